"""End to end: a simulated session on disk -> ``glassnav replay`` -> nav2 maps, with and without glass."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from glassnav.cli import main
from glassnav.config import CameraConfig
from glassnav.exports import load_map, read_nav2_map
from glassnav.metrics import glass_free_share, glass_recall
from glassnav.sim.scene import Trajectory
from glassnav.segmenter import resolve_model_path
from glassnav.sim.simulate import simulate_session
from tests.conftest import pane_scene


@pytest.fixture(scope="module")
def pane_session(tmp_path_factory):
    """A glass pane 2.5 m in front of the robot, a wall 3 m behind it; the robot drives past."""
    return simulate_session(pane_scene(), tmp_path_factory.mktemp("pane") / "session", size=(320, 240))


def _scores(session, out_dir, tolerance_cells=0):
    truth = load_map(session / "gt" / "map.npz")
    grid = load_map(out_dir / "map.npz")
    return glass_recall(truth, grid)[0], glass_free_share(truth, grid, tolerance_cells)


def test_replay_keeps_the_pane_and_depth_only_clears_it(pane_session, tmp_path):
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "glass"), "--model", "none",
                 "--no-tracking"]) == 0
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "depth"), "--no-glass"]) == 0
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "tracked"), "--model", "none"]) == 0
    glass_held, glass_free = _scores(pane_session, tmp_path / "glass")
    depth_held, depth_free = _scores(pane_session, tmp_path / "depth")
    assert glass_held >= 0.95 and glass_free == 0.0
    # The tracked pane (the default) lies 0.3 mm from x = 3.0 m, a cell boundary: it is held in the
    # cell before it, and the cell behind it (free space behind the pane) is cleared, but no cell of
    # the pane is free without a held neighbour.
    tracked_held, tracked_gap = _scores(pane_session, tmp_path / "tracked", tolerance_cells=1)
    assert tracked_held >= 0.95 and tracked_gap == 0.0
    assert depth_free >= 0.6  # the camera looks through: most of the pane is free space
    assert depth_held <= 0.1

    nav2 = read_nav2_map(tmp_path / "glass" / "map.yaml")  # what map_server would load
    grid = load_map(tmp_path / "glass" / "map.npz")
    assert np.array_equal(nav2.occupancy, grid.occupancy())
    assert nav2.origin_xy_m == pytest.approx(grid.origin_xy_m)
    summary = json.loads((tmp_path / "glass" / "summary.json").read_text())
    assert summary["frames"] == summary["integrated"] == 25 and summary["skipped"] == []
    assert {"radar", "prior", "grid"} <= set(summary["timing_ms"])
    config = json.loads((tmp_path / "glass" / "config.json").read_text())
    assert config["camera"]["width"] == 320 and config["glass"] is True
    assert json.loads((tmp_path / "depth" / "config.json").read_text())["glass"] is False
    for name in ("map.pgm", "glass_mask.yaml", "glass_mask.pgm", "costmap.yaml", "costmap.pgm"):
        assert (tmp_path / "glass" / name).is_file()


@pytest.mark.parametrize("size", [(424, 240), (848, 480)])
def test_replay_works_at_other_d455_sizes(tmp_path, size):
    w, h = size
    camera = CameraConfig(width=w, height=h, fx=0.68 * w, fy=0.68 * w, cx=w / 2, cy=h / 2)
    scene = dataclasses.replace(pane_scene(), camera=camera,
                                trajectory=Trajectory(((0.5, -0.4, 0.0), (0.5, 0.4, 0.0)), 0.4, 2.0))
    session = simulate_session(scene, tmp_path / "s")
    assert main(["-q", "replay", str(session), "--out", str(tmp_path / "out"), "--model", "none"]) == 0
    assert _scores(session, tmp_path / "out")[0] >= 0.5


def test_a_bad_frame_is_skipped_and_counted(pane_session, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(pane_session, copy)
    (copy / "depth" / "000003.png").write_bytes(b"broken")
    np.save(copy / "radar" / "000005.npy", np.zeros(200))
    assert main(["-q", "replay", str(copy), "--out", str(tmp_path / "out"), "--model", "none"]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["integrated"] == 23
    assert [s["index"] for s in summary["skipped"]] == [3, 5]
    assert "not a readable PNG" in summary["skipped"][0]["reason"]
    assert "zero" in summary["skipped"][1]["reason"]
    assert main(["-q", "replay", str(copy), "--out", str(tmp_path / "strict"), "--strict", "--model", "none"]) == 2


def test_malformed_session_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "session.json").write_text('{"format": "glassnav-session", "version": 7}')
    (tmp_path / "frames.csv").write_text("index\n")
    assert main(["replay", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "session.json" in err and "version" in err and "Traceback" not in err


def test_a_replay_with_no_frame_integrated_still_reports(pane_session, tmp_path, capsys):
    copy = tmp_path / "s"
    shutil.copytree(pane_session, copy)
    for npy in (copy / "radar").glob("*.npy"):
        np.save(npy, np.zeros_like(np.load(npy)))  # every frame rejected: an all-zero radar frame
    assert main(["-q", "replay", str(copy), "--out", str(tmp_path / "o"), "--model", "none"]) == 0
    out = capsys.readouterr().out
    assert "0/25 frames integrated, 25 skipped" in out and "no frame timed" in out


def test_output_paths_that_cannot_be_written_are_clear_errors(pane_session, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "afile" / "maps"), "--model", "none"]) == 2
    assert "cannot create the output folder" in capsys.readouterr().err
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "o"), "--model", "none",
                 "--rrd", str(tmp_path / "nowhere" / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert "--rrd" in err and "no folder" in err and "Traceback" not in err


@pytest.mark.skipif(resolve_model_path("default") is None, reason="no shipped model in models/")
def test_replay_with_the_shipped_model_keeps_the_pane(pane_session, tmp_path):
    assert main(["-q", "replay", str(pane_session), "--out", str(tmp_path / "model"), "--model", "default"]) == 0
    config = json.loads((tmp_path / "model" / "config.json").read_text())
    assert config["model"]["path"] == "default"
    held, gap = _scores(pane_session, tmp_path / "model", tolerance_cells=1)
    assert held >= 0.9 and gap <= 0.05


def test_replay_saves_a_rerun_recording(pane_session, tmp_path):
    from tests.test_viz import MAPS, PER_FRAME, _read_rrd

    rrd = tmp_path / "replay.rrd"
    out = tmp_path / "o"
    assert main(["-q", "replay", str(pane_session), "--out", str(out), "--model", "none", "--tracking",
                 "--maps", "both", "--rrd", str(rrd)]) == 0
    frames_of, timelines = _read_rrd(rrd)
    assert {"frame", "time"} <= timelines
    indices = list(range(25))
    for entity in PER_FRAME:  # tracked planes and voxels included: --tracking --maps both
        assert frames_of[entity] == indices, entity
    for entity in MAPS:  # every 5th frame, and the last one: the recording ends on the exported maps
        assert frames_of[entity] == indices[::5] + [24], entity
    summary = json.loads((out / "summary.json").read_text())
    assert summary["voxels"]["glass"] > 0 and (out / "voxels.ply").is_file() and (out / "map.yaml").is_file()


def test_the_demo_runs_again_into_its_own_folder(tmp_path, capsys):
    for _ in range(2):  # the second run replaces the session the first one simulated
        assert main(["-q", "demo", "--out", str(tmp_path / "demo"), "--frames", "4"]) == 0
    assert "glassnav" in capsys.readouterr().out and len(list((tmp_path / "demo" / "session" / "rgb").glob("*.png"))) == 4
    from glassnav.cli import DEMO_MARK

    for name in ("recorded", "simulated"):  # a recording (no gt/); a session of `glassnav simulate`
        kept = tmp_path / name
        shutil.copytree(tmp_path / "demo" / "session", kept / "session")
        (kept / "session" / DEMO_MARK).unlink()
        if name == "recorded":
            shutil.rmtree(kept / "session" / "gt")
        before = sorted(p.relative_to(kept) for p in kept.rglob("*"))
        assert main(["-q", "demo", "--out", str(kept), "--frames", "4"]) == 2
        assert "is not a session an earlier demo made" in capsys.readouterr().err
        assert sorted(p.relative_to(kept) for p in kept.rglob("*")) == before
    with pytest.raises(SystemExit, match="2"):  # refused by the argument parser, before anything is deleted
        main(["-q", "demo", "--out", str(tmp_path / "demo"), "--frames", "0"])
    assert (tmp_path / "demo" / "session" / DEMO_MARK).is_file()
    (tmp_path / "demo" / "session" / DEMO_MARK).unlink()  # a demo folder from before the mark: still its own,
    assert main(["-q", "demo", "--out", str(tmp_path / "demo"), "--frames", "3"]) == 0  # as its summary.json says
    assert len(list((tmp_path / "demo" / "session" / "rgb").glob("*.png"))) == 3
