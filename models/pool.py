"""Depth and flow inference in a pool of worker processes.

* Each worker process builds its own depth and flow sources (ONNX Runtime / OpenVINO sessions, or the
  classical DIS / stereo sources) from a :class:`~models.recipe.SourceRecipe` and runs depth of the current
  frame and flow of the pair concurrently (two threads; the runtimes release the GIL).
* A stream's frames go to one worker (``crc32(stream) % N``), so its flow features stay cached there;
  every request still carries the reference image, so a replaced worker recomputes what it lacks.
* Images and results cross the process boundary through shared memory: one copy in, one copy out.
* At most ``max_pending`` requests are in flight; more raise :class:`PoolBusyError` (backpressure).
* A worker that dies is replaced; the requests it held fail with :class:`WorkerCrashedError`.

Errors::

    InferenceError
    ├── PoolBusyError        the bounded queue is full (retry later)
    ├── WorkerCrashedError   the worker died while holding the request
    └── PoolClosedError      the pool was shut down
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import time
import traceback
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from dfvo_core.frames import PreparedFrame
from dfvo_core.types import FlowPair
from models.measure import InferenceResult
from models.recipe import NetworkCache, SourceRecipe, build_sources

__all__ = [
    "InferenceError",
    "InferencePool",
    "InferenceResult",
    "PoolBusyError",
    "PoolClosedError",
    "WorkerCrashedError",
]


class InferenceError(RuntimeError):
    """Base class of the pool's errors."""


class PoolBusyError(InferenceError):
    """Too many requests in flight."""


class WorkerCrashedError(InferenceError):
    """The worker process died while it held the request."""


class PoolClosedError(InferenceError):
    """The pool has been shut down."""


# ---------------------------------------------------------------- shared memory packing


def _pack(arrays: dict[str, NDArray[Any]]) -> tuple[SharedMemory | None, list[tuple[str, str, tuple[int, ...], int]]]:
    layout, offset = [], 0
    for name, arr in arrays.items():
        layout.append((name, arr.dtype.str, arr.shape, offset))
        offset += (arr.nbytes + 63) // 64 * 64
    if offset == 0:
        return None, layout
    shm = SharedMemory(create=True, size=offset)
    for (_, _, _, off), arr in zip(layout, arrays.values(), strict=True):
        np.ndarray(arr.shape, arr.dtype, buffer=shm.buf, offset=off)[...] = arr
    return shm, layout


def _unpack(shm: SharedMemory | None, layout: list[tuple[str, str, tuple[int, ...], int]]) -> dict[str, NDArray[Any]]:
    """Copies out of the shared block, so it can be released at once."""
    if shm is None:
        return {}
    return {name: np.ndarray(shape, np.dtype(dt), buffer=shm.buf, offset=off).copy() for name, dt, shape, off in layout}


# ---------------------------------------------------------------- worker process


def _timed(timings: dict[str, float], name: str, fn: Any, *args: Any) -> Any:
    start = time.perf_counter()
    out = fn(*args)
    timings[name] = (time.perf_counter() - start) * 1e3
    return out


def _worker_main(conn: Connection, recipe: SourceRecipe, threads: int) -> None:
    try:  # each worker caches its streams' flow features
        depth_source, flow_source = build_sources(recipe, NetworkCache(recipe.precision, threads, flow_cache_size=16))
    except Exception as exc:  # reported to the parent, which fails the pool's start
        conn.send(("error", -1, f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", os.getpid(), None))
    executor = ThreadPoolExecutor(2)
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        req_id, shm_name, layout, meta = message
        try:
            shm = SharedMemory(name=shm_name) if shm_name else None
            arrays = _unpack(shm, layout)
            if shm is not None:
                shm.close()
            if meta.get("crash"):  # test hook: die like a segfault would
                os._exit(3)
            prepared = PreparedFrame(
                meta["index"], meta["timestamp"], arrays["image_native"], arrays["image_work"],
                arrays.get("right_native"), arrays.get("depth_native_m"), meta["camera_native"], meta["camera_work"],
            )  # fmt: skip
            timings: dict[str, float] = {}

            depth_f = (
                executor.submit(_timed, timings, "depth", depth_source.depth, prepared)
                if depth_source and meta["want_depth"]
                else None
            )
            flow_f = None
            if "image_ref_work" in arrays:
                flow_f = executor.submit(
                    _timed, timings, "flow", flow_source.flow_pair, arrays["image_ref_work"], arrays["image_work"]
                )
            out: dict[str, NDArray[Any]] = {}
            if depth_f is not None and (d := depth_f.result()) is not None:
                out["depth"] = d
            if flow_f is not None:
                pair = flow_f.result()
                out["forward"], out["backward"] = pair.forward_hw2, pair.backward_hw2
            out_shm, out_layout = _pack(out)
            conn.send(("ok", req_id, (out_shm.name if out_shm else None, out_layout, timings)))
            if out_shm is not None:
                out_shm.close()  # the parent unlinks it after copying out
        except Exception as exc:
            conn.send(("fail", req_id, f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=3)}"))


# ---------------------------------------------------------------- parent side


@dataclass
class _Worker:
    process: Any
    conn: Connection
    pid: int
    pending: dict[int, tuple[Future[InferenceResult], SharedMemory | None]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)


class InferencePool:
    """``submit(stream, frame, image_ref_work)`` → ``Future[InferenceResult]``: the pooled
    :class:`~models.measure.Measurer`."""

    ACTIVE_S = 30.0  # a stream without a request for this long no longer counts towards its worker's load
    MAX_STREAMS = 4096

    def __init__(
        self,
        recipe: SourceRecipe,
        workers: int = 1,
        max_pending: int = 8,
        start_timeout_s: float = 120.0,
        threads: int | None = None,
    ) -> None:
        """``threads``: intra-op threads of each worker's networks (None: cores / (2 · workers))."""
        if workers < 1 or max_pending < 1:
            raise ValueError("workers and max_pending must be at least 1")
        self.recipe = recipe
        self.max_pending = max_pending
        self.start_timeout_s = start_timeout_s
        cores = os.cpu_count() or 1
        self.threads = threads or max(1, cores // (2 * workers))
        self._ctx = mp.get_context("spawn")
        self._slots = threading.BoundedSemaphore(max_pending)
        self._next_id = 0
        self._id_lock = threading.Lock()
        self._affinity: dict[str, tuple[int, float]] = {}
        self._closed = False
        self.restarts = 0
        self._workers: list[_Worker] = [self._start_worker() for _ in range(workers)]

    # -- lifecycle
    def _start_worker(self) -> _Worker:
        parent, child = self._ctx.Pipe()
        process = self._ctx.Process(target=_worker_main, args=(child, self.recipe, self.threads), daemon=True)
        process.start()
        child.close()
        if not parent.poll(self.start_timeout_s):
            process.kill()
            raise InferenceError(f"inference worker did not start within {self.start_timeout_s:.0f} s")
        try:
            kind, pid, error = parent.recv()
        except EOFError as exc:
            raise InferenceError("inference worker died while starting") from exc
        if kind != "ready":
            process.join(5)
            raise InferenceError(f"inference worker failed to start: {error}")
        worker = _Worker(process, parent, pid)
        threading.Thread(target=self._reader, args=(worker,), daemon=True, name=f"dfvo-pool-{pid}").start()
        return worker

    def close(self) -> None:
        self._closed = True
        for w in self._workers:
            with contextlib.suppress(OSError):
                w.conn.send(None)
        for w in self._workers:
            w.process.join(5)
            if w.process.is_alive():
                w.process.kill()
            self._fail_all(w, PoolClosedError("the inference pool was shut down"))

    def __enter__(self) -> InferencePool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pending(self) -> int:
        return sum(len(w.pending) for w in self._workers)

    @property
    def worker_pids(self) -> list[int]:
        return [w.pid for w in self._workers]

    # -- requests
    def worker_for(self, stream: str) -> int:
        """The stream's worker: sticky (its feature cache lives there), first given to the worker with
        the fewest streams, so that sessions spread evenly (a hash leaves 3 of 4 on one worker often)."""
        now = time.monotonic()
        with self._id_lock:
            entry = self._affinity.pop(stream, None)
            if entry is None:
                counts = [0] * len(self._workers)
                for i, last in self._affinity.values():
                    if now - last < self.ACTIVE_S:  # streams that went quiet do not count
                        counts[i] += 1
                index = min(range(len(counts)), key=lambda i: (counts[i], i))
            else:
                index = entry[0]
            self._affinity[stream] = (index, now)  # most recently used last
            while len(self._affinity) > self.MAX_STREAMS:
                self._affinity.pop(next(iter(self._affinity)))
            return index

    def submit(
        self,
        stream: str,
        frame: PreparedFrame,
        image_ref_work: NDArray[np.uint8] | None,
        want_depth: bool = True,
        _crash: bool = False,
    ) -> Future[InferenceResult]:
        if self._closed:
            raise PoolClosedError("the inference pool was shut down")
        if not self._slots.acquire(blocking=False):
            raise PoolBusyError(f"{self.max_pending} inference requests are already in flight")
        arrays: dict[str, NDArray[Any]] = {"image_native": frame.image_native, "image_work": frame.image_work}
        if frame.right_native is not None:
            arrays["right_native"] = frame.right_native
        if frame.depth_native_m is not None:
            arrays["depth_native_m"] = frame.depth_native_m
        if image_ref_work is not None:
            arrays["image_ref_work"] = image_ref_work
        shm, layout = _pack(arrays)
        meta = {
            "index": frame.index, "timestamp": frame.timestamp, "camera_native": frame.camera_native,
            "camera_work": frame.camera_work, "want_depth": want_depth, "crash": _crash,
        }  # fmt: skip
        future: Future[InferenceResult] = Future()
        with self._id_lock:
            self._next_id += 1
            req_id = self._next_id
        worker = self._workers[self.worker_for(stream)]
        with worker.lock:
            worker.pending[req_id] = (future, shm)
        try:
            worker.conn.send((req_id, shm.name if shm else None, layout, meta))
        except (OSError, BrokenPipeError):
            self._resolve(worker, req_id, exc=WorkerCrashedError("the inference worker is gone"))
        return future

    def infer(self, stream: str, frame: PreparedFrame, image_ref_work: NDArray[np.uint8] | None,
              timeout_s: float | None = 60.0) -> InferenceResult:  # fmt: skip
        return self.submit(stream, frame, image_ref_work).result(timeout_s)

    # -- responses
    def _resolve(self, worker: _Worker, req_id: int, result: InferenceResult | None = None,
                 exc: BaseException | None = None) -> None:  # fmt: skip
        with worker.lock:
            entry = worker.pending.pop(req_id, None)
        if entry is None:
            return
        future, shm = entry
        if shm is not None:
            shm.close()
            shm.unlink()
        self._slots.release()
        if exc is not None:
            future.set_exception(exc)
        else:
            future.set_result(result)  # type: ignore[arg-type]

    def _fail_all(self, worker: _Worker, exc: BaseException) -> None:
        for req_id in list(worker.pending):
            self._resolve(worker, req_id, exc=exc)

    def _reader(self, worker: _Worker) -> None:
        while True:
            try:
                kind, req_id, payload = worker.conn.recv()
            except (EOFError, OSError):
                break
            if kind == "ok":
                name, layout, timings = payload
                out_shm = SharedMemory(name=name) if name else None
                arrays = _unpack(out_shm, layout)
                if out_shm is not None:
                    out_shm.close()
                    out_shm.unlink()
                flow = FlowPair(arrays["forward"], arrays["backward"]) if "forward" in arrays else None
                self._resolve(worker, req_id, InferenceResult(arrays.get("depth"), flow, timings, worker.pid))
            else:
                self._resolve(worker, req_id, exc=InferenceError(f"inference failed in worker {worker.pid}: {payload}"))
        # the connection closed: the worker exited or crashed
        worker.process.join(1)
        code = worker.process.exitcode
        self._fail_all(worker, WorkerCrashedError(f"inference worker {worker.pid} died (exit code {code})"))
        if self._closed:
            return
        index = self._workers.index(worker)
        try:
            self._workers[index] = self._start_worker()
            self.restarts += 1
        except InferenceError:
            self._closed = True  # cannot keep serving: every later submit fails clearly
