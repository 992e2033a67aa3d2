import json
from pathlib import Path

import pytest

from dfvo_core import ConfigError, DfvoConfig
from dfvo_core.config import EssentialMethod, SelectionMethod


def test_defaults_are_the_reference_model() -> None:
    c = DfvoConfig()
    assert c.keypoints.num_points == 2000 and (c.keypoints.grid_rows, c.keypoints.grid_cols) == (10, 10)
    assert c.keypoints.fb_threshold_px == 0.1 and c.keypoints.method is SelectionMethod.LOCAL_BEST_N
    assert c.depth.crop == ((0.3, 1.0), (0.0, 1.0)) and c.depth.max_depth_m == 50.0
    assert c.essential.threshold_px == 0.2 and c.essential.gric_sigma_px == 0.8
    assert c.pnp.iterations == 100 and c.pnp.reprojection_px == 1.0
    assert c.seed == 4869
    assert c.image.working_size(1226, 370) == (640, 192)
    assert c.image.working_size(640, 480) == (640, 480)
    ref = DfvoConfig.reference()
    assert ref.essential.repeat == 5 and ref.essential.method is EssentialMethod.RANSAC


def test_files_and_overrides(tmp_path: Path) -> None:
    toml = tmp_path / "c.toml"
    toml.write_text('[keypoints]\nnum_points = 1000\n[essential]\nmethod = "ransac"\n')
    c = DfvoConfig.from_file(toml)
    assert c.keypoints.num_points == 1000 and c.essential.method is EssentialMethod.RANSAC
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"depth": {"max_depth_m": 80}}))
    assert DfvoConfig.from_file(js).depth.max_depth_m == 80
    assert DfvoConfig().merged({"seed": 1}).seed == 1


@pytest.mark.parametrize(
    "bad",
    [
        {"keypoints": {"num_points": 0}},
        {"depth": {"min_depth_m": 60}},
        {"nope": 1},
        {"depth": {"crop": [[0.5, 0.2], [0, 1]]}},
    ],
)
def test_invalid_configs_say_what_is_wrong(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError, match="invalid configuration"):
        DfvoConfig.from_dict(bad)


def test_unreadable_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        DfvoConfig.from_file(tmp_path / "missing.toml")
    broken = tmp_path / "b.json"
    broken.write_text("{")
    with pytest.raises(ConfigError, match="cannot parse"):
        DfvoConfig.from_file(broken)
