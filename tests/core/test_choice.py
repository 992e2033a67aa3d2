"""The model choice when E is rejected: PnP against the rotation fitted to the bearings with the
depth's translation (``rotation_depth``), on a rendered hand-held turn with exact flow and depth."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from dfvo_core import DfvoConfig, Intrinsics, TrackingMethod
from dfvo_core.choice import Motion, choose_against_rotation
from dfvo_core.correspondences import select_correspondences
from dfvo_core.se3 import se3_inverse, so3_angle_deg
from dfvo_core.synthetic import RoomScene, exact_flow_pair, handheld_trajectory
from dfvo_core.types import Correspondences, ScaleSource, StageClock

CAMERA = Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)


def _frame() -> tuple[np.ndarray, Correspondences, np.ndarray, np.ndarray]:
    poses = handheld_trajectory(12, "turn", seed=1)
    scene = RoomScene(1)
    (_, depth_ref), (_, depth_cur) = scene.render(CAMERA, poses[10]), scene.render(CAMERA, poses[11])
    T_true = se3_inverse(poses[10]) @ poses[11]
    flow = exact_flow_pair(depth_ref, depth_cur, CAMERA.K, T_true)
    corr = select_correspondences(flow, DfvoConfig().keypoints).correspondences
    return T_true, corr, depth_ref, depth_cur


def _choose(T_pnp: np.ndarray) -> Motion:
    _, corr, depth_ref, depth_cur = _frame()
    pnp = Motion(T_pnp, TrackingMethod.PNP, None, ScaleSource.PNP, "GRIC prefers a homography")
    counts: dict[str, int | float | None] = {}
    out = choose_against_rotation(pnp, corr, depth_ref, depth_cur, CAMERA.K, DfvoConfig(), np.random.default_rng(0),
                                  StageClock(), counts)  # fmt: skip
    assert counts["evidence_cost"] is not None
    return out


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    E = se3_inverse(T_true) @ T
    return float(np.linalg.norm(E[:3, 3])), so3_angle_deg(E[:3, :3])


def test_a_pnp_that_trades_rotation_for_translation_loses_to_the_rotation_with_the_depth() -> None:
    """PnP off by 0.4° of yaw and the sideways translation that hides it at the scene's median depth
    (what noisy flow and depth do to PnP on a turn): the rotation fit with the depth's translation wins
    and is far closer to the truth."""
    T_true, _, depth_ref, _ = _frame()
    assert so3_angle_deg(T_true[:3, :3]) > 0.5 and np.linalg.norm(T_true[:3, 3]) < 0.004  # a turn
    z = float(np.median(depth_ref[depth_ref > 0]))
    delta = np.radians(0.4)
    wrong = T_true.copy()
    wrong[:3, :3] = Rotation.from_rotvec([0.0, delta, 0.0]).as_matrix() @ T_true[:3, :3]
    wrong[0, 3] += delta * z  # the yaw's flow, nearly undone by a translation at depth z
    out = _choose(wrong)
    assert out.method is TrackingMethod.ROTATION_DEPTH
    assert out.reason is not None and out.reason.startswith("rotation_depth: GRIC prefers a homography; cost pnp")
    t_err, r_err = _errors(out.T_ref_cur, T_true)
    t_wrong, r_wrong = _errors(wrong, T_true)
    assert t_err < 0.2 * t_wrong and r_err < 0.2 * r_wrong
    assert out.scale_source is ScaleSource.PNP  # the metres still come from the reference depth


def test_a_right_pnp_keeps_its_pose() -> None:
    """PnP at the true motion: the rotation fit cannot beat it by the margin, so PnP stays."""
    T_true, *_ = _frame()
    out = _choose(T_true)
    assert out.method is TrackingMethod.PNP
    assert np.array_equal(out.T_ref_cur, T_true)
    assert out.reason is not None and out.reason.startswith("pnp: GRIC prefers a homography; cost pnp")
