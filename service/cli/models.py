"""``dfvo export-models``, ``dfvo models …`` and ``dfvo train``."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from dfvo_core import DfvoError
from service.cli.common import sizes_arg

OPEN_STEPS = 3000  # the open depth recipe's length (models/zoo/dfvo-depth-open-v1.md)


def _need_torch() -> None:
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        raise DfvoError("this command needs PyTorch: pip install -e '.[torch]'") from exc


def cmd_export_models(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.convert import export_models

    if not args.flow and not args.depth:
        raise DfvoError("give --flow, --depth or both")
    report = export_models(
        Path(args.flow) if args.flow else None, Path(args.depth) if args.depth else None, Path(args.out),
        sizes_arg(args.resolutions), args.depth_multiplier,
    )  # fmt: skip
    for path in report.files:
        print(f"  wrote {path}")
    for name, err in report.parity.items():
        print(f"  parity ONNX vs PyTorch {name}: relative error {err:.2e}")
    if args.int8_calib is not None:
        calib = [Path(d) for d in args.int8_calib if d]
        for path in report.files:
            if "decoder" not in path.name:
                _quantize_and_report(path, calib, args.int8_tolerance, 40, 1)
    return 0


def calibration_images(folders: list[Path], width: int, height: int, frames: int = 40,
                       step: int = 1) -> tuple[list[Any], str]:  # fmt: skip
    """(BGR frames at width×height, what they are): of each folder, its first ``frames`` images in name
    order, every ``step``-th, cropped to the aspect ratio about the centre and resized; no folder: the
    project's renders."""
    import cv2
    import numpy as np

    from models.quantize import synthetic_calibration

    if not folders:
        return synthetic_calibration(width, height), "synthetic renders (dfvo_core.synthetic, street + room)"
    images, parts = [], []
    for folder in folders:
        if not folder.is_dir():
            raise DfvoError(f"{folder}: no such calibration folder")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        picked = files[:frames:step]
        for f in picked:
            im = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if im is None:
                raise DfvoError(f"calibration image {f} cannot be read")
            h, w = im.shape[:2]
            ch, cw = (h, round(h * width / height)) if w * height > h * width else (round(w * height / width), w)
            y0, x0 = (h - ch) // 2, (w - cw) // 2
            crop = im[y0 : y0 + ch, x0 : x0 + cw]
            images.append(np.asarray(cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA), np.uint8))
        parts.append(f"{folder}: {len(picked)} images (the first {frames}, every {step})")
    if len(images) < 8:
        raise DfvoError(f"INT8 calibration needs at least 8 images (PNG/JPEG), found {len(images)}")
    return images, "; ".join(parts)


def _quantize_and_report(path: Path, calib: list[Path], tolerance: float, frames: int, step: int,
                         check: list[Path] | None = None) -> None:  # fmt: skip
    from models.quantize import describe, quantize, read_contract, relative_error_on

    spec = read_contract(path).input
    width, height = (spec.width, spec.height) if spec.width and spec.height else (640, 192)
    images, what = calibration_images(calib, width, height, frames, step)
    report = quantize(path, images, what, tolerance)
    for line in describe(report):
        print(f"  INT8 {line}")
    for folder in check or []:  # frames it was not calibrated on
        others, _ = calibration_images([folder], width, height, frames, step)
        print(f"  INT8 {report.files[0].name}: relative error {relative_error_on(path, others):.4f} on {folder} "
              f"({len(others)} images)")  # fmt: skip


def cmd_models_quantize(args: argparse.Namespace) -> int:
    for name in args.models:
        path = Path(name)
        if not path.is_file():
            raise DfvoError(f"{path}: no such model file")
        _quantize_and_report(path, [Path(d) for d in args.calib or []], args.tolerance, args.calib_frames,
                             args.calib_step, [Path(d) for d in args.check or []])  # fmt: skip
    return 0


def cmd_verify_reference(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.reference import verify_reference

    report = verify_reference(Path(args.folder))
    if args.json:
        keys = ("liteflownet", "monodepth2", "passed", "bounds", "failures")
        print(json.dumps({k: report[k] for k in keys}))
    else:
        print("dfvo models verify-reference: relative error (max |Δ| / max |reference|) of the outputs DF-VO uses")
        print(f"  liteflownet (flow level 1): {report['liteflownet']:.3e}")
        print(f"  monodepth2 (disparity, scale 0): {report['monodepth2']:.3e}")
        for net, errs in report["details"].items():
            print(f"  {net} all outputs: " + ", ".join(f"{k} {v:.1e}" for k, v in errs.items()))
        for net, bounds in report["bounds"].items():
            print(f"  {net} bounds (4 × noise floor): " + ", ".join(f"{k} {v:.1e}" for k, v in bounds.items()))
        print("  (_reuse_path: what the exported graphs compute, per-image terms reused; _float64: the definitions\n"
              "   in float64; a bound is 4 × (this CPU's float32 rounding + the float16 storage of monodepth2's\n"
              "   BatchNorm statistics), measured per tensor, so it holds on any CPU and fails for a wrong network)")
        for line in report["failures"]:
            print(f"  FAILED {line}")
        print("  passed" if report["passed"] else "  FAILED: the definitions do not reproduce the reference vectors")
    return 0 if report["passed"] else 1


def cmd_reference_checkpoints(args: argparse.Namespace) -> int:
    _need_torch()
    from models.export.convert import save_reference_checkpoints

    flow, depth = save_reference_checkpoints(Path(args.folder), Path(args.out))
    print(f"  wrote {flow} and {depth}/encoder.pth, depth.pth")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train a shipped depth or flow network from scratch and export it with its contract."""
    from models.registry import FLOW_FILE, KITTI_NC_DEPTH_FILE, OPEN_DEPTH_FILE
    from models.training.export import export_trained_depth, export_trained_flow
    from service.io.training_data import export_open_depth, train_default_depth, train_default_flow, train_open_depth

    shared, out = Path(args.shared), Path(args.out)
    open_recipe = args.network == "depth" and args.recipe == "open"
    args.steps = args.steps or (2400 if args.network == "flow" else OPEN_STEPS if open_recipe else 1000)
    if not (shared / "data").is_dir():
        raise SystemExit(f"dfvo train: {shared / 'data'} not found (the shared datasets are read in place)")
    recipe = f" --recipe {args.recipe}" if args.network == "depth" else ""
    provenance = {"recipe": f"dfvo train {args.network}{recipe} --steps {args.steps} --seed {args.seed}",
                  "seed": str(args.seed), "steps": str(args.steps)}  # fmt: skip
    if open_recipe:
        state = train_open_depth(shared, out, args.steps, args.seed, args.threads)
        onnx_path = export_open_depth(state, out / OPEN_DEPTH_FILE, provenance)
    elif args.network == "depth":
        state = train_default_depth(shared, out, args.steps, args.seed, args.threads)
        onnx_path = export_trained_depth(state, out / KITTI_NC_DEPTH_FILE, "dfvo-depth-s", provenance)
    else:
        state = train_default_flow(shared, out, args.steps, args.seed, args.threads)
        onnx_path = export_trained_flow(state, out / FLOW_FILE, "dfvo-flow-s", provenance)
    print(f"dfvo train {args.network}: {state} → {onnx_path}")
    return 0


def cmd_models_list(args: argparse.Namespace) -> int:
    from models.registry import model_sets

    for ms in model_sets(Path(args.model_dir) if args.model_dir else None).values():
        depth = ms.depth.name if ms.depth else "-"
        flow = ms.flow.name if ms.flow else "DIS (medium)"
        print(f"{ms.name:<12} depth {depth:<28} flow {flow:<28} {ms.description}")
    return 0


TOLERANCE_HELP = ("relative mean output error against FP32 on held-back images; convolutions nearest the output "
                  "stay FP32 until it is met (default 0.02)")


def add_commands(sub: Any) -> None:
    """Register this family's subcommands on the top-level subparsers."""
    x = sub.add_parser("export-models", help="convert DF-VO checkpoints to ONNX files with the model contract")
    x.add_argument("--flow", help="LiteFlowNet checkpoint (network-default.pytorch)")
    x.add_argument("--depth", help="monodepth2 folder (encoder.pth, depth.pth)")
    x.add_argument("--out", required=True, help="folder for the ONNX files")
    x.add_argument("--resolutions", default="640x192,1248x384", help="flow network sizes, WxH,…")
    x.add_argument("--depth-multiplier", type=float, default=5.4, help="DF-VO: 5.4 for stereo-trained KITTI models")
    x.add_argument("--int8-calib", nargs="*", metavar="DIR",
                   help="also write INT8 variants, calibrated on the first 40 images of each DIR (none: the "
                        "project's renders)")  # fmt: skip
    x.add_argument("--int8-tolerance", type=float, default=0.02, help=TOLERANCE_HELP)
    x.set_defaults(func=cmd_export_models)

    m = sub.add_parser("models", help="model utilities")
    msub = m.add_subparsers(dest="models", required=True)
    mv = msub.add_parser("verify-reference", help="parity of the PyTorch definitions with the reference vectors")
    mv.add_argument("folder", help="the reference vectors (../shared/models/reference-vectors)")
    mv.add_argument("--json", action="store_true", help="print the report as JSON")
    mv.set_defaults(func=cmd_verify_reference)
    ml = msub.add_parser("list", help="the named model sets (built in, and from --model-dir / $DFVO_MODEL_DIR)")
    ml.add_argument("--model-dir", default=os.environ.get("DFVO_MODEL_DIR"),
                    help="folder of extra model sets (default: $DFVO_MODEL_DIR)")  # fmt: skip
    ml.set_defaults(func=cmd_models_list)

    mq = msub.add_parser("quantize", help="write INT8 variants (x.int8.onnx) of models, for --precision fast")
    mq.add_argument("models", nargs="+", help="ONNX depth, flow_pair or flow_features files (a decoder follows)")
    mq.add_argument("--calib", metavar="DIR", action="append",
                    help="a folder of calibration images in sequence order, repeatable (default: the renders)")
    mq.add_argument("--calib-frames", type=int, default=40, help="of each folder, its first N images (default 40)")
    mq.add_argument("--calib-step", type=int, default=1, help="every K-th of them (default 1)")
    mq.add_argument("--check", metavar="DIR", action="append",
                    help="also measure the INT8 error on a folder of other frames (same selection), repeatable")
    mq.add_argument("--tolerance", type=float, default=0.02, help=TOLERANCE_HELP)
    mq.set_defaults(func=cmd_models_quantize)

    mc = msub.add_parser("reference-checkpoints", help="write the reference random states as DF-VO checkpoints")
    mc.add_argument("folder", help="the reference vectors (../shared/models/reference-vectors)")
    mc.add_argument("--out", required=True, help="folder for network-default.pytorch and encoder.pth/depth.pth")
    mc.set_defaults(func=cmd_reference_checkpoints)

    tr = sub.add_parser("train", help="train the project's own depth or flow network (needs the torch extra)")
    tr.add_argument("network", choices=["depth", "flow"], help="which network's recipe to run")
    tr.add_argument("--recipe", choices=["kitti-nc", "open"], default="kitti-nc",
                    help="depth: kitti-nc = the default set's network (KITTI-trained, CC BY-NC-SA 3.0); open = the "
                         "open set's (renders + TUM RGB-D, CC BY 4.0)")  # fmt: skip
    tr.add_argument("--shared", default="../shared", help="folder holding data/ (read in place)")
    tr.add_argument("--out", required=True, help="folder for the state dict, training journal and ONNX file")
    tr.add_argument("--steps", type=int,
                    help=f"default: the shipped recipe's (depth open {OPEN_STEPS}, kitti-nc 1000; flow 2400)")
    tr.add_argument("--seed", type=int, default=0, help="random seed (the recipes are seed-stable)")
    tr.add_argument("--threads", type=int, default=2, help="PyTorch intra-op threads")
    tr.set_defaults(func=cmd_train)
