"""``dfvo bench models``: accuracy and speed of the default models and DIS, side by side.

* flow end-point error on ``flow/kitti_pair`` (sparse KITTI ground truth) and Middlebury RubberWhale,
  over all valid pixels at the native size, and — what the tracker sees — on the forward–backward
  consistent points it selects at the working size (640×192 for KITTI);
* depth abs-rel against TUM fr1 sensor depth after median scaling, and against stereo block matching
  on ``kitti/06`` (median-scaled and metric), on all frames and on the frames training never saw;
* ms per frame at 640×192: depth, both flow directions, exact and fast paths (BF16 where the CPU has
  it, INT8 on the models' INT8 variants), and DIS;
* the accuracy cost of the fast paths where it shows, in the trajectory: VO ATE (6- and 7-DoF) on
  ``kitti/06`` and ``kitti/07`` for each set, each path, as ``dfvo run`` tracks them.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from dfvo_core import DfvoConfig
from dfvo_core.correspondences import select_correspondences
from dfvo_core.frames import FramePreparer, PreparedFrame
from dfvo_core.sources.base import FlowSource
from dfvo_core.sources.dis_flow import DisFlow
from dfvo_core.sources.stereo_depth import StereoDepth
from models.quantize import int8_variant
from models.registry import ModelSet
from models.runtime import Precision, RuntimeOptions, fast_path_support, int8_path_support
from models.sources import OnnxDepth, OnnxFlow
from service.io.datasets import open_sequence
from service.io.datasets.base import read_image
from service.io.training_data import KITTI_HELD_OUT_FROM, WORK_SIZE

__all__ = ["bench_models", "kitti_flow_check", "read_flo", "read_kitti_flow"]

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]


def read_flo(path: Path) -> tuple[F32, NDArray[np.bool_]]:
    """Middlebury .flo: (flow (H,W,2), valid (H,W))."""
    data = path.read_bytes()
    if data[:4] != b"PIEH":
        raise ValueError(f"{path}: not a .flo file")
    w, h = (int(v) for v in np.frombuffer(data[4:12], np.int32))
    flow = np.frombuffer(data[12:], np.float32, count=w * h * 2).reshape(h, w, 2).copy()
    valid = (np.abs(flow) < 1e9).all(-1)
    return flow, np.asarray(valid, dtype=np.bool_)


def read_kitti_flow(path: Path) -> tuple[F32, NDArray[np.bool_]]:
    """KITTI 16-bit flow PNG: u = (R − 2^15)/64, v = (G − 2^15)/64, valid = B > 0."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read {path}")
    bgr = raw.astype(np.float64)
    flow = np.stack([(bgr[..., 2] - 2**15) / 64.0, (bgr[..., 1] - 2**15) / 64.0], -1).astype(np.float32)
    return flow, raw[..., 0] > 0


def _grey(image: NDArray[Any]) -> U8:
    return image if image.ndim == 2 else np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), np.uint8)


def _epe(flow: F32, gt: F32, valid: NDArray[np.bool_]) -> float:
    return float(np.linalg.norm(flow - gt, axis=-1)[valid].mean())


def _selected_epe(source: FlowSource, a: U8, b: U8, gt: F32, valid: NDArray[np.bool_]) -> tuple[float, int]:
    """EPE on the points the tracker selects at the working size, against ground truth at native size."""
    H, W = a.shape[:2]
    ww, wh = WORK_SIZE
    sa = np.asarray(cv2.resize(a, WORK_SIZE, interpolation=cv2.INTER_AREA), np.uint8)
    sb = np.asarray(cv2.resize(b, WORK_SIZE, interpolation=cv2.INTER_AREA), np.uint8)
    corr = select_correspondences(source.flow_pair(sa, sb), DfvoConfig().keypoints).correspondences
    sx, sy = W / ww, H / wh
    ref_native = np.stack([(corr.kp_ref_n2[:, 0] + 0.5) * sx - 0.5, (corr.kp_ref_n2[:, 1] + 0.5) * sy - 0.5], 1)
    xi = np.clip(np.rint(ref_native[:, 0]).astype(int), 0, W - 1)
    yi = np.clip(np.rint(ref_native[:, 1]).astype(int), 0, H - 1)
    ok = valid[yi, xi]
    flow_native = np.stack([(corr.kp_cur_n2[:, 0] - corr.kp_ref_n2[:, 0]) * sx,
                            (corr.kp_cur_n2[:, 1] - corr.kp_ref_n2[:, 1]) * sy], 1)  # fmt: skip
    err = np.linalg.norm(flow_native[ok] - gt[yi[ok], xi[ok]], axis=1)
    return float(err.mean()) if err.size else float("nan"), int(ok.sum())


def kitti_flow_check(data: Path) -> Callable[[FlowSource], dict[str, float]]:
    """A flow source's EPE on the shared KITTI flow pair: all pixels with ground truth, and the points the
    tracker selects (what ``dfvo bench inference`` reports per path)."""
    kitti = data / "flow" / "kitti_pair"
    a, b = _grey(read_image(kitti / "frame1.png")), _grey(read_image(kitti / "frame2.png"))
    gt, valid = read_kitti_flow(kitti / "flow_gt.png")

    def check(source: FlowSource) -> dict[str, float]:
        selected, n = _selected_epe(source, a, b, gt, valid)
        return {"kitti_epe_px": _epe(source.flow_pair(a, b).forward_hw2, gt, valid),
                "kitti_selected_epe_px": selected, "kitti_selected_points_with_gt": n}  # fmt: skip

    return check


def _flow_checks(sources: dict[str, FlowSource], data: Path) -> dict[str, Any]:
    kitti = data / "flow" / "kitti_pair"
    mb = data / "flow" / "middlebury_rubberwhale"
    k_a, k_b = _grey(read_image(kitti / "frame1.png")), _grey(read_image(kitti / "frame2.png"))
    k_gt, k_valid = read_kitti_flow(kitti / "flow_gt.png")
    m_a = _grey(read_image(mb / "frame10_rubberwhale1.png"))
    m_b = _grey(read_image(mb / "frame11_rubberwhale2.png"))
    m_gt, m_valid = read_flo(mb / "flow_gt.flo")
    out: dict[str, Any] = {}
    for name, source in sources.items():
        sel_epe, sel_n = _selected_epe(source, k_a, k_b, k_gt, k_valid)
        out[name] = {
            "kitti_epe_px": _epe(source.flow_pair(k_a, k_b).forward_hw2, k_gt, k_valid),
            "kitti_selected_epe_px": sel_epe,
            "kitti_selected_points_with_gt": sel_n,
            "rubberwhale_epe_px": _epe(source.flow_pair(m_a, m_b).forward_hw2, m_gt, m_valid),
        }
    return out


def _abs_rel(pred: F32, gt: F32, median_scaled: bool, max_depth: float) -> float:
    valid = (gt > 0) & (gt < max_depth) & (pred > 0)
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    if median_scaled:
        p = p * (np.median(g) / np.median(p))
    return float(np.mean(np.abs(p - g) / g))


def _tum_abs_rel(depth: OnnxDepth, root: Path) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
    """(median-scaled, metric) abs-rel per depth frame of a TUM sequence, by position among them."""
    tum = open_sequence(root)
    prep = FramePreparer(tum.camera, tum.camera.size)
    scaled: list[tuple[int, float]] = []
    metric: list[tuple[int, float]] = []
    for i, spec in enumerate(s for s in tum.specs if s.depth is not None):
        frame = prep.prepare(tum.frame(spec, depth=True))
        pred = _predict(depth, frame)
        assert frame.depth_native_m is not None
        scaled.append((i, _abs_rel(pred, frame.depth_native_m, True, 10.0)))
        metric.append((i, _abs_rel(pred, frame.depth_native_m, False, 10.0)))
    return scaled, metric


def _depth_checks(depth: OnnxDepth, data: Path) -> dict[str, Any]:
    tum_rel, tum_metric = _tum_abs_rel(depth, data / "tum" / "fr1_xyz_f000-099")
    rpy_rel, rpy_metric = _tum_abs_rel(depth, data / "tum" / "fr1_rpy_f000-149")
    kitti = open_sequence(data / "kitti" / "06_f0000-0050")
    assert kitti.baseline_m is not None
    kprep = FramePreparer(kitti.camera, WORK_SIZE)
    stereo = StereoDepth(kitti.baseline_m)
    k_scaled: list[tuple[int, float]] = []
    k_metric: list[tuple[int, float]] = []
    for frame_in in kitti.frames(right=True):
        frame = kprep.prepare(frame_in)
        ref = stereo.depth(frame)
        assert ref is not None
        gt = kprep.depth_to_work(ref)
        gt[: int(0.3 * gt.shape[0])] = 0.0  # the rows the tracker uses (the reference's crop)
        pred = _predict(depth, frame)
        k_scaled.append((frame.index, _abs_rel(pred, gt, True, 80.0)))
        k_metric.append((frame.index, _abs_rel(pred, gt, False, 80.0)))

    def mean(rows: list[tuple[int, float]], keep: Callable[[int], bool] = lambda _: True) -> float:
        return float(np.mean([v for i, v in rows if keep(i)]))

    return {
        "tum_abs_rel_median_scaled": mean(tum_rel),
        "tum_abs_rel_median_scaled_held_out": mean(tum_rel, lambda i: i % 2 == 1),
        "tum_abs_rel_metric": mean(tum_metric),
        "tum_abs_rel_metric_held_out": mean(tum_metric, lambda i: i % 2 == 1),
        "tum_rpy_abs_rel_median_scaled": mean(rpy_rel),
        "tum_rpy_abs_rel_metric": mean(rpy_metric),
        "kitti06_abs_rel_median_scaled": mean(k_scaled),
        "kitti06_abs_rel_median_scaled_held_out": mean(k_scaled, lambda i: i >= KITTI_HELD_OUT_FROM),
        "kitti06_abs_rel_metric": mean(k_metric),
        "kitti06_abs_rel_metric_held_out": mean(k_metric, lambda i: i >= KITTI_HELD_OUT_FROM),
        "tum_frames": len(tum_rel),
        "tum_rpy_frames": len(rpy_rel),
        "kitti06_frames": len(k_scaled),
    }


FOCAL_RATIOS = (0.45, 0.58, 0.75, 0.9)  # fx / width: wide lenses to long ones (KITTI: 0.58)


def _camera_aware_check(depth: OnnxDepth) -> dict[str, dict[str, float]]:
    """Rendered streets (camera 1.65 m up) through lenses of several focal lengths: the median ratio of the
    network's depth to the true depth, as the network gives it and camera-aware as the contract says
    (its output rescaled, ``models.sources.camera_scale``, or its input resized to the canonical focal
    length); 1 is right."""
    from dfvo_core import Frame, Intrinsics
    from dfvo_core.synthetic import StreetScene, street_trajectory
    from models.sources import camera_scale

    w, h = WORK_SIZE
    scene, out = StreetScene(seed=77, ground_y=1.65), {}
    focal = depth.contract.depth.focal_ratio if depth.contract.depth else None
    canonical = depth.contract.depth.canonical_fx_px if depth.contract.depth else None
    for ratio in FOCAL_RATIOS:
        cam = Intrinsics(ratio * w, ratio * w, w / 2 - 0.5, h / 2 - 0.5, w, h)
        prep = FramePreparer(cam, WORK_SIZE)
        aware, raw = [], []
        for T in street_trajectory(8, seed=77)[::2]:
            grey, truth = scene.render(cam, T)
            frame = prep.prepare(Frame(0, grey))
            pred = _predict(depth, frame)
            ok = (truth > 0) & (truth < 40)
            ok[: int(0.3 * h)] = False
            aware.append(float(np.median(pred[ok] / truth[ok])))
            if canonical is not None:  # raw: the image as it is, as if its lens were the canonical one
                as_is = FramePreparer(Intrinsics(canonical, canonical, cam.cx, cam.cy, w, h), WORK_SIZE)
                raw_pred = _predict(depth, as_is.prepare(Frame(0, grey)))
                raw.append(float(np.median(raw_pred[ok] / truth[ok])))
            else:
                raw.append(aware[-1] / (camera_scale(frame, focal) if focal else 1.0))
        out[f"{ratio:.2f}"] = {"raw": float(np.median(raw)), "camera_aware": float(np.median(aware))}
    return out


def _predict(depth: OnnxDepth, frame: PreparedFrame) -> F32:
    """Depth at the working size (the network runs at its feed size)."""
    pred = depth.depth(frame)
    assert pred is not None
    h, w = frame.image_work.shape[:2]
    if pred.shape != (h, w):
        pred = np.asarray(cv2.resize(pred, (w, h), interpolation=cv2.INTER_NEAREST), np.float32)
    return pred


def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1000.0 * (time.perf_counter() - t0))
    return statistics.median(times)


def _paths(model_set: ModelSet | None = None) -> list[tuple[Precision | None, str]]:
    """The inference paths to measure here, by report key: exact, BF16 (``fast``, where the CPU has it)
    and INT8 (where the set's files have INT8 variants); None: not available here."""
    files = [p for p in ((model_set.depth, model_set.flow) if model_set else ()) if p is not None]
    # a set's files without an INT8 variant run exact on the INT8 path, as --precision fast runs them
    has_int8 = int8_path_support()[0] and (not files or any(int8_variant(p).is_file() for p in files))
    return [(Precision.EXACT, "exact"), (Precision.BF16 if fast_path_support()[0] else None, "fast"),
            (Precision.INT8 if has_int8 else None, "int8")]  # fmt: skip


def _files(model_set: ModelSet, precision: Precision) -> tuple[Path | None, Path | None, str]:
    """(depth file, flow file, the precision to ask for): on the INT8 path, each file's INT8 variant where
    it has one and the file itself, exact, where not (what ``--precision fast`` runs without BF16)."""
    if precision is not Precision.INT8:
        return model_set.depth, model_set.flow, precision.value

    def pick(p: Path | None) -> Path | None:
        return int8_variant(p) if p is not None and int8_variant(p).is_file() else p

    return pick(model_set.depth), pick(model_set.flow), Precision.EXACT.value


def _vo(data: Path, model_set: ModelSet) -> dict[str, Any]:
    """ATE 6- and 7-DoF of ``dfvo run`` on kitti/06 and kitti/07 with ``model_set``, per path."""
    from dfvo_core.evaluation import Alignment
    from models.recipe import DepthKind, FlowKind
    from service.runner import build_odometry, evaluate_against, recipe_for, run_sequence

    out: dict[str, Any] = {}
    for precision, key in _paths(model_set):
        if precision is None:
            continue
        for name in ("06_f0000-0050", "07_f0000-0159"):
            seq = open_sequence(data / "kitti" / name)
            depth_file, flow_file, asked = _files(model_set, precision)
            recipe = recipe_for(seq, DepthKind.MODEL, FlowKind.MODEL, model_set, depth_file, flow_file, asked)
            vo = build_odometry(seq, recipe, DfvoConfig())
            with tempfile.TemporaryDirectory() as tmp:
                start = time.perf_counter()
                summary = run_sequence(seq, vo, DepthKind.MODEL, Path(tmp) / "t.txt")
                wall = time.perf_counter() - start
            gt = seq.ground_truth
            assert gt is not None, f"{name}: ground truth"
            out.setdefault(key, {})[f"kitti/{name[:2]}"] = {
                "ate_6dof_m": evaluate_against(gt, summary.results, Alignment.SIX_DOF).ate,
                "ate_7dof_m": evaluate_against(gt, summary.results, Alignment.SEVEN_DOF).ate,
                "frames_per_s": len(summary.results) / wall,
            }
    return out


def _speed(model_set: ModelSet, frames: list[PreparedFrame], repeats: int) -> dict[str, Any]:
    """ms per frame at 640×192: depth of the current frame + both flow directions."""
    out: dict[str, Any] = {}
    dis = DisFlow("medium")
    out["dis_flow_ms"] = _median_ms(lambda: dis.flow_pair(frames[0].image_work, frames[1].image_work), repeats)
    nets: dict[str, tuple[OnnxDepth | None, OnnxFlow | None]] = {}
    for precision, key in _paths(model_set):
        if precision is None:
            out[f"{key}_depth_ms"] = out[f"{key}_flow_ms"] = out[f"{key}_total_ms"] = None
            continue
        depth_file, flow_file, asked = _files(model_set, precision)
        options = RuntimeOptions(precision=Precision(asked))
        nets[key] = (OnnxDepth(depth_file, options) if depth_file is not None else None,
                     OnnxFlow(flow_file, options) if flow_file is not None else None)  # fmt: skip
    times: dict[str, tuple[list[float], list[float]]] = {key: ([], []) for key in nets}
    for k in range(repeats + 1):  # the paths interleaved, so that machine noise hits all alike; 0: warm-up
        for key, (depth, flow) in nets.items():
            for i, source in enumerate((depth, flow)):
                if source is None:
                    continue
                t0 = time.perf_counter()
                if isinstance(source, OnnxDepth):
                    source.depth(frames[1])
                else:
                    source.flow_pair(frames[0].image_work, frames[1].image_work)
                if k:
                    times[key][i].append(1000.0 * (time.perf_counter() - t0))
    for key, (depth_times, flow_times) in times.items():
        depth_ms = statistics.median(depth_times) if depth_times else None
        flow_ms = statistics.median(flow_times) if flow_times else None
        flow_default = flow_ms if flow_ms is not None else out["dis_flow_ms"]
        out[f"{key}_depth_ms"], out[f"{key}_flow_ms"] = depth_ms, flow_ms
        out[f"{key}_total_ms"] = (depth_ms or 0.0) + flow_default
    return out


def bench_models(data: Path, default: ModelSet, flow_model_set: ModelSet | None, repeats: int = 10,
                 vo: bool = True) -> dict[str, Any]:  # fmt: skip
    """Accuracy and speed of ``default`` (its depth network; its flow, or DIS) with DIS and the flow
    network of ``flow_model_set`` beside it, on every inference path this CPU has; ``vo``: with the
    trajectories' ATE per path."""
    if not (data / "flow" / "kitti_pair").is_dir():
        raise FileNotFoundError(f"{data}: the shared data (flow/, tum/, kitti/) is needed")
    # the exact path, and the fast path beside it where the CPU has one (its accuracy cost)
    paths = {"": RuntimeOptions(precision=Precision.EXACT)}
    for precision, key in _paths(default):
        if precision not in (None, Precision.EXACT):
            paths[f" ({key})"] = RuntimeOptions(precision=precision)
    flow_sources: dict[str, FlowSource] = {"dis": DisFlow("medium"), "dis-fine": DisFlow("fine")}
    result: dict[str, Any] = {"default_set": default.name, "default_flow": default.flow.stem if default.flow else "dis",
                              "depth": {}}  # fmt: skip
    for suffix, options in paths.items():
        for ms in (default, flow_model_set):
            if ms is not None and ms.flow is not None and (options.precision is not Precision.INT8
                                                           or int8_variant(ms.flow).is_file()):  # fmt: skip
                flow_sources[ms.flow.stem + suffix] = OnnxFlow(ms.flow, options)
        if default.depth is not None:
            result["depth"][default.depth.stem + suffix] = _depth_checks(OnnxDepth(default.depth, options), data)
    if default.depth is not None:
        result["camera_aware"] = _camera_aware_check(OnnxDepth(default.depth))
    result["flow"] = _flow_checks(flow_sources, data)
    kitti = open_sequence(data / "kitti" / "06_f0000-0050")
    prep = FramePreparer(kitti.camera, WORK_SIZE)
    frames = [prep.prepare(kitti.frame(spec)) for spec in kitti.specs[:2]]
    result["speed_640x192"] = {default.name: _speed(default, frames, repeats)}
    if flow_model_set is not None and flow_model_set.name != default.name:
        result["speed_640x192"][flow_model_set.name] = _speed(flow_model_set, frames, repeats)
    if vo:
        sets = [default] + ([flow_model_set] if flow_model_set and flow_model_set.name != default.name else [])
        result["vo"] = {ms.name: _vo(data, ms) for ms in sets}
    return result
