"""A RealSense D455 colour + aligned depth camera, rendered by ray casting a scene's geometry.

One ray per pixel centre, ``d_camera = ((u - cx) / fx, (v - cy) / fy, 1)``, so a cast's t is z-depth.
Casts per frame: every pixel on ``full``; glass pixels again on ``full`` from 1 mm past the pane
(what is behind it, a mirror included) and, where that is a second pane or nothing, on ``opaque``
from the camera (through every pane); then one cast on ``full`` of the mirrored rays of the glass
and mirror pixels and of mirrors seen through glass. Only pane pixels are cast more than once.
A pane or frame lying in a wall's plane (a mirror hung on a wall) takes the hits on the wall
within its rectangle, which the ray caster would otherwise share out at random between the two:
a pane there is a window through the wall (on ``opaque`` too, rays go on past the wall within
it); a mirror reflects on the side the scene is seen from (``SceneGeometry.interior_xy``) and
shows the wall's back to the other side. A free-standing mirror reflects on both sides.

RGB, in linear radiance (a white diffuse surface in daylight is about 1):

- Albedo: procedural, per material, in each surface's own metres,
  box-filtered to the pixel footprint so distant brick and tiles do not alias. Base colours and
  texture offsets vary per element (+-15 % brightness, +-5 % hue) from ``texture_seed`` alone.
- Light (:data:`LIGHT_LEVELS`): ambient irradiance (x (0.9 + 0.1 n_z)) plus ceiling lamps on a
  3 m world grid (offset 1.5 m, hanging 1 cm below the ceiling), each a downward Lambertian
  emitter: irradiance ``lamp * cos_surface * cos_lamp / (d^2 + 0.5^2 m^2)``, no shadows. It is
  baked once per geometry into light maps (0.15 m cells, both sides of every surface, bilinear).
  Lamp diffusers are emissive 0.6 m squares in the ceiling, so their reflections are highlights.
  Rays that leave the scene (through windows, over walls) see ``outside``, sky-blue.
- Glass: ``tint * (1 - F) * behind + F * reflected``, Schlick's Fresnel with n = 1.5 (R0 = 0.04),
  F = R0 + (1 - R0)(1 - cos i)^5; frames and mullions are the geometry's opaque metal surfaces.
  Mirrors: 0.9 * reflected. One bounce: a reflected ray that meets another pane sees it as dark
  grey (albedo 0.1). Behind two panes: both tints, neither the second's reflection nor a mirror.
- Glare ('glare' only): a sun lobe at azimuth 30 deg, elevation 20 deg (Gaussian sigma 4 deg
  plus a 15 deg halo at 10 %, peak radiance 30) seen by rays that leave the scene and added to
  every glass and mirror reflection (sun through the windows falls on the panes, unoccluded),
  and diffusers 4x as bright as in daylight, both far past saturation.
- Sensor: partial auto-exposure: the multiplier from radiance to full scale is
  (0.18 / mean luminance) ** 0.8 (each pixel clipped at 1.5 for the mean), made of exposure time
  up to 4x and then gain up to 4x, so it makes up 80 % of a change in light (in log) and stops
  at 16x: frames get darker from daylight to dark, and noisier as the gain rises.
  Bloom: the over-exposed signal, blurred (sigma 2 % of the width) at half strength, added
  before clipping. Noise in electrons: full well 9000 e-, shot noise sqrt(N) and 3 e- read noise,
  both amplified by the gain; then clip, gamma 1/2.2, 8 bit. A clear pane in daylight darkens
  red by about 3.5 DN against 1.3 DN of noise (and shows reflections); in 'dark' (ambient 1/20000
  of daylight, lamps off; mean 6 DN) by about 0.2 DN against 6.4 DN, so glass is hard to see in RGB
  alone. (An earlier 'dark' of 1/400 of daylight left 1.4 DN against 3.5 DN, and networks still
  found the glass: averaged over a pane, that is plenty.)

Depth, a D455 (active IR stereo, so independent of the lighting):

- Glass pixels give the z-depth of the opaque surface behind the pane (stereo matches the texture
  seen through it), never the pane's; mirrors give the z-depth of the mirrored path
  (t_pane + t_reflected, the virtual image), both measured from the same rays.
- Both drop to 0 in spatially coherent patches: a smooth Gaussian field (bicubic from a grid of
  one node per 1/16 of the image width, fresh each frame) above 0.43 sigma: about a third.
- Holes at depth discontinuities: between neighbours on different surfaces whose depths differ by
  more than 4 %, the farther pixel, and one more beyond it where they differ by more than 20 %.
- Noise: Gaussian per pixel, sigma = 0.005 m^-1 * z^2 (2 % at 4 m, the D455's RMS error).
- 0 outside [min_depth_m, max_depth_m] (tested after noise and quantisation); uint16 in
  ``depth_scale_m`` units.

Known limit: a mirror's reflected ray ends on the first surface it meets, glass included, so where
a mirror shows a pane its depth is the pane's virtual depth; a D455 would match what lies behind the
pane (or nothing). Fixing it changes every dataset with mirrors facing glass, and with them every
model figure, so it waits for the next regeneration of the training data.

Deterministic: textures and light maps depend only on the geometry and ``texture_seed``; noise
only on ``rng``, drawn in a fixed order (RGB noise, depth noise, dropout field).
"""

from __future__ import annotations

import functools
import math
import weakref
from dataclasses import dataclass

import numpy as np

from glassnav.config import CameraConfig
from glassnav.sim.textures import albedo
from glassnav.sim.geometry import BOX, CEILING, FRAME, GLASS, MIRROR, WALL, SceneGeometry, Surfaces


@dataclass(frozen=True)
class CameraFrame:
    rgb: np.ndarray  # uint8 (H, W, 3) RGB
    depth: np.ndarray  # uint16 (H, W), units of camera.depth_scale_m, 0 = no depth
    glass_mask: np.ndarray  # bool (H, W): first surface hit is GLASS or MIRROR
    true_depth_m: np.ndarray  # float32 (H, W): z-depth of the first surface hit (glass included), inf = miss


@dataclass(frozen=True)
class LightLevel:
    """One lighting condition, in radiance units where a white diffuse surface in daylight is ~1."""

    ambient: float  # irradiance on every surface
    lamp: float  # power of each ceiling lamp: irradiance lamp / (1 + 0.5^2) = 0.8 lamp at 1 m straight below
    panel: float  # radiance of a lamp diffuser, seen directly or reflected
    outside: float  # radiance beyond the scene (sky through windows)
    sun: float = 0.0  # peak radiance of the glare lobe


#: daylight: bright ambient through windows, lamps on. indoor: the lamps dominate, evening outside.
#: dim: lamps at a tenth, dusk. dark: lamps off at night, 1/20000 of daylight (about 0.05 lux against
#: 1000 lux of daylight indoors: a room lit only by a distant street lamp). glare: daylight plus a
#: low sun and diffusers bright enough to saturate in reflections.
LIGHT_LEVELS = {
    "daylight": LightLevel(ambient=0.8, lamp=0.3, panel=1.5, outside=1.3),
    "indoor": LightLevel(ambient=0.12, lamp=1.0, panel=3.0, outside=0.15),
    "dim": LightLevel(ambient=0.015, lamp=0.1, panel=0.4, outside=0.02),
    "dark": LightLevel(ambient=4e-5, lamp=0.0, panel=0.0, outside=4e-5),
    "glare": LightLevel(ambient=0.8, lamp=0.3, panel=6.0, outside=1.5, sun=30.0),
}

R0, MIRROR_R = 0.04, 0.9
_EL, _AZ = math.radians(20.0), math.radians(30.0)
SUN_DIR = np.array([math.cos(_EL) * math.cos(_AZ), math.cos(_EL) * math.sin(_AZ), math.sin(_EL)])
SUN_SIGMA_RAD, HALO_SIGMA_RAD, HALO = math.radians(4.0), math.radians(15.0), 0.1
LAMP_SPACING_M, LAMP_HALF_M, LAMP_SOFT_M, LAMP_REACH_M, LIGHTMAP_CELL_M = 3.0, 0.3, 0.5, (6.0, 9.0), 0.15
AE_TARGET, AE_STRENGTH, AE_CLIP, MAX_EXPOSURE, MAX_GAIN = 0.18, 0.8, 1.5, 4.0, 4.0
FULL_WELL_E, READ_NOISE_E, BLOOM, BLOOM_SIGMA = 9000.0, 3.0, 0.5, 0.02
DEPTH_SIGMA_PER_M, DROPOUT_Z, DROPOUT_CELLS, EDGE_REL, EDGE_WIDE_REL = 0.005, 0.4307, 16, 0.04, 0.20
REFLECT_OFFSET_M = 1e-3
SKY_RGB, LAMP_RGB = np.array([0.80, 0.90, 1.00]), np.array([1.00, 0.97, 0.90])
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


def render(geometry: SceneGeometry, camera: CameraConfig, world_from_camera: np.ndarray,
           lighting: "str | LightLevel", rng: np.random.Generator, texture_seed: int = 0) -> CameraFrame:
    """RGB, D455 depth, glass mask and true z-depth of one view; see the module docstring for the model.
    ``lighting``: a name of :data:`LIGHT_LEVELS` or a :class:`LightLevel` of one's own."""
    if not isinstance(lighting, LightLevel) and lighting not in LIGHT_LEVELS:
        raise ValueError(f"lighting: expected one of {sorted(LIGHT_LEVELS)} or a LightLevel, got {lighting!r}")
    level = lighting if isinstance(lighting, LightLevel) else LIGHT_LEVELS[lighting]
    baked = _baked(geometry)
    h, w, n = camera.height, camera.width, camera.height * camera.width
    pose = np.asarray(world_from_camera, np.float64)
    eye = pose[:3, 3]
    dirs_camera, dir_norm = _pixel_dirs(w, h, camera.fx, camera.fy, camera.cx, camera.cy)
    dirs = pose[:3, :3].astype(np.float32) @ dirs_camera  # (3, N) world; camera z = 1, so t is z-depth
    px_rad = 1.0 / max(camera.fx, camera.fy)
    t, sid = _cast(geometry, baked, eye, dirs, "full")
    kind = baked.kind[sid]  # sid -1 (miss) reads the trailing -1
    is_glass, is_mirror = kind == GLASS, kind == MIRROR
    is_pane = is_glass | is_mirror
    gl, pane = np.flatnonzero(is_glass), np.flatnonzero(is_pane)

    # What the camera sees along its own rays: past a clear pane, the next surface; past a second
    # pane, the first opaque surface (through every pane, with both tints). Rays that leave the
    # scene past a pane are cast again from the camera: 1 mm past a pane's bottom edge can be below the floor.
    t_seen, sid_seen = t.copy(), sid.copy()
    tint = np.take(baked.tint, sid[gl], axis=1)
    if len(gl):
        d_gl = np.take(dirs, gl, axis=1)
        start = t[gl] + REFLECT_OFFSET_M / dir_norm[gl]
        t_next, sid_next = _cast(geometry, baked, eye[:, None] + start * d_gl, d_gl, "full")
        t_seen[gl], sid_seen[gl] = start + t_next, sid_next
        second = baked.kind[sid_next] == GLASS
        tint[:, second] *= np.take(baked.tint, sid_next[second], axis=1)
        again = np.flatnonzero(second | (sid_next < 0))
        if len(again):
            t_seen[gl[again]], sid_seen[gl[again]] = _cast(geometry, baked, eye, np.take(d_gl, again, axis=1), "opaque")
    radiance = _radiance(baked, geometry.surfaces, level, eye[:, None], dirs, dir_norm, t_seen, sid_seen,
                         dir_norm * t_seen, px_rad, texture_seed)

    # What each pane the camera meets reflects, and what mirrors seen through a pane reflect: one
    # bounce, cast from just off the surface. A D455 matches a mirror's virtual image: depth along the path.
    through = gl[baked.kind[sid_seen[gl]] == MIRROR]
    bounce = np.concatenate([pane, through])
    if len(bounce):
        t_bounce = np.concatenate([t[pane], t_seen[through]])
        d_b, norm_b = np.take(dirs, bounce, axis=1), dir_norm[bounce]
        normal = np.take(baked.table[:3], np.concatenate([sid[pane], sid_seen[through]]), axis=1)
        d_dot_n = np.einsum("ij,ij->j", d_b, normal)
        refl = d_b - 2.0 * d_dot_n * normal  # as long as d_b, so t_refl is in z units too
        refl_origin = eye[:, None] + t_bounce * d_b - (np.sign(d_dot_n) * REFLECT_OFFSET_M) * normal
        t_refl, sid_refl = _cast(geometry, baked, refl_origin, refl, "full")
        l_refl = _radiance(baked, geometry.surfaces, level, refl_origin, refl, norm_b, t_refl, sid_refl,
                           norm_b * (t_bounce + t_refl), px_rad, texture_seed)
        if level.sun > 0:  # sunlight through the windows falls on every pane (misses already have it)
            lit = np.flatnonzero(sid_refl >= 0)
            l_refl[:, lit] += _sun(np.take(refl, lit, axis=1) / norm_b[lit], level)
        mirrored = np.concatenate([~is_glass[pane], np.ones(len(through), bool)])
        mirror_px = bounce[mirrored]
        radiance[:, mirror_px] = MIRROR_R * l_refl[:, mirrored]
        t_seen[mirror_px] = t_bounce[mirrored] + t_refl[mirrored]
        sid_seen[mirror_px] = np.where(sid_refl[mirrored] >= 0, sid_refl[mirrored] + len(baked.kind), -1)
        front = np.flatnonzero(is_glass[pane])  # == the order of gl
        cos_i = np.abs(d_dot_n[front]) / norm_b[front]
        fresnel = (R0 + (1.0 - R0) * (1.0 - cos_i) ** 5).astype(np.float32)
        radiance[:, gl] = tint * (1.0 - fresnel) * np.take(radiance, gl, axis=1) + fresnel * l_refl[:, front]
    rgb = _expose(radiance.reshape(3, h, w), rng)

    # Depth: what the stereo pair matches (t_seen), then D455 noise, dropouts, edge holes and range.
    z = np.where(sid_seen >= 0, t_seen, np.inf)
    finite = np.isfinite(z)
    z_noisy = np.where(finite, z, 0.0)
    z_noisy += DEPTH_SIGMA_PER_M * z_noisy ** 2 * rng.standard_normal(n, dtype=np.float32)
    dropout = is_pane & (_smooth_field(h, w, rng).ravel() > DROPOUT_Z)
    q = np.rint(z_noisy / camera.depth_scale_m)
    q_m = q * camera.depth_scale_m
    valid = finite & ~dropout & ~_edge_holes(z.reshape(h, w), sid_seen.reshape(h, w)).ravel()
    valid &= (q_m >= camera.min_depth_m) & (q_m <= camera.max_depth_m) & (q <= np.iinfo(np.uint16).max)
    depth = np.where(valid, q, 0).astype(np.uint16).reshape(h, w)
    true_depth = np.where(sid >= 0, t, np.inf).astype(np.float32).reshape(h, w)
    return CameraFrame(rgb, depth, is_pane.reshape(h, w), true_depth)


def cast(geometry: SceneGeometry, origins: np.ndarray, dirs: np.ndarray, which: str = "full") -> tuple[np.ndarray, np.ndarray]:
    """What the camera's rays meet: origins (3,) or (3, N), dirs (3, N); t in units of |dirs| and the
    surface id, a wall lying under a pane or mirror settled as the renderer settles it (:func:`_cast`)."""
    return _cast(geometry, _baked(geometry), origins, dirs, which)


def _cast(geometry: SceneGeometry, baked: "_Baked", origins: np.ndarray, dirs: np.ndarray,
          which: str) -> tuple[np.ndarray, np.ndarray]:
    """geometry.cast of rays in the (3,) or (3, N) layout used here (contiguous float32 (N, 3) casts
    fastest), with hits on a wall given to a pane or frame lying on it (see _coplanar)."""
    origins = np.asarray(origins, np.float32)
    o = np.broadcast_to(origins, (dirs.shape[1], 3)) if origins.ndim == 1 else np.ascontiguousarray(origins.T)
    d = np.ascontiguousarray(dirs.T, np.float32)
    t, sid = geometry.cast(o, d, which)
    surf = geometry.surfaces
    if which == "opaque":  # a pane in a wall's plane is a window through it: go on past the wall
        windows = [(host, part) for host, part, _ in baked.coplanar if baked.kind[part] == GLASS]
        for _ in range(4 if windows else 0):
            through = np.zeros(len(t), bool)
            for host, part in windows:
                on_host = np.flatnonzero(sid == host)
                through[on_host[_inside(surf, part, o[on_host] + t[on_host, None] * d[on_host])]] = True
            if not through.any():
                break
            k = np.flatnonzero(through)
            start = t[k] + REFLECT_OFFSET_M / np.linalg.norm(d[k], axis=1)
            t_next, sid[k] = geometry.cast(o[k] + start[:, None] * d[k], d[k], "opaque")
            t[k] = start + t_next
    for host, part, front in baked.coplanar:
        if which == "opaque" and baked.kind[part] in (GLASS, MIRROR):
            continue
        on_host = np.flatnonzero(sid == host)
        if len(on_host):
            p = o[on_host] + t[on_host, None] * d[on_host]
            sid[on_host[_inside(surf, part, p)]] = part
        if front:  # a hung mirror seen from behind is the wall's back
            on_part = np.flatnonzero(sid == part)
            behind = on_part[(d[on_part] @ surf.normal[part]) * front > 0]
            sid[behind] = host
    return t, sid


def _inside(surf: Surfaces, s: int, points: np.ndarray) -> np.ndarray:
    """(N,) bool: points (N, 3) on the plane of surface s lie within its rectangle."""
    rel = points - surf.origin[s]
    a, b = rel @ surf.u[s] / (surf.u[s] @ surf.u[s]), rel @ surf.v[s] / (surf.v[s] @ surf.v[s])
    return (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)


@functools.lru_cache(maxsize=8)
def _pixel_dirs(w: int, h: int, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """(3, H * W) camera-frame rays through pixel centres (z = 1, row-major) and their lengths; read-only."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    dirs = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)]).reshape(3, -1)
    norm = np.sqrt((dirs ** 2).sum(axis=0)).astype(np.float32)
    dirs = dirs.astype(np.float32)
    dirs.flags.writeable = norm.flags.writeable = False
    return dirs, norm


# ---- what the scene looks like ---------------------------------------------------------------------
@dataclass(frozen=True)
class _Baked:
    """Per-geometry tables, one column per surface, and the light maps."""

    kind: np.ndarray  # (S + 1,) with -1 last, so that sid -1 (a miss) reads -1
    table: np.ndarray  # (_ROWS, S) float32, rows below
    tint: np.ndarray  # (3, S) float32
    lightmap: np.ndarray  # (total,) float32 lamp irradiance per unit lamp power, both sides of every surface
    coplanar: tuple[tuple[int, int, float], ...]  # (wall, pane or frame lying on it, front), see _coplanar


# Rows of _Baked.table: normal (3); light-map coordinates in cells are p . A - A0 and p . B - B0
# (A = unit u * cells along u / |u|, likewise B for v); metres per cell along u and v; cells along u
# and v; start of the front (normal side) and back maps in _Baked.lightmap.
_N, _A, _A0, _B, _B0, _CELL, _SIZE, _START = 0, 3, 6, 7, 10, 11, 13, 15
_ROWS = 17

_BAKED: dict[int, tuple[weakref.ref, _Baked]] = {}


def _baked(geometry: SceneGeometry) -> _Baked:
    """The geometry's tables and light maps, computed once per geometry object."""
    key = id(geometry)
    if key in _BAKED and _BAKED[key][0]() is geometry:
        return _BAKED[key][1]
    baked = _bake(geometry.surfaces, geometry.interior_xy)
    _BAKED[key] = (weakref.ref(geometry), baked)
    weakref.finalize(geometry, _BAKED.pop, key, None)
    return baked


def _lamps(surf: Surfaces) -> np.ndarray:
    """(L, 3) lamp positions: the 3 m world grid over the ceiling, 1 cm below it."""
    ceiling = np.flatnonzero(surf.kind == CEILING)
    if len(ceiling) == 0:
        return np.zeros((0, 3))
    c = ceiling[0]
    corners = surf.origin[c] + np.array([[0, 0], [1, 0], [0, 1], [1, 1]]) @ np.stack([surf.u[c], surf.v[c]])
    lo, hi = corners[:, :2].min(axis=0), corners[:, :2].max(axis=0)
    first = np.ceil((lo - LAMP_SPACING_M / 2) / LAMP_SPACING_M)
    last = np.floor((hi - LAMP_SPACING_M / 2) / LAMP_SPACING_M)
    gx, gy = np.meshgrid(np.arange(first[0], last[0] + 1), np.arange(first[1], last[1] + 1))
    xy = np.stack([gx.ravel(), gy.ravel()], axis=1) * LAMP_SPACING_M + LAMP_SPACING_M / 2
    return np.concatenate([xy, np.full((len(xy), 1), corners[0, 2] - 0.01)], axis=1)


def _bake(surf: Surfaces, interior_xy: np.ndarray | None = None) -> _Baked:
    lamps = _lamps(surf)
    length = np.stack([np.linalg.norm(surf.u, axis=1), np.linalg.norm(surf.v, axis=1)])
    unit_u, unit_v = surf.u / length[0, :, None], surf.v / length[1, :, None]
    cells = np.maximum(np.ceil(length / LIGHTMAP_CELL_M) + 1, 2)
    size = cells[0] * cells[1]
    start = np.concatenate([[0], np.cumsum(2 * size)[:-1]]) + np.array([[0], [1]]) * size
    maps = [_bake_surface(surf.origin[s], surf.u[s], surf.v[s], surf.normal[s], cells[:, s].astype(int), lamps)
            for s in range(len(surf))]
    per_cell = (cells - 1) / length  # light-map cells per metre along u and v
    a, b = unit_u * per_cell[0, :, None], unit_v * per_cell[1, :, None]
    table = np.concatenate([surf.normal.T, a.T, (surf.origin * a).sum(1)[None], b.T, (surf.origin * b).sum(1)[None],
                            1.0 / per_cell, cells, start]).astype(np.float32)
    return _Baked(np.append(surf.kind, -1), table, surf.tint.T.astype(np.float32),
                  np.concatenate([m for pair in maps for m in pair]).astype(np.float32), _coplanar(surf, interior_xy))


def _coplanar(surf: Surfaces, interior_xy: np.ndarray | None = None,
              tol_m: float = 1e-3) -> tuple[tuple[int, int, float], ...]:
    """(wall or box face, pane or frame, front) triples in one plane that overlap, e.g. a mirror
    hung on a wall.

    The ray caster picks either of two coplanar triangles at random, so such a mirror shows as
    speckle (or one of its two triangles); a hit on the wall within the pane is the pane's. front:
    for a mirror, +1 or -1, the side of its normal that faces ``interior_xy`` (the one it reflects
    on); 0 for panes, frames, or without ``interior_xy``.
    """
    parts = np.flatnonzero(np.isin(surf.kind, (GLASS, MIRROR, FRAME)))
    hosts = np.flatnonzero(np.isin(surf.kind, (WALL, BOX)))
    triples = []
    for part in parts:
        centre = surf.origin[part] + 0.5 * (surf.u[part] + surf.v[part])
        parallel = np.abs(surf.normal[hosts] @ surf.normal[part]) > 1 - 1e-6
        offset = np.abs(np.einsum("ij,ij->i", surf.normal[hosts], centre - surf.origin[hosts]))
        front = 0.0
        if surf.kind[part] == MIRROR and interior_xy is not None:
            side = float(surf.normal[part, :2] @ (np.asarray(interior_xy, float) - centre[:2]))
            front = 1.0 if side >= 0 else -1.0
        for host in hosts[parallel & (offset < tol_m)]:
            if _inside(surf, host, centre[None])[0]:
                triples.append((int(host), int(part), front))
    return tuple(triples)


def _bake_surface(origin, u, v, normal, cells, lamps, tile: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Lamp irradiance per unit power on the front (normal) and back side, (cells_u * cells_v,) each,
    in tiles of cells so that memory stays bounded and each tile only meets the lamps within reach."""
    front, back = np.zeros((cells[0], cells[1])), np.zeros((cells[0], cells[1]))
    au, bv = np.linspace(0, 1, cells[0]), np.linspace(0, 1, cells[1])
    for i in range(0, cells[0], tile):
        for j in range(0, cells[1], tile):
            p = origin + au[i:i + tile, None, None] * u + bv[None, j:j + tile, None] * v  # (ti, tj, 3)
            flat = p.reshape(-1, 3)
            centre = flat.mean(axis=0)
            reach = LAMP_REACH_M[1] + np.linalg.norm(flat - centre, axis=1).max()
            near = lamps[np.linalg.norm(lamps - centre, axis=1) < reach]
            to_lamp = near[None, None] - p[:, :, None]  # (ti, tj, L, 3)
            d2 = (to_lamp ** 2).sum(axis=3)
            # cos at the surface x cos at the (downward) lamp / softened d^2 (both cosines' 1/d folded in),
            # faded out between the two reach radii so that far lamps can be skipped without a seam.
            fade = np.clip((LAMP_REACH_M[1] - np.sqrt(d2)) / (LAMP_REACH_M[1] - LAMP_REACH_M[0]), 0.0, 1.0)
            kernel = fade * fade * (3 - 2 * fade) * np.maximum(to_lamp[..., 2], 0) / (
                np.maximum(d2, 1e-6) * (d2 + LAMP_SOFT_M ** 2))
            n_dot = to_lamp @ normal
            front[i:i + tile, j:j + tile] = (np.maximum(n_dot, 0) * kernel).sum(axis=2)
            back[i:i + tile, j:j + tile] = (np.maximum(-n_dot, 0) * kernel).sum(axis=2)
    return front.ravel(), back.ravel()


def _radiance(baked: _Baked, surf: Surfaces, level: LightLevel, origin: np.ndarray, dirs: np.ndarray,
              dir_norm: np.ndarray, t: np.ndarray, sid: np.ndarray, path_m: np.ndarray, px_rad: float,
              texture_seed: int) -> np.ndarray:
    """(3, N) float32 radiance arriving along rays origin (3, 1 or N) m + t (N,) * dirs (3, N), with
    |dirs| = dir_norm (N,), hitting surfaces sid (N,) (-1: a miss) path_m (N,) from the camera."""
    hit = sid >= 0
    origin, t = origin.astype(np.float32), t.astype(np.float32)
    if hit.all():
        return _shade(baked, surf, level, origin + t * dirs, dirs, dir_norm, sid, path_m, px_rad, texture_seed)
    out = np.empty(dirs.shape, np.float32)
    miss, hit = np.flatnonzero(~hit), np.flatnonzero(hit)
    out[:, miss] = _outside(np.take(dirs, miss, axis=1) / dir_norm[miss], level)
    if len(hit):
        d = np.take(dirs, hit, axis=1)
        o = origin if origin.shape[1] == 1 else np.take(origin, hit, axis=1)
        out[:, hit] = _shade(baked, surf, level, o + t[hit] * d, d, dir_norm[hit], sid[hit], path_m[hit], px_rad,
                             texture_seed)
    return out


def _shade(baked: _Baked, surf: Surfaces, level: LightLevel, points: np.ndarray, dirs: np.ndarray,
           dir_norm: np.ndarray, sid: np.ndarray, path_m: np.ndarray, px_rad: float, texture_seed: int) -> np.ndarray:
    """(3, M) float32 radiance of opaque surface points (3, M) seen along dirs (3, M): albedo x irradiance."""
    f32 = np.float32
    col = np.take(baked.table, sid, axis=1)  # (_ROWS, M) float32
    points, dirs = points.astype(f32, copy=False), dirs.astype(f32, copy=False)
    normal = col[_N:_N + 3]
    cos_view = np.einsum("ij,ij->j", normal, dirs) / dir_norm.astype(f32)
    back = cos_view > 0  # the ray meets the side opposite the normal
    fu, fv, uv = _surface_coords(col, points)
    irradiance = f32(level.ambient) * (f32(0.9) + f32(0.1) * np.where(back, -normal[2], normal[2]))
    if level.lamp > 0:
        irradiance += f32(level.lamp) * _lightmap(baked.lightmap, col, fu, fv, back)
    footprint_m = path_m.astype(f32) * f32(px_rad) / np.maximum(np.abs(cos_view), f32(0.25))
    shaded = albedo(surf, sid, uv, footprint_m, texture_seed)
    shaded *= irradiance
    if level.panel > 0:
        ceiling = np.flatnonzero(baked.kind[sid] == CEILING)
        offset = np.abs(np.mod(np.take(points[:2], ceiling, axis=1), f32(LAMP_SPACING_M)) - f32(LAMP_SPACING_M / 2))
        shaded[:, ceiling[(offset < LAMP_HALF_M).all(axis=0)]] = (LAMP_RGB * level.panel)[:, None]
    return shaded


def _surface_coords(col: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Light-map coordinates fu, fv (M,) in cells and texture coordinates uv (2, M) in metres along
    u and v (those of Surfaces.local_uv_m, computed in the (3, M) layout, which is far faster here)
    of points (3, M) on the surfaces whose table columns are col (_ROWS, M)."""
    fu = np.einsum("ij,ij->j", points, col[_A:_A + 3]) - col[_A0]
    fv = np.einsum("ij,ij->j", points, col[_B:_B + 3]) - col[_B0]
    return fu, fv, np.stack([fu * col[_CELL], fv * col[_CELL + 1]])


def _lightmap(lightmap: np.ndarray, col: np.ndarray, fu: np.ndarray, fv: np.ndarray, back: np.ndarray) -> np.ndarray:
    """(M,) baked lamp irradiance per unit power at light-map coordinates fu, fv (M,) cells, bilinear,
    from the front or back map by ``back``."""
    fu = np.clip(fu, 0, col[_SIZE] - 1)
    fv = np.clip(fv, 0, col[_SIZE + 1] - 1)
    iu, iv = np.minimum(np.floor(fu), col[_SIZE] - 2), np.minimum(np.floor(fv), col[_SIZE + 1] - 2)
    wu, wv = fu - iu, fv - iv
    nv = col[_SIZE + 1].astype(np.int32)
    i00 = np.where(back, col[_START + 1], col[_START]).astype(np.int32) + iu.astype(np.int32) * nv + iv.astype(np.int32)
    top = np.take(lightmap, i00) * (1 - wv) + np.take(lightmap, i00 + 1) * wv
    i00 += nv
    bottom = np.take(lightmap, i00) * (1 - wv) + np.take(lightmap, i00 + 1) * wv
    return top * (1 - wu) + bottom * wu


def _outside(unit: np.ndarray, level: LightLevel) -> np.ndarray:
    """(3, N) float32 radiance of rays (3, N) that leave the scene: sky, plus the sun where it shines."""
    out = np.broadcast_to((SKY_RGB * level.outside).astype(np.float32)[:, None], unit.shape).copy()
    if level.sun > 0:
        out += _sun(unit, level)
    return out


def _sun(unit: np.ndarray, level: LightLevel) -> np.ndarray:
    """(N,) float32 glare lobe radiance along unit directions (3, N)."""
    angle = np.arccos(np.clip(SUN_DIR @ unit, -1.0, 1.0))
    lobe = np.exp(-0.5 * (angle / SUN_SIGMA_RAD) ** 2) + HALO * np.exp(-0.5 * (angle / HALO_SIGMA_RAD) ** 2)
    return (level.sun * lobe).astype(np.float32)


# ---- the sensor ------------------------------------------------------------------------------------
def _expose(radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """uint8 (H, W, 3) image of linear radiance (3, H, W): auto-exposure, bloom, shot and read noise."""
    import cv2

    metered = radiance[:, ::4, ::4]  # a metering grid, as cameras do: every 4th pixel is plenty
    mean = float(np.minimum(np.tensordot(LUMA, metered, 1), AE_CLIP).mean())
    want = (AE_TARGET / max(mean, 1e-12)) ** AE_STRENGTH
    exposure = min(want, MAX_EXPOSURE)
    gain = float(np.clip(want / exposure, 1.0, MAX_GAIN))
    signal = radiance * np.float32(exposure * gain)  # 1 = full scale
    if signal.max() > 1.0:  # blur at a quarter resolution: the bloom is wide and smooth anyway
        excess = np.maximum(signal - 1.0, 0.0)
        _, h, w = signal.shape
        small = (max(w // 4, 1), max(h // 4, 1))
        for c in range(3):
            blurred = cv2.GaussianBlur(cv2.resize(excess[c], small, interpolation=cv2.INTER_AREA), (0, 0),
                                       BLOOM_SIGMA * small[0])
            signal[c] += BLOOM * cv2.resize(blurred, (w, h), interpolation=cv2.INTER_LINEAR)
    electrons = np.minimum(signal * np.float32(FULL_WELL_E / gain), FULL_WELL_E, out=signal)  # full before the gain
    sigma = np.sqrt(electrons + np.float32(READ_NOISE_E ** 2))
    sigma *= rng.standard_normal(electrons.shape, dtype=np.float32)
    electrons += sigma
    out = np.clip(electrons * np.float32(gain / FULL_WELL_E), 0.0, 1.0) ** np.float32(1.0 / 2.2)
    return np.ascontiguousarray(np.rint(out * 255.0).astype(np.uint8).transpose(1, 2, 0))


def _smooth_field(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """(H, W) smooth Gaussian random field, zero mean and unit standard deviation, correlated over ~W/16 px."""
    import cv2

    cell = max(w / DROPOUT_CELLS, 2.0)
    grid = rng.standard_normal((int(math.ceil(h / cell)) + 3, DROPOUT_CELLS + 3)).astype(np.float32)
    big = cv2.resize(grid, (int(round(grid.shape[1] * cell)), int(round(grid.shape[0] * cell))),
                     interpolation=cv2.INTER_CUBIC)
    field = big[int(cell):int(cell) + h, int(cell):int(cell) + w]
    return (field - field.mean()) / max(float(field.std()), 1e-6)


def _edge_holes(z: np.ndarray, apparent: np.ndarray) -> np.ndarray:
    """(H, W) bool: the far side of depth discontinuities between different surfaces, 1-2 px wide."""
    hole = np.zeros(z.shape, bool)
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            zt, at, ht = (z, apparent, hole) if axis == 0 else (z.T, apparent.T, hole.T)  # views
            a, b = zt[:-1], zt[1:]
            gap, near = np.abs(a - b), np.minimum(a, b)
            jump = (at[:-1] != at[1:]) & (gap > EDGE_REL * near)
            wide = jump & (gap > EDGE_WIDE_REL * near)
            ht[1:] |= jump & (b > a)
            ht[:-1] |= jump & (a > b)
            ht[2:] |= (wide & (b > a))[:-1]
            ht[:-2] |= (wide & (a > b))[1:]
    return hole
