"""Simulated A121 frames of built scenes: panes, walls behind them, occluders, range law, receiver."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from glassnav.config import PeakConfig, RadarConfig, _default_base_from_camera
from glassnav.errors import InputError
from glassnav.geometry import from_xy_yaw
from glassnav.radar import detect
from glassnav.sim import radar as simradar
from glassnav.sim.geometry import GLASS, MIRROR, WALL, build
from glassnav.sim.radar import (GLASS_TRANSMISSION_TWO_WAY, REFLECTIVITY, ROUGHNESS, Reflector, beam_pattern,
                                fresnel, gain_factor, noise_sigma, radar_frame, reflectors)
from glassnav.sim.scene import parse_scene

RADAR = RadarConfig()
PEAKS = PeakConfig()
BIN_M = RADAR.bin_m  # 60 mm
# A 5 m wide room, x from -1 to 4; the radar stands at the origin looking along +x.
ROOM = [{"from": [-1, -2.5], "to": [4, -2.5]}, {"from": [4, -2.5], "to": [4, 2.5]},
        {"from": [4, 2.5], "to": [-1, 2.5]}, {"from": [-1, 2.5], "to": [-1, -2.5]}]
PANE = {"from": [2.5, -0.75], "to": [2.5, 0.75], "kind": "door"}


def pose(x: float = 0.0, y: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """world_from_radar of a robot at (x, y, yaw) whose radar looks along its x axis, 0.3 m up."""
    return from_xy_yaw(x, y, math.radians(yaw_deg)) @ np.asarray(_default_base_from_camera())


def scene(walls=(), glass=(), boxes=()):
    return build(parse_scene({"format": "glassnav-scene", "version": 1, "walls": list(walls),
                              "glass": list(glass), "boxes": list(boxes)}))


def turned(segment: dict, yaw_deg: float) -> dict:
    """``segment`` rotated about its midpoint by yaw_deg."""
    (x0, y0), (x1, y1) = segment["from"], segment["to"]
    cx, cy, hx, hy = (x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return {**segment, "from": [cx - c * hx + s * hy, cy - s * hx - c * hy],
            "to": [cx + c * hx - s * hy, cy + s * hx + c * hy]}


def peaks(geometry, world_from_radar=None, seed=0, config=RADAR):
    frame = radar_frame(geometry, pose() if world_from_radar is None else world_from_radar, config,
                        np.random.default_rng(seed))
    return detect(frame, config, PEAKS).peaks


def amplitude_on(geometry, kinds, world_from_radar=None, **kw) -> float:
    """Root-sum-square amplitude of the reflectors on surfaces of the given kinds."""
    rs = reflectors(geometry, pose() if world_from_radar is None else world_from_radar, RADAR, **kw)
    return math.sqrt(sum(r.amplitude ** 2 for r in rs if geometry.surfaces.kind[r.surface] in kinds))


def test_pose_helper_is_the_documented_matrix():
    expected = np.array([[0, 0, 1, 1.5], [-1, 0, 0, -0.5], [0, -1, 0, 0.3], [0, 0, 0, 1]], float)
    assert np.allclose(pose(1.5, -0.5), expected)
    # Yaw 90: the boresight (+z) points along world +y; a wall 3 m further along y is 3 m away.
    m = pose(1.0, 0.0, 90.0)
    assert np.allclose(m[:3, 2], [0, 1, 0]) and np.allclose(m[:3, 3], [1, 0, 0.3])
    got = peaks(scene([{"from": [-4, 3], "to": [6, 3]}]), m)
    assert got and abs(got[0].range_m - 3.0) < BIN_M


def test_pane_ahead_and_the_wall_behind_are_both_detected():
    with_pane, without = scene(ROOM, [PANE]), scene(ROOM)
    for seed in range(3):
        got = peaks(with_pane, seed=seed)
        assert abs(got[0].range_m - 2.5) < BIN_M  # the strongest is the pane
        behind = [p for p in got[1:] if abs(p.range_m - 4.0) < BIN_M]
        assert len(behind) == 1
        alone = peaks(without, seed=seed)
        assert abs(alone[0].range_m - 4.0) < BIN_M
        assert not [p for p in alone if abs(p.range_m - 2.5) < 0.3]
        # Through the pane the wall keeps the two-way transmission of its amplitude:
        # (1 - 0.45^2) for the reflection times 2 x 1.5 dB absorption, 0.57.
        assert behind[0].amplitude / alone[0].amplitude == pytest.approx(0.57, rel=0.1)
    assert GLASS_TRANSMISSION_TWO_WAY == pytest.approx((1 - 0.45 ** 2) * 10 ** (-3 / 20))


def test_reflector_amplitudes_follow_the_documented_scale():
    rs = reflectors(scene([], [{"from": [1.0, -0.75], "to": [1.0, 0.75], "kind": "door", "frame_m": 0.0}]),
                    pose(), RADAR)
    pane = [r for r in rs if r.kind == "specular" and abs(r.range_m - 1.0) < 1e-6]
    assert len(pane) == 1 and isinstance(pane[0], Reflector)
    # K * reflectivity * gain factor / d with the foot well inside: a few thousand at 1 m.
    expected = simradar.AMPLITUDE_SCALE * REFLECTIVITY[5] * gain_factor(RADAR) / 1.0
    assert pane[0].amplitude == pytest.approx(expected, rel=0.03)
    assert 2000 < pane[0].amplitude < 6000
    assert gain_factor(RADAR) == pytest.approx(10 ** (3 / 20))
    assert all(r.kind in ("specular", "diffuse") for r in rs)
    assert [r.range_m for r in rs] == sorted(r.range_m for r in rs)
    assert REFLECTIVITY[5] == 0.45 and ROUGHNESS[5] == 0.0  # smooth glass: specular only


def test_pane_turned_45_degrees_is_far_weaker_than_facing_the_radar():
    facing = scene(ROOM, [PANE])
    away = scene(ROOM, [turned(PANE, 45.0)])
    ratio_db = 20 * math.log10(amplitude_on(facing, (GLASS,)) / max(amplitude_on(away, (GLASS,)), 1e-9))
    assert ratio_db > 20.0
    face_peaks = peaks(facing)
    away_peaks = peaks(away)
    strongest_face = face_peaks[0].amplitude
    # The pane spans 1.97 .. 3.03 m; nothing there comes within 20 dB of the facing pane.
    near_pane = [p for p in away_peaks if 1.5 < p.range_m < 3.3]
    assert all(20 * math.log10(strongest_face / p.amplitude) > 20.0 for p in near_pane)
    assert abs(away_peaks[0].range_m - 4.0) < BIN_M  # the wall behind now dominates


def test_oblique_rough_wall_stays_visible_where_an_oblique_pane_does_not():
    brick = {"from": PANE["from"], "to": PANE["to"], "material": "brick"}
    wall = scene([turned(brick, 45.0)])
    pane = scene([], [turned(PANE, 45.0)])
    rs = reflectors(wall, pose(), RADAR)
    assert not [r for r in rs if r.kind == "specular" and wall.surfaces.kind[r.surface] == WALL]
    assert amplitude_on(wall, (WALL,)) > 10 * max(amplitude_on(pane, (GLASS,)), 1e-9)
    assert [p for p in peaks(wall) if 1.9 < p.range_m < 3.2]
    assert not [p for p in peaks(pane) if p.range_m > PEAKS.min_range_m]


def test_opaque_wall_in_front_hides_everything_behind_it():
    front = {"from": [1.5, -2.5], "to": [1.5, 2.5], "material": "concrete"}
    g = scene(ROOM + [front], [PANE])
    front_id = len(ROOM)  # walls come first, in order
    rs = reflectors(g, pose(), RADAR)
    assert not [r for r in rs if g.surfaces.kind[r.surface] == GLASS]
    far_wall = 1  # ROOM[1], 4 m ahead; the side walls' feet lie beside the radar, not behind the wall
    assert not [r for r in rs if r.surface == far_wall]
    assert not [r for r in rs if r.range_m > 2.3 and r.amplitude > noise_sigma(RADAR)]
    assert max(rs, key=lambda r: r.amplitude).surface == front_id
    for seed in range(3):
        got = peaks(g, seed=seed)
        assert abs(got[0].range_m - 1.5) < BIN_M
        assert all(p.range_m < 2.3 for p in got)


def test_plane_amplitude_falls_as_one_over_distance():
    near = peaks(scene([{"from": [2.0, -5], "to": [2.0, 5], "material": "concrete"}]))
    far = peaks(scene([{"from": [4.0, -5], "to": [4.0, 5], "material": "concrete"}]))
    assert abs(near[0].range_m - 2.0) < BIN_M and abs(far[0].range_m - 4.0) < BIN_M
    assert near[0].amplitude / far[0].amplitude == pytest.approx(2.0, rel=0.2)


def test_mirror_reflects_like_metal_and_hides_the_wall_behind():
    mirror = dict(PANE, kind="mirror")
    g, glass = scene(ROOM, [mirror]), scene(ROOM, [PANE])
    ratio = amplitude_on(g, (MIRROR,)) / amplitude_on(glass, (GLASS,))
    assert ratio == pytest.approx(REFLECTIVITY[4] / REFLECTIVITY[5], rel=0.15)
    far_wall = 1  # ROOM[1], 4 m ahead
    assert not [r for r in reflectors(g, pose(), RADAR) if r.surface == far_wall and r.kind == "specular"]


def test_edge_return_of_a_pane_beside_the_boresight():
    def glass_amp(shift):
        pane = {"from": [2.5, -0.75 + shift], "to": [2.5, 0.75 + shift], "kind": "door", "frame_m": 0.0}
        return amplitude_on(scene([], [pane]), (GLASS,))

    centre = glass_amp(0.0)
    assert glass_amp(0.75) == pytest.approx(0.5 * centre, rel=0.05)  # foot on the edge: half
    assert glass_amp(0.85) < 0.15 * centre  # 10 cm outside: an edge return, weak
    assert glass_amp(1.2) == 0.0  # far outside: none


def test_diffuse_return_does_not_depend_much_on_the_sample_grid():
    g = scene([turned({"from": [2.5, -1.5], "to": [2.5, 1.5], "material": "concrete"}, 50.0)])
    coarse, fine = amplitude_on(g, (WALL,), grid=9), amplitude_on(g, (WALL,), grid=25)
    assert coarse > 0 and coarse == pytest.approx(fine, rel=0.3)
    with pytest.raises(InputError):
        reflectors(g, pose(), RADAR, grid=0)


def test_frames_are_deterministic_complex64_and_integer():
    g = scene(ROOM, [PANE])
    a = radar_frame(g, pose(), RADAR, np.random.default_rng(5))
    b = radar_frame(g, pose(), RADAR, np.random.default_rng(5))
    c = radar_frame(g, pose(), RADAR, np.random.default_rng(6))
    assert a.dtype == np.complex64 and a.shape == (3, 200)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert np.array_equal(a.real, np.rint(a.real)) and np.array_equal(a.imag, np.rint(a.imag))
    five = radar_frame(g, pose(), dataclasses.replace(RADAR, sweeps_per_frame=5), np.random.default_rng(0))
    assert five.shape == (5, 200)


def test_leakage_and_noise_alone_give_no_detection():
    g = scene()  # floor and ceiling only
    assert all(r.range_m < PEAKS.min_range_m or r.amplitude < 3 * noise_sigma(RADAR)
               for r in reflectors(g, pose(), RADAR))
    for seed in range(10):
        frame = radar_frame(g, pose(), RADAR, np.random.default_rng(seed))
        assert detect(frame, RADAR, PEAKS).peaks == ()
        assert np.abs(frame[:, 0]).mean() > 20 * noise_sigma(RADAR)  # the leakage tail is there


def test_noise_follows_hwaas_and_gain():
    g = scene()
    far = RADAR.distances_m() > 3.0  # nothing there
    for hwaas, gain in ((64, 13), (16, 10), (8, 20)):
        config = dataclasses.replace(RADAR, hwaas=hwaas, receiver_gain=gain, sweeps_per_frame=50)
        frame = radar_frame(g, pose(), config, np.random.default_rng(1))[:, far]
        expected = 20 / math.sqrt(hwaas) * 10 ** ((gain - 10) / 20)
        assert noise_sigma(config) == pytest.approx(expected)
        measured = math.sqrt(0.5 * np.mean(np.abs(frame - frame.mean(axis=0)) ** 2) * 50 / 49)
        assert measured == pytest.approx(math.sqrt(expected ** 2 + 1 / 12), rel=0.08)  # + rounding


def test_close_metal_saturates_at_int16():
    g = scene([{"from": [0.32, -2], "to": [0.32, 2], "material": "metal"}])
    loud = dataclasses.replace(RADAR, receiver_gain=20)
    frame = radar_frame(g, pose(), loud, np.random.default_rng(0))
    parts = np.concatenate([frame.real.ravel(), frame.imag.ravel()])
    assert parts.max() <= 32767 and parts.min() >= -32768
    assert np.sum((parts == 32767) | (parts == -32768)) >= 2  # clipped, as the sensor saturates
    quiet = radar_frame(g, pose(), RADAR, np.random.default_rng(0))
    assert np.abs(quiet).max() < 32767


def test_beam_pattern_and_fresnel_integral():
    assert beam_pattern(math.radians(20), 40.0) ** 2 == pytest.approx(0.5)  # two-way half power
    assert beam_pattern(0.0, 40.0) == 1.0
    x = np.linspace(-8, 8, 4001)
    scipy_special = pytest.importorskip("scipy.special")
    s, c = scipy_special.fresnel(x)
    assert np.abs(fresnel(x) - (c + 1j * s)).max() < 3e-3
    assert fresnel(np.array([1e6]))[0] == pytest.approx(0.5 + 0.5j, abs=1e-6)


def test_bad_pose_is_rejected():
    with pytest.raises(InputError, match="world_from_radar"):
        reflectors(scene(ROOM), np.eye(3), RADAR)
    with pytest.raises(InputError, match="world_from_radar"):
        radar_frame(scene(ROOM), 2 * np.eye(4), RADAR, np.random.default_rng(0))


def test_a_scene_far_from_the_world_origin_returns_as_near_it():
    """Specular returns of one plane are merged by their foot point; the key once overflowed past 1 km."""
    import dataclasses

    from glassnav.geometry import from_xy_yaw
    from glassnav.sim.geometry import build
    from glassnav.sim.library import builtin
    from glassnav.sim.radar import reflectors
    from glassnav.sim.simulate import Rig

    scene = builtin("pane_room")
    rig = Rig.for_scene(scene)

    def strongest(dx, dy):
        def shift(p):
            return (p[0] + dx, p[1] + dy)
        moved = dataclasses.replace(
            scene, walls=tuple(dataclasses.replace(w, start=shift(w.start), end=shift(w.end)) for w in scene.walls),
            glass=tuple(dataclasses.replace(g, start=shift(g.start), end=shift(g.end)) for g in scene.glass))
        world_from_radar = from_xy_yaw(0.5 + dx, dy, 0.0) @ rig.base_from_camera @ rig.camera_from_radar
        spec = [r for r in reflectors(build(moved), world_from_radar, rig.radar) if r.kind == "specular"]
        return sorted((round(r.range_m, 2), round(r.amplitude, -1)) for r in spec if r.amplitude > 100)

    here = strongest(0, 0)
    assert [r for r, _ in here] == [2.5, 5.5]  # the pane and the wall behind it
    assert strongest(-1500, -1500) == here
