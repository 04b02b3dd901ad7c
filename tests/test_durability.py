"""Checkpoints, resume and atomic map files under interruption (SIGINT, kill -9)."""

import json
import os
import signal
import shutil
import subprocess
import sys
import time

import numpy as np
import pytest

from glassnav import GlassCostmap, GlassnavConfig
from glassnav.config import ModelConfig
from glassnav.errors import CheckpointError
from glassnav.exports import load_map
from glassnav.replay import replay
from glassnav.session import Session
from glassnav.sim.simulate import simulate_session
from tests.conftest import pane_scene

CONFIG = GlassnavConfig(tracking=True, maps="both", model=ModelConfig(path="none"))


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    return simulate_session(pane_scene(), tmp_path_factory.mktemp("dur") / "s", size=(160, 120))


def _arrays(out):
    with np.load(out / "map.npz") as z:
        grid = {k: z[k].copy() for k in ("log_odds", "glass", "observed", "origin_xy_m")}
    return grid


def _same_maps(a, b):
    ga, gb = _arrays(a), _arrays(b)
    assert all(np.array_equal(ga[k], gb[k]) for k in ga)
    assert (a / "voxels.ply").read_bytes() == (b / "voxels.ply").read_bytes()


class StopAt:
    """A reader that sends this process SIGINT (Ctrl-C) when it hands out frame ``at``."""

    def __init__(self, session, at):
        self.session, self.at = session, at
        self.kind, self.path = session.kind, session.path

    def __len__(self):
        return len(self.session)

    def apply_to(self, config):
        return self.session.apply_to(config)

    def stats(self):
        return {}

    def frames(self, start=0):
        for i, frame in enumerate(self.session.frames(start), start):
            if i == self.at:
                os.kill(os.getpid(), signal.SIGINT)
            yield frame


def test_ctrl_c_then_resume_gives_the_uninterrupted_map(session_dir, tmp_path):
    full = replay(session_dir, tmp_path / "full", config=CONFIG, progress=False)
    session = Session.open(session_dir)
    stopped = replay(StopAt(session, 12), tmp_path / "part", config=CONFIG, progress=False, checkpoint_every=5)
    assert stopped.interrupted and stopped.integrated == 13  # frame 12 finishes, then it stops
    assert load_map(tmp_path / "part" / "map.npz").observed.any()  # the map of the frames done is written
    resumed = replay(session_dir, tmp_path / "part", config=CONFIG, progress=False, checkpoint_every=5, resume=True)
    assert resumed.resumed_from == 13 and resumed.integrated == full.integrated == len(session)
    _same_maps(tmp_path / "full", tmp_path / "part")


def test_kill_9_mid_replay_then_resume_gives_the_uninterrupted_map(session_dir, tmp_path):
    """A replay killed with SIGKILL (no chance to clean up) resumes from its last periodic checkpoint."""
    cfg = tmp_path / "config.json"
    cfg.write_text(json.dumps({"tracking": True, "maps": "both", "model": {"path": "none"}}))
    full = tmp_path / "full"
    assert replay(session_dir, full, config=CONFIG, progress=False).integrated == 25
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "glassnav.cli", "-q", "replay", str(session_dir), "--out", str(out),
           "--config", str(cfg), "--checkpoint-every", "2", "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=os.getcwd())
    deadline = time.monotonic() + 120
    while not (out / "checkpoint.npz").exists() and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (out / "checkpoint.npz").exists()
    subprocess.run(cmd + ["--resume"], check=True, cwd=os.getcwd())
    summary = json.loads((out / "summary.json").read_text())
    assert summary["integrated"] == 25 and summary["resumed_from"] >= 2
    _same_maps(full, out)


def test_a_checkpoint_of_another_configuration_is_refused(session_dir, tmp_path):
    costmap = GlassCostmap.from_session(session_dir, CONFIG)
    path = costmap.save_state(tmp_path / "c.npz")
    other = GlassCostmap.from_session(session_dir, GlassnavConfig(tracking=False, model=ModelConfig(path="none")))
    before = other.grid_map().log_odds.copy()
    with pytest.raises(CheckpointError, match="another configuration; differs in maps, tracking"):
        other.load_state(path)
    assert np.array_equal(other.grid_map().log_odds, before)
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really")
    (tmp_path / "empty.npz").write_bytes(b"")
    for junk in ("junk.npz", "empty.npz"):
        with pytest.raises(CheckpointError, match="not a readable glassnav checkpoint"):
            costmap.load_state(tmp_path / junk)
    with pytest.raises(CheckpointError, match="no checkpoint to resume from"):
        replay(session_dir, tmp_path / "none", config=CONFIG, progress=False, resume=True)
    (tmp_path / "bare").mkdir()
    costmap.save_state(tmp_path / "bare" / "checkpoint.npz")  # a costmap's own state: no replay progress
    with pytest.raises(CheckpointError, match="holds no replay progress"):
        replay(session_dir, tmp_path / "bare", config=CONFIG, progress=False, resume=True)


def test_a_checkpoint_of_another_recording_is_refused(session_dir, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(session_dir, other)  # the same rig and configuration, another recording
    replay(other, tmp_path / "out", config=CONFIG, progress=False, checkpoint_every=4)
    with pytest.raises(CheckpointError, match=r"made from another recording \(session .*other, 25 frames\)"):
        replay(session_dir, tmp_path / "out", config=CONFIG, progress=False, resume=True)
    resumed = replay(other, tmp_path / "out", config=CONFIG, progress=False, resume=True)
    assert resumed.resumed_from == 24 and resumed.integrated == 25


WRITER = r"""
import sys
import numpy as np
from glassnav.config import CostmapConfig
from glassnav.exports import write_all
from glassnav.gridmap import GridMap

def grid(n):
    rng = np.random.default_rng(n)
    h, w = 300 + 40 * n, 400
    return GridMap(log_odds=rng.normal(0, 2, (h, w)).astype(np.float32), glass=np.zeros((h, w), np.float32),
                   observed=np.ones((h, w), bool), origin_xy_m=(float(n), -1.0), resolution_m=0.05,
                   occupied_logodds=0.619, free_logodds=-1.409, glass_threshold=0.5)

grids = [grid(0), grid(1)]
print("ready", flush=True)
i = 0
while True:
    write_all(grids[i % 2], CostmapConfig(), sys.argv[1])
    i += 1
"""


def test_kill_9_while_writing_maps_never_leaves_a_torn_file(tmp_path):
    """Kill a process that rewrites the map files in a loop, at 15 random moments: every map file is
    then whole (one of the two maps it alternates between), never a mix or a truncated file."""
    from glassnav.exports import read_nav2_map

    out = tmp_path / "maps"
    rng = np.random.default_rng(0)
    origins = {0.0, 1.0}
    for _ in range(15):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(out)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(float(rng.uniform(0.05, 0.6)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        if not (out / "map.npz").exists():
            continue
        grid = load_map(out / "map.npz")
        assert grid.origin_xy_m[0] in origins and grid.shape in ((300, 400), (340, 400))
        nav2 = read_nav2_map(out / "map.yaml")  # parses, and its image is whole
        assert nav2.occupancy.shape in ((300, 400), (340, 400))
        for name in ("glass_mask.yaml", "costmap.yaml"):
            assert read_nav2_map(out / name).occupancy.size > 0
