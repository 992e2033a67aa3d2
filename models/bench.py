"""``dfvo bench inference``: ms per frame for depth, flow and both, on the exact path, the fast paths
(BF16 where the CPU has it; INT8 on every CPU, on the models' INT8 variants, made here with
``models.quantize`` on the project's renders when the files have none) and PyTorch eager, side by side
in one run, interleaved frame by frame so machine noise hits all alike; with each path's output
difference against exact, and (``flow_check``) its flow error on real data.

A "frame" is what the tracker needs per new image: the depth of the current frame and the forward and
backward flow of the (previous, current) pair. Ours computes the current image's flow features (and its
share of the widest decoder convolutions) once, the previous image's come from the cache, and decodes
both directions; PyTorch eager runs the reference's way (``LiteFlowNet.forward_reference``), LiteFlowNet
on a batch of two pairs, so each image's features are computed twice per frame and again on the next
frame.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from dfvo_core import Intrinsics
from dfvo_core.frames import FramePreparer, PreparedFrame
from dfvo_core.synthetic import StreetScene, street_trajectory
from models.contract import ModelKind
from models.quantize import decoder_feeds, image_feeds, int8_variant, quantize, read_contract, synthetic_calibration
from models.runtime import Engine, Precision, RuntimeOptions, exact_engine, fast_path_support
from models.sources import OnnxDepth, OnnxFlow

FlowCheck = Callable[[OnnxFlow], dict[str, float]]

__all__ = ["bench_inference"]


def _frames(width: int, height: int, n: int) -> list[PreparedFrame]:
    cam = Intrinsics(0.58 * width, 0.58 * width, width / 2 - 0.5, height / 2 - 0.5, width, height)
    scene = StreetScene(seed=2)
    prep = FramePreparer(cam, (width, height))
    from dfvo_core import Frame

    out = []
    for k, T in enumerate(street_trajectory(n, seed=2)):
        grey, _ = scene.render(cam, T)
        out.append(prep.prepare(Frame(k, np.repeat(grey[:, :, None], 3, axis=2))))
    return out


SETTLE_S = 0.2  # before each timed call: idle threads of the runtime that ran last stop spinning


def _time(fn: Any) -> float:
    time.sleep(SETTLE_S)
    start = time.perf_counter()
    fn()
    return (time.perf_counter() - start) * 1e3


def _random_models(folder: Path, width: int, height: int) -> tuple[Path, Path, Any, Any]:
    import torch

    from models.export.liteflownet import LiteFlowNet
    from models.export.monodepth2 import Monodepth2
    from models.export.onnx_export import export_depth, export_flow

    torch.manual_seed(0)
    flow_net, depth_net = LiteFlowNet().eval(), Monodepth2().eval()
    depth = export_depth(depth_net, folder, 640, 192, 5.4, "random weights (benchmark)", {})
    flow, _ = export_flow(flow_net, folder, width, height, "random weights (benchmark)", {})
    return depth, flow, flow_net, depth_net


def with_int8(path: Path, folder: Path) -> Path:
    """``path``'s INT8 variant: the one beside it, else one quantised here (into ``folder``, on the
    project's renders at the model's size)."""
    if int8_variant(path).is_file():
        return int8_variant(path)
    contract = read_contract(path)
    folder.mkdir(parents=True, exist_ok=True)
    copy = folder / path.name
    if copy != path:
        shutil.copy(path, copy)
        if contract.kind is ModelKind.FLOW_FEATURES and contract.flow and contract.flow.decoder_file:
            shutil.copy(path.with_name(contract.flow.decoder_file), folder / contract.flow.decoder_file)
    spec = contract.input
    width, height = (spec.width, spec.height) if spec.width and spec.height else (640, 192)
    quantize(copy, synthetic_calibration(width, height, n=12))
    return int8_variant(copy)


def op_profile(exact: tuple[Path, Path], int8: tuple[Path, Path], width: int, height: int) -> dict[str, Any]:
    """Where the time goes (OpenVINO's per-layer counters, one inference after warm-up): per graph (depth,
    flow features, flow decoder) and path, the ms in convolutions and in everything else."""
    import openvino as ov

    images = synthetic_calibration(width, height, n=3, seed=9)
    core = ov.Core()
    out: dict[str, dict[str, dict[str, float]]] = {}
    for label, (depth, features) in (("exact", exact), ("int8", int8)):
        flow = read_contract(features).flow
        assert flow is not None and flow.decoder_file is not None
        decoder = features.with_name(flow.decoder_file)
        f_feeds = image_feeds(features, read_contract(features), images)
        graphs = {
            "depth": (depth, image_feeds(depth, read_contract(depth), images)[0]),
            "flow_features": (features, f_feeds[0]),
            "flow_decoder": (decoder, decoder_feeds(features, decoder, read_contract(decoder), f_feeds[:2])[0]),
        }
        for graph, (path, feeds) in graphs.items():
            model = core.read_model(str(path))
            model.reshape({k: list(v.shape) for k, v in feeds.items()})
            compiled = core.compile_model(model, "CPU", {"PERF_COUNT": "YES", "PERFORMANCE_HINT": "LATENCY",
                                                         "INFERENCE_PRECISION_HINT": "f32"})  # fmt: skip
            request = compiled.create_infer_request()
            for _ in range(3):
                request.infer(feeds)
            conv = other = 0.0
            for layer in request.profiling_info:
                ms = layer.real_time.total_seconds() * 1e3
                conv, other = (conv + ms, other) if layer.node_type == "Convolution" else (conv, other + ms)
            out.setdefault(graph, {})[label] = {"convolution_ms": conv, "other_ms": other}
    return out


def bench_inference(
    resolutions: list[tuple[int, int]] | None = None,
    frames: int = 6,
    depth_model: Path | None = None,
    flow_model: Path | None = None,
    threads: int | None = None,
    flow_check: FlowCheck | None = None,
    profile: bool = False,
) -> dict[str, Any]:
    """``flow_check``: a flow source's error on real data (``dfvo bench inference`` passes the KITTI
    flow pair's), reported per path; ``profile``: with :func:`op_profile` (OpenVINO only)."""
    resolutions = resolutions or [(640, 192)]
    fast_ok, fast_reason = fast_path_support()
    try:
        import torch

        torch.set_num_threads(threads or torch.get_num_threads())
        have_torch = True
    except ImportError:
        have_torch = False
    report: dict[str, Any] = {"fast_path": fast_reason if fast_ok else f"unavailable: {fast_reason}", "resolutions": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for width, height in resolutions:
            flow_net = depth_net = None
            if flow_model is None or depth_model is None:
                if not have_torch:
                    raise RuntimeError("random-weight DF-VO networks need PyTorch; pass --depth-model and --flow-model")
                d_path, f_path, flow_net, depth_net = _random_models(Path(tmp) / f"{width}x{height}", width, height)
            d_path = depth_model or d_path
            f_path = flow_model or f_path
            int8_dir = Path(tmp) / f"int8_{width}x{height}"
            int8 = (with_int8(d_path, int8_dir), with_int8(f_path, int8_dir))
            report["resolutions"][f"{width}x{height}"] = _bench_resolution(
                width, height, frames, (d_path, f_path), int8, threads, fast_ok, flow_net if have_torch else None,
                depth_net, flow_check,
            )  # fmt: skip
            if profile and read_contract(f_path).kind is ModelKind.FLOW_FEATURES:
                report["resolutions"][f"{width}x{height}"]["profile"] = op_profile((d_path, f_path), int8, width,
                                                                                   height)  # fmt: skip
    main = report["resolutions"].get("640x192") or next(iter(report["resolutions"].values()))
    report |= {k: main[k] for k in ("depth_ms", "flow_ms", "total_ms", "fast_total_ms", "torch_total_ms",
                                    "exact_engine", "ort_total_ms", "int8_total_ms", "int8_vs_exact_total",
                                    "int8_engine")}  # fmt: skip
    return report


def _bench_resolution(width: int, height: int, n: int, exact_files: tuple[Path, Path], int8_files: tuple[Path, Path],
                      threads: int | None, fast_ok: bool, flow_net: Any, depth_net: Any,
                      flow_check: FlowCheck | None) -> dict[str, Any]:  # fmt: skip
    frames = _frames(width, height, n + 1)
    depth_path, flow_path = exact_files
    int8_options = RuntimeOptions(Precision.INT8, threads)
    paths: dict[str, tuple[OnnxDepth, OnnxFlow]] = {
        "exact": (OnnxDepth(depth_path, RuntimeOptions(Precision.EXACT, threads)),
                  OnnxFlow(flow_path, RuntimeOptions(Precision.EXACT, threads))),
    }  # fmt: skip
    if exact_engine() is not Engine.ONNXRUNTIME:  # the exact path on ONNX Runtime beside it
        ort = RuntimeOptions(Precision.EXACT, threads, engine=Engine.ONNXRUNTIME)
        paths["ort"] = (OnnxDepth(depth_path, ort), OnnxFlow(flow_path, ort))
    if fast_ok:
        paths["fast"] = (
            OnnxDepth(depth_path, RuntimeOptions(Precision.FAST, threads)),
            OnnxFlow(flow_path, RuntimeOptions(Precision.FAST, threads)),
        )
    paths["int8"] = (OnnxDepth(int8_files[0], int8_options), OnnxFlow(int8_files[1], int8_options))
    times: dict[str, dict[str, list[float]]] = {p: {"depth": [], "flow": []} for p in [*paths, "torch"]}
    flows: dict[str, list[np.ndarray]] = {p: [] for p in paths}
    depths: dict[str, list[np.ndarray]] = {p: [] for p in paths}
    for depth, flow in paths.values():  # warm-up: first runs allocate and, for OpenVINO, compile
        depth.depth(frames[0])
        flow.flow_pair(frames[0].image_work, frames[1].image_work)
    torch_inputs = _torch_inputs(frames) if flow_net is not None else None
    for k in range(1, n + 1):
        prev, cur = frames[k - 1], frames[k]
        for name, (depth, flow) in paths.items():
            result: list[Any] = []
            times[name]["depth"].append(_time(lambda: result.append(depth.depth(cur))))  # noqa: B023
            depths[name].append(result.pop())
            times[name]["flow"].append(_time(lambda: result.append(flow.flow_pair(prev.image_work, cur.image_work))))  # noqa: B023
            flows[name].append(result[0].forward_hw2)
        if torch_inputs is not None:
            t_flow, t_depth = _torch_frame(flow_net, depth_net, torch_inputs, k)
            times["torch"]["flow"].append(t_flow)
            times["torch"]["depth"].append(t_depth)

    def med(path: str, what: str) -> float | None:
        values = times[path][what]
        return statistics.median(values) if values else None

    def total(path: str) -> float | None:
        values = [a + b for a, b in zip(times[path]["depth"], times[path]["flow"], strict=True)]
        return statistics.median(values) if values else None

    out: dict[str, Any] = {
        "depth_ms": med("exact", "depth"), "flow_ms": med("exact", "flow"), "total_ms": total("exact"),
        "fast_depth_ms": med("fast", "depth") if "fast" in paths else None,
        "fast_flow_ms": med("fast", "flow") if "fast" in paths else None,
        "fast_total_ms": total("fast") if "fast" in paths else None,
        "exact_engine": paths["exact"][1].runner.backend,
        "ort_depth_ms": med("ort", "depth") if "ort" in paths else None,
        "ort_flow_ms": med("ort", "flow") if "ort" in paths else None,
        "ort_total_ms": total("ort") if "ort" in paths else None,
        "torch_depth_ms": med("torch", "depth"), "torch_flow_ms": med("torch", "flow"),
        "torch_total_ms": total("torch"),
        "int8_depth_ms": med("int8", "depth"), "int8_flow_ms": med("int8", "flow"), "int8_total_ms": total("int8"),
        "int8_engine": paths["int8"][1].runner.backend,
        "int8_files": [p.name for p in int8_files],
        "frames": n,
    }  # fmt: skip
    out["exact_flow_mean_px"] = float(np.mean([np.linalg.norm(f, axis=2).mean() for f in flows["exact"]]))
    exact_total = out["total_ms"]
    out["int8_vs_exact_total"] = out["int8_total_ms"] / exact_total if exact_total else None
    for other in ("fast", "ort", "int8"):
        if other in paths:
            diffs = [np.linalg.norm(a - b, axis=2).mean() for a, b in zip(flows["exact"], flows[other], strict=True)]
            out[f"{other}_vs_exact_flow_epe_px"] = float(np.mean(diffs))
            rel = [np.abs(a - b).mean() / np.abs(b).mean() for a, b in zip(depths[other], depths["exact"], strict=True)]
            out[f"{other}_vs_exact_depth_rel"] = float(np.mean(rel))
    if flow_check is not None:  # the flow's error on real data, per path
        out["flow_check"] = {name: flow_check(flow) for name, (_, flow) in paths.items()}
    for key in ("total_ms", "fast_total_ms", "ort_total_ms", "int8_total_ms"):
        if out[key] and out["torch_total_ms"]:
            out[key.replace("total_ms", "speedup_vs_torch").lstrip("_")] = out["torch_total_ms"] / out[key]
    return out


def _torch_inputs(frames: list[PreparedFrame]) -> list[Any]:
    import torch

    from models.contract import InputSpec
    from models.sources import _to_tensor

    spec = InputSpec()
    h, w = frames[0].image_work.shape[:2]
    return [torch.from_numpy(_to_tensor(f.image_work, spec, w, h)) for f in frames]


def _torch_frame(flow_net: Any, depth_net: Any, images: list[Any], k: int) -> tuple[float, float]:
    """The reference's way: LiteFlowNet on the batch ([ref, cur], [cur, ref]); monodepth2 on cur."""
    import torch
    import torch.nn.functional as F

    ref, cur = images[k - 1], images[k]
    with torch.no_grad():
        t_flow = _time(lambda: flow_net.forward_reference(torch.cat([ref, cur]), torch.cat([cur, ref])))
        feed = F.interpolate(cur, size=(192, 640), mode="bilinear", align_corners=False)
        t_depth = _time(lambda: depth_net(feed))
    return t_flow, t_depth
