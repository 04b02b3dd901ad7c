import math
from types import SimpleNamespace

import numpy as np
import pytest

from glassnav.tracker import GlassPlaneTracker, PlaneMeasurement, TrackerConfig, View, measure_planes, wrap

# The pane of most tests: 2 m wide, 2 m high, normal at 10 deg, the sensor 3 m in front of its centre.
THETA = math.radians(10.0)
N = np.array([math.cos(THETA), math.sin(THETA)])
T = np.array([-N[1], N[0]])
CENTRE = np.array([4.0, 1.0])
SENSOR = CENTRE + 3.0 * N
D = float(N @ CENTRE)
VIEW = View(tuple(SENSOR), THETA + math.pi, math.radians(87), 6.0)  # facing the pane


def pane_points(rng, centre=CENTRE, theta=THETA, width=2.0, count=150, sigma=0.03):
    """Glass points on a random subset of a vertical pane, with normal noise sigma (m)."""
    n = np.array([math.cos(theta), math.sin(theta)])
    t = np.array([-n[1], n[0]])
    s = rng.uniform(-width / 2, width / 2, count)
    xy = centre + s[:, None] * t + rng.normal(0, sigma, count)[:, None] * n
    return np.column_stack([xy, rng.uniform(0.0, 2.0, count)])


def beam(origin_xy, toward_xy, ranges):
    o = np.array([*origin_xy, 0.3])
    b = np.array([*(np.asarray(toward_xy) - origin_xy), 0.0])
    return SimpleNamespace(origin_m=o, boresight=b / np.linalg.norm(b), ranges_m=tuple(ranges),
                           min_range_m=0.2, max_range_m=8.0)


def run_frames(tracker, rng, frames, radar_sigma=None, view=VIEW, bias_m=0.0):
    for _ in range(frames):
        pts = pane_points(rng)
        pts[:, :2] += bias_m * N  # a depth bias along the normal, towards the sensor
        meas = measure_planes(pts, SENSOR, tracker.config)
        radar = None
        if radar_sigma is not None:
            radar = beam(SENSOR, CENTRE, [3.0 + rng.normal(0, radar_sigma), 6.5])
        tracker.update(meas, view, radar)
    return tracker


def measurement(theta, d, s=(-1.0, 1.0), sd=(0.01, 0.02)):
    return PlaneMeasurement(theta, d, s[0], s[1], 0.0, 2.0, np.diag(np.square(sd)), 100)


def test_measure_planes_recovers_two_panes_with_normals_towards_sensor(rng):
    other_c = SENSOR + 2.5 * np.array([math.cos(THETA + 2.4), math.sin(THETA + 2.4)])
    pts = np.concatenate([pane_points(rng), pane_points(rng, other_c, THETA + 2.4 - math.pi, count=100)])
    planes = sorted(measure_planes(pts, SENSOR, TrackerConfig()), key=lambda m: -m.inliers)
    assert len(planes) == 2
    a, b = planes
    assert abs(math.degrees(wrap(a.theta_rad - THETA))) < 2.0 and abs(a.d_m - D) < 0.01
    assert abs(math.degrees(wrap(b.theta_rad - (THETA + 2.4 - math.pi)))) < 3.0
    for m in planes:  # normal towards the sensor: the sensor is on the positive side
        assert np.array([math.cos(m.theta_rad), math.sin(m.theta_rad)]) @ SENSOR - m.d_m > 2.4
    assert 130 <= a.inliers <= 150 and a.s1_m - a.s0_m > 1.9
    sd_d = math.sqrt(a.covariance[1, 1])  # the 1 cm floor
    assert 0.001 < sd_d < 0.02  # 3 cm points, ~145 of them, plus the angle's lever arm


def test_track_converges_and_radar_pins_offset():
    rng = np.random.default_rng(1)
    tr = run_frames(GlassPlaneTracker(), rng, 10)
    (track,) = tr.confirmed()
    assert abs(track.d_m - D) < 0.03
    assert abs(math.degrees(wrap(track.theta_rad - THETA))) < 2.0
    (x0, y0), (x1, y1) = track.segment_xy()
    assert math.hypot(x1 - x0, y1 - y0) > 1.9
    assert track.quad_world().shape == (4, 3)

    rng = np.random.default_rng(1)
    tr = run_frames(GlassPlaneTracker(), rng, 10, radar_sigma=0.005)
    (track,) = tr.confirmed()
    assert track.radar_hits >= 7  # from the frame it is confirmed
    assert abs(track.d_m - D) < 0.01
    assert math.sqrt(track.covariance[1, 1]) < 0.01


def test_radar_pulls_a_biased_camera_offset_to_millimetres():
    camera = run_frames(GlassPlaneTracker(), np.random.default_rng(6), 10, bias_m=0.025)
    radar = run_frames(GlassPlaneTracker(), np.random.default_rng(6), 10, radar_sigma=0.005, bias_m=0.025)
    (c,), (r,) = camera.confirmed(), radar.confirmed()
    assert 0.02 < c.d_m - D < 0.03  # the camera alone keeps its bias
    assert abs(r.d_m - D) < 0.01


def test_two_panes_keep_two_tracks_with_stable_ids():
    rng = np.random.default_rng(2)
    second = CENTRE + 1.5 * N - 3.0 * T  # another pane, 1.5 m nearer, to the side
    tracker = GlassPlaneTracker()
    ids = None
    for k in range(12):
        pts = np.concatenate([pane_points(rng), pane_points(rng, second, THETA, width=1.2, count=90)])
        tracker.update(measure_planes(pts, SENSOR, tracker.config), View(tuple(SENSOR), THETA + math.pi,
                                                                          math.radians(120), 6.0))
        if k >= 3:
            now = sorted(t.id for t in tracker.confirmed())
            assert ids is None or now == ids
            ids = now
    assert len(ids) == 2 and len(tracker.tracks) == 2


def test_hidden_pane_is_kept_and_missing_pane_in_view_is_deleted():
    rng = np.random.default_rng(3)
    tracker = run_frames(GlassPlaneTracker(), rng, 5)
    (track,) = tracker.confirmed()
    away = View(tuple(SENSOR), THETA, math.radians(87), 6.0)  # facing away: no misses
    for _ in range(15):
        tracker.update([], away)
    assert tracker.confirmed() == [track] and track.misses == 0
    for _ in range(5):  # in view, unseen, fewer than M frames
        tracker.update([], VIEW)
    assert tracker.confirmed() == [track] and track.misses == 5
    run_frames(tracker, rng, 1)
    assert track.misses == 0 and tracker.confirmed() == [track]
    for _ in range(tracker.config.delete_misses - 1):
        tracker.update([], VIEW)
    assert tracker.confirmed() == [track]
    tracker.update([], VIEW)
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == "deleted"


def test_opened_door_is_released_by_the_radar():
    rng = np.random.default_rng(4)
    tracker = run_frames(GlassPlaneTracker(), rng, 4, radar_sigma=0.005)
    (track,) = tracker.confirmed()
    k = tracker.config.release_frames
    open_door = beam(SENSOR, CENTRE, [6.5])  # the wall behind, nothing at 3 m
    for _ in range(k - 1):
        tracker.update([], VIEW, open_door)
    assert tracker.confirmed() == [track] and track.radar_past == k - 1
    # A radar that looks past the pane's edge says nothing about it.
    tracker.update([], VIEW, beam(SENSOR + 2.5 * T, SENSOR + 2.5 * T - N, [6.5]))
    assert track.radar_past == k - 1
    tracker.update([], VIEW, open_door)
    assert tracker.tracks == [] and track.status == "released"


def test_coarse_edges_keep_the_radar_off_a_prior_mask_overshoot():
    """With the radar prior as mask, an extent can overshoot the pane by the beam's footprint: a radar
    0.8 m inside the extent's end (less than 3 m * tan 20 deg = 1.09 m) must not release the pane."""
    rng = np.random.default_rng(4)
    tracker = run_frames(GlassPlaneTracker(), rng, 4, radar_sigma=0.005)
    (track,) = tracker.confirmed()
    near_edge = SENSOR + (track.extent[1] - 0.8) * T
    past = beam(near_edge, near_edge - N, [6.5])
    for _ in range(tracker.config.release_frames + 1):
        tracker.update([], None, past, coarse_edges=True)
    assert track.status == "confirmed" and track.radar_past == 0
    for _ in range(tracker.config.release_frames):
        tracker.update([], None, past)  # a tight mask: that is the pane, and the radar sees past it
    assert track.status == "released"


def test_gate_rejects_a_measurement_1m_away():
    tracker = GlassPlaneTracker()
    for _ in range(4):
        tracker.update([measurement(THETA, D)])
    (track,) = tracker.confirmed()
    before = track.state
    tracker.update([measurement(THETA, D - 1.0)])
    assert np.abs(track.state - before).max() < 1e-3
    assert len(tracker.tracks) == 2 and tracker.tracks[1].status == "tentative"
    assert abs(tracker.tracks[1].d_m - (D - 1.0)) < 1e-9


def test_angle_wrap_near_pi_and_a_flipped_normal():
    tracker = GlassPlaneTracker()
    rng = np.random.default_rng(5)
    for k in range(10):  # measurements alternate either side of +-pi
        theta = math.pi - 0.004 + 0.008 * (k % 2) + rng.normal(0, 0.002)
        tracker.update([measurement(float(wrap(theta)), -3.0)])
    (track,) = tracker.tracks
    assert track.status == "confirmed" and track.hits == 10
    assert abs(math.degrees(wrap(track.theta_rad - math.pi))) < 0.3
    assert -math.pi <= track.theta_rad < math.pi
    # The same pane seen from its other side: (theta - pi, +3) is associated, not a new track.
    tracker.update([measurement(0.001, 3.0)])
    assert tracker.tracks == [track] and abs(track.d_m + 3.0) < 0.01


def test_panes_out_of_reach_wait_and_stale_tentative_tracks_are_dropped(rng):
    tracker = run_frames(GlassPlaneTracker(TrackerConfig()), rng, 5)
    (pane,) = tracker.confirmed()
    state = pane.state
    far_view = View((SENSOR[0] + 50.0, SENSOR[1]), THETA + math.pi, math.radians(87), 6.0)
    tracker.update([measurement(THETA, D + 60.0)], far_view)  # a one-off detection out there
    assert len(tracker.tracks) == 2
    assert tracker.confirmed(tuple(SENSOR), 6.5) == [pane]
    assert tracker.confirmed(far_view.sensor_xy, 6.5) == []
    for _ in range(TrackerConfig().tentative_max_age_frames + 1):
        tracker.update([], far_view)
    assert tracker.tracks == [pane] and pane.status == "confirmed"  # the noise went, the pane waited
    assert np.array_equal(pane.state, state) and pane.misses == 0  # out of reach: neither predicted nor missed


def _track_far_pane(offset_y, frames, seed=1):
    """A 1 m pane (x in [0, 1] + offset, y = 2 m + offset) seen from 2 m for ``frames`` frames."""
    rng = np.random.default_rng(seed)
    tracker = GlassPlaneTracker(TrackerConfig())
    sensor = np.array([0.5, offset_y])
    for _ in range(frames):
        pts = np.column_stack([rng.uniform(0, 1, 200), offset_y + 2 + rng.normal(0, 0.01, 200), rng.uniform(0.2, 1.8, 200)])
        tracker.update(measure_planes(pts, sensor, tracker.config), View(tuple(sensor), math.pi / 2, 1.5, 4.5))
    (track,) = tracker.tracks
    (x0, y0), (x1, y1) = track.segment_xy()
    return sorted([x0, x1]), (y0 + y1) / 2 - offset_y - 2


def test_a_pane_far_from_the_world_origin_is_tracked_as_one_near_it():
    """The extent is along-line coordinates of the track's angle and the process noise acts on
    (theta, d) from the world origin: both are re-expressed at the pane, so where the origin lies
    changes nothing (before, the drawn pane grew to 1.15 m at 60 m from the origin)."""
    near, near_err = _track_far_pane(0.0, 300)
    for offset in (60.0, 150.0):
        far, far_err = _track_far_pane(offset, 300)
        assert far == [pytest.approx(v, abs=0.005) for v in near]
        assert abs(far_err) < 0.01 and abs(far_err - near_err) < 0.002
    assert near == [pytest.approx(0.0, abs=0.01), pytest.approx(1.0, abs=0.01)]


def test_a_pane_is_released_only_by_consecutive_frames_seeing_past_it():
    """A radar that sees the pane again in between resets the count: a flicker never opens a door."""
    rng = np.random.default_rng(4)
    tracker = run_frames(GlassPlaneTracker(), rng, 4, radar_sigma=0.005)
    (track,) = tracker.confirmed()
    open_door, closed = beam(SENSOR, CENTRE, [6.5]), beam(SENSOR, CENTRE, [3.0, 6.5])
    for _ in range(3 * tracker.config.release_frames):
        for radar in [open_door] * (tracker.config.release_frames - 1) + [closed]:
            tracker.update([], None, radar)  # no view: no misses, only the radar speaks
    assert tracker.confirmed() == [track] and track.radar_past == 0
    for _ in range(tracker.config.release_frames):
        tracker.update([], None, open_door)
    assert track.status == "released"


def test_a_measurement_of_part_of_a_pane_never_shrinks_its_extent(rng):
    tracker = run_frames(GlassPlaneTracker(), rng, 4)
    (track,) = tracker.confirmed()
    full = track.extent.copy()
    part = pane_points(rng, centre=CENTRE + 0.5 * T, width=0.8)  # the right 0.8 m of the 2 m pane
    tracker.update(measure_planes(part, SENSOR, tracker.config), VIEW)
    assert track.extent[0] <= full[0] + 0.02 and track.extent[1] >= full[1] - 0.02
    assert track.extent[1] - track.extent[0] >= full[1] - full[0] - 0.04


def _drive_past_panes(tracker, rng, frames=240, drop_caches=False):
    """A robot driving along x past panes on both sides, with clutter (tentative tracks that age out),
    panes that vanish (deleted by misses) and a radar that sometimes sees past one (released).
    Returns the tracker's state after every frame."""
    # theta, d, centre x: panes 1.5 m left (normal -y) and right (normal +y) of the path, in turn
    panes = [(math.pi / 2 if k % 2 else -math.pi / 2, -1.5, 1.2 * k) for k in range(40)]
    states = []
    for f in range(frames):
        x = 0.2 * f
        view = View((x, 0.0), 0.0, math.radians(87), 6.0)
        meas = []
        for k, (theta, d, cx) in enumerate(panes):
            if abs(cx - x) < 3.0 and not (k % 7 == 3 and f > 5 * k) and rng.random() < 0.8:
                meas.append(measurement(theta + rng.normal(0, 0.01), d + rng.normal(0, 0.02),
                                        s=tuple(np.sort(rng.uniform(-0.5, 0.5, 2)) + (cx if theta < 0 else -cx))))
        if rng.random() < 0.3:  # clutter
            meas.append(measurement(rng.uniform(-math.pi, math.pi), rng.uniform(1.0, 4.0)))
        ahead = (x + 1.0, 1.5 if f % 2 else -1.5)
        radar = beam((x, 0.0), ahead, [8.0]) if f % 11 == 0 else None
        if drop_caches:
            tracker._geometry = tracker._tentative = None  # rebuilt from the tracks, as every frame once did
        tracker.update(meas, view, radar)
        states.append((tracker.state(), sorted(t.id for t in tracker.removed)))
    return states


def test_tracks_out_of_reach_cost_nothing_and_change_nothing():
    """The per-track arrays kept between frames (so a frame costs what the panes in reach cost)
    give exactly the tracks that rebuilding them every frame gives, over a drive past 40 panes."""
    kept = GlassPlaneTracker(TrackerConfig())
    rebuilt = GlassPlaneTracker(TrackerConfig())
    a = _drive_past_panes(kept, np.random.default_rng(5))
    b = _drive_past_panes(rebuilt, np.random.default_rng(5), drop_caches=True)
    assert a == b
    final, _ = a[-1]
    statuses = [t["status"] for t in final["tracks"]]
    assert statuses.count("confirmed") >= 20  # most panes were confirmed and kept once passed
    assert any(removed for _, removed in a)  # clutter aged out or panes were deleted on the way
    geometry = np.array([(t.kf.x[0, 0], t.kf.x[1, 0], t.extent[0], t.extent[1]) for t in kept.tracks])
    assert np.array_equal(kept._geometry, geometry)
    assert list(kept._tentative) == [t.status == "tentative" for t in kept.tracks]


def test_replacing_the_track_list_rebuilds_the_kept_lines(rng):
    a = run_frames(GlassPlaneTracker(TrackerConfig()), rng, 5)
    b = GlassPlaneTracker(TrackerConfig())
    far = View((SENSOR[0] + 50.0, SENSOR[1]), THETA + math.pi, math.radians(87), 6.0)
    for _ in range(5):
        shift = 50.0 * T[0]  # the same pane 50 m along x: its line and its extent along it move
        b.update([measurement(THETA, D + 50.0 * N[0], s=(-1.0 + shift, 1.0 + shift))], far)
    assert a.confirmed(tuple(SENSOR), 6.5) and len(a.tracks) == len(b.tracks) == 1
    a.tracks = list(b.tracks)  # same length, other panes
    assert a.confirmed(tuple(SENSOR), 6.5) == [] and a.confirmed(far.sensor_xy, 6.5) == b.tracks
