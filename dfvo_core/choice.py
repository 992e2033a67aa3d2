"""The per-frame model choice where metric depth (or the monocular triangulated depth) exists: the
motions a frame's correspondences allow, scored on the same evidence (:mod:`dfvo_core.evidence`;
README: How the tracker chooses its model).

* E accepted: E+scale against PnP and E's rotation with the depth's translation
  (:func:`choose_with_essential`; E wins ties).
* E rejected, or without a scale (mostly: GRIC prefers a homography, the motion looks like a rotation): PnP against the
  rotation fitted to the bearings with the depth's translation (:func:`choose_against_rotation`; PnP
  wins ties). Without this a rotation-dominant hand-held frame took PnP unopposed, whose translation
  trades against the rotation when the depth varies little.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from dfvo_core.config import DfvoConfig
from dfvo_core.essential import EssentialResult
from dfvo_core.evidence import choose_motion, score_motions, translation_given_rotation
from dfvo_core.pnp import pose_from_pnp, pose_from_pnp_guided, refine_pnp
from dfvo_core.rotation import rotation_from_bearings
from dfvo_core.types import Correspondences, ScaleSource, StageClock, TrackingMethod

__all__ = ["Motion", "choose_against_rotation", "choose_with_essential"]

F64 = NDArray[np.float64]
Counts = dict[str, int | float | None]


@dataclass(frozen=True)
class Motion:
    """A frame's chosen relative motion ``T_ref_cur`` (4,4) and how it was obtained."""

    T_ref_cur: F64
    method: TrackingMethod
    scale: float | None
    scale_source: ScaleSource
    reason: str | None = None
    scale_log_var: float | None = None  # the scale filter's variance of log(scale) after this frame, if it ran


def choose_with_essential(
    scaled: Motion, ess: EssentialResult, corr: Correspondences, depth_ref_hw: NDArray[np.float32],
    depth_hw: NDArray[np.float32] | None, K: F64, config: DfvoConfig, source: ScaleSource,
    rng: np.random.Generator, clock: StageClock, counts: Counts,
) -> Motion:  # fmt: skip
    """E+scale against PnP on the same correspondences and depth; ``source``: what PnP's metres are."""
    t = config.tracking
    sample = corr.spread(t.evidence_points)
    with clock.stage("pnp"):
        # seeded by E+scale where that already explains the depth, else RANSAC; refined on the sample
        # for the competition (a full refinement follows if it wins)
        pnp = pose_from_pnp_guided(scaled.T_ref_cur, corr, depth_ref_hw, K, config.pnp, len(sample))
        if pnp is None:
            pnp = pose_from_pnp(corr, depth_ref_hw, K, config.pnp, rng, refine=False)
            if pnp.T_ref_cur is not None and config.pnp.refine:
                pnp = replace(pnp, T_ref_cur=refine_pnp(pnp.T_ref_cur, sample, depth_ref_hw, K, config.pnp))
    counts["num_pnp_inliers"] = pnp.num_inliers
    if pnp.T_ref_cur is None:
        return replace(scaled, reason=f"essential: {pnp.failure}")
    evidence = ess.evidence
    hypotheses = {TrackingMethod.PNP: pnp.T_ref_cur}
    direction_ok = evidence is None or evidence.t_sigma_deg <= t.max_direction_sigma_deg
    if direction_ok:
        hypotheses[TrackingMethod.ESSENTIAL] = scaled.T_ref_cur
    with clock.stage("evidence"):
        assert ess.R_ref_cur is not None
        T_rot = translation_given_rotation(ess.R_ref_cur, sample, depth_ref_hw, K, t.evidence_px)
        if T_rot is not None:
            hypotheses[TrackingMethod.ESSENTIAL_ROTATION] = T_rot
        scores = score_motions(hypotheses, sample, depth_ref_hw, depth_hw, K, t.evidence_sigma_floor_px,
                               t.evidence_truncation)  # fmt: skip
        best, tally = choose_motion(scores, TrackingMethod.ESSENTIAL, t.evidence_margin)
        counts["evidence_cost"] = scores[best].cost
    why = f"{best}: cost {tally}"
    if not direction_ok:
        assert evidence is not None
        why += f"; E's translation direction ±{evidence.t_sigma_deg:.1f}° (parallax {evidence.parallax_px:.2f} px)"
    if best is TrackingMethod.ESSENTIAL:
        return replace(scaled, reason=why)
    T = hypotheses[best]
    if best is TrackingMethod.PNP and config.pnp.refine:  # only the winner is refined
        with clock.stage("pnp"):
            T = refine_pnp(T, corr, depth_ref_hw, K, config.pnp)
    return Motion(T, best, None, source, why)


def choose_against_rotation(
    pnp: Motion, corr: Correspondences, depth_ref_hw: NDArray[np.float32], depth_hw: NDArray[np.float32] | None,
    K: F64, config: DfvoConfig, rng: np.random.Generator, clock: StageClock, counts: Counts,
) -> Motion:  # fmt: skip
    """E was rejected and PnP measured ``pnp``: it against the rotation fitted to the bearings (RANSAC)
    with the translation the reference depth implies (``rotation_depth``)."""
    t = config.tracking
    sample = corr.spread(t.evidence_points)
    with clock.stage("evidence"):
        rot = rotation_from_bearings(corr, K, config.pnp.reprojection_px, rng)
        if rot.R_ref_cur is None:
            return pnp
        T_rot = translation_given_rotation(rot.R_ref_cur, sample, depth_ref_hw, K, t.evidence_px)
        if T_rot is None:
            return pnp
        hypotheses = {TrackingMethod.PNP: pnp.T_ref_cur, TrackingMethod.ROTATION_DEPTH: T_rot}
        scores = score_motions(hypotheses, sample, depth_ref_hw, depth_hw, K, t.evidence_sigma_floor_px,
                               t.evidence_truncation)  # fmt: skip
        best, tally = choose_motion(scores, TrackingMethod.PNP, t.evidence_margin)
        counts["evidence_cost"] = scores[best].cost
    reason = f"{pnp.reason}; cost {tally}" if pnp.reason else f"cost {tally}"
    return replace(pnp, T_ref_cur=hypotheses[best], method=best, reason=f"{best}: {reason}")
