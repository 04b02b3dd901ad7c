import dataclasses
import json
from pathlib import Path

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
    # an even opening/closing rectangle shifts the prior mask by 2 px; a float crashed OpenCV at run time
    ("prior", "kernel_px", 4, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "kernel_px", 2, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "kernel_px", 0, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "kernel_px", 2.5, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "kernel_px", 5.0, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "kernel_px", True, "prior.kernel_px must be an odd integer >= 1"),
    ("prior", "tau_m", -0.1, "prior.tau_m must be >= 0"),
    # a beam of zero or negative width gives an empty prior; 180 degrees or more is no beam
    ("prior", "beamwidth_deg", -40.0, r"prior.beamwidth_deg must be None \(radar.beamwidth_deg\) or in \(0, 180\)"),
    ("prior", "beamwidth_deg", 0.0, "prior.beamwidth_deg must be None"),
    ("prior", "beamwidth_deg", 180.0, "prior.beamwidth_deg must be None"),
    ("prior", "beamwidth_deg", float("nan"), "prior.beamwidth_deg must be"),
    # a non-integer limit is never reached: every peak is kept
    ("peaks", "max_peaks", 2.5, "peaks.max_peaks must be an integer"),
    ("peaks", "max_peaks", 0, "peaks.max_peaks must be positive"),
    ("peaks", "cfar_window_m", 0.0, "peaks.cfar_window_m must be positive"),
    # a negative guard puts the tested bin into its own background window
    ("peaks", "cfar_guard_m", -0.5, "peaks.cfar_guard_m must be >= 0"),
    ("peaks", "max_range_m", 0.5, r"peaks.max_range_m must be None or greater than peaks.min_range_m \(0.76\)"),
    ("peaks", "max_range_m", 0.76, "peaks.max_range_m must be None or greater than peaks.min_range_m"),
    ("peaks", "min_range_m", float("inf"), "peaks.min_range_m must be a finite number"),
])
def test_values_that_would_silently_break_the_map_are_refused(section, field, value, needle):
    """Each passed validation before and then disabled part of the map, or failed only at export."""
    config = GlassnavConfig()
    setattr(getattr(config, section), field, value)
    with pytest.raises(ConfigError, match=needle):
        config.validate()


@pytest.mark.parametrize("section, field, value", [
    ("prior", "kernel_px", 6), ("prior", "beamwidth_deg", -1.0), ("peaks", "max_peaks", 1.5),
    ("peaks", "cfar_guard_m", -0.1), ("peaks", "max_range_m", 0.1),
])
def test_prior_and_peak_sections_refuse_bad_values_on_their_own(section, field, value):
    """PeakConfig / PriorConfig.validate() alone (as the radar tools call it) names the config key."""
    section_config = dataclasses.replace(getattr(GlassnavConfig(), section), **{field: value})
    with pytest.raises(ConfigError, match=f"^{section}.{field} must be"):
        section_config.validate()


def test_even_kernel_from_a_file_names_the_field_and_says_odd(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"prior": {"kernel_px": 4}}))
    with pytest.raises(ConfigError, match="prior.kernel_px must be an odd integer"):
        GlassnavConfig.from_file(path)


def test_valid_prior_and_peak_settings_still_validate():
    GlassnavConfig().validate()
    for prior in ({"kernel_px": 1}, {"kernel_px": 3}, {"kernel_px": 7}, {"beamwidth_deg": None},
                  {"beamwidth_deg": 25.0}, {"beamwidth_deg": 179.0}, {"tau_m": 0.0}):
        GlassnavConfig.from_dict({"prior": prior})
    config = GlassnavConfig()
    config.prior.kernel_px = np.int64(5)  # a numpy integer is an integer
    config.validate()
    for peaks in ({"max_peaks": 1}, {"cfar_guard_m": 0.0}, {"max_range_m": None}, {"max_range_m": 6.0},
                  {"min_range_m": -1.0, "max_range_m": 0.1}, {"min_range_m": 9.0}):
        GlassnavConfig.from_dict({"peaks": peaks})


def test_every_shipped_config_validates():
    """The built-in scenes' sensors, the shipped models' prior settings and the defaults."""
    from glassnav.config import PriorConfig
    from glassnav.sim import library

    GlassnavConfig().validate()
    for name in library.builtin_names():
        scene = library.builtin(name)
        for section in (scene.camera, scene.radar):
            if section is not None:
                section.validate()
    for card in Path(__file__).resolve().parents[1].joinpath("models").glob("*.json"):
        prior = json.loads(card.read_text())["training"]["data"]["prior"]
        PriorConfig(**prior).validate()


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
