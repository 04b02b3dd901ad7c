"""Views facing the glass, and datasets rendered from them."""

import dataclasses
import json
import math

import numpy as np
import pytest

from glassnav.errors import ConfigError
from glassnav.sim.dataset import assign_splits, simulate_dataset
from glassnav.sim.geometry import build
from glassnav.sim.library import generate
from glassnav.sim.simulate import Rig, render_frame
from glassnav.sim.views import DISTANCE_M, YAW_JITTER_DEG, facing_glass
from tests.conftest import pane_scene


def test_facing_views_stand_in_front_of_the_pane_and_look_at_it():
    scene = pane_scene()  # a 2 m pane at x = 3 m, y -1..1; the trajectory runs at x = 0.5 m
    geometry = build(scene)
    views = facing_glass(scene, geometry, 10, eye_height_m=0.3)
    assert len(views) == 10
    near = 0
    for world_from_base in views:
        x, y = world_from_base[:2, 3]
        toward = np.sign(3.0 - x)
        assert DISTANCE_M[0] - 1e-9 <= abs(x - 3.0) <= DISTANCE_M[1] + 1e-9
        assert -0.5 <= y <= 0.5  # in front of the pane's middle half
        heading = world_from_base[:2, 0]  # the base's x axis, the way the camera looks
        assert heading @ np.array([toward, 0.0]) >= math.cos(math.radians(YAW_JITTER_DEG)) - 1e-9
        near += x < 3.0
    assert near >= 6  # mostly from the trajectory's side
    again = facing_glass(scene, geometry, 10, eye_height_m=0.3)
    assert all(np.array_equal(a, b) for a, b in zip(views, again))


def test_facing_views_see_the_pane_and_the_radar_ranges_it():
    scene = pane_scene()
    geometry = build(scene)
    rig = Rig.for_scene(scene, (160, 120))
    from glassnav.config import GlassnavConfig
    from glassnav.prior import prior_range
    from glassnav.radar import detect

    config = GlassnavConfig()
    for i, world_from_base in enumerate(facing_glass(scene, geometry, 4, float(rig.base_from_camera[2, 3]))):
        frame, iq = render_frame(geometry, scene, rig, world_from_base, i)
        assert frame.glass_mask.mean() > 0.15
        range_m = prior_range(detect(iq, rig.radar, config.peaks), config.prior, config.peaks.method)
        assert range_m == pytest.approx(abs(world_from_base[0, 3] - 3.0), abs=0.15)


def test_facing_views_need_glass_and_a_clear_line_of_sight():
    scene = pane_scene()
    assert facing_glass(dataclasses.replace(scene, glass=()), build(scene), 5, 0.3) == []
    screens = tuple(dataclasses.replace(scene.walls[0], start=(x, -1.5), end=(x, 1.5)) for x in (2.9, 3.1))
    walled = dataclasses.replace(scene, walls=scene.walls + screens)
    assert facing_glass(walled, build(walled), 5, 0.3) == []  # walls on both sides hide the pane


def test_facing_test_split_of_a_trajectory_dataset(tmp_path):
    scenes = [generate(s) for s in range(3)]
    root = simulate_dataset(tmp_path / "f", scenes, frames_per_scene=3, lightings=("daylight", "dark"),
                            size=(96, 72), views="facing", splits=("test",))
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["views"] == "facing"
    assert manifest["splits"] == assign_splits(scenes)  # the same scenes held out as the trajectory set's
    test_scene = [n for n, s in manifest["splits"].items() if s == "test"]
    assert {r["scene"] for r in manifest["frames"]} == set(test_scene)
    assert len(manifest["frames"]) == 3 * 2 and all(r["split"] == "test" for r in manifest["frames"])
    assert not (root / "train").exists() and not (root / "val").exists()
    assert all(r["range_m"] is not None and r["glass_fraction"] > 0.05 for r in manifest["frames"])
    with pytest.raises(ConfigError, match="views"):
        simulate_dataset(tmp_path / "x", scenes, views="orbit")
    with pytest.raises(ConfigError, match="splits"):
        simulate_dataset(tmp_path / "x", scenes, splits=("tests",))


def test_simulate_cli_facing_test_split(tmp_path, capsys):
    from glassnav.cli import main

    root = tmp_path / "f"
    assert main(["-q", "simulate", "--dataset", str(root), "--no-builtin", "--generated", "3", "--frames", "1",
                 "--size", "96x72", "--views", "facing", "--splits", "test"]) == 0
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["views"] == "facing" and len(manifest["frames"]) == 5  # one per lighting
    assert main(["simulate", "--dataset", str(tmp_path / "x"), "--splits", "test,holdout"]) == 2
    assert "splits" in capsys.readouterr().err
    assert main(["simulate", "pane_room", str(tmp_path / "s"), "--views", "facing"]) == 2
    assert "--dataset" in capsys.readouterr().err


def test_facing_views_of_a_mirror_stand_in_front_of_it_and_see_it():
    """A mirror hung on a partition is looked at from the side it reflects on only, and the camera's
    own cast (not the raw one, which picks the wall or the mirror at random) settles the line of sight."""
    from glassnav.sim.scene import parse_scene

    scene = parse_scene({"format": "glassnav-scene", "version": 1, "name": "m", "seed": 3,
                         "walls": [{"from": [3, 3], "to": [3, -3]}, {"from": [-2, -3], "to": [-2, 3]},
                                   {"from": [8, -3], "to": [8, 3]}],
                         "glass": [{"from": [3.0, 1.0], "to": [3.0, -1.0], "bottom": 0.3, "top": 1.9,
                                    "kind": "mirror"}],
                         "trajectory": {"waypoints": [[0, 0, 0], [1, 0, 0]]}})
    geometry = build(scene)
    rig = Rig.for_scene(scene, (96, 72))
    views = facing_glass(scene, geometry, 8, float(rig.base_from_camera[2, 3]))
    assert len(views) == 8 and all(v[0, 3] < 3.0 for v in views)
    for i, world_from_base in enumerate(views[:3]):
        assert render_frame(geometry, scene, rig, world_from_base, i)[0].glass_mask.mean() > 0.1


def test_facing_views_of_a_high_window_keep_it_in_the_beam():
    from glassnav.sim.views import MAX_ELEVATION_DEG

    scene = pane_scene()
    high = dataclasses.replace(scene, glass=(dataclasses.replace(scene.glass[0], bottom_m=0.9, top_m=2.0,
                                                                 kind="window"),))
    views = facing_glass(high, build(high), 20, eye_height_m=0.3)
    assert views
    for v in views:
        distance = abs(v[0, 3] - 3.0)
        assert math.degrees(math.atan2(1.0 - 0.3, distance)) <= MAX_ELEVATION_DEG + 1e-9  # the point at 1.0 m
