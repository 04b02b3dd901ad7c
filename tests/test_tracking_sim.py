"""Pane tracking and the voxel map inside GlassCostmap, on frames rendered by the simulator.

The scene of tests/conftest.py: a 2 m pane at x = 3 m (normal along world x, offset 3 m), the far
wall at x = 6 m, the robot driving past at x = 0.5 m facing the pane.
"""

import dataclasses
import math

import numpy as np
import pytest

from glassnav import GlassCostmap, GlassnavConfig
from glassnav.config import ModelConfig, TrackerConfig, VoxelConfig
from glassnav.sim.geometry import build
from glassnav.sim.simulate import Rig, poses, render_frame
from tests.conftest import pane_scene

PANE_X_M = 3.0


@pytest.fixture(scope="module")
def rendered():
    """(rig, frames with the pane, the same poses with the pane gone: the door opened)."""
    scene = pane_scene()
    open_scene = dataclasses.replace(scene, glass=())
    rig = Rig.for_scene(scene, size=(320, 240))
    out = []
    for s in (scene, open_scene):
        geometry = build(s)
        frames = []
        for i, pose in enumerate(poses(s)):
            frame, iq = render_frame(geometry, s, rig, pose, i)
            frames.append((frame.rgb, frame.depth, iq, pose, frame.glass_mask))
        out.append(frames)
    return rig, out[0], out[1]


def _config(rig, **kw) -> GlassnavConfig:
    kw = {"tracking": True, **kw}
    return dataclasses.replace(GlassnavConfig(), camera=rig.camera, base_from_camera=rig.base_from_camera.tolist(),
                               camera_from_radar=rig.camera_from_radar.tolist(), model=ModelConfig(path="none"), **kw)


def _angle_error_deg(theta_rad: float) -> float:
    """Angle between the track's normal and the pane's (world x), either way round."""
    return math.degrees(math.acos(min(1.0, abs(math.cos(theta_rad)))))


class GroundTruthSegmenter:
    """The simulator's glass mask, or nothing on the frames in ``hidden``: a detector that misses."""

    def __init__(self, frames, hidden=()):
        self.masks = [f[4] for f in frames]
        self.hidden, self.i = set(hidden), 0

    def __call__(self, rgb, prior):
        mask = self.masks[self.i] if self.i not in self.hidden else np.zeros_like(prior)
        self.i += 1
        return mask


@pytest.mark.parametrize("radar_update, tolerance_m", [(False, 0.03), (True, 0.01)])
def test_simulated_pane_track_converges(rendered, radar_update, tolerance_m):
    rig, frames, _ = rendered
    costmap = GlassCostmap(_config(rig, tracker=TrackerConfig(radar_update=radar_update)))
    for rgb, depth, iq, pose, _ in frames[:10]:
        result = costmap.update(rgb, depth, iq, pose)
    panes = [t for t in result.tracks if abs(abs(t.d_m) - PANE_X_M) < 0.5]
    assert len(panes) == 1
    track = panes[0]
    assert _angle_error_deg(track.theta_rad) <= 2.0
    assert abs(abs(track.d_m) - PANE_X_M) <= tolerance_m
    assert (track.radar_hits > 0) == radar_update


def test_hidden_pane_keeps_its_track_and_cells(rendered):
    rig, frames, _ = rendered
    hidden = range(8, 13)  # the detector misses the pane for five frames
    costmap = GlassCostmap(_config(rig), segmenter=GroundTruthSegmenter(frames, hidden))
    ids = []
    for i, (rgb, depth, iq, pose, _) in enumerate(frames[:16]):
        result = costmap.update(rgb, depth, iq, pose)
        if i == 7:
            before = costmap.grid_map()
        if i >= 7:
            ids.append({t.id for t in result.tracks})
    assert ids[0] and all(ids[0] <= s for s in ids)  # the pane's track lives through the gap
    after = costmap.grid_map()
    held = before.glass_mask()
    rows, cols = np.nonzero(held)
    assert len(rows) > 10
    rc = after.cell_of(before.center_of(rows, cols))
    assert (after.occupancy()[rc[:, 0], rc[:, 1]] == 100).all()


def test_opened_door_releases_the_track_and_frees_the_cells(rendered):
    rig, closed, opened = rendered
    costmap = GlassCostmap(_config(rig), segmenter=GroundTruthSegmenter(closed[:12] + opened[12:20]))
    for rgb, depth, iq, pose, _ in closed[:12]:
        result = costmap.update(rgb, depth, iq, pose)
    assert len(result.tracks) == 1
    pane_id = result.tracks[0].id
    released = False
    for rgb, depth, iq, pose, _ in opened[12:20]:  # the same place, the pane gone
        result = costmap.update(rgb, depth, iq, pose)
        released |= any(t.id == pane_id and t.status == "released" for t in costmap.tracker.removed)
    assert released and pane_id not in {t.id for t in result.tracks}
    grid = costmap.grid_map()
    centre = grid.cell_of(np.array([[PANE_X_M, 0.0]]))[0]
    assert grid.occupancy()[centre[0], centre[1]] == 0  # depth sees through the open door again


def test_voxel_map_holds_the_pane_that_depth_only_clears(rendered):
    rig, frames, _ = rendered
    voxel = VoxelConfig(resolution_m=0.10, max_range_m=6.0)  # the far wall is 5.5 m away
    both = GlassCostmap(_config(rig, maps="both", voxel=voxel), segmenter=GroundTruthSegmenter(frames))
    depth_only = GlassCostmap(_config(rig, maps="3d", voxel=voxel, glass=False, tracking=False))
    assert depth_only.grid is None
    for rgb, depth, iq, pose, _ in frames:
        result = both.update(rgb, depth, iq, pose)
        depth_only.update(rgb, depth, iq, pose)
    assert "voxels" in result.timings_ms
    # The pane's voxels in front of the robot's path: |y| < 0.8 m, 0.3 m < z < 1.5 m, at x = 3 m, which
    # is a voxel boundary: the pane is the voxel just before it or just after it.
    y, z = np.meshgrid(np.arange(-0.75, 0.8, 0.1), np.arange(0.35, 1.5, 0.1))
    pane = [np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()]) for x in (PANE_X_M - 0.05, PANE_X_M + 0.05)]
    cfg = both.voxels.config
    lo_both, glass_both = (np.maximum(a, b) for a, b in zip(both.voxels.query(pane[0])[:2], both.voxels.query(pane[1])[:2]))
    lo_depth = np.maximum(depth_only.voxels.query(pane[0])[0], depth_only.voxels.query(pane[1])[0])
    seen_depth = depth_only.voxels.query(pane[1])[2]
    assert seen_depth.mean() > 0.9 and (lo_depth > cfg.occupied_logodds).mean() < 0.1  # rays went through
    assert (glass_both > cfg.glass_threshold).mean() > 0.95  # held as glass: depth rays never clear it
    occupied, is_glass = both.voxels.occupied()
    on_pane = (np.abs(occupied[:, 0] - PANE_X_M) < 0.1) & (np.abs(occupied[:, 1]) < 0.8) & (np.abs(occupied[:, 2] - 0.9) < 0.6)
    assert on_pane.sum() >= y.size and is_glass[on_pane].all()
    # The far wall behind the pane is mapped through the glass as well as without glass handling.
    wall = [np.column_stack([np.full(y.size, x), y.ravel(), z.ravel()]) for x in (5.95, 6.05)]
    wall_both, wall_depth = (np.maximum(m.voxels.query(wall[0])[0], m.voxels.query(wall[1])[0]) > cfg.occupied_logodds
                             for m in (both, depth_only))
    assert wall_both.mean() > 0.5 and (wall_both == wall_depth).mean() > 0.95
    with pytest.raises(Exception, match="no 2D grid"):
        depth_only.grid_map()

