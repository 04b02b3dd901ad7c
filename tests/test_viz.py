from collections import defaultdict

import numpy as np
import pytest

from glassnav import viz
from glassnav.config import CameraConfig, GlassnavConfig, RadarConfig
from glassnav.glass_costmap import GlassCostmap
from glassnav.radar import synthetic_iq

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

W, H = 160, 120

PER_FRAME = [viz.CAMERA, viz.CAMERA_RGB, viz.CAMERA_GLASS_MASK, viz.CAMERA_RADAR_PRIOR, viz.CAMERA_DEPTH,
             viz.RADAR, viz.RADAR_CONE, viz.RADAR_PROFILE, viz.RANGE_STRONGEST, viz.RANGE_PRIOR,
             viz.TRAJECTORY, viz.GLASS_POINTS, viz.GLASS_PLANES]
MAPS = ([viz.MAP_GLASS_AWARE, viz.MAP_DEPTH_ONLY] if hasattr(rr, "GridMap") else
        [viz.IMAGE_MAP_GLASS_AWARE, viz.IMAGE_MAP_DEPTH_ONLY]) + [viz.VOXELS]  # the maps: with every Nth frame


class Pane:
    """A tracked plane stand-in: a 2 m x 2 m pane at x = 2.5 m."""

    def quad_world(self):
        return np.array([[2.5, -1, 0], [2.5, 1, 0], [2.5, 1, 2], [2.5, -1, 2]], dtype=np.float64)


def _config(glass: bool) -> GlassnavConfig:
    config = GlassnavConfig(camera=CameraConfig().scaled_to(W, H), glass=glass)
    config.model.path = "none"
    return config


@pytest.fixture(scope="module")
def frames():
    """Five frames driving toward a wall at 3 m with a depth hole (the pane) and a radar echo at 2.5 m:
    (rgb, depth_m, result, config, glass_map, depth_only_map) each."""
    glass_aware, depth_only = GlassCostmap(_config(True)), GlassCostmap(_config(False))
    rgb = np.full((H, W, 3), 120, np.uint8)
    out = []
    for i in range(5):  # the world stands still while the robot drives 5 cm per frame
        depth_m = np.full((H, W), 3.0 - 0.05 * i, np.float32)
        depth_m[30:90, 50:110] = 0.0
        iq = synthetic_iq([2.5 - 0.05 * i], [2000.0], RadarConfig(), rng=np.random.default_rng(i))
        pose = (0.05 * i, 0.0, 0.0)
        result = glass_aware.update(rgb, depth_m, iq, pose)
        depth_only.update(rgb, depth_m, iq, pose)
        out.append((rgb, depth_m, result, glass_aware.config, glass_aware.grid_map(), depth_only.grid_map()))
    return out


def _log_all(vis, frames, stamps=True):
    voxels = (np.array([[2.5, 0, 0.5], [3.0, 0, 0.5]]), np.array([True, False]))
    for i, (rgb, depth_m, result, config, glass_map, depth_only_map) in enumerate(frames):
        stamp_ns = 1_700_000_000_000_000_000 + i * 100_000_000 if stamps else None
        vis.log_frame(i, rgb, depth_m, result, config, stamp_ns=stamp_ns, glass_map=glass_map,
                      depth_only_map=depth_only_map, tracks=[Pane()], voxels=voxels)


def _read_rrd(path):
    """entity path -> sorted frame indices with data, and the timelines seen."""
    frames_of, timelines = defaultdict(set), set()
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.is_static:
            continue
        timelines.update(chunk.timeline_names)
        batch = chunk.to_record_batch()
        frames_of[chunk.entity_path.lstrip("/")].update(batch.column("frame").to_pylist())
    return {k: sorted(v) for k, v in frames_of.items()}, timelines


def _last_row(path, entity, column):
    rows = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            if column in batch.schema.names:
                rows += list(zip(batch.column("frame").to_pylist(), batch.column(column).to_pylist()))
    return max(rows, key=lambda r: r[0])[1]


def test_null_visualizer_accepts_everything(frames):
    vis = viz.make_visualizer(rerun=False, rrd=None)
    assert isinstance(vis, viz.NullVisualizer) and not vis.enabled
    with vis:
        _log_all(vis, frames)
        assert vis.log_frame(0, None, None, None, None, tracks="anything", voxels=object()) is False


def test_rerun_visualizer_writes_every_entity_per_frame(frames, tmp_path):
    path = tmp_path / "run.rrd"
    vis = viz.make_visualizer(rerun=False, rrd=str(path), max_rate_hz=0)
    assert isinstance(vis, viz.RerunVisualizer)
    with vis:
        _log_all(vis, frames)
    assert vis.frames_logged == 5 and vis.frames_skipped == 0

    frames_of, timelines = _read_rrd(path)
    assert {"frame", "time"} <= timelines
    for entity in PER_FRAME + MAPS:
        assert frames_of.get(entity) == [0, 1, 2, 3, 4], entity
    # The trajectory strip holds every pose so far; the radar cone ends at the 2.5 m echo.
    strips = _last_row(path, viz.TRAJECTORY, "LineStrips3D:strips")
    assert len(strips) == 1 and len(strips[0]) == 5
    assert np.allclose(np.asarray(strips[0])[:, 0], [0.0, 0.05, 0.1, 0.15, 0.2], atol=1e-6)
    assert len(RrdReader(path).blueprints()) == 1


def test_radar_cone_reaches_range_at_half_beamwidth():
    segments = viz.radar_cone_segments(2.5, 40.0, sides=8)
    assert segments.shape == (16, 2, 3)
    rim = segments[:8, 1]
    assert np.allclose(np.linalg.norm(rim, axis=1), 2.5, atol=1e-5)
    assert np.allclose(np.degrees(np.arccos(rim[:, 2] / 2.5)), 20.0, atol=1e-3)


def test_map_colours_follow_occupancy(frames):
    glass_map = frames[-1][4]
    rgba = viz.map_rgba(glass_map)
    occupancy = glass_map.occupancy()
    assert rgba.shape == (*occupancy.shape, 4)
    assert glass_map.glass_mask().any()
    assert (rgba[glass_map.glass_mask()][:, :3] == viz.GLASS_BLUE).all()
    assert (rgba[(occupancy == -1)][:, 0] == 128).all()


def test_maps_fall_back_to_images_north_up(frames, tmp_path):
    glass_map = frames[-1][4]
    path = tmp_path / "image_maps.rrd"
    rec = rr.RecordingStream("glassnav_test")
    rec.save(str(path))
    rec.set_time(viz.FRAME_TIMELINE, sequence=0)
    viz.log_grid_map(rec, viz.IMAGE_MAP_GLASS_AWARE, glass_map, as_grid_map=False)
    rec.flush()
    rec.disconnect()
    buffer = np.asarray(_last_row(path, viz.IMAGE_MAP_GLASS_AWARE, "Image:buffer")[0], np.uint8)
    height, width = glass_map.shape
    image = buffer.reshape(height, width, 4)
    assert (image[::-1] == viz.map_rgba(glass_map)).all()  # the top image row is the highest world y


@pytest.mark.skipif(not hasattr(rr, "GridMap"), reason="rerun without GridMap")
def test_grid_maps_lie_in_the_world_with_row_0_at_the_origin(frames, tmp_path):
    """rerun draws a GridMap's first data row at the top (its translation is the lower-left corner), so
    the map goes in with its rows reversed: the map's row 0, at the origin's y, is the last data row."""
    glass_map = frames[-1][4]
    path = tmp_path / "grid_maps.rrd"
    rec = rr.RecordingStream("glassnav_test")
    rec.save(str(path))
    rec.set_time(viz.FRAME_TIMELINE, sequence=0)
    viz.log_grid_map(rec, viz.MAP_GLASS_AWARE, glass_map)
    rec.flush()
    rec.disconnect()
    data = np.asarray(_last_row(path, viz.MAP_GLASS_AWARE, "GridMap:data")[0], np.uint8)
    height, width = glass_map.shape
    assert (data.reshape(height, width, 4)[::-1] == viz.map_rgba(glass_map)).all()
    corner = _last_row(path, viz.MAP_GLASS_AWARE, "GridMap:translation")[0]
    assert np.allclose(corner[:2], glass_map.origin_xy_m)


def test_the_frame_time_line_carries_the_recordings_frame_number(tmp_path):
    """A replay that skips a broken frame: the frames after it keep their own numbers."""
    from glassnav.config import GlassnavConfig, ModelConfig
    from glassnav.replay import replay
    from glassnav.sim.library import builtin
    from glassnav.sim.simulate import simulate_session

    session = simulate_session(builtin("pane_room"), tmp_path / "s", size=(80, 60), max_frames=6)
    (session / "rgb" / "000002.png").write_bytes(b"not a png")
    vis = viz.RerunVisualizer(rrd_path=tmp_path / "r.rrd", max_rate_hz=0)
    with vis:
        replay(session, tmp_path / "out", config=GlassnavConfig(model=ModelConfig(path="none")), progress=False,
               visualizer=vis)
    frames_of, _ = _read_rrd(tmp_path / "r.rrd")
    assert frames_of[viz.CAMERA_RGB] == [0, 1, 3, 4, 5]


def test_throttle_skips_fast_frames_but_keeps_maps_fresh(frames, tmp_path):
    ticks = iter(np.arange(20) * 0.25)  # 4 frames a second against a 1 Hz limit
    path = tmp_path / "throttled.rrd"
    vis = viz.RerunVisualizer(rrd_path=path, max_rate_hz=1.0, map_every_n=2, clock=lambda: next(ticks))
    frames9 = [frames[i % 5] for i in range(9)]
    with vis:
        _log_all(vis, frames9, stamps=False)
    assert (vis.frames_logged, vis.frames_skipped) == (3, 6)

    frames_of, timelines = _read_rrd(path)
    assert "time" not in timelines
    for entity in PER_FRAME:
        assert frames_of[entity] == [0, 4, 8], entity
    for entity in MAPS:  # logged frames, plus every 2nd skipped frame in a row
        assert frames_of[entity] == [0, 2, 4, 6, 8], entity
    # Skipped frames still extend the trajectory.
    assert len(_last_row(path, viz.TRAJECTORY, "LineStrips3D:strips")[0]) == 9


def test_closing_logs_a_throttled_last_frame_in_full(frames, tmp_path):
    ticks = iter([0.0, 0.15, 0.20])  # the last two frames come faster than 10 Hz
    path = tmp_path / "last.rrd"
    vis = viz.RerunVisualizer(rrd_path=path, max_rate_hz=10.0, clock=lambda: next(ticks))
    with vis:
        _log_all(vis, frames[:3], stamps=False)
        assert (vis.frames_logged, vis.frames_skipped) == (2, 1)  # frame 2 throttled so far
    frames_of, _ = _read_rrd(path)
    for entity in PER_FRAME + MAPS:  # the viewer ends on the last frame and the final maps
        assert frames_of[entity][-1] == 2, entity


def test_blueprint_builds_both_layouts():
    import rerun.blueprint as rrb

    assert isinstance(viz.blueprint(True), rrb.Blueprint)
    assert isinstance(viz.blueprint(False), rrb.Blueprint)


def test_a_viewer_attached_on_resume_starts_its_depth_only_map_empty(tmp_path):
    """The checkpoint was saved without a viewer (so without the depth-only map kept to show beside the
    map): resuming with one works, and the map is the uninterrupted run's."""
    from glassnav.config import GlassnavConfig, ModelConfig
    from glassnav.exports import load_map
    from glassnav.replay import replay
    from glassnav.sim.library import builtin
    from glassnav.sim.simulate import simulate_session

    session = simulate_session(builtin("pane_room"), tmp_path / "s", size=(80, 60), max_frames=6)
    config = GlassnavConfig(model=ModelConfig(path="none"))
    replay(session, tmp_path / "full", config=config, progress=False)
    replay(session, tmp_path / "out", config=config, progress=False, checkpoint_every=3)
    with viz.RerunVisualizer(rrd_path=tmp_path / "r.rrd", max_rate_hz=0) as vis:
        summary = replay(session, tmp_path / "out", config=config, progress=False, visualizer=vis, resume=True)
    assert summary.resumed_from == 6
    assert np.array_equal(load_map(tmp_path / "out" / "map.npz").log_odds, load_map(tmp_path / "full" / "map.npz").log_odds)
