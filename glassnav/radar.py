"""A121 range profiles and the reflectors in them.

One A121 frame is complex IQ of shape (sweeps, num_points). :func:`make_profile` averages the
sweeps coherently and takes the magnitude; :func:`find_peaks` turns that profile into the ranges of
reflectors, strongest first, or none at all; :func:`detect` does both. :func:`synthetic_iq` draws
frames of a known scene for tests and the simulator.

Amplitudes are in the sensor's own units; distances in metres from the sensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from glassnav.config import PeakConfig, RadarConfig
from glassnav.errors import ConfigError, InputError

#: Carrier wavelength of the A121 (60.5 GHz), metres.
WAVELENGTH_M = 4.96e-3

# Pure noise in |complex Gaussian| is Rayleigh: median sigma*sqrt(2 ln 2), mean sigma*sqrt(pi/2).
_RAYLEIGH_MEDIAN = math.sqrt(2.0 * math.log(2.0))
_RAYLEIGH_MEAN = math.sqrt(math.pi / 2.0)
_FWHM_TO_SIGMA = 1.0 / (2.0 * math.sqrt(2.0 * math.log(2.0)))

# Synthetic leakage tail, relative to the leakage peak: chosen so that a 10000-unit leakage falls to
# the HWAAS-64 noise level (2.5) near 0.76 m, where Acconeer says PROFILE_4 leakage ends.
_LEAKAGE_TAIL_FRACTION = 0.05
_LEAKAGE_TAIL_LENGTH_M = 0.14

# A reflector's envelope spans several bins, so the larger neighbour of a real peak is at least
# exp(-(bin / width)^2 / 2) of it (0.76 for PROFILE_4 at 6 cm bins). Asking for half of that at the
# threshold rejects most lone noise spikes (false alarms / 10 on white noise) at no loss of detections.
_NEIGHBOUR_FRACTION = 0.5


# eq=False: the fields are arrays, so generated == and hash would fail; identity is what is meant.
@dataclass(frozen=True, eq=False)
class RangeProfile:
    """Amplitude against distance for one frame.

    distances_m: (N,) float64, metres, increasing. amplitude: (N,) float64 >= 0, the magnitude of the
    coherent mean of the frame's sweeps. noise_sigma: per-component noise standard deviation of that
    mean (same units as amplitude), or None when unknown; :func:`find_peaks` then estimates it from
    the profile, which is only right for a profile that is not background-subtracted.
    Both arrays are stored as read-only float64.
    """

    distances_m: np.ndarray
    amplitude: np.ndarray
    noise_sigma: float | None = None

    def __post_init__(self) -> None:
        d = _readonly_float(self.distances_m, "RangeProfile.distances_m")
        a = _readonly_float(self.amplitude, "RangeProfile.amplitude")
        if d.ndim != 1 or d.size == 0 or a.shape != d.shape:
            raise InputError(f"RangeProfile: expected distances_m and amplitude of the same shape (N,), "
                             f"got {d.shape} and {a.shape}")
        if d.size > 1 and not np.all(np.diff(d) > 0):
            raise InputError("RangeProfile.distances_m: must be strictly increasing")
        if np.any(a < 0):
            raise InputError(f"RangeProfile.amplitude: must be >= 0, got min {a.min():.6g}")
        sigma = self.noise_sigma
        if sigma is not None:
            if isinstance(sigma, bool) or not isinstance(sigma, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(sigma) or sigma < 0:
                raise InputError(f"RangeProfile.noise_sigma: expected None or a finite number >= 0, "
                                 f"got {sigma!r}")
            sigma = float(sigma)
        object.__setattr__(self, "distances_m", d)
        object.__setattr__(self, "amplitude", a)
        object.__setattr__(self, "noise_sigma", sigma)


@dataclass(frozen=True)
class RadarPeak:
    """One reflector: range in metres, amplitude in sensor units, SNR in dB over the noise floor."""

    range_m: float
    amplitude: float
    snr_db: float


@dataclass(frozen=True)
class RadarDetection:
    """The reflectors of one frame, strongest first (empty: no reflector), and the profile used.

    ``profile.noise_sigma`` holds the noise sigma the thresholds used, estimated if it was unknown.
    """

    peaks: tuple[RadarPeak, ...]
    profile: RangeProfile

    @property
    def range_m(self) -> float | None:
        """Range of the strongest reflector in metres, or None when there is none."""
        return self.peaks[0].range_m if self.peaks else None


#: Median absolute deviation of Rayleigh noise of unit per-component sigma (that of a Gaussian is 0.674).
RAYLEIGH_MAD = 0.4485


def make_profile(radar: object, config: RadarConfig, background: np.ndarray | None = None,
                 name: str = "radar") -> RangeProfile:
    """Turn one frame into a :class:`RangeProfile` on ``config``'s distances.

    ``radar`` is one of: a RangeProfile (checked against ``config`` and returned as is, or with
    ``background`` subtracted); a real
    amplitude vector (num_points,); one complex sweep (num_points,); complex IQ (sweeps, num_points),
    averaged coherently over the sweeps before the magnitude is taken, which lowers the noise by
    sqrt(sweeps) for a static scene. ``background``: an empty-scene amplitude profile (num_points,),
    ideally the mean of many frames, subtracted from the amplitude (not the complex signal, so it
    needs no phase stability) and clipped at 0. The subtracted profile is no longer Rayleigh noise,
    so its ``noise_sigma`` is the smaller of the frame's own estimate (right where most bins are
    noise; too high where static clutter fills the profile, which is what a background is for) and
    the spread of the frame about the background (MAD; at most 1.5x too high, where the background
    holds strong clutter and the residual is the noise's in-phase part). Raises InputError naming
    ``name`` for a malformed frame, including an all-zero one (dead sensor or lost frame).
    """
    if isinstance(radar, RangeProfile):
        _check_profile_matches(radar, config, name)
        if background is None:
            return radar
        amplitude, sigma = radar.amplitude, radar.noise_sigma
    else:
        amplitude, sigma = _amplitude_of(radar, config.num_points, name), None
    if background is not None:
        bg = _background_of(background, config.num_points)
        residual = amplitude - bg
        if sigma is None:
            own = estimate_noise_sigma(amplitude)
            spread = float(np.median(np.abs(residual - np.median(residual)))) / RAYLEIGH_MAD
            sigma = min(own, spread) if spread > 0 else own
        amplitude = np.maximum(residual, 0.0)
    return RangeProfile(config.distances_m(), amplitude, sigma)


def estimate_noise_sigma(amplitude: np.ndarray) -> float:
    """Per-component noise sigma from amplitudes (K,) that are mostly pure noise.

    The median of Rayleigh noise is sigma * sqrt(2 ln 2); a median ignores the few bins that
    reflectors occupy, where a mean or RMS would not.
    """
    a = np.asarray(amplitude, dtype=np.float64)
    if a.size == 0:
        raise InputError("amplitude: expected at least one value to estimate noise from")
    return float(np.median(a)) / _RAYLEIGH_MEDIAN


def find_peaks(profile: RangeProfile, config: PeakConfig, radar: RadarConfig) -> RadarDetection:
    """Reflectors in ``profile``, strongest first, at most ``config.max_peaks``.

    ``method='argmax'`` is the paper's: the distance of the largest amplitude anywhere, no threshold,
    no interpolation. ``method='robust'``: only [min_range_m, max_range_m]; a peak is a local maximum
    above the threshold (noise_factor * sigma, raised to cfar_factor * the local CFAR mean when
    ``threshold='cfar'``) whose larger neighbour fits an envelope (not a lone spike), refined to
    sub-bin range by a parabola through the log amplitudes of three bins (exact on a Gaussian
    envelope); peaks closer than ``radar.envelope_fwhm_m`` are merged into the stronger. Peak
    centres lie at least one bin inside the range limits. SNR is 20 log10(amplitude / Rayleigh mean
    noise floor), dB. Noise sigma: ``profile.noise_sigma``, else the median estimate over the range.
    """
    if not isinstance(profile, RangeProfile):
        raise InputError(f"profile: expected a RangeProfile (see make_profile), got {type(profile).__name__}")
    if profile.amplitude.size != radar.num_points:
        raise InputError(f"profile: expected {radar.num_points} points (radar.num_points), "
                         f"got {profile.amplitude.size}")
    if config.method == "argmax":
        return _argmax(profile)
    if config.method != "robust":
        raise ConfigError(f"peaks.method must be 'robust' or 'argmax', got {config.method!r}")
    if config.threshold not in ("cfar", "noise"):
        raise ConfigError(f"peaks.threshold must be 'cfar' or 'noise', got {config.threshold!r}")

    amp, dist = profile.amplitude, profile.distances_m
    valid = dist >= config.min_range_m
    if config.max_range_m is not None:
        valid &= dist <= config.max_range_m
    sigma = profile.noise_sigma
    if sigma is None:
        # Leakage below min_range_m is not noise; keep it out of the estimate when there is a choice.
        sigma = estimate_noise_sigma(amp[valid] if valid.any() else amp)
        profile = replace(profile, noise_sigma=sigma)
    if amp.size < 3 or not valid.any():
        return RadarDetection((), profile)

    threshold = np.full(amp.size, config.noise_factor * sigma)
    if config.threshold == "cfar":
        threshold = np.maximum(threshold, _cfar_threshold(amp, valid, config, radar.bin_m))
    mid = amp[1:-1]
    # Both neighbours must be in range too: the refinement needs them, and a maximum whose neighbour
    # lies in the leakage (or past max_range_m or the profile's end) may be the tail of something out
    # of range. So peak centres start one bin past min_range_m.
    inside = valid[:-2] & valid[1:-1] & valid[2:]
    width = radar.envelope_fwhm_m * _FWHM_TO_SIGMA
    neighbour_ratio = _NEIGHBOUR_FRACTION * math.exp(-0.5 * (radar.bin_m / width) ** 2)
    is_peak = ((mid >= amp[:-2]) & (mid > amp[2:]) & (mid > threshold[1:-1]) & inside
               & (np.maximum(amp[:-2], amp[2:]) > neighbour_ratio * threshold[1:-1]))
    idx = np.flatnonzero(is_peak) + 1
    ranges, heights = _refine_log_parabola(dist, amp, idx)

    kept: list[int] = []
    for k in np.argsort(-heights, kind="stable"):
        if all(abs(ranges[k] - ranges[j]) >= radar.envelope_fwhm_m for j in kept):
            kept.append(int(k))
            if len(kept) == config.max_peaks:
                break
    peaks = tuple(RadarPeak(float(ranges[k]), float(heights[k]), _snr_db(heights[k], sigma)) for k in kept)
    return RadarDetection(peaks, profile)


def detect(radar: object, radar_config: RadarConfig, peak_config: PeakConfig,
           background: np.ndarray | None = None) -> RadarDetection:
    """:func:`make_profile` then :func:`find_peaks`: one frame in, its reflectors out."""
    return find_peaks(make_profile(radar, radar_config, background), peak_config, radar_config)


def synthetic_iq(ranges_m: object, amplitudes: object, config: RadarConfig, noise_sigma: float = 20 / 8,
                 rng: np.random.Generator | int | None = None, sweeps: int | None = None,
                 leakage_amplitude: float = 0.0) -> np.ndarray:
    """A simulated frame, complex128 (sweeps, num_points), of a static scene.

    Each reflector (ranges_m, amplitudes: (K,) or scalars) is a Gaussian envelope of width
    ``config.envelope_fwhm_m`` with phase exp(-j 4 pi r / lambda), the same in every sweep. Leakage,
    if ``leakage_amplitude`` > 0, is a peak at 0 m plus an exponential tail reaching about 0.76 m.
    Noise is complex Gaussian, ``noise_sigma`` per component per sweep. ``sweeps`` defaults to
    ``config.sweeps_per_frame``. Deterministic for a given ``rng`` (Generator or seed); None draws
    fresh entropy.
    """
    r = np.atleast_1d(np.asarray(ranges_m, dtype=np.float64))
    amp = np.atleast_1d(np.asarray(amplitudes, dtype=np.float64))
    if r.ndim != 1 or r.shape != amp.shape:
        raise InputError(f"ranges_m, amplitudes: expected equal shapes (K,), got {r.shape} and {amp.shape}")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(amp)) and np.all(amp >= 0)):
        raise InputError("ranges_m, amplitudes: expected finite values and amplitudes >= 0")
    sweeps = config.sweeps_per_frame if sweeps is None else sweeps
    if isinstance(sweeps, bool) or not isinstance(sweeps, (int, np.integer)) or sweeps < 1:
        raise InputError(f"sweeps: expected an integer >= 1, got {sweeps!r}")
    for label, value in (("noise_sigma", noise_sigma), ("leakage_amplitude", leakage_amplitude)):
        if not (math.isfinite(value) and value >= 0):
            raise InputError(f"{label}: expected a finite number >= 0, got {value!r}")
    rng = np.random.default_rng(rng)

    d = config.distances_m()
    width = config.envelope_fwhm_m * _FWHM_TO_SIGMA
    envelope = np.exp(-0.5 * ((d[None, :] - r[:, None]) / width) ** 2)  # (K, N)
    clean = (amp * np.exp(-4j * np.pi * r / WAVELENGTH_M)) @ envelope  # (N,) complex
    if leakage_amplitude > 0:
        clean = clean + leakage_amplitude * (np.exp(-0.5 * (d / width) ** 2)
                                             + _LEAKAGE_TAIL_FRACTION * np.exp(-d / _LEAKAGE_TAIL_LENGTH_M))
    noise = rng.standard_normal((2, sweeps, d.size))
    return clean[None, :] + noise_sigma * (noise[0] + 1j * noise[1])


def _argmax(profile: RangeProfile) -> RadarDetection:
    amp = profile.amplitude
    sigma = profile.noise_sigma
    if sigma is None:
        sigma = estimate_noise_sigma(amp)
        profile = replace(profile, noise_sigma=sigma)
    i = int(np.argmax(amp))
    if amp[i] <= 0:
        return RadarDetection((), profile)
    peak = RadarPeak(float(profile.distances_m[i]), float(amp[i]), _snr_db(amp[i], sigma))
    return RadarDetection((peak,), profile)


def _cfar_threshold(amp: np.ndarray, valid: np.ndarray, config: PeakConfig, bin_m: float) -> np.ndarray:
    """cfar_factor * mean of the windows on both sides of each bin past a guard, (N,).

    Only valid bins are averaged, so near min_range_m the window becomes one-sided and the leakage
    never raises the threshold; likewise windows end at max_range_m and at the profile's end.
    """
    n = amp.size
    guard = int(round(config.cfar_guard_m / bin_m))
    width = max(1, int(round(config.cfar_window_m / bin_m)))
    csum = np.concatenate(([0.0], np.cumsum(np.where(valid, amp, 0.0))))
    ccount = np.concatenate(([0], np.cumsum(valid)))
    i = np.arange(n)
    # Window [lo, hi) before each bin and after it, clipped to the profile.
    near_lo, near_hi = np.clip(i - guard - width, 0, n), np.clip(i - guard, 0, n)
    far_lo, far_hi = np.minimum(i + guard + 1, n), np.minimum(i + guard + width + 1, n)
    total = csum[near_hi] - csum[near_lo] + csum[far_hi] - csum[far_lo]
    count = ccount[near_hi] - ccount[near_lo] + ccount[far_hi] - ccount[far_lo]
    return config.cfar_factor * np.where(count > 0, total / np.maximum(count, 1), 0.0)


def _refine_log_parabola(dist: np.ndarray, amp: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-bin ranges (K,) and heights (K,) of local maxima at interior indices ``idx`` (K,)."""
    left, centre, right = amp[idx - 1], amp[idx], amp[idx + 1]
    ok = (left > 0) & (right > 0)  # a zero neighbour (clipped background) has no log: keep the bin
    ll = np.log(np.where(ok, left, 1.0))
    lc = np.log(np.where(ok, centre, 1.0))
    lr = np.log(np.where(ok, right, 1.0))
    curvature = ll - 2.0 * lc + lr  # < 0 at a strict maximum, so the division is safe where ok
    delta = np.where(ok, 0.5 * (ll - lr) / np.where(ok, curvature, -1.0), 0.0)
    delta = np.clip(delta, -0.5, 0.5)
    heights = np.where(ok, np.exp(lc - 0.25 * (ll - lr) * delta), centre)
    ranges = dist[idx] + delta * 0.5 * (dist[idx + 1] - dist[idx - 1])
    return ranges, heights


def _snr_db(amplitude: float, sigma: float) -> float:
    floor = sigma * _RAYLEIGH_MEAN
    return math.inf if floor <= 0 else 20.0 * math.log10(float(amplitude) / floor)


def _readonly_float(values: object, where: str) -> np.ndarray:
    arr = np.asarray(values)
    if arr.dtype.kind not in "iuf":
        raise InputError(f"{where}: expected real numbers, got dtype {arr.dtype}")
    if not (arr.dtype == np.float64 and not arr.flags.writeable):
        arr = np.array(arr, dtype=np.float64)
        arr.flags.writeable = False
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{where}: contains NaN or inf")
    return arr


def _check_profile_matches(profile: RangeProfile, config: RadarConfig, name: str) -> None:
    if profile.amplitude.size != config.num_points:
        raise InputError(f"{name}: RangeProfile has {profile.amplitude.size} points, expected "
                         f"{config.num_points} (radar.num_points)")
    # 0.1 mm: a profile built with another base_step_length_m or start_point must not pass.
    if not np.allclose(profile.distances_m, config.distances_m(), rtol=0.0, atol=1e-4):
        raise InputError(f"{name}: RangeProfile distances do not match the radar configuration "
                         "(start_point, step_length, base_step_length_m)")


def _amplitude_of(radar: object, num_points: int, name: str) -> np.ndarray:
    """(num_points,) float64 amplitude of an amplitude vector, a complex sweep or IQ (sweeps, points)."""
    expected = (f"expected an amplitude vector ({num_points},), one complex sweep ({num_points},) or "
                f"complex IQ (sweeps, {num_points})")
    try:
        arr = np.asarray(radar)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name}: {expected}; cannot read it as an array ({exc})") from None
    if arr.dtype.kind not in "iufc":
        raise InputError(f"{name}: {expected}, got dtype {arr.dtype} (a recording's compound "
                         "{real, imag} must be converted to complex first)")
    if arr.ndim not in (1, 2) or (arr.ndim == 2 and arr.dtype.kind != "c"):
        kind = "complex" if arr.dtype.kind == "c" else "real"
        raise InputError(f"{name}: {expected}, got a {arr.ndim}-D {kind} array of shape {arr.shape}")
    if arr.shape[-1] != num_points or arr.shape[0] == 0:
        raise InputError(f"{name}: {expected}, got shape {arr.shape} (radar.num_points is {num_points})")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: contains NaN or inf")
    if not np.any(arr):
        raise InputError(f"{name}: all samples are zero: a dead sensor or a disconnected frame")
    if arr.dtype.kind == "c":
        # Mean before magnitude: coherent averaging keeps a static reflector and cuts the noise.
        mean = arr.astype(np.complex128).mean(axis=0) if arr.ndim == 2 else arr
        return np.abs(mean).astype(np.float64)
    if arr.min() < 0:
        raise InputError(f"{name}: a real input is an amplitude and must be >= 0, got min {arr.min():.6g}; "
                         "pass complex IQ or its magnitude")
    return arr.astype(np.float64)


def _background_of(background: object, num_points: int) -> np.ndarray:
    try:
        bg = np.asarray(background)
    except (TypeError, ValueError):
        bg = np.asarray(None)
    if bg.dtype.kind not in "iuf" or bg.shape != (num_points,):
        raise InputError(f"background: expected a real amplitude profile ({num_points},), "
                         f"got dtype {bg.dtype} and shape {bg.shape}")
    if not np.all(np.isfinite(bg)) or bg.min() < 0:
        raise InputError("background: expected finite amplitudes >= 0")
    return bg.astype(np.float64)
