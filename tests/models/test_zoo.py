"""The shipped models: contract, cards, size budget, and metric depth on a real frame."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dfvo_core.frames import FramePreparer
from dfvo_core.sources import StereoDepth
from models.contract import ModelKind
from models.registry import DEFAULT_SET, OPEN_DEPTH_FILE, ZOO_DIR, model_sets
from models.runtime import open_model
from models.sources import OnnxDepth, OnnxFlow
from service.io.datasets import open_sequence
from tests.conftest import shared


def test_shipped_models_meet_the_contract_have_cards_and_fit_the_budget() -> None:
    files = sorted(ZOO_DIR.glob("*.onnx"))
    assert files, "models/zoo holds the default models"
    assert sum(f.stat().st_size for f in files) <= 40 * 1024 * 1024
    for f in files:
        runner = open_model(f)
        assert runner.contract.kind in (ModelKind.DEPTH, ModelKind.FLOW_PAIR)
        # the open network learnt from no KITTI frame (renders, TUM RGB-D: CC BY 4.0); the others did
        licence = "CC-BY-4.0" if f.name == OPEN_DEPTH_FILE else "CC-BY-NC-SA-3.0"
        assert runner.contract.licence.startswith(licence), (f.name, runner.contract.licence)
        assert {"recipe", "seed", "state_dict_sha256"} <= set(runner.contract.provenance)
        if runner.contract.precision == "int8":  # an INT8 variant: described in its FP32 model's card
            source = runner.contract.provenance["quantised_from"]
            assert (ZOO_DIR / source).is_file() and f.name == source.replace(".onnx", ".int8.onnx")
            assert "## INT8 variant" in (ZOO_DIR / source).with_suffix(".md").read_text()
            continue
        card = f.with_suffix(".md")
        assert card.is_file() and "## Measured" in card.read_text(), f"{card.name}: the model card"
    default = model_sets()[DEFAULT_SET]
    assert default.depth is not None and default.depth.is_file() and default.flow is None  # DIS, by measurement


@pytest.mark.shared_data
def test_default_depth_is_metric_on_a_held_out_kitti_frame() -> None:
    seq = open_sequence(shared("kitti/06_f0000-0050"))
    assert seq.baseline_m is not None
    prep = FramePreparer(seq.camera, (640, 192))
    frame = prep.prepare(seq.frame(seq.specs[45], right=True))  # frames ≥ 40 were never trained on
    ref = prep.depth_to_work(StereoDepth(seq.baseline_m).depth(frame))
    default = model_sets()[DEFAULT_SET]
    assert default.depth is not None
    pred = OnnxDepth(default.depth).depth(frame)
    assert pred is not None and pred.shape == (192, 640)
    valid = (ref > 0) & (ref < 30)
    valid[:60] = False
    abs_rel = float(np.mean(np.abs(pred[valid] - ref[valid]) / ref[valid]))
    assert abs_rel < 0.3, abs_rel  # metric without any scaling


@pytest.mark.shared_data
def test_the_open_depth_network_is_nearer_the_metres_indoors_than_the_default() -> None:
    """TUM fr1/rpy (never trained on), unscaled: the open set's depth (read at the canonical focal length)
    is within a factor of 4 of the sensor's in median on every frame and nearer it than the KITTI-trained
    default's on every frame (measured: 0.28–0.70× against the default's 6–17×; the model card)."""
    seq = open_sequence(shared("tum/fr1_rpy_f000-149"))
    prep = FramePreparer(seq.camera, seq.camera.size)
    sets = model_sets()
    open_path, default_path = sets["open"].depth, sets[DEFAULT_SET].depth
    assert open_path is not None and default_path is not None
    open_depth, default_depth = OnnxDepth(open_path), OnnxDepth(default_path)
    assert open_depth.contract.depth is not None and open_depth.contract.depth.canonical_fx_px is not None
    for spec in [s for s in seq.specs if s.depth is not None][::25]:
        frame = prep.prepare(seq.frame(spec, depth=True))
        ref = frame.depth_native_m
        assert ref is not None
        errors = []
        for net in (open_depth, default_depth):
            fed = net.depth(frame)
            assert fed is not None
            pred = np.asarray(cv2.resize(fed, ref.shape[::-1], interpolation=cv2.INTER_NEAREST))  # sensor's pixels
            valid = (ref > 0) & (pred > 0)
            errors.append(abs(float(np.log(np.median(pred[valid] / ref[valid])))))
        assert errors[0] < np.log(4.0) and errors[0] < errors[1], errors


@pytest.mark.shared_data
def test_the_shipped_flow_network_is_accurate_where_the_tracker_looks() -> None:
    """The ``dfvo-s`` set's flow on the KITTI flow pair: fb-consistent selected points within a few
    pixels of the ground truth (DIS medium: 4.6 px), and far better than zero flow over all pixels."""
    from service.bench.models import _epe, _grey, _selected_epe, read_kitti_flow
    from service.io.datasets.base import read_image

    flow_set = model_sets()["dfvo-s"]
    assert flow_set.flow is not None and flow_set.flow.is_file()
    net = OnnxFlow(flow_set.flow)
    kitti = shared("flow/kitti_pair")
    gt, valid = read_kitti_flow(kitti / "flow_gt.png")
    a, b = _grey(read_image(kitti / "frame1.png")), _grey(read_image(kitti / "frame2.png"))
    selected, n = _selected_epe(net, a, b, gt, valid)
    assert n >= 20 and selected < 6.0, (selected, n)
    zero = float(np.linalg.norm(gt, axis=-1)[valid].mean())
    assert _epe(net.flow_pair(a, b).forward_hw2, gt, valid) < 0.5 * zero
