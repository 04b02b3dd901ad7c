import json

import numpy as np
import pytest

from glassnav.config import CameraConfig, GlassnavConfig, RadarConfig
from glassnav.errors import ConfigError


def test_round_trip_through_dict_and_json(tmp_path):
    config = GlassnavConfig()
    config.grid.resolution_m = 0.1
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config.to_dict()))
    back = GlassnavConfig.from_file(path)
    assert back == config
    assert back.grid.resolution_m == 0.1


def test_yaml_subset_overrides_defaults(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("grid:\n  resolution_m: 0.1\nprior:\n  tau_m: 0.2\nglass: false\n")
    config = GlassnavConfig.from_file(path)
    assert (config.grid.resolution_m, config.prior.tau_m, config.glass) == (0.1, 0.2, False)
    assert config.grid.hit == 0.85  # untouched default


@pytest.mark.parametrize("data, needle", [
    ({"grid": {"resolutoin_m": 0.1}}, "resolutoin_m"),
    ({"grid": {"resolution_m": "fine"}}, "grid.resolution_m"),
    ({"grid": {"resolution_m": -0.1}}, "grid.resolution_m"),
    ({"peaks": {"method": "median"}}, "peaks.method"),
    ({"base_from_camera": [[1, 0], [0, 1]]}, "base_from_camera"),
    ({"camera_from_radar": (2 * np.eye(4)).tolist()}, "camera_from_radar"),
    ({"glass": 1}, "glass"),
])
def test_bad_config_names_the_field(data, needle):
    with pytest.raises(ConfigError, match=needle):
        GlassnavConfig.from_dict(data)


@pytest.mark.parametrize("section, field, value, needle", [
    ("grid", "clamp_min", -1.0, "no cell is ever free"),
    ("grid", "clamp_max", 0.5, "no cell is ever occupied"),
    ("grid", "glass_clamp_max", 0.4, "no glass is ever held"),
    ("grid", "obstacle_max_range_m", -1.0, "grid.obstacle_max_range_m must be positive"),
    ("glass_points", "ring_px", -5, "glass_points.ring_px must be >= 0"),
    ("tracker", "ransac_threshold_m", -0.06, "tracker.ransac_threshold_m must be positive"),
    ("tracker", "visible_fraction", 0.0, "tracker.visible_fraction must be in"),
    ("tracker", "release_margin_m", -0.1, "tracker.release_margin_m must be >= 0"),
    ("grid", "max_height_m", float("inf"), "grid.max_height_m must be a finite number"),
    ("camera", "max_depth_m", float("nan"), "camera.max_depth_m must be a finite number"),
])
def test_values_that_would_silently_break_the_map_are_refused(section, field, value, needle):
    """Each passed validation before and then disabled part of the map, or failed only at export."""
    config = GlassnavConfig()
    setattr(getattr(config, section), field, value)
    with pytest.raises(ConfigError, match=needle):
        config.validate()


def test_grid_thresholds_in_log_odds():
    grid = GlassnavConfig().grid
    assert grid.occupied_logodds == pytest.approx(np.log(0.65 / 0.35))
    assert grid.free_logodds == pytest.approx(np.log(0.196 / 0.804))


def test_scaled_intrinsics_keep_the_field_of_view():
    cam = CameraConfig()
    half = cam.scaled_to(320, 240)
    assert half.fx == pytest.approx(195.0)
    # The image edge maps to the same ray before and after scaling.
    assert (0 - 0.5 - half.cx) / half.fx == pytest.approx((0 - 0.5 - cam.cx) / cam.fx)


def test_paper_radar_distances():
    d = RadarConfig().distances_m()
    assert len(d) == 200
    assert d[0] == pytest.approx(120 * 0.00250227)
    assert d[-1] == pytest.approx((120 + 199 * 24) * 0.00250227)
    assert RadarConfig().bin_m == pytest.approx(0.06005448)
