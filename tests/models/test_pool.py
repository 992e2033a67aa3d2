import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from dfvo_core import Frame, Intrinsics
from dfvo_core.frames import FramePreparer, PreparedFrame
from dfvo_core.sources import DisFlow
from models.pool import InferencePool, PoolBusyError, PoolClosedError, WorkerCrashedError
from models.recipe import DepthKind, FlowKind, SourceRecipe
from models.sources import OnnxDepth, OnnxFlow

CAM = Intrinsics(300, 300, 159.5, 47.5, 320, 96)


def frames(n: int, seed: int = 0, size: tuple[int, int] = (320, 96)) -> list[PreparedFrame]:
    cam = Intrinsics(300, 300, size[0] / 2 - 0.5, size[1] / 2 - 0.5, *size)
    prep = FramePreparer(cam, size)
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (size[1] + 8, size[0] + 8), np.uint8)
    return [prep.prepare(Frame(k, np.ascontiguousarray(base[k : k + size[1], k : k + size[0]]))) for k in range(n)]


@pytest.fixture(scope="module")
def pool() -> Iterator[InferencePool]:
    with InferencePool(SourceRecipe(DepthKind.NONE, FlowKind.DIS), workers=2, max_pending=8) as p:
        yield p


def test_results_match_in_process_sources_for_concurrent_streams(pool: InferencePool) -> None:
    a, b = frames(4, seed=1), frames(4, seed=2)
    futures = [(s, k, pool.submit(s, f[k], f[k - 1].image_work)) for s, f in (("a", a), ("b", b)) for k in range(1, 4)]
    dis = DisFlow("medium")
    for stream, k, fut in futures:
        seq = a if stream == "a" else b
        got = fut.result(30)
        expected = dis.flow_pair(seq[k - 1].image_work, seq[k].image_work)
        assert got.flow is not None and np.array_equal(got.flow.forward_hw2, expected.forward_hw2)
        assert got.worker_pid == pool.worker_pids[pool.worker_for(stream)]
    assert pool.pending == 0


def test_a_crashed_request_fails_clearly_and_the_worker_is_replaced(pool: InferencePool) -> None:
    f = frames(3)

    def wait_for_restarts(n: int) -> None:
        deadline = time.time() + 30
        while pool.restarts < n and time.time() < deadline:
            time.sleep(0.05)
        assert pool.restarts == n

    restarts = pool.restarts
    with pytest.raises(WorkerCrashedError, match="died"):
        pool.submit("crashy", f[1], f[0].image_work, _crash=True).result(30)
    wait_for_restarts(restarts + 1)
    victim = pool.worker_pids[pool.worker_for("other")]
    os.kill(victim, signal.SIGKILL)  # killed from outside, while idle
    wait_for_restarts(restarts + 2)
    assert victim not in pool.worker_pids
    assert pool.infer("other", f[2], f[1].image_work).flow is not None
    assert pool.pending == 0


def test_a_full_queue_pushes_back() -> None:
    big = frames(2, size=(1600, 480))
    with InferencePool(SourceRecipe(DepthKind.NONE, FlowKind.DIS_FINE), workers=1, max_pending=1) as p:
        first = p.submit("s", big[1], big[0].image_work)
        with pytest.raises(PoolBusyError, match="in flight"):
            p.submit("s", big[1], big[0].image_work)
        assert first.result(60).flow is not None
        p.submit("s", big[1], big[0].image_work).result(60)  # a slot is free again
    with pytest.raises(PoolClosedError):
        p.submit("s", big[1], big[0].image_work)


def test_onnx_models_in_workers(tiny_models: dict[str, Path]) -> None:
    prep = FramePreparer(Intrinsics(50, 50, 31.5, 15.5, 64, 32), (64, 32))
    f0, f1 = (prep.prepare(Frame(k, np.full((32, 64, 3), 40 * k, np.uint8))) for k in range(2))
    spec = SourceRecipe(DepthKind.MODEL, FlowKind.MODEL, tiny_models["depth"], tiny_models["flow_features"])
    with InferencePool(spec, workers=1) as p:
        got = p.infer("s", f1, f0.image_work)
    expected_flow = OnnxFlow(tiny_models["flow_features"]).flow_pair(f0.image_work, f1.image_work)
    expected_depth = OnnxDepth(tiny_models["depth"]).depth(f1)
    assert got.flow is not None and np.allclose(got.flow.forward_hw2, expected_flow.forward_hw2)
    assert got.depth_hw is not None and expected_depth is not None and np.allclose(got.depth_hw, expected_depth)
    assert {"depth", "flow"} <= set(got.timings_ms)


def test_a_broken_spec_fails_at_start(tmp_path: Path) -> None:
    from models.pool import InferenceError

    with pytest.raises(InferenceError, match="failed to start"):
        InferencePool(SourceRecipe(DepthKind.NONE, FlowKind.MODEL, flow_model=tmp_path / "missing.onnx"), workers=1)


def test_streams_spread_evenly_over_workers() -> None:
    with InferencePool(SourceRecipe(DepthKind.NONE, FlowKind.DIS_FAST), workers=2) as fresh:
        placed = [fresh.worker_for(f"session-{i}") for i in range(4)]
        assert sorted(placed) == [0, 0, 1, 1]
        assert [fresh.worker_for(f"session-{i}") for i in range(4)] == placed  # sticky
