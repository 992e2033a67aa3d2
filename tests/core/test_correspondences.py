import numpy as np
import pytest

from dfvo_core import FlowPair, InvalidInputError
from dfvo_core.config import KeypointConfig, SelectionMethod
from dfvo_core.correspondences import fb_inconsistency_px, select_correspondences
from tests.conftest import SyntheticSequence


def constant_flow(h: int, w: int, u: float, v: float) -> FlowPair:
    fwd = np.zeros((h, w, 2), np.float32)
    fwd[..., 0], fwd[..., 1] = u, v
    return FlowPair(fwd, -fwd)


def test_consistency_of_exact_flow_is_zero_and_leaving_pixels_are_excluded() -> None:
    flow = constant_flow(40, 60, 3.5, -1.25)
    diff = fb_inconsistency_px(flow)
    inside = np.isfinite(diff)
    assert np.allclose(diff[inside], 0.0, atol=1e-5)
    # pixels whose target leaves the image are +inf (columns x > 59 − 3.5, rows y < 1.25)
    assert not inside[:, 57:].any() and not inside[0, :].any() and inside[5:, :50].all()


def test_inconsistent_backward_flow_is_measured() -> None:
    flow = constant_flow(40, 60, 2.0, 0.0)
    bwd = flow.backward_hw2.copy()
    bwd[..., 1] += 0.3
    diff = fb_inconsistency_px(FlowPair(flow.forward_hw2, bwd))
    assert np.allclose(diff[np.isfinite(diff)], 0.3, atol=1e-5)


def test_local_best_n_spreads_points_over_exact_cells(street: SyntheticSequence) -> None:
    cfg = KeypointConfig()
    sel = select_correspondences(street.flow(1), cfg)
    assert sel.failure is None
    c = sel.correspondences
    assert len(c) <= 2000 and len(c) > 1500
    assert (c.score_n < 0.1).all()
    assert np.allclose(c.kp_ref_n2, np.round(c.kp_ref_n2))  # ref points are pixel centres
    rows = np.searchsorted((192 * np.arange(11)) // 10, c.kp_ref_n2[:, 1], side="right") - 1
    cols = np.searchsorted((640 * np.arange(11)) // 10, c.kp_ref_n2[:, 0], side="right") - 1
    counts = np.bincount(rows * 10 + cols, minlength=100)
    assert counts.max() <= 20
    # the last row/column of each cell may be chosen (the reference's off-by-one skips them)
    h_edges = (192 * np.arange(1, 11)) // 10 - 1
    assert np.isin(c.kp_ref_n2[:, 1], h_edges).any()


def test_selection_fails_as_a_value_when_flow_is_inconsistent() -> None:
    rng = np.random.default_rng(0)
    fwd = rng.normal(0, 3, (96, 128, 2)).astype(np.float32)
    bwd = rng.normal(0, 3, (96, 128, 2)).astype(np.float32)
    sel = select_correspondences(FlowPair(fwd, bwd), KeypointConfig())
    assert sel.failure is not None and len(sel.correspondences) == 0


@pytest.mark.parametrize("method", [SelectionMethod.GLOBAL_BEST_N, SelectionMethod.UNIFORM])
def test_alternative_selections(street: SyntheticSequence, method: SelectionMethod) -> None:
    sel = select_correspondences(street.flow(1), KeypointConfig(method=method))
    assert sel.failure is None and 1500 < len(sel.correspondences) <= 2000


@pytest.mark.parametrize(
    "fwd, bwd",
    [
        (np.zeros((10, 10, 2), np.float32), np.zeros((10, 12, 2), np.float32)),
        (np.zeros((10, 10), np.float32), np.zeros((10, 10), np.float32)),
        (np.full((10, 10, 2), np.nan, np.float32), np.zeros((10, 10, 2), np.float32)),
        (np.zeros((0, 10, 2), np.float32), np.zeros((0, 10, 2), np.float32)),
    ],
)
def test_bad_flow_is_a_clear_error(fwd: np.ndarray, bwd: np.ndarray) -> None:
    with pytest.raises(InvalidInputError):
        fb_inconsistency_px(FlowPair(fwd, bwd))
