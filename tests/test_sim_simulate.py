"""Sessions and datasets written by the simulator."""

import dataclasses
import json

import cv2
import numpy as np
import pytest

from glassnav.cli import main
from glassnav.config import GlassnavConfig, RadarConfig
from glassnav.exports import load_map, read_nav2_map
from glassnav.session import Session
from glassnav.sim.dataset import simulate_dataset
from glassnav.sim.library import generate
from glassnav.sim.scene import Trajectory, load_scene
from glassnav.sim import radar as sim_radar
from glassnav.sim.simulate import Rig, simulate_session
from tests.conftest import pane_scene


def _short(scene, n=4):
    return dataclasses.replace(scene, trajectory=Trajectory(((0.5, -0.3, 0.0), (0.5, 0.3, 0.0)), 0.6 / (n - 1), 1.0))


def test_session_with_ground_truth(tmp_path):
    scene = _short(pane_scene())
    root = simulate_session(scene, tmp_path / "s", size=(160, 120))
    session = Session.open(root)
    assert len(session) == 4
    frame = session[1]
    assert frame.rgb.shape == (120, 160, 3) and frame.radar.shape == (3, 200)
    assert frame.gt_glass is not None and frame.gt_glass.mean() > 0.1  # the pane fills the view centre
    assert load_scene(root / "gt" / "scene.json") == scene
    truth = load_map(root / "gt" / "map.npz")
    assert truth.glass_mask().sum() >= 40  # a 2 m pane at 5 cm
    nav2 = read_nav2_map(root / "gt" / "map.yaml")
    assert np.array_equal(nav2.occupancy, truth.occupancy())
    glass = read_nav2_map(root / "gt" / "glass.yaml")
    assert np.array_equal(glass.occupancy == 100, truth.glass_mask())


def test_same_scene_same_session(tmp_path):
    scene = _short(pane_scene(), 2)
    a = simulate_session(scene, tmp_path / "a", size=(160, 120))
    b = simulate_session(scene, tmp_path / "b", size=(160, 120))
    for sub, name in (("rgb", "000001.png"), ("depth", "000001.png"), ("gt/glass", "000001.png")):
        assert np.array_equal(cv2.imread(str(a / sub / name), -1), cv2.imread(str(b / sub / name), -1))
    assert np.array_equal(np.load(a / "radar" / "000001.npy"), np.load(b / "radar" / "000001.npy"))
    c = simulate_session(dataclasses.replace(scene, seed=scene.seed + 1), tmp_path / "c", size=(160, 120))
    assert not np.array_equal(cv2.imread(str(a / "rgb/000001.png")), cv2.imread(str(c / "rgb/000001.png")))


def test_dataset_in_the_reference_layout(tmp_path):
    scenes = [_short(generate(s), 2) for s in range(3)]
    root = simulate_dataset(tmp_path / "d", scenes, frames_per_scene=2, lightings=("daylight", "dark"),
                            size=(160, 120))
    manifest = json.loads((root / "manifest.json").read_text())
    assert len(manifest["frames"]) == 3 * 2 * 2
    assert sorted(set(manifest["splits"].values())) == ["test", "train", "val"]
    by_scene = {}
    for rec in manifest["frames"]:
        by_scene.setdefault(rec["scene"], set()).add(rec["split"])
        for sub in ("images", "radar_mask", "gt_masks", "depth"):
            assert (root / rec["split"] / sub / rec["file"]).is_file()
    assert all(len(s) == 1 for s in by_scene.values())  # split by scene, never by frame
    low = [r for r in manifest["frames"] if r["low_light"]]
    assert {r["lighting"] for r in low} == {"dark"} and len(low) == 6
    rec = manifest["frames"][0]
    mask = cv2.imread(str(root / rec["split"] / "radar_mask" / rec["file"]), -1)
    assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
    assert cv2.imread(str(root / rec["split"] / "depth" / rec["file"]), -1).dtype == np.uint16


def test_thinned_session_keeps_the_trajectory_times(tmp_path):
    """max_frames spreads the frames over the trajectory; their stamps stay the trajectory's, so
    the speed read from them is the scene's."""
    scene = dataclasses.replace(pane_scene(), trajectory=Trajectory(((0.5, -1.0, 0.0), (0.5, 1.0, 0.0)), 0.5, 10.0))
    session = Session.open(simulate_session(scene, tmp_path / "s", size=(96, 72), max_frames=3))
    stamps_s = np.array([session[i].stamp_ns for i in range(len(session))]) * 1e-9
    ys = np.array([session[i].world_from_base[1, 3] for i in range(len(session))])
    assert stamps_s == pytest.approx([0.0, 2.0, 4.0])  # 41 poses over 4 s; kept 0, 20 and 40
    assert np.diff(ys) / np.diff(stamps_s) == pytest.approx([0.5, 0.5])


def test_dataset_renders_with_the_given_config(tmp_path, monkeypatch):
    """A scene without its own radar is rendered with the config's radar, and the manifest says so;
    a scene's own radar wins."""
    config = GlassnavConfig()
    config.radar.hwaas, config.radar.receiver_gain = 8, 20
    used = []
    real = sim_radar.radar_frame
    monkeypatch.setattr(sim_radar, "radar_frame", lambda g, pose, radar, rng: used.append(radar) or real(g, pose, radar, rng))
    root = simulate_dataset(tmp_path / "d", [_short(generate(0), 2)], frames_per_scene=1, lightings=("daylight",),
                            size=(96, 72), config=config)
    assert json.loads((root / "manifest.json").read_text())["config"]["radar"]["hwaas"] == 8
    assert used and all((r.hwaas, r.receiver_gain) == (8, 20) for r in used)
    own = dataclasses.replace(generate(1), radar=RadarConfig(hwaas=32))
    assert Rig.for_scene(own, defaults=config).radar.hwaas == 32
    assert Rig.for_scene(generate(1)).radar == RadarConfig()


def test_dataset_with_workers_is_the_same_dataset(tmp_path):
    scenes = [_short(generate(s), 2) for s in range(3)]
    kw = dict(frames_per_scene=2, lightings=("daylight", "dark"), size=(96, 72))
    one = simulate_dataset(tmp_path / "one", scenes, **kw)
    two = simulate_dataset(tmp_path / "two", scenes, workers=2, **kw)
    assert (one / "manifest.json").read_text() == (two / "manifest.json").read_text()
    for rec in json.loads((one / "manifest.json").read_text())["frames"]:
        for sub in ("images", "radar_mask", "depth"):
            a, b = (cv2.imread(str(r / rec["split"] / sub / rec["file"]), -1) for r in (one, two))
            assert np.array_equal(a, b), (sub, rec["file"])


def test_simulate_cli(tmp_path, capsys):
    assert main(["-q", "simulate", "--list"]) == 0
    assert "office_meeting_room" in capsys.readouterr().out
    scene_file = tmp_path / "scene.json"
    scene = _short(pane_scene(), 2)
    scene_file.write_text(json.dumps(scene.to_dict()))
    assert main(["-q", "simulate", str(scene_file), str(tmp_path / "out"), "--size", "160x120",
                 "--lighting", "dark"]) == 0
    assert len(Session.open(tmp_path / "out")) == 2
    assert load_scene(tmp_path / "out" / "gt" / "scene.json").lighting == "dark"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**scene.to_dict(), "walls": [{"from": [0, 0], "to": [1, 0], "material": "jelly"}]}))
    assert main(["simulate", str(bad), str(tmp_path / "x")]) == 2
    assert "walls[0].material" in capsys.readouterr().err


def test_simulate_dataset_cli_generated_scenes_only(tmp_path):
    root = tmp_path / "d"
    assert main(["-q", "simulate", "--dataset", str(root), "--no-builtin", "--generated", "3", "--frames", "1",
                 "--size", "96x72", "--seed", "4", "--workers", "2"]) == 0
    manifest = json.loads((root / "manifest.json").read_text())
    assert sorted(manifest["splits"]) == [f"generated_{400_000 + i}" for i in range(3)]
    assert len(manifest["frames"]) == 3 * 5  # one frame per scene under each of the five lightings
    assert manifest["camera"]["width"] == 96
