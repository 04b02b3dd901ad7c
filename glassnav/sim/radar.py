"""Simulated A121 frames: what one 40-degree range-only beam returns from a scene of rectangles.

The model, with its numbers (amplitudes in sensor units at receiver gain 10 unless stated):

- **Beam.** Gaussian in the angle theta off boresight (radar +z). The two-way power pattern falls to
  half at theta = beamwidth / 2 (config.beamwidth_deg = 40: +-20 degrees), so the amplitude pattern is
  ``exp(-2 ln2 (theta / beamwidth)^2)``: 0.71 at 20 degrees, 0.17 at 45, 0.001 at 90.
- **Specular returns of planes** (physical optics, stationary phase). For each rectangle the foot of
  the perpendicular from the radar onto its plane is the only point whose echo adds in phase. Its
  return lies at the perpendicular distance d with amplitude
  ``K * reflectivity * sqrt(1 - roughness^2) * beam(theta_foot) * F / d`` (image theory: a plane
  falls off as 1/d). F is the Fresnel-zone factor of the finite rectangle, one complex Fresnel
  integral per edge pair, ``|E(2 x2 / sqrt(lambda d)) - E(2 x1 / sqrt(lambda d))| / |1 + j|`` with
  x1, x2 the edges' offsets from the foot (lambda = 4.96 mm): about 1 when the foot lies well inside,
  0.5 on an edge, and decaying as the foot moves outside (the edge return, tapered off beyond about
  two Fresnel radii sqrt(lambda d / 2), 8 cm at 2.5 m), so a pane turned away from the radar, whose
  foot falls beside it, is nearly invisible. Coplanar pieces (a pane and its frame bars) share a
  foot and are summed as complex values into one return. Mirrors reflect like metal. Known limit:
  a mirror hung on a wall shares the wall's plane, so its return includes the wall's, and diffuse
  rays inside its rectangle may be credited to the wall (the camera resolves such surfaces, this
  model does not yet; fixing it waits for the next regeneration of the training data, as in
  ``sim.camera``).
- **Diffuse returns of rough surfaces.** A grid of 9 x 9 directions over +-beamwidth in azimuth and
  elevation is cast; a hit on a surface of roughness r > 0 at range R with incidence i gives
  ``K * reflectivity * r * beam(theta) * cos(i) * sqrt(dOmega / pi) / R``. That is a point scatterer
  (amplitude sqrt(RCS) / R^2) of RCS sigma0 * dA, with the patch dA = R^2 dOmega / cos(i) it stands
  for and sigma0 ~ r^2 reflectivity^2 cos^3(i) (a little steeper than Lambert, for fairly smooth
  indoor surfaces): so a beam-filling rough wall falls off as 1/R, like a plane, and its samples add
  in power, not amplitude. Hits are merged per surface and range bin (power sum at the power-weighted
  range) so the result does not depend on the grid density. Glass has r = 0 and gives no diffuse
  return: an oblique wall stays weakly visible, an oblique pane does not.
- **Glass in the path.** Every glass pane crossed multiplies the amplitude by
  GLASS_TRANSMISSION_TWO_WAY = 0.57, the one-way power transmission (the two-way amplitude factor):
  (1 - 0.45^2) = 0.80 for the reflection times 10^(-1.5 / 10) for an assumed 1.5 dB one-way
  absorption (float glass, loss tangent a few 1e-2 at 60 GHz). Mirrors are silvered: 0.1 um of
  silver has a sheet resistance far below 377 ohm, so they transmit nothing. Any other surface in
  front blocks.
- **Scale.** K = AMPLITUDE_SCALE = 6000: a perfect infinite plane at 1 m on boresight. A glass pane at
  1 m gives 2700 (3800 at the paper's gain 13); a metal plane at 0.5 m about 11000, matching the
  Acconeer mock's ~10000 target near 0.5 m.
- **Receiver.** Noise is complex Gaussian, 20 / sqrt(HWAAS) per component per sweep at gain 10 (2.5
  at HWAAS 64); leakage at 0 m is 10000 (the mock). Gain law (assumed, not measured): each
  receiver_gain step is +1 dB on signal, leakage and noise alike, i.e. a factor
  10^((gain - 10) / 20) (1.41 at gain 13), so gain leaves the SNR unchanged and matters through
  saturation: I and Q are rounded and clipped to int16 like the sensor's output.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from glassnav.config import RadarConfig
from glassnav.errors import InputError
from glassnav.geometry import check_rigid
from glassnav.radar import WAVELENGTH_M, synthetic_iq
from glassnav.sim.geometry import GLASS, MATERIAL_IDS, MIRROR, SceneGeometry, Surfaces

#: Amplitude reflection coefficient at normal incidence, by material id (MATERIAL_IDS). Glass,
#: concrete and plaster are the values in the project's A121 notes (reference/acconeer-a121.md). The
#: others are |(sqrt(eps) - 1) / (sqrt(eps) + 1)| for a half-space with roughly the ITU-R P.2040
#: permittivities of brick (~3.8), wood (~2.0), floorboard (~3.7) and ceiling board (~1.5); metal is
#: a conductor, 0.95 to allow for paint and seams. A real slab's value swings with its thickness.
REFLECTIVITY = {
    MATERIAL_IDS["plaster"]: 0.24,
    MATERIAL_IDS["concrete"]: 0.33,
    MATERIAL_IDS["brick"]: 0.32,
    MATERIAL_IDS["wood"]: 0.17,
    MATERIAL_IDS["metal"]: 0.95,
    MATERIAL_IDS["glass"]: 0.45,
    MATERIAL_IDS["floor"]: 0.31,
    MATERIAL_IDS["ceiling"]: 0.10,
}

#: Fraction of the reflected amplitude scattered diffusely, by material id (assumptions). At
#: lambda = 4.96 mm a surface looks rough once its relief passes about lambda / 8 = 0.6 mm: brick
#: (texture, mortar joints) is rough, bare concrete partly, painted plaster and wood a little, metal
#: sheet hardly, float glass not at all. Floors (tile, vinyl, sealed concrete) are smooth and seen
#: at grazing incidence from a robot; a larger value would make floor clutter the nearest return.
ROUGHNESS = {
    MATERIAL_IDS["plaster"]: 0.2,
    MATERIAL_IDS["concrete"]: 0.35,
    MATERIAL_IDS["brick"]: 0.5,
    MATERIAL_IDS["wood"]: 0.25,
    MATERIAL_IDS["metal"]: 0.1,
    MATERIAL_IDS["glass"]: 0.0,
    MATERIAL_IDS["floor"]: 0.05,
    MATERIAL_IDS["ceiling"]: 0.3,
}

#: K: amplitude of a perfect (reflectivity 1) infinite plane 1 m ahead on boresight, at gain 10.
AMPLITUDE_SCALE = 6000.0
#: Assumed one-way absorption of a pane, dB.
GLASS_ABSORPTION_DB = 1.5
#: Two-way amplitude factor of one glass pane crossed (= its one-way power transmission), 0.57.
GLASS_TRANSMISSION_TWO_WAY = ((1.0 - REFLECTIVITY[MATERIAL_IDS["glass"]] ** 2)
                              * 10.0 ** (-GLASS_ABSORPTION_DB / 10.0))
#: Noise per component per sweep at HWAAS 1 and gain 10 (20 / sqrt(HWAAS) in general).
NOISE_SIGMA_HWAAS1 = 20.0
#: Direct leakage at 0 m, gain 10.
LEAKAGE_AMPLITUDE = 10000.0
#: Gain step at which the amplitudes above hold; each step is assumed to be 1 dB.
REFERENCE_GAIN = 10
#: int16 output: I and Q saturate here.
SATURATION = 32767
#: Directions per axis of the diffuse sample grid.
DIFFUSE_GRID = 9

_TABLE_SIZE = max(MATERIAL_IDS.values()) + 1
_REFLECTIVITY = np.array([REFLECTIVITY[i] for i in range(_TABLE_SIZE)])
_ROUGHNESS = np.array([ROUGHNESS[i] for i in range(_TABLE_SIZE)])
_MAX_PANES = 4  # panes a ray may cross; more is not a real building
_BLOCK_EPS_M = 0.01  # a hit this close before the foot is the target itself (coplanar frame, float32)
_STEP_PAST_M = 1e-4  # restart a ray just past the pane it crossed
_MIN_RANGE_M = 0.05  # closer than this a 1/d law means nothing; the leakage hides it anyway
_DROP_OF_NOISE = 0.05  # reflectors below this fraction of the per-sweep noise sigma are left out


@dataclass(frozen=True)
class Reflector:
    """One return: range in metres, amplitude in sensor units (gain applied), surface id, and
    ``kind`` 'specular' (a plane's foot) or 'diffuse' (rough-surface hits merged per range bin)."""

    range_m: float
    amplitude: float
    surface: int
    kind: str


def gain_factor(config: RadarConfig) -> float:
    """Amplitude factor of ``config.receiver_gain`` relative to gain 10: 10^((gain - 10) / 20)."""
    return 10.0 ** ((config.receiver_gain - REFERENCE_GAIN) / 20.0)


def noise_sigma(config: RadarConfig) -> float:
    """Per-component noise sigma of one sweep: 20 / sqrt(HWAAS) times :func:`gain_factor`."""
    return NOISE_SIGMA_HWAAS1 / math.sqrt(config.hwaas) * gain_factor(config)


def beam_pattern(theta_rad: np.ndarray, beamwidth_deg: float) -> np.ndarray:
    """Two-way amplitude pattern at angles (any shape, radians) off boresight; its square is 1/2
    at beamwidth / 2."""
    return np.exp(-2.0 * math.log(2.0) * (np.asarray(theta_rad) / math.radians(beamwidth_deg)) ** 2)


def reflectors(geometry: SceneGeometry, world_from_radar: np.ndarray, config: RadarConfig,
               gain: float = AMPLITUDE_SCALE, *, grid: int = DIFFUSE_GRID) -> list[Reflector]:
    """Every return the radar at ``world_from_radar`` (4x4, boresight +z) sees, nearest first.

    ``gain`` is K (see the module docstring); ``config`` gives the beamwidth, the receiver gain, the
    range kept (up to one envelope past the last point) and, through HWAAS, the level below which
    returns are dropped. ``grid``: diffuse sample directions per axis.
    """
    r, a, s, diffuse = _returns(geometry, world_from_radar, config, gain, grid)
    order = np.argsort(r, kind="stable")
    return [Reflector(float(r[i]), float(a[i]), int(s[i]), "diffuse" if diffuse[i] else "specular")
            for i in order]


def radar_frame(geometry: SceneGeometry, world_from_radar: np.ndarray, config: RadarConfig,
                rng: np.random.Generator) -> np.ndarray:
    """One frame, complex64 (sweeps_per_frame, num_points), integer-valued and clipped to int16.

    The scene's returns (:func:`reflectors`), leakage and noise of ``config``'s HWAAS and gain go
    through :func:`glassnav.radar.synthetic_iq`. Deterministic for a given ``rng`` state.
    """
    r, a, _, _ = _returns(geometry, world_from_radar, config, AMPLITUDE_SCALE, DIFFUSE_GRID)
    g = gain_factor(config)
    iq = synthetic_iq(r, a, config, noise_sigma=noise_sigma(config), rng=rng,
                      leakage_amplitude=LEAKAGE_AMPLITUDE * g)
    # The sensor's ADC and its int16 output saturate; Acconeer flags it (data_saturated).
    lo, hi = -SATURATION - 1, SATURATION
    re = np.clip(np.rint(iq.real), lo, hi)
    im = np.clip(np.rint(iq.imag), lo, hi)
    return (re + 1j * im).astype(np.complex64)


def fresnel(x: np.ndarray) -> np.ndarray:
    """Complex Fresnel integral C(x) + j S(x) of real x (any shape), |error| < 2e-3.

    Abramowitz & Stegun 7.3.32-33 rational approximations of the auxiliary functions; odd in x.
    """
    x = np.asarray(x, dtype=np.float64)
    ax = np.abs(x)
    f = (1.0 + 0.926 * ax) / (2.0 + ax * (1.792 + 3.104 * ax))
    g = 1.0 / (2.0 + ax * (4.142 + ax * (3.492 + 6.670 * ax)))
    phase = 0.5 * np.pi * ax * ax
    c, s = np.cos(phase), np.sin(phase)
    return np.sign(x) * ((0.5 + f * s - g * c) + 1j * (0.5 - f * c - g * s))


def _returns(geometry: SceneGeometry, world_from_radar: np.ndarray, config: RadarConfig, gain: float,
             grid: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(range_m, amplitude, surface, is_diffuse), each (K,): specular returns, then diffuse."""
    pose = check_rigid(world_from_radar, "world_from_radar")
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or grid < 1:
        raise InputError(f"grid: expected an integer >= 1, got {grid!r}")
    scale = gain * gain_factor(config)
    floor = _DROP_OF_NOISE * noise_sigma(config)
    max_range = config.distances_m()[-1] + config.envelope_fwhm_m
    position, boresight = pose[:3, 3], pose[:3, 2]
    srf = geometry.surfaces
    # A mirror reflects like metal but its face is float glass: smooth, no diffuse part.
    reflectivity = _REFLECTIVITY[np.where(srf.kind == MIRROR, MATERIAL_IDS["metal"], srf.material)]
    roughness = np.where(srf.kind == MIRROR, 0.0, _ROUGHNESS[srf.material])

    # Specular: the foot of the perpendicular onto every plane, complex so that coplanar pieces
    # (a pane, its frame bars, the wall around it) can be summed as one plane below.
    signed = ((position - srf.origin) * srf.normal).sum(axis=1)
    dist = np.abs(signed)
    foot = position - signed[:, None] * srf.normal
    near = np.maximum(dist, _MIN_RANGE_M)
    to_foot = (foot - position) / near[:, None]
    theta = np.arccos(np.clip(to_foot @ boresight, -1.0, 1.0))
    spec_amp = (scale * reflectivity * np.sqrt(1.0 - roughness ** 2) * beam_pattern(theta, config.beamwidth_deg)
                / near * _fresnel_factor(srf, foot, near))
    spec = np.flatnonzero((dist >= _MIN_RANGE_M) & (dist <= max_range) & (np.abs(spec_amp) > floor))

    local, solid_angle = _sample_grid(config.beamwidth_deg, int(grid))
    dirs_diffuse = local @ pose[:3, :3].T
    # One walk for both: the specular rays stop just before their foot, the diffuse ones never.
    dirs = np.concatenate([to_foot[spec], dirs_diffuse])
    stop = np.concatenate([dist[spec] - _BLOCK_EPS_M, np.full(len(dirs_diffuse), np.inf)])
    t, sid, transmission = _walk(geometry, position, dirs, stop)
    n = len(spec)

    # Clear when nothing opaque stands before the foot: the hit is the target itself, something
    # coplanar, or (foot outside the rectangle) whatever lies beyond.
    clear = (sid[:n] < 0) | (t[:n] >= stop[:n])
    r_s, a_s, s_s = _merge_coplanar(dist[spec][clear], spec_amp[spec][clear] * transmission[:n][clear],
                                    foot[spec][clear], spec[clear])
    keep_s = a_s > floor

    t_d, s_d, tr_d = t[n:], sid[n:], transmission[n:]
    hit = (s_d >= 0) & (t_d >= _MIN_RANGE_M) & (t_d <= max_range) & (tr_d > 0)
    t_d, s_d, tr_d = t_d[hit], s_d[hit], tr_d[hit]
    cos_inc = np.abs((dirs_diffuse[hit] * srf.normal[s_d]).sum(axis=1))
    beam = beam_pattern(np.arccos(np.clip(local[hit, 2], -1.0, 1.0)), config.beamwidth_deg)
    amp_d = (scale * reflectivity[s_d] * roughness[s_d] * beam * cos_inc * np.sqrt(solid_angle[hit] / np.pi)
             / t_d * tr_d)
    rough = amp_d > 0
    r_d, a_d, s_d = _merge_per_bin(t_d[rough], amp_d[rough], s_d[rough], config.bin_m)
    keep_d = a_d > floor

    ranges = np.concatenate([r_s[keep_s], r_d[keep_d]])
    amps = np.concatenate([a_s[keep_s], a_d[keep_d]])
    surfaces = np.concatenate([s_s[keep_s], s_d[keep_d]]).astype(np.int64)
    is_diffuse = np.concatenate([np.zeros(int(keep_s.sum()), bool), np.ones(int(keep_d.sum()), bool)])
    return ranges, amps, surfaces, is_diffuse


def _fresnel_factor(srf: Surfaces, foot: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(S,) complex Fresnel-zone factor of each finite rectangle for the echo from its foot point.

    The two-way phase at offset x from the foot is 2 pi x^2 / (lambda d), i.e. pi t^2 / 2 with
    t = 2 x / sqrt(lambda d); an infinite plane integrates to (1 + j) per axis, hence the division.
    A foot outside the rectangle is tapered off past about two Fresnel radii sqrt(lambda d / 2):
    this paraxial integral would keep a slow 1/x tail there, but a far edge scatters from its own
    range and angle, which the model leaves out.
    """
    rel = foot - srf.origin
    k = 2.0 / np.sqrt(WAVELENGTH_M * dist)
    taper_m = 2.0 * np.sqrt(WAVELENGTH_M * dist / 2.0)
    factor = np.ones(len(dist), complex)
    for edge in (srf.u, srf.v):
        length = np.linalg.norm(edge, axis=1)
        along = (rel * edge).sum(axis=1) / length  # the foot's offset from the edge at 0, metres
        outside = np.maximum(np.maximum(-along, along - length), 0.0)
        factor *= ((fresnel(k * (length - along)) - fresnel(-k * along)) / (1.0 + 1.0j)
                   * np.exp(-(outside / taper_m) ** 2))
    return factor


def _merge_coplanar(dist: np.ndarray, amp: np.ndarray, foot: np.ndarray,
                    surface: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Complex specular returns (K,) that share a foot point (so a plane) summed into one each.

    Returns range (M,), amplitude (M,) >= 0 and the surface contributing most to each.
    """
    if not dist.size:
        return dist, np.abs(amp), surface
    order = np.argsort(-np.abs(amp), kind="stable")
    dist, amp, foot, surface = dist[order], amp[order], foot[order], surface[order]
    # 1 mm: the same plane gives the same foot to float precision, parallel planes do not. Rows of
    # millimetre coordinates, anywhere in the world (packing them into one int64 overflowed past 1 km).
    mm = np.rint(foot / 1e-3).astype(np.int64)
    _, first, inverse = np.unique(mm, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    total = np.bincount(inverse, amp.real) + 1j * np.bincount(inverse, amp.imag)
    return dist[first], np.abs(total), surface[first]


@functools.lru_cache(maxsize=8)
def _sample_grid(beamwidth_deg: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (n*n, 3) in the radar frame over +-beamwidth and their solid angles (n*n,)."""
    half = math.radians(beamwidth_deg)
    step = 2.0 * half / n
    angles = -half + step * (np.arange(n) + 0.5)  # cell centres, so the cells tile the square
    az, el = np.meshgrid(angles, angles, indexing="xy")
    az, el = az.ravel(), el.ravel()
    dirs = np.stack([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)], axis=1)
    dirs.flags.writeable = False
    solid = np.cos(el) * step * step
    solid.flags.writeable = False
    return dirs, solid


def _walk(geometry: SceneGeometry, origin: np.ndarray, dirs: np.ndarray,
          stop: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Follow unit rays (N, 3) from ``origin`` (3,) through glass panes hit before ``stop`` (N,) m.

    Returns the first other hit: t (N,) metres, surface id (N,), -1 for a miss, and the two-way
    transmission (N,) of the panes crossed (0 when more than _MAX_PANES are).
    """
    kind = geometry.surfaces.kind
    n = len(dirs)
    t_out, sid_out = np.full(n, np.inf), np.full(n, -1, np.int64)
    transmission = np.ones(n)
    active, travelled = np.arange(n), np.zeros(n)
    for _ in range(_MAX_PANES + 1):
        if not active.size:
            break
        t, sid = geometry.cast(origin + dirs[active] * travelled[:, None], dirs[active], "full")
        t = t + travelled
        crossed = (sid >= 0) & (t < stop[active])
        crossed[crossed] = kind[sid[crossed]] == GLASS
        done = active[~crossed]
        t_out[done], sid_out[done] = t[~crossed], sid[~crossed]
        active, travelled = active[crossed], t[crossed] + _STEP_PAST_M
        transmission[active] *= GLASS_TRANSMISSION_TWO_WAY
    transmission[active] = 0.0
    return t_out, sid_out, transmission


def _merge_per_bin(t: np.ndarray, amp: np.ndarray, surface: np.ndarray,
                   bin_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Diffuse hits (K,) merged per (surface, range bin): power-weighted range, root-sum-square amplitude."""
    if not t.size:
        return t, amp, surface
    key = surface * 100000 + np.floor(t / bin_m).astype(np.int64)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    power = amp * amp
    total = np.bincount(inverse, power)
    ranges = np.bincount(inverse, power * t) / total
    return ranges, np.sqrt(total), surface[first]
