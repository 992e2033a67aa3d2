"""Model runners: ONNX Runtime and OpenVINO, for the exact (FP32) and the fast (BF16 or INT8) paths.

``open_model`` loads a file, reads and checks its contract against the graph, and returns a runner.
The exact path runs FP32 with parity to PyTorch: on OpenVINO's CPU plugin when it is installed and no
ONNX Runtime GPU provider is (its JIT convolutions run the DF-VO decoders ~1.3x faster than ONNX Runtime's
on these CPUs: ``dfvo bench inference`` prints both), else on ONNX Runtime. The fast path is OpenVINO
with BF16 where the CPU has native BF16 (AVX-512 BF16 or AMX), else INT8: the model's quantised variant
(``x.int8.onnx`` beside ``x.onnx``, ``models.quantize``) on OpenVINO when installed, else on ONNX Runtime,
where the CPU has integer dot products worth using (AVX2 but not on AMD Zen/Zen+, AVX-VNNI/AVX-512 VNNI,
or ARM's dot product; :mod:`models.hardware` says what this CPU has). ``resolve_precision`` says which
path a request takes here and why. ``exact_engine`` says which engine the exact path uses here.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from models.contract import ContractError, ModelContract, ModelKind
from models.hardware import fast_path_support, has_openvino, int8_gains_nothing, int8_path_support, machine

__all__ = [
    "Engine",
    "Precision",
    "Runner",
    "RuntimeOptions",
    "default_providers",
    "exact_engine",
    "fast_path_support",
    "int8_path_support",
    "machine",
    "open_model",
    "resolve_precision",
    "runs_on",
]


class Precision(StrEnum):
    EXACT = "exact"  # FP32, parity with PyTorch
    FAST = "fast"  # BF16 where the hardware has it, else INT8 where it pays, else exact (said so)
    AUTO = "auto"  # the same as fast (kept for configurations that name it)
    BF16 = "bf16"  # BF16 or an error
    INT8 = "int8"  # the model's INT8 variant or an error


def default_providers() -> tuple[str, ...]:
    names = [p.strip() for p in os.environ.get("DFVO_PROVIDERS", "CUDAExecutionProvider").split(",") if p.strip()]
    return (*[p for p in names if p != "CPUExecutionProvider"], "CPUExecutionProvider")


class Engine(StrEnum):
    """Which runtime runs the exact path (``DFVO_EXACT_ENGINE``; the fast path is always OpenVINO)."""

    AUTO = "auto"  # OpenVINO FP32 on CPU when installed and no ONNX Runtime GPU provider is; else ONNX Runtime
    ONNXRUNTIME = "onnxruntime"
    OPENVINO = "openvino"


def _engine_from_env() -> Engine:
    value = os.environ.get("DFVO_EXACT_ENGINE", "auto")
    try:
        return Engine(value)
    except ValueError:
        raise ValueError(f"DFVO_EXACT_ENGINE={value!r}: use one of {', '.join(e.value for e in Engine)}") from None


@dataclass(frozen=True)
class RuntimeOptions:
    precision: Precision = Precision.EXACT
    threads: int | None = None  # intra-op threads; None = all cores
    # ONNX Runtime execution providers in order of preference, those not installed skipped; CPU always
    # last. ``DFVO_PROVIDERS`` (comma-separated) overrides for every process (workers inherit it).
    providers: tuple[str, ...] = field(default_factory=default_providers)
    engine: Engine = field(default_factory=_engine_from_env)


def exact_engine(options: RuntimeOptions | None = None) -> Engine:
    """The engine of the exact path under ``options``: ONNX Runtime or OpenVINO (never ``auto``)."""
    options = options or RuntimeOptions()
    if options.engine is not Engine.AUTO:
        return options.engine
    import onnxruntime as ort

    gpu = [p for p in options.providers if p != "CPUExecutionProvider" and p in ort.get_available_providers()]
    return Engine.OPENVINO if has_openvino() and not gpu else Engine.ONNXRUNTIME


class Runner(Protocol):
    contract: ModelContract
    input_names: list[str]
    backend: str

    def run(self, feeds: Mapping[str, Any]) -> list[NDArray[np.float32]]:
        """Outputs as arrays; ``feeds`` are arrays, or what ``run_intermediate`` of this runtime gave."""
        ...

    def run_intermediate(self, feeds: Mapping[str, Any]) -> list[Any]:
        """Outputs that only feed another graph of this runtime (the flow features for the decoder),
        in the runtime's own form."""
        ...


def resolve_precision(precision: Precision | str) -> tuple[Precision, str]:
    """(EXACT, BF16 or INT8, why): the path a request for ``precision`` takes on this CPU. ``fast`` and
    ``auto`` take BF16 where the CPU has it, else INT8 where that pays, else exact; ``bf16`` and ``int8``
    raise ``ContractError`` where they are unavailable."""
    precision = Precision(precision)
    if precision is Precision.EXACT:
        return Precision.EXACT, "FP32"
    bf16, bf16_reason = fast_path_support()
    int8, int8_reason = int8_path_support()
    if precision is Precision.BF16 or (precision in (Precision.FAST, Precision.AUTO) and bf16):
        if not bf16:
            raise ContractError(f"BF16 path requested but unavailable: {bf16_reason}")
        return Precision.BF16, bf16_reason
    no_gain = int8_gains_nothing() if precision is not Precision.INT8 else None
    if int8 and no_gain is not None:  # fast/auto: the exact path is as fast here
        return Precision.EXACT, f"exact: {no_gain}; no BF16 here ({bf16_reason})"
    if precision is Precision.INT8 or int8:
        if not int8:
            raise ContractError(f"INT8 path requested but unavailable: {int8_reason}")
        return Precision.INT8, f"{int8_reason}; no BF16 here ({bf16_reason})" if not bf16 else int8_reason
    return Precision.EXACT, f"exact: {int8_reason}"


def runs_on(resolved: Precision, options: RuntimeOptions | None = None) -> Engine:
    """The engine a resolved path (EXACT, BF16, INT8) runs on here: BF16 on OpenVINO, INT8 on OpenVINO when
    installed (else ONNX Runtime), exact on ``exact_engine``."""
    if resolved is Precision.BF16 or (resolved is Precision.INT8 and has_openvino()):
        return Engine.OPENVINO
    return Engine.ONNXRUNTIME if resolved is Precision.INT8 else exact_engine(options)


def _check_graph(contract: ModelContract, path: Path, inputs: list[tuple[str, list[Any]]], n_outputs: int) -> None:
    expected_inputs = {
        ModelKind.DEPTH: 1,
        ModelKind.FLOW_PAIR: 2,
        ModelKind.FLOW_FEATURES: 1,
        ModelKind.FLOW_DECODER: sum(map(len, contract.flow.decoder_inputs())) if contract.flow else 0,
    }[contract.kind]
    if len(inputs) != expected_inputs:
        raise ContractError(f"{path.name}: contract field 'kind' is wrong: a {contract.kind} graph has "
                            f"{expected_inputs} inputs, this one has {len(inputs)}")  # fmt: skip
    if contract.kind is ModelKind.FLOW_FEATURES:
        assert contract.flow is not None
        if n_outputs != contract.flow.num_feature_tensors:
            raise ContractError(f"{path.name}: contract field 'flow.num_feature_tensors' is wrong: the graph "
                                f"has {n_outputs} outputs")  # fmt: skip
    elif n_outputs != 1:
        raise ContractError(f"{path.name}: contract field 'kind' is wrong: expected one output, found {n_outputs}")
    if contract.kind in (ModelKind.DEPTH, ModelKind.FLOW_PAIR, ModelKind.FLOW_FEATURES):
        for name, shape in inputs:
            if len(shape) != 4 or shape[1] != 3:
                raise ContractError(f"{path.name}: contract field 'input.layout' is wrong: input '{name}' has "
                                    f"shape {shape}, not N×3×H×W")  # fmt: skip
            spec = contract.input
            if (
                spec.width is not None
                and isinstance(shape[3], int)
                and (shape[2], shape[3]) != (spec.height, spec.width)
            ):
                raise ContractError(f"{path.name}: contract field 'input.width' is wrong: the graph takes "
                                    f"{shape[3]}x{shape[2]}, the contract says {spec.width}x{spec.height}")  # fmt: skip


class _OrtRunner:
    backend = "onnxruntime"

    def __init__(self, path: Path, options: RuntimeOptions, optimise: bool = True) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        level = ort.GraphOptimizationLevel
        so.graph_optimization_level = level.ORT_ENABLE_ALL if optimise else level.ORT_DISABLE_ALL
        so.intra_op_num_threads = options.threads or (os.cpu_count() or 1)
        available = set(ort.get_available_providers())
        providers = [p for p in options.providers if p in available] or ["CPUExecutionProvider"]
        try:
            self.session = ort.InferenceSession(str(path), so, providers=providers)
        except Exception as exc:  # ORT raises its own exception types for unreadable models
            raise ContractError(f"{path.name}: ONNX Runtime cannot load it: {exc}") from exc
        self.contract = ModelContract.from_metadata(self.session.get_modelmeta().custom_metadata_map, path)
        ins = [(i.name, list(i.shape)) for i in self.session.get_inputs()]
        _check_graph(self.contract, path, ins, len(self.session.get_outputs()))
        self.input_names = [name for name, _ in ins]
        self.providers = self.session.get_providers()

    def run(self, feeds: Mapping[str, Any]) -> list[NDArray[np.float32]]:
        return [np.asarray(o) for o in self.session.run(None, dict(feeds))]

    def run_intermediate(self, feeds: Mapping[str, Any]) -> list[Any]:
        return list(self.run(feeds))


class _OpenVinoRunner:
    """OpenVINO CPU at FP32 (exact) or BF16 (fast) inference precision. Each input-shape signature is
    compiled once with static shapes (a dynamic batch costs ~25 % on the flow decoder). Inputs are read
    in place (copying the decoder's cached feature tensors in cost ~15 % of a BF16 frame). Large outputs
    (the flow features graph's ~60 MB) are handed out without a copy: such a call runs on an infer request
    of its own, whose output tensors the returned arrays keep alive; small ones are copied out of a pooled
    request. At BF16 the flow features cross from the features graph to the decoder as BF16 tensors (the
    precision they were computed in): no FP32 round trip and half the memory (~8 % of a fast frame); the
    image pyramid stays FP32. Safe to run from several threads."""

    _SHARE_OUTPUTS_BYTES = 4 << 20

    def __init__(self, path: Path, options: RuntimeOptions, contract: ModelContract, input_names: list[str],
                 precision: str) -> None:  # fmt: skip
        import openvino as ov

        self.core = ov.Core()
        self.path = path
        self.backend = f"openvino-{precision}"
        self.config = {"INFERENCE_PRECISION_HINT": precision, "PERFORMANCE_HINT": "LATENCY"}
        if options.threads:
            self.config["INFERENCE_NUM_THREADS"] = str(options.threads)
            if options.threads < (os.cpu_count() or 1):
                # a share of the cores (pool workers): unpinned, else every worker pins its threads to the
                # same first cores (dfvo bench load, two workers on two cores: 0.87 frames/s pinned, 1.77 not)
                self.config["ENABLE_CPU_PINNING"] = "NO"
        self.contract = contract
        self.input_names = input_names
        self._bf16_features = precision == "bf16" and contract.kind in (ModelKind.FLOW_FEATURES, ModelKind.FLOW_DECODER)
        self._compiled: dict[tuple[tuple[int, ...], ...], _Compiled] = {}  # per input-shape signature
        self._lock = threading.Lock()

    @staticmethod
    def _is_feature(port: Any) -> bool:
        """A feature tensor (more than 3 channels), not an image of the pyramid."""
        shape = port.get_partial_shape()
        return bool(len(shape) == 4 and shape[1].is_static and shape[1].get_length() > 3)

    def _compiled_for(self, feeds: Mapping[str, Any]) -> _Compiled:
        key = tuple(tuple(int(d) for d in feeds[name].shape) for name in self.input_names)
        with self._lock:
            if key not in self._compiled:
                import openvino as ov
                from openvino.preprocess import PrePostProcessor

                model = self.core.read_model(str(self.path))
                model.reshape({name: list(shape) for name, shape in zip(self.input_names, key, strict=True)})
                features = self.contract.kind is ModelKind.FLOW_FEATURES
                bf16 = [False] * len(model.outputs)
                if self._bf16_features:
                    ppp = PrePostProcessor(model)
                    for i, port in enumerate(model.outputs if features else model.inputs):
                        if self._is_feature(port):
                            (ppp.output(i) if features else ppp.input(i)).tensor().set_element_type(ov.Type.bf16)
                    model = ppp.build()
                    bf16 = [features and self._is_feature(o) for o in model.outputs]
                compiled = self.core.compile_model(model, "CPU", self.config)
                out_bytes = sum(4 * int(np.prod(o.get_shape())) for o in compiled.outputs)
                self._compiled[key] = _Compiled(compiled, out_bytes > self._SHARE_OUTPUTS_BYTES, bf16)
            return self._compiled[key]

    @staticmethod
    def _infer_shared(compiled: _Compiled, feeds: Mapping[str, Any]) -> tuple[Any, Any]:
        """(request, result) on an infer request of its own: what it hands out stays valid."""
        request = compiled.model.create_infer_request()
        return request, request.infer(dict(feeds), share_inputs=True, share_outputs=True)

    def run(self, feeds: Mapping[str, Any]) -> list[NDArray[np.float32]]:
        compiled = self._compiled_for(feeds)
        if compiled.share_outputs:
            _, result = self._infer_shared(compiled, feeds)
            return [np.asarray(result[o]) for o in compiled.model.outputs]
        with self._lock:
            request = compiled.idle.pop() if compiled.idle else compiled.model.create_infer_request()
        try:
            result = request.infer(dict(feeds), share_inputs=True)  # outputs are copies: the request is reused
            return [np.asarray(result[o]) for o in compiled.model.outputs]
        finally:
            with self._lock:
                compiled.idle.append(request)

    def run_intermediate(self, feeds: Mapping[str, Any]) -> list[Any]:
        compiled = self._compiled_for(feeds)
        if not (compiled.share_outputs and any(compiled.bf16_outputs)):
            return list(self.run(feeds))
        request, result = self._infer_shared(compiled, feeds)
        # BF16 tensors as OpenVINO tensors (NumPy has no bfloat16), the FP32 images as arrays
        return [
            request.get_output_tensor(i) if bf16 else np.asarray(result[o])
            for i, (o, bf16) in enumerate(zip(compiled.model.outputs, compiled.bf16_outputs, strict=True))
        ]


@dataclass
class _Compiled:
    """One input-shape signature of an OpenVINO model."""

    model: Any  # the compiled model
    share_outputs: bool  # outputs handed out without a copy (each call on a request of its own)
    bf16_outputs: list[bool]  # per output: a BF16 tensor for the next graph (the flow features)
    idle: list[Any] = field(default_factory=list)  # requests free to reuse (calls that copy outputs out)


def open_model(path: str | Path, options: RuntimeOptions | None = None) -> Runner:
    """Load and check a model file on the path ``options.precision`` resolves to here
    (``resolve_precision``): FP32, BF16, or the file's INT8 variant. A fast request for a model without
    an INT8 variant, or on a CPU with no fast path, runs exact (``Runner.backend`` says so); an ``int8``
    request fails. A file named as an INT8 variant (its contract must say so) runs as what it is."""
    from models.quantize import INT8_SUFFIX, int8_variant

    options = options or RuntimeOptions()
    path = Path(path)
    if not path.is_file():
        raise ContractError(f"{path}: no such model file")
    resolved, _ = resolve_precision(options.precision)
    wants_fast = options.precision in (Precision.FAST, Precision.AUTO)
    no_gain = int8_gains_nothing() if wants_fast and resolved is Precision.EXACT else None
    why = f"INT8 no faster on this CPU ({no_gain})" if no_gain else "no fast path on this CPU"
    note = f" (exact: {why})" if wants_fast and resolved is Precision.EXACT else ""
    if resolved is Precision.INT8 and not path.name.endswith(INT8_SUFFIX):
        variant = int8_variant(path)
        if variant.is_file():
            path = variant
        elif options.precision is Precision.INT8:
            raise ContractError(f"{path.name}: no INT8 variant ({variant.name}); `dfvo models quantize {path}` "
                                "makes one")  # fmt: skip
        else:
            resolved, note = Precision.EXACT, " (exact: no INT8 variant)"
    elif resolved is not Precision.INT8 and path.name.endswith(INT8_SUFFIX):
        resolved, note = Precision.INT8, ""  # asked for by name: it runs as what it is
    engine = runs_on(resolved, options)
    # always: ONNX Runtime validates the contract against the graph (unoptimised when it will not run it)
    ort_runner = _OrtRunner(path, options, optimise=engine is Engine.ONNXRUNTIME)
    is_int8 = ort_runner.contract.precision == "int8"
    if (resolved is Precision.INT8) != is_int8:
        raise ContractError(f"{path.name}: contract field 'precision' is wrong: the file is named as "
                            f"{'an INT8' if resolved is Precision.INT8 else 'an FP32'} model, its contract says "
                            f"{ort_runner.contract.precision}")  # fmt: skip
    runner: _OrtRunner | _OpenVinoRunner = ort_runner
    if engine is Engine.OPENVINO:
        if not has_openvino():
            raise ContractError("exact engine 'openvino' requested but the openvino package is not installed")
        hint = "bf16" if resolved is Precision.BF16 else "f32"
        runner = _OpenVinoRunner(path, options, ort_runner.contract, ort_runner.input_names, hint)
    kind = "int8" if is_int8 else "bf16" if resolved is Precision.BF16 else "f32"
    runner.backend = "onnxruntime" if (engine, kind) == (Engine.ONNXRUNTIME, "f32") else f"{engine.value}-{kind}"
    runner.backend += note
    return runner
