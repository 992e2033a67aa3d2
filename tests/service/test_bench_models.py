"""Ground-truth readers and the flow checks of ``dfvo bench models`` against published DIS figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dfvo_core.sources import DisFlow
from service.bench.models import _epe, _grey, _selected_epe, read_flo, read_kitti_flow
from service.io.datasets.base import read_image
from tests.conftest import shared


@pytest.mark.shared_data
def test_dis_epe_matches_the_published_baseline() -> None:
    """shared/data/README.md: OpenCV DIS medium, grey input: KITTI pair 38.5 px, RubberWhale 0.23 px."""
    kitti, mb = shared("flow/kitti_pair"), shared("flow/middlebury_rubberwhale")
    gt, valid = read_kitti_flow(kitti / "flow_gt.png")
    assert 0.1 < valid.mean() < 0.25  # sparse: ~16 % valid
    a, b = _grey(read_image(kitti / "frame1.png")), _grey(read_image(kitti / "frame2.png"))
    dis = DisFlow("medium")
    assert _epe(dis.flow_pair(a, b).forward_hw2, gt, valid) == pytest.approx(38.5, abs=3.0)
    selected, n = _selected_epe(dis, a, b, gt, valid)
    assert n > 100 and selected < 38.5  # the fb-consistent points are the good ones
    mgt, mvalid = read_flo(mb / "flow_gt.flo")
    ma = _grey(read_image(mb / "frame10_rubberwhale1.png"))
    mb2 = _grey(read_image(mb / "frame11_rubberwhale2.png"))
    assert mgt.shape == (*ma.shape, 2) and not mvalid.all()
    assert _epe(dis.flow_pair(ma, mb2).forward_hw2, mgt, mvalid) == pytest.approx(0.23, abs=0.05)


def test_read_flo_rejects_other_files(tmp_path: Path) -> None:
    p = tmp_path / "x.flo"
    p.write_bytes(b"nope" + np.zeros(8, np.uint8).tobytes())
    with pytest.raises(ValueError, match=r"not a \.flo file"):
        read_flo(p)


@pytest.mark.shared_data
def test_the_flows_bench_compares_candidates_on_flow_and_on_vo() -> None:
    """``dfvo bench flows`` on two candidates and one short sequence: DIS medium is far more accurate than
    ultrafast on KITTI's large motions, and costs more time; each row carries the VO figures."""
    from models.recipe import DepthKind
    from service.bench.flows import FarnebackFlow, bench_flows

    data = shared("flow").parent
    r = bench_flows(data, repeats=3, sequences=(("tum/fr1_xyz_f000-099", DepthKind.IMAGE),),
                    only=["dis-ultrafast", "dis-medium"], frames=15)  # fmt: skip
    rows = {row["flow"]: row for row in r["rows"]}
    assert set(rows) == {"dis-ultrafast", "dis-medium"} and rows["dis-medium"]["time_vs_dis_medium"] == 1.0
    assert rows["dis-medium"]["kitti_selected_epe_px"] < 0.7 * rows["dis-ultrafast"]["kitti_selected_epe_px"]
    assert rows["dis-medium"]["pair_ms_640x192"] > rows["dis-ultrafast"]["pair_ms_640x192"]
    for row in rows.values():
        vo = row["tum/fr1_xyz_f000-099"]
        assert vo["lost"] == 0 and 0 < vo["ate_6dof_m"] < 0.05
    a = np.zeros((48, 64), np.uint8)
    a[20:28, 20:28] = 255
    pair = FarnebackFlow().flow_pair(a, np.roll(a, 2, axis=1))
    assert pair.forward_hw2.shape == (48, 64, 2) and np.median(pair.forward_hw2[22:26, 22:26, 0]) > 0.5
