import dataclasses
import logging

import numpy as np
import pytest

from glassnav import GlassCostmap, GlassnavConfig, InputError
from glassnav.config import ModelConfig
from glassnav.geometry import from_xy_yaw
from glassnav.sim.geometry import build
from glassnav.sim.simulate import Rig, render_frame
from tests.conftest import pane_scene


@pytest.fixture(scope="module")
def rendered():
    scene = pane_scene()
    rig = Rig.for_scene(scene, size=(320, 240))
    pose = from_xy_yaw(0.5, 0.0, 0.0)
    frame, iq = render_frame(build(scene), scene, rig, pose, 0)
    return rig, (frame.rgb, frame.depth, iq, pose), frame.glass_mask


@pytest.fixture
def setup(rendered):
    rig, frame, gt = rendered
    # The radar prior alone: these tests are about the core, not the network.
    config = dataclasses.replace(GlassnavConfig(), camera=rig.camera, model=ModelConfig(path="none"))
    return config, frame, gt


def _snapshot(costmap):
    m = costmap.grid_map()
    return m.log_odds.copy(), m.glass.copy(), m.observed.copy(), m.origin_xy_m


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b))


def test_one_frame_finds_the_pane(setup, caplog):
    config, (rgb, depth, iq, pose), gt = setup
    costmap = GlassCostmap(config)
    with caplog.at_level(logging.INFO, logger="glassnav"):
        result = costmap.update(rgb, depth, iq, pose)
        costmap.update(rgb, depth, iq, pose)
    assert sum("radar prior is the glass mask" in r.message for r in caplog.records) == 1
    assert result.range_m == pytest.approx(2.5, abs=0.01)  # camera at x = 0.5, pane at x = 3
    # The prior covers the pane where the radar's beam is, and most of what it marks is the pane.
    assert (result.glass_mask & gt).sum() > 0.5 * result.glass_mask.sum()
    assert result.glass_points_world[:, 0] == pytest.approx(3.0, abs=0.02)
    assert set(result.timings_ms) == {"validate", "radar", "prior", "segment", "glass_points", "tracking", "scan",
                                      "grid"}
    assert result.status == "ok"


def test_a_segmenter_replaces_the_prior(setup):
    config, (rgb, depth, iq, pose), gt = setup
    seen = {}

    def segmenter(rgb_in, prior):
        seen["shapes"] = (rgb_in.shape, prior.shape)
        return gt

    result = GlassCostmap(config, segmenter=segmenter).update(rgb, depth, iq, pose)
    assert seen["shapes"] == ((240, 320, 3), (240, 320))
    assert np.array_equal(result.glass_mask, gt)


def test_numpy_blas_runs_on_one_thread_during_an_update_and_is_restored(setup):
    from threadpoolctl import threadpool_info, threadpool_limits

    if not any(p["user_api"] == "blas" for p in threadpool_info()):
        pytest.skip("numpy has no BLAS thread pool here")
    config, (rgb, depth, iq, pose), gt = setup
    seen = []

    def segmenter(rgb_in, prior):
        seen.extend(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")
        return gt

    with threadpool_limits(limits=2, user_api="blas"):
        GlassCostmap(config, segmenter=segmenter).update(rgb, depth, iq, pose)
        after = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    assert seen and set(seen) == {1}
    assert after and set(after) == {2}


def test_uint16_and_float_depth_agree(setup):
    config, (rgb, depth, iq, pose), _ = setup
    a, b = GlassCostmap(config), GlassCostmap(config)
    a.update(rgb, depth, iq, pose)
    b.update(rgb, depth.astype(np.float32) * np.float32(config.camera.depth_scale_m), iq, pose)
    assert _same(_snapshot(a), _snapshot(b))
    c = GlassCostmap(config)  # a ROS image with is_bigendian = 1: the same numbers, the other byte order
    c.update(rgb, depth.astype(">u2"), iq, pose)
    assert _same(_snapshot(a), _snapshot(c))


def test_nan_depth_reads_as_no_depth_and_is_counted(setup):
    config, (rgb, depth, iq, pose), _ = setup
    metres = depth.astype(np.float32) * 1e-3
    metres[:10] = np.nan
    metres[10:12] = np.inf
    result = GlassCostmap(config).update(rgb, metres, iq, pose)
    assert result.depth_nonfinite == 12 * 320


def test_all_invalid_depth_is_a_counted_status_not_an_error(setup):
    config, (rgb, depth, iq, pose), _ = setup
    result = GlassCostmap(config).update(rgb, np.zeros_like(depth), iq, pose)
    assert result.status == "no_depth"
    assert len(result.glass_points_world) > 0  # the radar still reports the pane: all of it is glass


def test_pose_none_keeps_the_last_pose(setup):
    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(config)
    costmap.update(rgb, depth, iq, (1.0, 2.0, 0.5))
    result = costmap.update(rgb, depth, iq, None)
    assert result.world_from_base == pytest.approx(from_xy_yaw(1.0, 2.0, 0.5))


def test_stamps_must_be_integer_and_increasing_and_a_refused_one_leaves_the_map(setup):
    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(config)
    first = costmap.update(rgb, depth, iq, pose, stamp_ns=1000)
    first.world_from_base[0, 3] += 100.0  # the result's pose is a copy: the costmap's last pose stays
    before = _snapshot(costmap)
    for stamp, message in ((1000, "not after the last frame's 1000"), (999, "not after"), ("abc", "integer"),
                           (float("nan"), "integer"), (1.5, "integer"), (True, "integer")):
        with pytest.raises(InputError, match=f"stamp_ns: .*{message}"):
            costmap.update(rgb, depth, iq, pose, stamp_ns=stamp)
    assert _same(_snapshot(costmap), before) and costmap.frames == 1
    assert costmap.update(rgb, depth, iq, None, stamp_ns=np.int64(2000)).world_from_base == pytest.approx(pose)
    costmap.update(rgb, depth, iq, pose)  # no stamp: not checked


def test_a_config_that_is_not_a_glassnav_config_is_a_config_error():
    from glassnav.errors import ConfigError

    with pytest.raises(ConfigError, match="expected a GlassnavConfig .*got dict"):
        GlassCostmap({"maps": "both"})


def test_a_voxel_only_export_writes_its_config_beside_it(setup, tmp_path):
    import json

    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(dataclasses.replace(config, maps="3d"))
    costmap.update(rgb, depth, iq, pose)
    paths = costmap.export(tmp_path)
    assert json.loads(paths["config"].read_text()) == costmap.config_dict()
    assert GlassnavConfig.from_dict(json.loads(paths["config"].read_text())) == costmap.config


def test_a_guessed_plane_needs_two_frames_in_the_voxel_map_too(setup):
    """With no frame fit, one frame's glass lies on the plane perpendicular to the boresight: a guess
    worth guessed_glass_weight of a hit, below the glass threshold in 3D as in 2D."""
    config, (rgb, depth, iq, pose), _ = setup
    guess_only = dataclasses.replace(config.glass_points, plane_fit=False, framed_panes=False)
    costmap = GlassCostmap(dataclasses.replace(config, maps="both", tracking=False, glass_points=guess_only))
    assert len(costmap.update(rgb, depth, iq, pose).glass_points_world) > 0
    assert costmap.voxels.occupied()[1].sum() == 0 and not costmap.grid_map().glass_mask().any()
    costmap.update(rgb, depth, iq, pose)
    assert costmap.voxels.occupied()[1].sum() > 0 and costmap.grid_map().glass_mask().any()


BAD = {
    "rgb float": (lambda rgb, d, r: (rgb.astype(np.float32), d, r), "rgb"),
    "rgb gray": (lambda rgb, d, r: (rgb[..., 0], d, r), "rgb"),
    "rgb size": (lambda rgb, d, r: (rgb[:-2], d, r), "rgb"),
    "depth size": (lambda rgb, d, r: (rgb, d[:, :-4], r), "depth"),
    "depth int32": (lambda rgb, d, r: (rgb, d.astype(np.int32), r), "depth"),
    "depth negative": (lambda rgb, d, r: (rgb, -np.ones(d.shape, np.float32), r), "depth"),
    "depth 3d": (lambda rgb, d, r: (rgb, d[..., None], r), "depth"),
    "radar length": (lambda rgb, d, r: (rgb, d, r[:, :-1]), "radar"),
    "radar nan": (lambda rgb, d, r: (rgb, d, np.full(200, np.nan)), "radar"),
    "radar zero": (lambda rgb, d, r: (rgb, d, np.zeros(200)), "radar"),
    "radar text": (lambda rgb, d, r: (rgb, d, "radar"), "radar"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_named_and_leaves_the_grid_unchanged(setup, case):
    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(config)
    costmap.update(rgb, depth, iq, pose)
    before = _snapshot(costmap)
    make, needle = BAD[case]
    with pytest.raises(InputError, match=needle):
        costmap.update(*make(rgb, depth, iq), pose)
    assert _same(before, _snapshot(costmap))
    assert costmap.frames == 1


@pytest.mark.parametrize("pose", [2 * np.eye(4), np.eye(3), (0.0, np.nan, 0.0)])
def test_bad_pose_is_rejected_and_the_last_pose_kept(setup, pose):
    config, (rgb, depth, iq, good), _ = setup
    costmap = GlassCostmap(config)
    costmap.update(rgb, depth, iq, good)
    before = _snapshot(costmap)
    with pytest.raises(InputError, match="pose"):
        costmap.update(rgb, depth, iq, pose)
    assert _same(before, _snapshot(costmap))
    assert costmap.world_from_base == pytest.approx(good)


def test_costmap_and_occupancy_accessors(setup):
    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(config)
    for _ in range(3):
        costmap.update(rgb, depth, iq, pose)
    occupancy, cost = costmap.occupancy(), costmap.costmap()
    assert occupancy.dtype == np.int8 and cost.dtype == np.uint8
    assert occupancy.shape == cost.shape
    assert (cost[occupancy == 100] == 254).all()
    assert (cost[occupancy == -1] >= 253).all()


def test_tracking_draws_the_confirmed_pane(setup):
    config, (rgb, depth, iq, pose), _ = setup
    costmap = GlassCostmap(dataclasses.replace(config, tracking=True))
    results = [costmap.update(rgb, depth, iq, pose) for _ in range(4)]
    assert results[0].tracks == ()  # tentative at first
    assert len(results[-1].tracks) >= 1
    track = results[-1].tracks[0]
    # The pane stands at x = 3 m, facing the robot: normal along world x, 3 m offset.
    assert abs(np.cos(track.theta_rad)) == pytest.approx(1.0, abs=0.01)
    assert abs(track.d_m) == pytest.approx(3.0, abs=0.05)


def test_the_visualizer_keeps_every_confirmed_pane_not_just_those_in_reach():
    """A pane the robot left 20 m behind is still held (and drawn); this frame's tracks are the near ones."""
    from glassnav.config import CameraConfig, RadarConfig
    from glassnav.radar import synthetic_iq

    class Spy:
        enabled = True
        tracks = None

        def log_frame(self, index, *args, tracks=None, **kwargs):
            Spy.tracks = tracks

        def close(self):
            pass

    config = GlassnavConfig(camera=CameraConfig().scaled_to(160, 120), model=ModelConfig(path="none"))
    costmap = GlassCostmap(config, visualizer=Spy())
    costmap.tracker.restore({"next_id": 1, "frame": 50, "tracks": [
        {"id": 0, "x": [np.pi, -20.0], "P": [[1e-6, 0], [0, 1e-6]], "extent": [-1.0, 1.0, 0.2, 1.8],
         "status": "confirmed", "hits": 40, "misses": 0, "radar_past": 0, "radar_hits": 0}]})
    result = costmap.update(np.full((120, 160, 3), 120, np.uint8), np.full((120, 160), 3.0, np.float32),
                            synthetic_iq([], [], RadarConfig(), rng=np.random.default_rng(0)), (0, 0, 0))
    assert result.tracks == () and [t.id for t in Spy.tracks] == [0]
