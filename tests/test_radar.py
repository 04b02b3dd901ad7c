"""Radar profiles and peaks on synthetic A121 frames of known scenes (paper configuration)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from glassnav.config import PeakConfig, RadarConfig
from glassnav.errors import InputError
from glassnav.radar import (WAVELENGTH_M, RadarDetection, RangeProfile, detect, estimate_noise_sigma,
                            find_peaks, make_profile, synthetic_iq)

RADAR = RadarConfig()
ROBUST = PeakConfig()
ARGMAX = PeakConfig(method="argmax")
SIGMA = 20 / 8  # per sweep, per component, HWAAS 64
OFF_GRID_M = [1.0437, 2.3171, 3.0, 4.4444, 5.5555, 7.9012, 10.123]


def test_distances_of_the_paper_configuration():
    profile = make_profile(synthetic_iq([2.0], [100.0], RADAR, rng=0), RADAR)
    d = profile.distances_m
    assert d.shape == (200,) and d.dtype == np.float64
    assert d[0] == pytest.approx(120 * 0.00250227, abs=1e-9)
    assert d[0] == pytest.approx(0.3003, abs=1e-4)
    assert d[-1] == pytest.approx((120 + 199 * 24) * 0.00250227, abs=1e-9)
    assert d[-1] == pytest.approx(12.2511, abs=1e-4)
    assert np.allclose(np.diff(d), 0.06005448) and RADAR.bin_m == pytest.approx(0.060, abs=1e-4)


def test_synthetic_iq_shape_phase_and_determinism():
    iq = synthetic_iq([2.3171], [300.0], RADAR, rng=7)
    assert iq.shape == (3, 200) and iq.dtype == np.complex128
    assert np.array_equal(iq, synthetic_iq([2.3171], [300.0], RADAR, rng=np.random.default_rng(7)))
    assert not np.array_equal(iq, synthetic_iq([2.3171], [300.0], RADAR, rng=8))
    clean = synthetic_iq([2.3171], [300.0], RADAR, noise_sigma=0.0, sweeps=5)
    assert clean.shape == (5, 200) and np.allclose(clean, clean[0])  # static scene: identical sweeps
    i = int(np.argmax(np.abs(clean[0])))
    expected = np.exp(-4j * np.pi * 2.3171 / WAVELENGTH_M)
    assert np.angle(clean[0, i] / expected) == pytest.approx(0.0, abs=1e-9)
    # Half maximum of the envelope lies FWHM / 2 from the reflector.
    d = RADAR.distances_m()
    half = np.abs(synthetic_iq([d[50] + RADAR.envelope_fwhm_m / 2], [1.0], RADAR, noise_sigma=0.0)[0, 50])
    assert half == pytest.approx(0.5, abs=1e-9)


def test_noise_free_reflector_is_exact():
    for r in OFF_GRID_M:
        det = detect(synthetic_iq([r], [300.0], RADAR, noise_sigma=0.0), RADAR, ROBUST)
        assert len(det.peaks) == 1
        assert det.range_m == pytest.approx(r, abs=1e-6)  # log-parabola is exact on a Gaussian
        assert det.peaks[0].amplitude == pytest.approx(300.0, rel=1e-6)
        paper = detect(synthetic_iq([r], [300.0], RADAR, noise_sigma=0.0), RADAR, ARGMAX)
        assert abs(paper.range_m - r) <= RADAR.bin_m / 2 + 1e-9  # argmax: nearest bin, no better
        assert paper.range_m in RADAR.distances_m()


def test_robust_recovers_off_grid_ranges_and_beats_argmax():
    robust_err, argmax_err = [], []
    for r in OFF_GRID_M:
        for seed in range(5):
            iq = synthetic_iq([r], [300.0], RADAR, rng=seed)
            robust_err.append(abs(detect(iq, RADAR, ROBUST).range_m - r))
            argmax_err.append(abs(detect(iq, RADAR, ARGMAX).range_m - r))
    robust_err, argmax_err = np.array(robust_err), np.array(argmax_err)
    assert robust_err.max() < 0.005
    # Noise can tip argmax to the other bin when a reflector sits near a bin's middle: a few mm past
    # half a bin (31.5 mm seen in 400 random draws).
    assert argmax_err.max() <= RADAR.bin_m / 2 + 0.003
    assert argmax_err.mean() > 5 * robust_err.mean()
    assert np.mean(argmax_err > robust_err) > 0.8


def test_snr_matches_the_rayleigh_noise_floor():
    peak = detect(synthetic_iq([3.0], [300.0], RADAR, rng=3), RADAR, ROBUST).peaks[0]
    floor = SIGMA / math.sqrt(3) * math.sqrt(math.pi / 2)
    assert peak.snr_db == pytest.approx(20 * math.log10(300.0 / floor), abs=1.0)


def test_pure_noise_gives_no_reflector():
    robust_hits = argmax_hits = 0
    for seed in range(200):
        iq = synthetic_iq([], [], RADAR, rng=seed)
        robust_hits += len(detect(iq, RADAR, ROBUST).peaks) > 0
        argmax_hits += len(detect(iq, RADAR, ARGMAX).peaks) == 1
    assert robust_hits <= 2  # >= 99 % "no reflector"; expected about 0.03 in 200 frames
    assert argmax_hits == 200


def test_noise_threshold_alone_also_rejects_noise_and_finds_target():
    noise_only = PeakConfig(threshold="noise")
    assert sum(bool(detect(synthetic_iq([], [], RADAR, rng=s), RADAR, noise_only).peaks)
               for s in range(100)) <= 1
    assert detect(synthetic_iq([4.2], [100.0], RADAR, rng=1), RADAR, noise_only).range_m == \
        pytest.approx(4.2, abs=0.005)


def test_leakage_alone_is_no_reflector_but_argmax_takes_it():
    for seed in range(50):
        iq = synthetic_iq([], [], RADAR, rng=seed, leakage_amplitude=10000.0)
        assert detect(iq, RADAR, ROBUST).peaks == ()
        assert detect(iq, RADAR, ARGMAX).range_m == pytest.approx(RADAR.distances_m()[0])


def test_leakage_and_target_at_3m():
    for seed in range(10):
        iq = synthetic_iq([3.0], [100.0], RADAR, rng=seed, leakage_amplitude=10000.0)
        det = detect(iq, RADAR, ROBUST)
        assert len(det.peaks) == 1
        assert det.range_m == pytest.approx(3.0, abs=0.005)


def test_leakage_stays_out_of_the_cfar_window():
    # A weak reflector just past the leakage: a CFAR window reaching into the leakage would hide it.
    for seed in range(10):
        iq = synthetic_iq([1.25], [25.0], RADAR, rng=seed, leakage_amplitude=10000.0)
        assert detect(iq, RADAR, ROBUST).range_m == pytest.approx(1.25, abs=0.03)  # SNR only 23 dB


def test_cfar_raises_the_threshold_beside_a_strong_reflector():
    # The weak reflector is 0.5 m past a strong one, inside its CFAR window: only 'noise' keeps it.
    iq = synthetic_iq([3.0, 3.5], [3000.0, 60.0], RADAR, rng=0)
    assert [round(p.range_m, 1) for p in detect(iq, RADAR, PeakConfig(threshold="noise")).peaks] == [3.0, 3.5]
    assert [round(p.range_m, 1) for p in detect(iq, RADAR, ROBUST).peaks] == [3.0]


def test_two_reflectors_strongest_first():
    det = detect(synthetic_iq([1.5, 4.0], [400.0, 200.0], RADAR, rng=1), RADAR, ROBUST)
    assert [round(p.range_m, 2) for p in det.peaks] == [1.5, 4.0]
    assert det.peaks[0].amplitude > det.peaks[1].amplitude
    det = detect(synthetic_iq([1.5, 4.0], [100.0, 300.0], RADAR, rng=2), RADAR, ROBUST)
    assert [round(p.range_m, 2) for p in det.peaks] == [4.0, 1.5]
    assert det.range_m == pytest.approx(4.0, abs=0.005)


def test_close_reflectors_are_merged_and_max_peaks_holds():
    det = detect(synthetic_iq([3.0, 3.1], [300.0, 200.0], RADAR, rng=4), RADAR, ROBUST)
    assert len(det.peaks) == 1 and abs(det.range_m - 3.0) < 0.1
    ranges = [1.5, 3.0, 4.5, 6.0, 7.5]
    many = synthetic_iq(ranges, [500, 400, 300, 200, 100], RADAR, rng=5)
    assert len(detect(many, RADAR, ROBUST).peaks) == 5
    top2 = detect(many, RADAR, PeakConfig(max_peaks=2)).peaks
    assert [round(p.range_m, 1) for p in top2] == [1.5, 3.0]


def test_maxima_closer_than_an_envelope_width_merge_into_the_stronger():
    def profile_with(bumps):
        a = np.ones(200)
        for i, value in bumps.items():
            a[i] = value
        return RangeProfile(RADAR.distances_m(), a, noise_sigma=1.0)

    close = find_peaks(profile_with({79: 40, 80: 100, 81: 60, 82: 80, 83: 40}), ROBUST, RADAR)
    assert len(close.peaks) == 1
    assert close.peaks[0].range_m == pytest.approx(RADAR.distances_m()[80], abs=0.03)
    apart = find_peaks(profile_with({79: 40, 80: 100, 81: 40, 83: 40, 84: 80, 85: 40}), ROBUST, RADAR)
    assert len(apart.peaks) == 2 and apart.peaks[0].amplitude > apart.peaks[1].amplitude


def test_a_lone_one_bin_spike_is_not_a_reflector():
    # A real envelope spans about three 6 cm bins; a spike with noise-level neighbours is a glitch.
    a = np.ones(200)
    a[80] = 100.0
    assert find_peaks(RangeProfile(RADAR.distances_m(), a, noise_sigma=1.0), ROBUST, RADAR).peaks == ()
    a[79] = a[81] = 40.0
    assert len(find_peaks(RangeProfile(RADAR.distances_m(), a, noise_sigma=1.0), ROBUST, RADAR).peaks) == 1


def test_range_limits():
    iq = synthetic_iq([8.0], [300.0], RADAR, rng=6)
    assert detect(iq, RADAR, PeakConfig(max_range_m=6.0)).peaks == ()
    assert detect(iq, RADAR, PeakConfig(min_range_m=9.0)).peaks == ()
    assert detect(iq, RADAR, PeakConfig(max_range_m=9.0)).range_m == pytest.approx(8.0, abs=0.005)


def test_coherent_averaging_lowers_noise_by_sqrt_sweeps():
    one, three = [], []
    for seed in range(20):
        one.append(detect(synthetic_iq([2.0], [300.0], RADAR, rng=seed, sweeps=1), RADAR, ROBUST)
                   .profile.noise_sigma)
        three.append(detect(synthetic_iq([2.0], [300.0], RADAR, rng=seed, sweeps=3), RADAR, ROBUST)
                     .profile.noise_sigma)
    assert np.mean(one) == pytest.approx(SIGMA, rel=0.05)
    assert np.mean(three) / np.mean(one) == pytest.approx(1 / math.sqrt(3), rel=0.05)


def test_estimate_noise_sigma_on_rayleigh():
    rng = np.random.default_rng(0)
    a = np.abs(rng.normal(0, 1.7, 100_000) + 1j * rng.normal(0, 1.7, 100_000))
    assert estimate_noise_sigma(a) == pytest.approx(1.7, rel=0.01)


def test_background_subtraction_removes_a_static_reflector():
    rng = np.random.default_rng(9)
    background = np.mean([make_profile(synthetic_iq([2.0], [300.0], RADAR, rng=rng), RADAR).amplitude
                          for _ in range(50)], axis=0)
    static = synthetic_iq([2.0], [300.0], RADAR, rng=rng)
    assert detect(static, RADAR, ROBUST).range_m == pytest.approx(2.0, abs=0.005)
    for _ in range(20):
        det = detect(synthetic_iq([2.0], [300.0], RADAR, rng=rng), RADAR, ROBUST, background=background)
        assert det.peaks == ()
        assert det.profile.noise_sigma == pytest.approx(SIGMA / math.sqrt(3), rel=0.2)
    scene = synthetic_iq([2.0, 5.0], [300.0, 80.0], RADAR, rng=rng)
    det = detect(scene, RADAR, ROBUST, background=background)
    assert len(det.peaks) == 1 and det.range_m == pytest.approx(5.0, abs=0.01)
    profile = make_profile(static, RADAR, background=background)
    assert profile.amplitude.min() >= 0.0


def test_background_in_a_cluttered_scene_keeps_the_noise_estimate_near_the_noise():
    """25 static reflectors fill the profile: the frame's own median estimate read 21 (the clutter);
    the spread about the background reads the noise, and a weak pane keeps its SNR."""
    rng = np.random.default_rng(0)
    ranges, amps = np.sort(rng.uniform(2.6, 11.5, 25)), rng.uniform(100, 600, 25)
    background = np.mean([np.abs(synthetic_iq(ranges, amps, RADAR, rng=s).mean(0)) for s in range(100)], axis=0)
    frame = synthetic_iq(np.r_[ranges, 2.03], np.r_[amps, 300.0], RADAR, rng=1000)
    true_sigma = SIGMA / math.sqrt(3)
    assert estimate_noise_sigma(make_profile(frame, RADAR).amplitude) > 10 * true_sigma  # the frame's own estimate
    det = detect(frame, RADAR, ROBUST, background=background)
    assert true_sigma <= det.profile.noise_sigma <= 1.5 * true_sigma
    assert det.range_m == pytest.approx(2.03, abs=0.02) and det.peaks[0].snr_db > 40


def test_input_forms_agree():
    iq = synthetic_iq([2.5], [200.0], RADAR, rng=11)
    from_iq = make_profile(iq, RADAR)
    assert np.allclose(from_iq.amplitude, np.abs(iq.mean(axis=0)))
    assert np.allclose(make_profile(iq.mean(axis=0), RADAR).amplitude, from_iq.amplitude)
    assert np.allclose(make_profile(list(from_iq.amplitude), RADAR).amplitude, from_iq.amplitude)
    assert make_profile(from_iq, RADAR) is from_iq
    assert make_profile(np.arange(200), RADAR).amplitude.dtype == np.float64


def test_profile_is_read_only_and_checked():
    p = make_profile(synthetic_iq([2.5], [200.0], RADAR, rng=0), RADAR)
    with pytest.raises(ValueError):
        p.amplitude[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.noise_sigma = 1.0
    with pytest.raises(InputError, match="radar_frame"):
        make_profile(RangeProfile(np.arange(10.0), np.ones(10)), RADAR, name="radar_frame")
    shifted = RangeProfile(RADAR.distances_m() + 0.01, p.amplitude)
    with pytest.raises(InputError, match="distances"):
        make_profile(shifted, RADAR)
    with pytest.raises(InputError, match="RangeProfile.amplitude"):
        RangeProfile(RADAR.distances_m(), -np.ones(200))
    with pytest.raises(InputError, match="noise_sigma"):
        RangeProfile(RADAR.distances_m(), np.ones(200), noise_sigma=-1.0)


@pytest.mark.parametrize("frame, message", [
    (np.ones(199), "shape"),
    (np.ones((3, 200, 2)), "3-D"),
    (np.ones((3, 200)), "2-D real"),
    (np.full(200, "a"), "dtype"),
    (np.array([np.nan] + [1.0] * 199), "NaN"),
    (np.array([np.inf] + [1.0] * 199), "inf"),
    (np.zeros((3, 200), dtype=np.complex64), "dead sensor"),
    (np.zeros(200), "all samples are zero"),
    (-np.ones(200), ">= 0"),
    (np.ones(200, dtype=bool), "dtype"),
    ("not a frame", "dtype"),
])
def test_bad_frames_raise_input_error_naming_the_argument(frame, message):
    with pytest.raises(InputError, match="radar_frame") as info:
        make_profile(frame, RADAR, name="radar_frame")
    assert message in str(info.value)


def test_bad_background_and_profile_type():
    iq = synthetic_iq([2.5], [200.0], RADAR, rng=0)
    with pytest.raises(InputError, match="background"):
        make_profile(iq, RADAR, background=np.ones(10))
    with pytest.raises(InputError, match="background"):
        make_profile(iq, RADAR, background=np.full(200, np.nan))
    with pytest.raises(InputError, match="profile"):
        find_peaks(np.ones(200), ROBUST, RADAR)


def test_argmax_of_an_empty_profile_is_no_reflector():
    empty = RangeProfile(RADAR.distances_m(), np.zeros(200))
    assert find_peaks(empty, ARGMAX, RADAR).peaks == ()
    assert find_peaks(empty, ROBUST, RADAR).range_m is None


def test_detection_range_property():
    det = detect(synthetic_iq([6.0], [300.0], RADAR, rng=0), RADAR, ROBUST)
    assert isinstance(det, RadarDetection) and det.range_m == det.peaks[0].range_m
    assert RadarDetection((), det.profile).range_m is None


def test_find_peaks_is_fast():
    profile = make_profile(synthetic_iq([1.5, 4.0], [400.0, 200.0], RADAR, rng=0), RADAR)
    for _ in range(20):
        find_peaks(profile, ROBUST, RADAR)
    times = []
    for _ in range(200):
        t0 = time.perf_counter()
        find_peaks(profile, ROBUST, RADAR)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 1e-3
