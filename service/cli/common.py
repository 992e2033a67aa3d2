"""Helpers the command families share: argument types, progress, metric lines."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from dfvo_core import DfvoConfig, DfvoError, FrameResult
from dfvo_core.evaluation import OdometryMetrics
from models.recipe import DepthKind, FlowKind
from service.runner import AUTO

# the sources' one vocabulary (models.recipe), plus the CLI's own ``auto`` and ``files`` (the older name of
# ``image``, kept for scripts)
DEPTH_CHOICES = [*(k.value for k in DepthKind), AUTO, "files"]
DEPTH_HELP = ("model: the model set's depth network (default); stereo: SGBM on the right images; image (or "
              "files): the sequence's depth images; none: monocular; auto: stereo or depth images when it has them")
FLOW_CHOICES = [k.value for k in FlowKind]
FLOW_HELP = "model: the model set's flow (DIS medium for the default set); dis, dis-fine, dis-fast: DIS presets"


def depth_kind(value: str) -> DepthKind | str:
    """``--depth``'s value in the sources' vocabulary (``auto`` stays, to be resolved against a sequence)."""
    return DepthKind.IMAGE if value == "files" else (value if value == AUTO else DepthKind(value))


def frames_arg(text: str) -> tuple[int, int | None, int]:
    """``--frames``: ``START:STOP[:STEP]`` as a Python slice of the sequence's frames (``10:``, ``:200``,
    ``0:300:2``); (start, stop or None, step)."""
    expected = "expected START:STOP[:STEP] (frame positions, e.g. 100:400 or 0:300:2; either end may be left out)"
    parts = text.strip().split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"{expected}, got {text!r}")
    try:
        start, stop, step = (int(p) if p.strip() else None for p in (*parts, "")[:3])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{expected}, got {text!r}") from exc
    if (start is not None and start < 0) or (stop is not None and stop < 0) or (step is not None and step < 1):
        raise argparse.ArgumentTypeError(f"START and STOP are ≥ 0 and STEP ≥ 1, got {text!r}")
    return start or 0, stop, step or 1


def intrinsics_arg(text: str) -> list[float]:
    """``--intrinsics``: fx,fy,cx,cy and up to five distortion values, all numbers."""
    expected = "expected fx,fy,cx,cy[,k1,k2,p1,p2,k3] (4 to 9 comma-separated numbers)"
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{expected}, got {text!r}") from exc
    if not 4 <= len(values) <= 9:
        raise argparse.ArgumentTypeError(f"{expected}, got {len(values)} in {text!r}")
    if not (values[0] > 0 and values[1] > 0):
        raise argparse.ArgumentTypeError(f"fx and fy must be positive, got {text!r}")
    return values


def sizes_arg(text: str) -> list[tuple[int, int]]:
    """``"640x192,1248x384"`` → [(640, 192), (1248, 384)]."""
    try:
        pairs = [r.lower().split("x") for r in text.split(",") if r]
        return [(int(w), int(h)) for w, h in pairs]
    except ValueError as exc:
        raise DfvoError(f"resolutions are WxH,WxH…, got {text!r}") from exc


def format_metrics(m: OdometryMetrics) -> str:
    def f(v: float | None, unit: str, digits: int = 4) -> str:
        return "n/a (path < 100 m)" if v is None else f"{v:.{digits}f} {unit}"

    share = f", {100 * m.ate / m.path_length_m:.2f} % of it" if m.path_length_m > 1.0 else ""
    scale = f", scale {m.scale:.4f}" if m.scale != 1.0 else ""
    return (
        f"  align {m.alignment}: ATE {m.ate:.4f} m over {m.num_frames} frames ({m.path_length_m:.2f} m path{share})\n"
        f"    t_err {f(m.t_err, '%')}, r_err {f(m.r_err, 'deg/100m')}, "
        f"RPE {m.rpe_m:.4f} m / {m.rpe_deg:.4f} deg (worst {m.rpe_deg_max:.3f} deg){scale}"
    )


def load_config(path: str | None) -> DfvoConfig:
    return DfvoConfig.from_file(path) if path else DfvoConfig()


def method_counts(results: list[FrameResult]) -> str:
    counts: dict[str, int] = {}
    for r in results:
        counts[str(r.method)] = counts.get(str(r.method), 0) + 1
    return ", ".join(f"{k} {v}" for k, v in sorted(counts.items()))


def progress_bar(total: int, quiet: bool) -> Any:
    """A progress bar on stderr; in logs (no terminal) an update every 10 s at most."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(total=total or None, unit="frame", disable=quiet, file=sys.stderr,
                mininterval=0.1 if tty else 10.0, ascii=not tty)  # fmt: skip

FORMAT_HELP = (
    "kitti: 12 numbers a line, line N is frame N; kitti-indexed: the frame index, then the 12 numbers; "
    "tum: timestamp tx ty tz qx qy qz qw"
)
