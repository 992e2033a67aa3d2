"""INT8 post-training quantisation of depth and flow models (ONNX Runtime static QDQ), and where a
model's INT8 variant lives.

``quantize(path, images)`` writes ``<stem>.int8.onnx`` beside ``path`` (a flow features graph: its
decoder's INT8 variant too, which the new contract names), calibrated on ``images``: by default the
project's own renders (:func:`synthetic_calibration`, so the shipped files need no third-party data),
or frames a user gives (``dfvo models quantize --calib DIR``). Convolutions only are quantised
(weights int8 per output channel, activations uint8 per tensor, min–max calibration); everything
else, LiteFlowNet's correlation and warping included, stays FP32. Which convolutions stay FP32 is
chosen by measurement: all of them are quantised if the INT8 output on held-back calibration images is
then within ``tolerance`` (relative mean error against FP32); else each convolution's own error is
measured and the worst are kept FP32, 1, 2, 4, … of them, until the tolerance is met. The contract records the
precision, the calibration set and the layers kept FP32.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from models.contract import METADATA_KEY, ModelContract, ModelKind

__all__ = [
    "INT8_SUFFIX",
    "QuantReport",
    "decoder_feeds",
    "image_feeds",
    "int8_variant",
    "quantize",
    "read_contract",
    "relative_error_on",
    "synthetic_calibration",
]

INT8_SUFFIX = ".int8.onnx"
EXCLUDE_STEPS = (0, 1, 2, 4, 8, 16)  # the most sensitive convolutions kept FP32, tried in this order

Feeds = dict[str, NDArray[np.float32]]


def int8_variant(path: Path) -> Path:
    """Where the INT8 variant of a model file lives (beside it: ``x.onnx`` → ``x.int8.onnx``)."""
    return path if path.name.endswith(INT8_SUFFIX) else path.with_name(path.name[: -len(".onnx")] + INT8_SUFFIX)


def read_contract(path: Path) -> ModelContract:
    """The contract of a model file, read from its metadata (or sidecar) without building a session."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    return ModelContract.from_metadata({p.key: p.value for p in model.metadata_props}, path)


def synthetic_calibration(width: int = 640, height: int = 192, n: int = 24, seed: int = 11) -> list[NDArray[np.uint8]]:
    """BGR frames the project renders itself: a street drive and a handheld room walk, alternating
    (what the shipped INT8 files are calibrated on)."""
    from dfvo_core import Intrinsics
    from dfvo_core.synthetic import RoomScene, StreetScene, handheld_trajectory, street_trajectory

    street_cam = Intrinsics(0.58 * width, 0.58 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    room_cam = Intrinsics(0.9 * width, 0.9 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    street, room = StreetScene(seed=seed), RoomScene(seed=seed)
    out = []
    poses_s, poses_r = street_trajectory(n, seed=seed), handheld_trajectory(n, "orbit", seed=seed, fps=6.0)
    for k in range(n):
        grey, _ = street.render(street_cam, poses_s[k]) if k % 4 < 2 else room.render(room_cam, poses_r[k])
        out.append(np.repeat(grey[:, :, None], 3, axis=2))
    return out


@dataclass(frozen=True)
class QuantReport:
    """What ``quantize`` wrote and measured: per file, its relative error on held-back images and the
    convolutions kept FP32."""

    files: tuple[Path, ...]
    relative_error: tuple[float, ...]
    fp32_convs: tuple[int, ...]
    calibration: str
    images: int


def image_feeds(path: Path, contract: ModelContract, images: Sequence[NDArray[np.uint8]]) -> list[Feeds]:
    """Network inputs for each image (depth, flow features) or consecutive pair (flow_pair)."""
    import onnxruntime as ort

    from models.sources import _to_tensor, network_size

    names = [i.name for i in ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_inputs()]
    spec = contract.input
    h, w = images[0].shape[:2]
    width, height = (spec.width, spec.height) if spec.width and spec.height else network_size(h, w)[::-1]
    tensors = [_to_tensor(im, spec, width, height) for im in images]
    if contract.kind is ModelKind.FLOW_PAIR:
        pairs = list(itertools.pairwise(tensors))
        return [{names[0]: np.concatenate([a, b]), names[1]: np.concatenate([b, a])} for a, b in pairs]
    return [{names[0]: t} for t in tensors]


def decoder_feeds(features: Path, decoder: Path, contract: ModelContract, image_feeds: list[Feeds]) -> list[Feeds]:
    """Decoder inputs for consecutive pairs, both directions, from the FP32 features graph
    (``contract``: the decoder's, which names the feature tensors it takes)."""
    import onnxruntime as ort

    f_sess = ort.InferenceSession(str(features), providers=["CPUExecutionProvider"])
    names = [i.name for i in ort.InferenceSession(str(decoder), providers=["CPUExecutionProvider"]).get_inputs()]
    assert contract.flow is not None
    first, second = contract.flow.decoder_inputs()
    feats = [f_sess.run(None, feeds) for feeds in image_feeds]
    out = []
    for a, b in itertools.pairwise(feats):
        for one, two in ((a, b), (b, a)):
            out.append(dict(zip(names, [one[i] for i in first] + [two[i] for i in second], strict=True)))
    return out


def _conv_names(path: Path) -> list[str]:
    """The graph's convolutions."""
    import onnx

    graph = onnx.load(str(path)).graph
    return [n.name for n in reversed(graph.node) if n.op_type in ("Conv", "ConvTranspose")]


class _Reader:
    def __init__(self, feeds: list[Feeds]) -> None:
        self._it: Iterator[Feeds] = iter(feeds)

    def get_next(self) -> Feeds | None:
        return next(self._it, None)

    def rewind(self) -> None:  # ONNX Runtime calls it between calibration passes
        pass


def _relative_error(fp32: Path, int8: Path, feeds: list[Feeds]) -> float:
    import onnxruntime as ort

    a = ort.InferenceSession(str(fp32), providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(str(int8), providers=["CPUExecutionProvider"])
    errs = []  # per output tensor (a features graph has many), per image
    for f in feeds:
        for ra, rb in zip(a.run(None, f), b.run(None, f), strict=True):
            errs.append(float(np.abs(ra - rb).mean() / max(float(np.abs(ra).mean()), 1e-12)))
    return float(np.mean(errs))


def _quantize_static(pre: Path, out: Path, calib: list[Feeds], exclude: list[str],
                     only: list[str] | None = None) -> None:  # fmt: skip
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(
        str(pre), str(out), _Reader(calib), quant_format=QuantFormat.QDQ, op_types_to_quantize=["Conv"],
        per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
        calibrate_method=CalibrationMethod.MinMax, nodes_to_exclude=exclude, nodes_to_quantize=only,
    )  # fmt: skip


def _quantize_one(src: Path, dst: Path, calib: list[Feeds], check: list[Feeds], tolerance: float,
                  contract: ModelContract, calibration: str) -> tuple[float, int]:  # fmt: skip
    """Quantise ``src`` into ``dst`` with few FP32 convolutions: all quantised if that meets
    ``tolerance``; else each convolution's own error is measured (it alone quantised) and the worst are
    kept FP32, 1, 2, 4, … of them, until the tolerance is met."""
    import onnx
    from onnxruntime.quantization.shape_inference import quant_pre_process

    best: tuple[float, int, bytes] | None = None
    with tempfile.TemporaryDirectory() as tmp:
        pre, out, source = Path(tmp) / "pre.onnx", Path(tmp) / "int8.onnx", src.resolve()
        with contextlib.chdir(tmp):  # the pre-processor leaves scratch files in the working directory
            quant_pre_process(str(source), str(pre), skip_symbolic_shape=True)
        convs = _conv_names(pre)
        order: list[str] = []
        tried: list[str] = []
        for keep in EXCLUDE_STEPS:
            if keep > len(convs):
                break
            if keep and not order:  # the sensitivity of each convolution, worst first
                errors = {}
                for name in convs:
                    _quantize_static(pre, out, calib[:4], [], [name])
                    errors[name] = _relative_error(src, out, check[:2])
                order = sorted(convs, key=lambda n: -errors[n])
            _quantize_static(pre, out, calib, order[:keep])
            err = _relative_error(src, out, check)
            tried.append(f"{keep}: {err:.4f}")
            if best is None or err < best[0] or err <= tolerance:
                best = (err, keep, out.read_bytes())
            if err <= tolerance:
                break
    assert best is not None
    err, keep, data = best
    model = onnx.load_from_string(data)
    provenance = dict(contract.provenance) | {
        "quantised_from": src.name, "quantised_from_sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
        "calibration": calibration, "int8_relative_error": f"{err:.4g}", "fp32_convolutions": str(keep),
        "int8_search": "FP32 convolutions: relative error; " + ", ".join(tried),
        "fp32_convolution_names": ", ".join(order[:keep]),
        "quantiser": "onnxruntime.quantization.quantize_static (QDQ, Conv only, per-channel int8 weights, "
                     "uint8 activations, min-max)",
    }  # fmt: skip
    new = contract.model_copy(update={"precision": "int8", "provenance": provenance})
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, new.to_json()
    onnx.save(model, str(dst))
    return err, keep


def _split(feeds: list[Feeds], held_back: int) -> tuple[list[Feeds], list[Feeds]]:
    """(calibration, check): ``held_back`` feeds evenly spread over the sequence are the check."""
    picked = set(np.linspace(0, len(feeds) - 1, held_back + 2)[1:-1].round().astype(int).tolist())
    return [f for i, f in enumerate(feeds) if i not in picked], [f for i, f in enumerate(feeds) if i in picked]


def quantize(path: Path, images: Sequence[NDArray[np.uint8]], calibration: str = "synthetic renders",
             tolerance: float = 0.02, held_back: int = 4) -> QuantReport:  # fmt: skip
    """Write the INT8 variant of ``path`` (and of its decoder) beside it; ``images`` are BGR frames in
    sequence order (flow models see consecutive pairs); ``held_back`` of them, evenly spread, only
    measure the error."""
    if len(images) < held_back + 3:
        raise ValueError(f"calibration needs at least {held_back + 3} images, got {len(images)}")
    contract = read_contract(path)
    if contract.precision == "int8":
        raise ValueError(f"{path.name} is already INT8")
    if contract.kind is ModelKind.FLOW_DECODER:
        raise ValueError(f"{path.name} is a flow decoder: quantise its features graph, which names it")
    feeds = image_feeds(path, contract, images)
    tag = f"{calibration} ({len(images) - held_back} images, {images[0].shape[1]}x{images[0].shape[0]})"
    dst = int8_variant(path)
    files, errors, kept = [dst], [], []
    if contract.kind is ModelKind.FLOW_FEATURES:
        assert contract.flow is not None and contract.flow.decoder_file
        dec_src = path.with_name(contract.flow.decoder_file)
        dec_dst = int8_variant(dec_src)
        dec_contract = read_contract(dec_src)
        dec_feeds = decoder_feeds(path, dec_src, dec_contract, feeds)
        err, keep = _quantize_one(dec_src, dec_dst, *_split(dec_feeds, 2 * held_back), tolerance, dec_contract, tag)
        files.append(dec_dst)
        errors.append(err)
        kept.append(keep)
        contract = contract.model_copy(update={"flow": contract.flow.model_copy(update={"decoder_file": dec_dst.name})})
    err, keep = _quantize_one(path, dst, *_split(feeds, held_back), tolerance, contract, tag)
    errors.insert(0, err)
    kept.insert(0, keep)
    return QuantReport(tuple(files), tuple(errors), tuple(kept), tag, len(images) - held_back)


def relative_error_on(path: Path, images: Sequence[NDArray[np.uint8]]) -> float:
    """The INT8 variant of ``path`` against ``path`` itself on other frames (BGR, sequence order): the
    relative mean output error, as the search measured it on its held-back frames."""
    contract = read_contract(path)
    if contract.kind is ModelKind.FLOW_FEATURES:
        raise ValueError(f"{path.name}: checking a features + decoder pair on other frames is not supported")
    return _relative_error(path, int8_variant(path), image_feeds(path, contract, images))


def describe(report: QuantReport) -> list[str]:
    """One line per file written (for the CLI)."""
    return [f"{f.name}: relative error {e:.4f} on held-back images, {k} convolution(s) kept FP32"
            for f, e, k in zip(report.files, report.relative_error, report.fp32_convs, strict=True)]  # fmt: skip
