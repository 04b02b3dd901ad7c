"""The tracker's gates, each at its threshold: a value just inside passes and one just outside does not.

Association (chi-square and extent gap, greedy nearest first), the reach of a view, confirmation,
misses and deletion, tentative age, the radar's gates (edge margin, coarse-edge core, beam, range,
height, release margin, range gate, release frames) and measure_planes' thresholds. Most tests use a
config without process noise, so that a track's covariance is exactly that of its first measurement
and a gate's edge can be computed in advance.
"""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from glassnav.tracker import GlassPlaneTracker, PlaneMeasurement, TrackerConfig, View, measure_planes, wrap
from tests.test_tracker import CENTRE, D, N, SENSOR, T, THETA, VIEW, measurement, pane_points

S_C = float(T @ CENTRE)  # the test pane's centre along its line
SD = (0.01, 0.02)  # sd of (theta rad, d m) of the synthetic measurements


def still(**overrides) -> TrackerConfig:
    """A valid config without process noise: a track's covariance is exactly its first measurement's."""
    cfg = TrackerConfig(process_sigma_theta_rad=0.0, process_sigma_d_m=0.0, **overrides)
    cfg.validate()
    return cfg


def pane(d=D, theta=THETA, width=2.0, shift=0.0, sd=SD) -> PlaneMeasurement:
    """The 2 m test pane (z 0 to 2 m), or one ``width`` wide centred ``shift`` m further along its line."""
    c = S_C + shift
    return measurement(theta, d, (c - width / 2, c + width / 2), sd)


def confirmed_track(cfg, **pane_kw):
    """A tracker with one confirmed track of ``pane(**pane_kw)``, seen confirm_hits times, no view."""
    tracker = GlassPlaneTracker(cfg)
    for _ in range(cfg.confirm_hits):
        tracker.update([pane(**pane_kw)])
    (track,) = tracker.confirmed()
    return tracker, track


def radar_at(along_m=0.0, off_deg=0.0, z=0.3, ranges=(6.5,), limits=(0.2, 8.0)):
    """A radar at SENSOR (3 m in front of the pane's centre) moved ``along_m`` along the pane, looking
    at it ``off_deg`` off the perpendicular (horizontally); default ranges: only the wall behind, the
    door is open. limits: (min_range_m, max_range_m), or None for a beam without them."""
    a = THETA + math.pi + math.radians(off_deg)
    ns = SimpleNamespace(origin_m=np.array([*(SENSOR + along_m * T), z]),
                         boresight=np.array([math.cos(a), math.sin(a), 0.0]), ranges_m=tuple(ranges))
    if limits is not None:
        ns.min_range_m, ns.max_range_m = limits
    return ns


def pane_range(track) -> float:
    """The perpendicular range from SENSOR to the track's line (what the radar would measure)."""
    return float(np.array([math.cos(track.theta_rad), math.sin(track.theta_rad)]) @ SENSOR - track.d_m)


# ---- association ----------------------------------------------------------------------------------
@pytest.mark.parametrize("gate_chi2", [13.82, 4.0])
@pytest.mark.parametrize("axis", [0, 1])
def test_chi2_gate_just_inside_associates_just_outside_starts_a_track(gate_chi2, axis):
    """Track and measurement have the same diagonal covariance, so S = 2 diag(SD^2) and a lone
    offset in theta or d reaches the gate at sqrt(gate_chi2 * 2 * sd^2)."""
    edge = math.sqrt(gate_chi2 * 2 * SD[axis] ** 2)
    for factor, count in ((0.99, 1), (1.01, 2)):
        tracker = GlassPlaneTracker(still(gate_chi2=gate_chi2))
        tracker.update([pane()])
        (track,) = tracker.tracks
        off = factor * edge
        tracker.update([pane(theta=THETA + off) if axis == 0 else pane(d=D + off)])
        assert len(tracker.tracks) == count
        assert track.hits == 3 - count  # 2: updated; 1: left alone, the measurement is a new track
        if count == 2:
            assert np.array_equal(track.state, [THETA, D])
            assert tracker.tracks[1].state[axis] == pytest.approx([THETA, D][axis] + off, abs=1e-12)


def _correlated(theta, d, s, cov) -> PlaneMeasurement:
    return PlaneMeasurement(theta, d, s[0], s[1], 0.0, 2.0, np.array(cov, np.float64), 100)


@pytest.mark.parametrize("from_behind", [False, True])
def test_chi2_gate_uses_the_cross_covariance(from_behind):
    """Correlation 0.9 between theta and d (track and measurement alike, S = 2 C): an offset of 3 sd
    along the correlation is d2 = 9 / 1.9 = 4.7 (in), against it 9 / 0.1 = 90 (out); a gate on the
    diagonal alone would take both (4.5). Seen from the pane's other side (theta + pi, -d, s reversed,
    the cross term negated) the same measurement gates the same: flipped() turns it back right."""
    a, b, rho = SD[0], SD[1], 0.9
    cov = [[a * a, rho * a * b], [rho * a * b, b * b]]
    s = (S_C - 1.0, S_C + 1.0)
    for sign, count in ((1, 1), (-1, 2)):
        tracker = GlassPlaneTracker(still())
        tracker.update([_correlated(THETA, D, s, cov)])
        theta, d = THETA + 3 * a, D + sign * 3 * b
        m = _correlated(theta, d, s, cov)
        if from_behind:
            m = _correlated(float(wrap(theta + math.pi)), -d, (-s[1], -s[0]),
                            [[cov[0][0], -cov[0][1]], [-cov[1][0], cov[1][1]]])
        tracker.update([m])
        assert len(tracker.tracks) == count, (sign, from_behind)


@pytest.mark.parametrize("max_gap", [0.5, 0.2])
@pytest.mark.parametrize("side", [1, -1])
def test_extent_gap_gate_along_the_line(max_gap, side):
    """A 1 m measurement on the track's line whose near end is max_gap - 1 cm past the track's end
    extends the track; 1 cm further it is another pane, at either end."""
    for gap, count in ((max_gap - 0.01, 1), (max_gap + 0.01, 2)):
        tracker = GlassPlaneTracker(still(max_extent_gap_m=max_gap))
        tracker.update([pane()])
        (track,) = tracker.tracks
        tracker.update([pane(width=1.0, shift=side * (1.0 + gap + 0.5))])
        assert len(tracker.tracks) == count, gap
        grown = S_C + side * (2.0 + gap)
        if count == 1:
            assert track.extent[0 if side < 0 else 1] == pytest.approx(grown, abs=1e-9)
        else:
            assert track.extent[:2] == pytest.approx([S_C - 1.0, S_C + 1.0], abs=1e-9)


def test_extent_gap_gate_zero_takes_only_an_overlap():
    for shift, count in ((1.49, 1), (1.51, 2)):  # 1 m measurement: overlap 1 cm, gap 1 cm
        tracker = GlassPlaneTracker(still(max_extent_gap_m=0.0))
        tracker.update([pane()])
        tracker.update([pane(width=1.0, shift=shift)])
        assert len(tracker.tracks) == count


def test_extent_gap_gate_seen_from_the_other_side():
    """From behind (theta + pi, -d) the measurement's s runs the other way: 1 m of pane starting
    ``gap`` m past the track's far end is s in [-(S_C + 2 + gap), -(S_C + 1 + gap)]. The tracker's
    flipped() must turn it back: 0.49 m joins the far end, 0.51 m is another pane."""
    for gap, count in ((0.49, 1), (0.51, 2)):
        tracker = GlassPlaneTracker(still())
        tracker.update([pane()])
        (track,) = tracker.tracks
        far = S_C + 1.0 + gap
        m = measurement(float(wrap(THETA + math.pi)), -D, (-(far + 1.0), -far), SD)
        tracker.update([m])
        assert len(tracker.tracks) == count
        if count == 1:
            assert track.extent[1] == pytest.approx(S_C + 2.0 + gap, abs=1e-9)
            assert track.d_m == pytest.approx(D, abs=1e-9)


def test_a_track_takes_its_nearest_measurement_and_the_other_starts_a_track():
    """Both measurements are inside the gate (d2 = 3.1 and 0.5 of 13.82); the nearer one updates the
    track (equal covariances: the mean), the farther one, listed first, becomes a new track."""
    tracker = GlassPlaneTracker(still())
    tracker.update([pane()])
    (track,) = tracker.tracks
    tracker.update([pane(d=D + 0.05), pane(d=D + 0.02)])
    assert len(tracker.tracks) == 2 and tracker.tracks[0] is track
    assert track.d_m == pytest.approx(D + 0.01, abs=1e-9) and track.hits == 2
    assert tracker.tracks[1].d_m == pytest.approx(D + 0.05, abs=1e-12)


def test_a_measurement_goes_to_its_nearest_track():
    """Tracks at D and D + 0.15 m, both within the gate of a measurement between them (d2 4.5 and 10.1)."""
    for d, nearest in ((D + 0.06, 0), (D + 0.09, 1)):
        tracker = GlassPlaneTracker(still())
        tracker.update([pane(), pane(d=D + 0.15)])
        a, b = tracker.tracks
        tracker.update([pane(d=d)])
        assert [a.hits, b.hits] == ([2, 1] if nearest == 0 else [1, 2])
        assert len(tracker.tracks) == 2


def test_association_takes_the_globally_nearest_pair_first():
    """Tracks A (D) and B (D + 0.15); m1 at D + 0.095 (A: d2 11.3, B: 3.8), m2 at D - 0.10 (A: 12.5,
    B: out). Going track by track, A would take m1 and m2 would start a track; greedy on the smallest
    d2 pairs B-m1 first, then A-m2: no new track."""
    tracker = GlassPlaneTracker(still())
    tracker.update([pane(), pane(d=D + 0.15)])
    a, b = tracker.tracks
    tracker.update([pane(d=D + 0.095), pane(d=D - 0.10)])
    assert tracker.tracks == [a, b] and a.hits == b.hits == 2
    assert a.d_m == pytest.approx(D - 0.05, abs=1e-9) and b.d_m == pytest.approx(D + 0.1225, abs=1e-9)


# ---- reach, visibility, misses ---------------------------------------------------------------------
@pytest.mark.parametrize("max_gap", [0.5, 1.0])
def test_only_tracks_within_view_range_plus_extent_gap_take_part(max_gap):
    """reach = max_range_m + max_extent_gap_m from the sensor to the pane's nearest point: a track
    1 cm inside is predicted (its covariance grows by the process noise), 1 cm outside it waits."""
    cfg = TrackerConfig(max_extent_gap_m=max_gap)
    for extra, active in ((-0.01, True), (0.01, False)):
        tracker = GlassPlaneTracker(cfg)
        tracker.update([pane()])
        (track,) = tracker.tracks
        before = track.covariance
        sensor = CENTRE + (6.0 + max_gap + extra) * N  # CENTRE is the pane's point nearest the sensor
        tracker.update([], View(tuple(sensor), THETA + math.pi, math.radians(87), 6.0))
        assert (track.covariance[1, 1] > before[1, 1]) == active
        if not active:
            assert np.array_equal(track.covariance, before)


# A pane on y = 3 m (normal towards the origin: theta = -pi/2, d = -3), s = x; the sensor at the
# origin facing +y. _visible_fraction samples the pane at 9 points.
def _line_track(cfg, x0, x1):
    tracker = GlassPlaneTracker(cfg)
    for _ in range(cfg.confirm_hits):
        tracker.update([measurement(-math.pi / 2, -3.0, (x0, x1))])
    (track,) = tracker.confirmed()
    return tracker, track


@pytest.mark.parametrize("max_range, visible_fraction, missed", [
    (5.4, 0.5, True),  # samples x = 0..4 m (ranges 3 to 5 m) inside: 5/9
    (4.6, 0.5, False),  # x = 0..3: 4/9
    (6.0, 0.6, True),  # x = 0..5 (5.83 m): 6/9
    (5.4, 0.6, False),  # 5/9
    (8.6, 1.0, True),  # all 9 (x = 8: 8.54 m)
    (8.5, 1.0, False),  # 8/9
])
def test_a_miss_counts_only_with_visible_fraction_of_the_pane_in_range(max_range, visible_fraction, missed):
    tracker, track = _line_track(still(visible_fraction=visible_fraction), 0.0, 8.0)
    tracker.update([], View((0.0, 0.0), math.pi / 2, math.radians(170), max_range))
    assert track.misses == int(missed)


@pytest.mark.parametrize("half_fov_deg, missed", [(35.0, True), (32.0, False)])
def test_a_miss_counts_only_with_visible_fraction_of_the_pane_in_the_fov(half_fov_deg, missed):
    """Samples at x = -4..4 m: x = +-2 m are at 33.7 deg off the camera's axis; 35 deg takes 5/9 of the
    pane in, 32 deg 3/9."""
    tracker, track = _line_track(still(), -4.0, 4.0)
    tracker.update([], View((0.0, 0.0), math.pi / 2, math.radians(2 * half_fov_deg), 10.0))
    assert track.misses == int(missed)


def test_without_a_view_no_miss_is_counted():
    tracker, track = confirmed_track(still(delete_misses=1))
    for _ in range(5):
        tracker.update([], None)
    assert tracker.tracks == [track] and track.misses == 0


@pytest.mark.parametrize("confirm_hits", [1, 2, 3, 5])
def test_a_track_is_confirmed_after_exactly_n_hits(confirm_hits):
    """The frame that brings the hits to N confirms, the first one too (confirm_hits 1)."""
    tracker = GlassPlaneTracker(still(confirm_hits=confirm_hits))
    for k in range(1, confirm_hits):
        tracker.update([pane()])
        (track,) = tracker.tracks
        assert track.hits == k and track.status == "tentative" and tracker.confirmed() == []
    tracker.update([pane()])
    (track,) = tracker.tracks
    assert track.hits == confirm_hits and tracker.confirmed() == [track]


def test_hits_need_not_be_consecutive_and_a_hit_resets_the_misses():
    """Hit, miss, hit, miss, hit: three hits confirm (confirm_hits 3), and each hit clears the single
    miss before it, so tentative_misses 2 never drops the track."""
    tracker = GlassPlaneTracker(still(confirm_hits=3, tentative_misses=2))
    tracker.update([pane()], VIEW)
    (track,) = tracker.tracks
    for _ in range(2):
        tracker.update([], VIEW)
        assert track.misses == 1 and track.status == "tentative"
        tracker.update([pane()], VIEW)
        assert track.misses == 0
    assert track.hits == 3 and tracker.confirmed() == [track]


@pytest.mark.parametrize("delete_misses", [1, 4])
def test_a_confirmed_track_is_deleted_after_exactly_m_misses_in_view(delete_misses):
    tracker, track = confirmed_track(still(delete_misses=delete_misses, tentative_misses=1))
    for _ in range(delete_misses - 1):
        tracker.update([], VIEW)
    assert tracker.tracks == [track] and track.status == "confirmed" and track.misses == delete_misses - 1
    tracker.update([], VIEW)
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == "deleted"


@pytest.mark.parametrize("tentative_misses", [1, 2, 3])
def test_a_tentative_track_is_deleted_after_exactly_tentative_misses(tentative_misses):
    tracker = GlassPlaneTracker(still(tentative_misses=tentative_misses, delete_misses=10))
    tracker.update([pane()], VIEW)
    (track,) = tracker.tracks
    for _ in range(tentative_misses - 1):
        tracker.update([], VIEW)
    assert tracker.tracks == [track] and track.status == "tentative" and track.misses == tentative_misses - 1
    tracker.update([], VIEW)
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == "deleted"


@pytest.mark.parametrize("age", [2, 5, 30])
def test_a_tentative_track_is_dropped_exactly_age_frames_after_its_last_hit(age):
    """No view, so no misses: only tentative_max_age_frames drops it; a hit restarts the count and a
    confirmed track never ages."""
    tracker = GlassPlaneTracker(still(tentative_max_age_frames=age, confirm_hits=3))
    tracker.update([pane()])
    (track,) = tracker.tracks
    for _ in range(age - 1):
        tracker.update([])
    tracker.update([pane()])  # age - 1 frames without a hit, then a hit
    for _ in range(age - 1):
        tracker.update([])
    assert tracker.tracks == [track] and track.status == "tentative" and track.hits == 2
    tracker.update([])
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == "deleted"

    tracker, track = confirmed_track(still(tentative_max_age_frames=age))
    for _ in range(2 * age):
        tracker.update([])
    assert tracker.confirmed() == [track]


# ---- radar -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("margin", [0.05, 0.3])
@pytest.mark.parametrize("end", [0, 1])
def test_radar_counts_only_with_its_foot_margin_inside_the_extent(margin, end):
    for inside in (0.01, -0.01):
        tracker, track = confirmed_track(still(radar_edge_margin_m=margin))
        inward = 1.0 if end == 0 else -1.0
        foot = track.extent[end] + inward * (margin + inside)
        tracker.update([], None, radar_at(foot - S_C))
        assert track.radar_past == int(inside > 0), inside
        if inside > 0:
            assert track.past_feet_s == [pytest.approx(foot, abs=1e-9)]


@pytest.mark.parametrize("margin, inside, coarse, counts", [
    (0.05, 0.01, True, True), (0.05, -0.01, True, False), (0.05, -0.01, False, True),  # core 1.09 m
    (1.5, 0.01, True, True), (1.5, -0.01, True, False), (1.5, -0.01, False, False),  # core: the margin
])
def test_coarse_edges_count_only_the_core_of_the_extent(margin, inside, coarse, counts):
    """Coarse edges: the foot must be max(margin, range tan(beamwidth / 2)) inside the extent's end; at
    3 m with 40 deg that is 1.09 m, unless the margin is larger. The foot is put ``inside`` m inside
    that core's edge. A 6 m pane, so that the core is not empty. (With the larger margin the tight
    on_pane test already decides: the max() in the core is redundant, these cases pin the outcome.)"""
    cfg = still(radar_edge_margin_m=margin)
    tracker, track = confirmed_track(cfg, width=6.0)
    core = max(margin, pane_range(track) * math.tan(math.radians(cfg.radar_beamwidth_deg / 2)))
    tracker.update([], None, radar_at(track.extent[1] - core - inside - S_C), coarse_edges=coarse)
    assert track.radar_past == int(counts)


@pytest.mark.parametrize("beamwidth", [40.0, 20.0])
def test_radar_counts_only_with_the_pane_inside_its_beam(beamwidth):
    for off, counts in ((beamwidth / 2 - 0.5, True), (beamwidth / 2 + 0.5, False), (-beamwidth / 2 - 0.5, False)):
        tracker, track = confirmed_track(still(radar_beamwidth_deg=beamwidth))
        tracker.update([], None, radar_at(off_deg=off))
        assert track.radar_past == int(counts), off


@pytest.mark.parametrize("limits, counts", [
    (None, True),  # a beam without min_range_m / max_range_m: no limits
    ((0.2, 3.01), True), ((0.2, 2.99), False),  # the pane is 3 m away
    ((2.99, 8.0), True), ((3.01, 8.0), False),
])
def test_radar_counts_only_with_the_pane_within_its_range(limits, counts):
    tracker, track = confirmed_track(still())
    assert pane_range(track) == pytest.approx(3.0, abs=1e-9)
    tracker.update([], None, radar_at(limits=limits))
    assert track.radar_past == int(counts)


@pytest.mark.parametrize("z, counts", [(1.99, True), (2.01, False), (0.01, True), (-0.01, False)])
def test_radar_counts_only_at_a_height_within_the_pane(z, counts):
    tracker, track = confirmed_track(still())  # z extent 0 to 2 m
    tracker.update([], None, radar_at(z=z))
    assert track.radar_past == int(counts)


def test_radar_with_no_returns_leaves_the_count_alone():
    tracker, track = confirmed_track(still())
    tracker.update([], None, radar_at())
    tracker.update([], None, radar_at(ranges=()))
    assert track.radar_past == 1 and track.radar_hits == 0


@pytest.mark.parametrize("release_margin", [0.10, 0.3])
def test_a_return_within_release_margin_of_the_pane_is_the_pane(release_margin):
    """A return release_margin + 1 cm behind the pane is past it; 1 cm nearer it is the pane and resets
    the count (and, being beyond radar_gate_m, does not update the range). A return only in front of
    the pane (an occluder) is no evidence of an open door either."""
    tracker, track = confirmed_track(still(release_margin_m=release_margin))
    rng = pane_range(track)
    tracker.update([], None, radar_at(ranges=[rng + release_margin + 0.01]))
    assert track.radar_past == 1 and track.past_feet_s == [pytest.approx(S_C, abs=1e-9)]
    tracker.update([], None, radar_at(ranges=[rng + release_margin - 0.01]))
    assert track.radar_past == 0 and track.past_feet_s == [] and track.radar_hits == 0
    tracker.update([], None, radar_at())
    tracker.update([], None, radar_at(ranges=[rng - release_margin - 0.01]))
    assert track.radar_past == 0 and track.radar_hits == 0


@pytest.mark.parametrize("radar_gate", [0.05, 0.02])
@pytest.mark.parametrize("sign", [1, -1])
def test_radar_range_gate(radar_gate, sign):
    """A return radar_gate - 5 mm from the pane's range updates it (d moves most of the way: the radar
    sd is 5 mm, the track's 12 mm); 5 mm further it is gated out and d stays."""
    for off, updates in ((radar_gate - 0.005, True), (radar_gate + 0.005, False)):
        tracker, track = confirmed_track(still(radar_gate_m=radar_gate))
        before = track.d_m
        tracker.update([], None, radar_at(ranges=[pane_range(track) + sign * off]))
        assert track.radar_hits == int(updates) and track.radar_past == 0
        if updates:  # a longer range puts the pane farther from the sensor: smaller d
            assert 0.6 * off < -sign * (track.d_m - before) < off
        else:
            assert track.d_m == before


@pytest.mark.parametrize("release_frames", [1, 5])
def test_a_track_is_released_after_exactly_k_frames_seeing_past_it(release_frames):
    tracker, track = confirmed_track(still(release_frames=release_frames))
    for _ in range(release_frames - 1):
        tracker.update([], None, radar_at())
    assert tracker.confirmed() == [track] and track.radar_past == release_frames - 1
    tracker.update([], None, radar_at())
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == "released"


def test_radar_update_off_ignores_the_radar():
    cfg = still(radar_update=False)
    tracker, track = confirmed_track(cfg)
    for _ in range(cfg.release_frames + 1):
        tracker.update([], None, radar_at())
    tracker.update([], None, radar_at(ranges=[pane_range(track) + 0.02]))
    assert tracker.confirmed() == [track] and track.radar_past == 0 and track.radar_hits == 0
    assert track.d_m == pytest.approx(D, abs=1e-12)


def test_only_confirmed_tracks_take_the_radar():
    """A tentative track ignores an open door; the radar is applied before this frame's confirmation,
    so the frame that confirms a track does not count yet, the next one does."""
    cfg = still(confirm_hits=2, release_frames=2)
    tracker = GlassPlaneTracker(cfg)
    tracker.update([pane()])
    (track,) = tracker.tracks
    for _ in range(cfg.release_frames + 1):
        tracker.update([], None, radar_at())
    assert tracker.tracks == [track] and track.status == "tentative" and track.radar_past == 0
    tracker.update([pane()], None, radar_at())
    assert track.status == "confirmed" and track.radar_past == 0
    tracker.update([], None, radar_at())
    assert track.radar_past == 1


@pytest.mark.parametrize("release_frames, status", [(3, "released"), (4, "deleted"), (2, "released")])
def test_a_track_released_as_it_reaches_its_misses_stays_released(release_frames, status):
    """In view, unseen, and the radar sees past it: delete_misses 3 and release_frames 3 end it in the
    same frame, as released (the evidence of an opened door), not deleted."""
    tracker, track = confirmed_track(still(delete_misses=3, release_frames=release_frames))
    for _ in range(min(3, release_frames)):
        tracker.update([], VIEW, radar_at())
    assert tracker.tracks == [] and tracker.removed == [track] and track.status == status


def test_released_span_is_the_feet_widened_by_the_margin_within_the_extent():
    tracker, track = confirmed_track(still(release_frames=3))
    e0, e1 = track.extent[:2]
    assert track.released_span_s(0.2) == pytest.approx((S_C - 0.2, S_C + 0.2), abs=1e-9)  # no feet: the centre
    for along in (-0.3, 0.4):
        tracker.update([], None, radar_at(along))
    assert track.past_feet_s == pytest.approx([S_C - 0.3, S_C + 0.4], abs=1e-9)
    assert track.released_span_s(0.2) == pytest.approx((S_C - 0.5, S_C + 0.6), abs=1e-9)
    assert track.released_span_s(0.8) == pytest.approx((e0, S_C + 1.0), abs=1e-9)  # clipped at the start
    assert track.released_span_s(5.0) == pytest.approx((e0, e1), abs=1e-9)


def test_confirmed_near_measures_to_the_nearest_point_of_the_segment():
    tracker, track = confirmed_track(still())
    tracker.update([pane(d=D - 1.0)])  # a tentative track 1 m behind: never returned
    in_front = CENTRE + 2.0 * N
    assert tracker.confirmed(tuple(in_front), 2.01) == [track]
    assert tracker.confirmed(tuple(in_front), 1.99) == []
    (_, _), end = track.segment_xy()
    past_end = np.asarray(end) + 1.0 * T  # on the line, 1 m past the end: 1 m, not its distance to the line
    assert tracker.confirmed(tuple(past_end), 1.01) == [track]
    assert tracker.confirmed(tuple(past_end), 0.99) == []


def test_state_and_restore_carry_the_lifecycle_counts():
    """A checkpoint mid-way (2 of 3 hits, 1 of 3 misses, 1 of 3 radar frames, 1 frame since the last
    hit) resumes with the same counts: one more hit confirms, and an old checkpoint without frame,
    last_hit_frame or past_feet_s gets the defaults."""
    cfg = still(confirm_hits=3, tentative_misses=3, tentative_max_age_frames=3)
    tracker = GlassPlaneTracker(cfg)
    tracker.update([pane()], VIEW)
    tracker.update([pane()], VIEW)
    tracker.update([], VIEW)
    state = json.loads(json.dumps(tracker.state()))
    again = GlassPlaneTracker(cfg)
    again.restore(state)
    (track,) = again.tracks
    assert (track.hits, track.misses, track.status, track.last_hit_frame, again.frame) == (2, 1, "tentative", 2, 3)
    assert np.array_equal(track.state, tracker.tracks[0].state)
    again.update([pane()], VIEW)
    assert again.confirmed() == [track] and track.hits == 3 and track.misses == 0

    tracker, track = confirmed_track(still())
    tracker.update([], None, radar_at())
    state = json.loads(json.dumps(tracker.state()))
    old = {"next_id": state["next_id"],
           "tracks": [{k: v for k, v in t.items() if k not in ("last_hit_frame", "past_feet_s")} for t in state["tracks"]]}
    again = GlassPlaneTracker(still())
    again.restore(state)
    assert again.tracks[0].radar_past == 1 and again.tracks[0].past_feet_s == track.past_feet_s
    again.restore(old)
    (t,) = again.tracks
    assert again.frame == 0 and t.last_hit_frame == 0 and t.past_feet_s == [] and t.radar_past == 1
    assert again.update([]) == [t] and t.status == "confirmed"


# ---- measure_planes ---------------------------------------------------------------------------------
def _stray(rng, count=15):
    """Glass points in a loose cloud 2 m behind the pane: no plane among them."""
    c = np.array([*(CENTRE - 2.0 * N), 1.0])
    return c + rng.normal(0.0, 0.3, (count, 3))


@pytest.mark.parametrize("min_inliers", [30, 50])
def test_a_pane_needs_min_inliers_glass_points_frame_points_do_not_count(min_inliers):
    """200 frame points on a 3 m pane, plus glass on 1 m of it and 15 stray glass points (so the glass
    in all exceeds min_inliers either way): min_inliers glass points on the pane make a measurement
    with that many inliers and the glass's extent; one fewer, none."""
    frame = pane_points(np.random.default_rng(7), width=3.0, count=200, sigma=0.002)
    for on_pane, found in ((min_inliers, True), (min_inliers - 1, False)):
        rng = np.random.default_rng(8)
        glass = np.concatenate([pane_points(rng, width=1.0, count=on_pane, sigma=0.002), _stray(rng)])
        planes = measure_planes(glass, SENSOR, TrackerConfig(min_inliers=min_inliers), frame_points_world=frame)
        assert len(planes) == int(found), on_pane
        if found:
            (m,) = planes
            assert m.inliers == min_inliers
            assert S_C - 0.5 <= m.s0_m < m.s1_m <= S_C + 0.5


def _tilted_points(tilt_deg, count=300):
    """A clean 2 m x 2 m plane through CENTRE whose normal is tilt_deg above the horizontal N."""
    rng = np.random.default_rng(9)
    tau = math.radians(tilt_deg)
    up = np.array([*(-math.sin(tau) * N), math.cos(tau)])  # in the plane, perpendicular to T
    s, h = rng.uniform(-1, 1, count), rng.uniform(0, 2, count)
    return np.array([*CENTRE, 0.0]) + s[:, None] * np.array([*T, 0.0]) + h[:, None] * up


@pytest.mark.parametrize("max_tilt", [20.0, 10.0])
def test_planes_tilted_past_max_tilt_are_not_panes(max_tilt):
    """0.5 deg inside max_tilt_deg the plane is taken (its xy refit may cut it into vertical strips: at
    least one pane, the largest facing N); 0.5 deg outside it is dropped."""
    cfg = TrackerConfig(max_tilt_deg=max_tilt)
    inside = measure_planes(_tilted_points(max_tilt - 0.5), SENSOR, cfg)
    largest = max(inside, key=lambda m: m.inliers)
    assert abs(math.degrees(wrap(largest.theta_rad - THETA))) < 2.0
    assert measure_planes(_tilted_points(max_tilt + 0.5), SENSOR, cfg) == []


@pytest.mark.parametrize("max_planes", [1, 2, 3])
def test_at_most_max_planes_panes_per_frame(max_planes):
    rng = np.random.default_rng(10)
    # Three parallel 1.5 m panes side by side, 0.8 m apart in depth, largest first: 170, 150, 130 points.
    pts = np.concatenate([pane_points(rng, CENTRE + k * (2.5 * T + 0.8 * N), width=1.5, count=150 - 20 * k,
                                      sigma=0.005) for k in (-1, 0, 1)])
    planes = measure_planes(pts, SENSOR, TrackerConfig(max_planes=max_planes))
    assert [m.inliers for m in planes] == [170, 150, 130][:max_planes]


def _pivot_offset_var(cov) -> float:
    """Variance of the offset at the pane's centroid (the angle's lever arm taken out)."""
    return float(cov[1, 1] - cov[0, 1] ** 2 / cov[0, 0])


@pytest.mark.parametrize("min_sigma, min_offset_sigma", [(0.005, 0.01), (0.01, 1e-4)])
def test_covariance_floors_of_a_clean_fit(min_sigma, min_offset_sigma):
    """Points exactly on a pane: the residual sigma is floored at min_sigma_m, so var(theta) =
    min_sigma^2 / spread; the offset's variance at the centroid is max(min_sigma^2 / k,
    min_offset_sigma_m^2) (1e-4 m: below min_sigma^2 / k, which then is the floor)."""
    pts = pane_points(np.random.default_rng(11), count=150, sigma=0.0)
    cfg = TrackerConfig(min_sigma_m=min_sigma, min_offset_sigma_m=min_offset_sigma)
    (m,) = measure_planes(pts, SENSOR, cfg)
    assert m.inliers == 150
    s = pts[:, :2] @ np.array([-math.sin(m.theta_rad), math.cos(m.theta_rad)])
    spread = float(((s - s.mean()) ** 2).sum())
    assert m.covariance[0, 0] == pytest.approx(min_sigma ** 2 / spread, rel=1e-6)
    assert _pivot_offset_var(m.covariance) == pytest.approx(max(min_sigma ** 2 / 150, min_offset_sigma ** 2), rel=1e-6)


def test_covariance_scales_with_covariance_scale_above_the_floor():
    pts = pane_points(np.random.default_rng(12), count=150, sigma=0.02)  # residual sigma 2 cm >> 5 mm floor
    (a,) = measure_planes(pts, SENSOR, TrackerConfig(covariance_scale=1.3))
    (b,) = measure_planes(pts, SENSOR, TrackerConfig(covariance_scale=2.6))
    assert a.inliers == b.inliers and a.theta_rad == b.theta_rad
    assert b.covariance[0, 0] == pytest.approx(2.0 * a.covariance[0, 0], rel=1e-9)
