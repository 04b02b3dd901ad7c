"""Back-projection of glass pixels at the radar range: 3D obstacle points where depth sees through.

The pane is the plane perpendicular to the radar boresight at d_r, unless the valid depth around the
mask (the window or door frame) fits a plane that agrees with d_r; then that plane is used, which gets
the pane's orientation right when the robot does not face it squarely.

Without a usable d_r (no reflector, one beyond ``framed_max_range_m``, or the radar's echo is the
surface depth sees: a pane at the side of the image, out of the beam) each connected part of the mask may still be placed, by
:func:`framed_panes`: panes stand vertical in frames (posts, sills, walls around a window, door
frames), so the valid depth in a ring around the part, within the obstacle height band, fits the
pane's vertical plane as a line in the horizontal plane. The part is kept only where depth sees past
that plane, as at d_r.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from glassnav.config import CameraConfig, GlassPointsConfig


@dataclass(frozen=True)
class Plane:
    """Points x with normal . x = offset_m, in the camera frame; the normal points away from the camera."""

    normal: np.ndarray  # (3,) unit
    offset_m: float
    source: str  # "boresight" or "frame"


@dataclass(frozen=True)
class GlassPoints:
    points_camera: np.ndarray  # (N, 3) float32, camera frame
    plane: Plane | None  # the (first) pane's plane
    panes: tuple["GlassPoints", ...] = ()  # framed panes: each part's points and plane

    def weights(self, guessed: float) -> np.ndarray:
        """(N,) evidence weight of every point: ``guessed`` on the plane perpendicular to the boresight
        (its orientation is a guess), 1 on fitted, framed or tracked planes."""
        parts = self.panes or (self,)
        return np.concatenate([np.full(len(p.points_camera), guessed if p.plane is not None and
                                       p.plane.source == "boresight" else 1.0, np.float32) for p in parts]
                              + [np.zeros(0, np.float32)])

    def normals_camera(self) -> np.ndarray | None:
        """(N, 3) pane normal of every point (camera frame), or None when there is no plane."""
        if self.panes:
            return np.concatenate([np.broadcast_to(p.plane.normal, (len(p.points_camera), 3)) for p in self.panes])
        return None if self.plane is None else np.broadcast_to(self.plane.normal, (len(self.points_camera), 3))


_SCORE_POINTS = 400  # RANSAC scores its hypotheses on this many points at most

EMPTY = GlassPoints(np.zeros((0, 3), np.float32), None)


def pixel_rays(camera: CameraConfig, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Pixel coordinates -> (N, 3) ray directions with z = 1 in the camera frame."""
    return np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u, dtype=np.float64)],
                    axis=-1)


def boresight_plane(camera_from_radar: np.ndarray, range_m: float) -> Plane:
    normal = camera_from_radar[:3, :3] @ np.array([0.0, 0.0, 1.0])
    point = camera_from_radar[:3, 3] + range_m * normal
    return Plane(normal, float(normal @ point), "boresight")


def fit_plane_ransac(points: np.ndarray, inlier_m: float, rng: np.random.Generator,
                     iterations: int = 64) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC plane fit of (N, 3) points, all hypotheses scored at once. Returns (normal, offset, inliers)."""
    n = len(points)
    if n < 3:
        return None
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = points[idx[:, 0]], points[idx[:, 1]], points[idx[:, 2]]
    normals = np.cross(b - a, c - a)
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-9
    if not ok.any():
        return None
    normals, a = normals[ok] / norms[ok, None], a[ok]
    return _refine_best(points, normals, np.einsum("ij,ij->i", normals, a), inlier_m)


def _refine_best(points: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                 inlier_m: float) -> tuple[np.ndarray, float, np.ndarray] | None:
    """The hypothesis (rows of ``normals``, ``offsets``) with the most inliers, refined by least
    squares on them: (normal, offset, inliers), or None with fewer inliers than the dimension.
    Hypotheses are scored on at most ``_SCORE_POINTS`` evenly spaced points; the inliers are then
    taken from all of them."""
    score = points[:: max(1, -(-len(points) // _SCORE_POINTS))]
    residuals = np.abs(score @ normals.T - offsets)  # (n, K)
    best = int(np.argmax((residuals < inlier_m).sum(axis=0)))
    inliers = np.abs(points @ normals[best] - offsets[best]) < inlier_m
    if inliers.sum() < points.shape[1]:
        return None
    p = points[inliers]
    centroid = p.mean(axis=0)
    normal = np.linalg.svd(p - centroid, full_matrices=False)[2][-1]
    return normal, float(normal @ centroid), inliers


def frame_plane(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig, reference: Plane,
                config: GlassPointsConfig, range_m: float, camera_from_radar: np.ndarray,
                up_camera: np.ndarray | None = None) -> Plane | None:
    """Fit the pane's plane to valid depth in a ring around the mask; None if not consistent with d_r.

    With ``up_camera`` (the world's up in the camera frame) the fit is made vertical: panes stand
    upright, and a ring of floor and frame points tilts a free fit by degrees, which moves glass
    tens of centimetres at the mask's top and bottom. The vertical plane keeps the fit's heading and
    goes through its crossing with the boresight."""
    step = config.pixel_stride
    mask_s = np.ascontiguousarray(mask[::step, ::step])
    k = 2 * math.ceil(config.ring_px / step) + 1  # the ring, on the sampled grid
    ring_s = cv2.dilate(mask_s, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))).astype(bool) & ~mask_s.astype(bool)
    d = depth_m[::step, ::step]
    with np.errstate(invalid="ignore"):
        ring_s &= d > 0
    v, u = np.nonzero(ring_s)
    if len(u) < config.min_frame_points:
        return None
    z = d[v, u].astype(np.float64)
    points = pixel_rays(camera, u * step, v * step) * z[:, None]
    fit = fit_plane_ransac(points, config.plane_inlier_m, np.random.default_rng(0))
    if fit is None:
        return None
    normal, offset, inliers = fit
    if inliers.sum() < config.min_frame_points:
        return None
    if normal @ reference.normal < 0:
        normal, offset = -normal, -offset
    if math.degrees(math.acos(min(1.0, float(normal @ reference.normal)))) > config.max_tilt_deg:
        return None
    # Where does the fitted plane cross the radar boresight? It must be near d_r.
    origin, axis = camera_from_radar[:3, 3], reference.normal
    denom = float(normal @ axis)
    if denom <= 1e-6:
        return None
    crossing_m = (offset - float(normal @ origin)) / denom
    if abs(crossing_m - range_m) > config.plane_consistency_m:
        return None
    if up_camera is not None:
        horizontal = normal - float(normal @ up_camera) * up_camera
        if np.linalg.norm(horizontal) < 1e-6:
            return None
        normal = horizontal / np.linalg.norm(horizontal)
        offset = float(normal @ (origin + crossing_m * axis))
    return Plane(normal, offset, "frame")


def glass_points(mask: np.ndarray, depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                 camera_from_radar: np.ndarray, config: GlassPointsConfig,
                 world_from_camera: np.ndarray | None = None,
                 height_band_m: tuple[float, float] | None = None,
                 beam_box_px: tuple[int, int, int, int] | None = None,
                 tracked_planes: tuple[Plane, ...] = ()) -> GlassPoints:
    """Back-project every ``pixel_stride``-th glass pixel of ``mask`` (H, W) onto the pane plane: the
    plane at d_r, or where that fails and ``world_from_camera`` and ``height_band_m`` (world z, metres)
    are given and ``config.framed_panes`` is on, the planes of :func:`framed_panes`.

    At d_r: only the connected parts of the mask that reach into ``beam_box_px`` (the radar's field
    of view in the image, (u0, v0, u1, v1) end-exclusive; None: the whole mask) are placed, the
    others go to :func:`framed_panes`; whether d_r is a pane's range is judged on the mask pixels
    inside the box, where the echo comes from; mask pixels whose depth ends in front of the plane are
    dropped (the camera sees an opaque surface there, nearer than the pane). The pane at d_r is the
    frame's fitted plane, else one of ``tracked_planes`` (camera frame) that meets the boresight
    within ``plane_consistency_m`` of d_r, else the plane perpendicular to the boresight."""
    if not mask.any():
        return EMPTY
    rest = None
    if beam_box_px is not None and range_m is not None and config.beam_parts_only:
        mask, rest = _split_by_beam(mask, beam_box_px, config.pixel_stride)
    up = None if world_from_camera is None else np.asarray(world_from_camera, np.float64)[2, :3]
    radar = _radar_points(mask, depth_m, range_m, camera, camera_from_radar, config, beam_box_px, tracked_planes, up)
    framed = config.framed_panes and world_from_camera is not None and height_band_m is not None
    if not framed:
        return radar
    # A reflector beyond framed_max_range_m places no glass within reach of the map.
    if radar is EMPTY or range_m > config.framed_max_range_m:
        rest = mask if rest is None else mask | rest
        radar = EMPTY
    panes = framed_panes(rest, depth_m, camera, config, world_from_camera, height_band_m) if rest is not None else []
    if not panes:
        return radar
    panes = ([radar] if radar is not EMPTY else []) + panes
    return GlassPoints(np.concatenate([p.points_camera for p in panes]), panes[0].plane, tuple(panes))


def _tracked_at_range(planes: tuple[Plane, ...], camera_from_radar: np.ndarray, range_m: float,
                      config: GlassPointsConfig) -> Plane | None:
    """The plane among ``planes`` that meets the radar boresight nearest d_r, within
    ``plane_consistency_m``; None if none does."""
    origin, axis = camera_from_radar[:3, 3], camera_from_radar[:3, :3] @ np.array([0.0, 0.0, 1.0])
    best, best_err = None, config.plane_consistency_m
    for plane in planes:
        denom = float(plane.normal @ axis)
        if abs(denom) <= 1e-6:
            continue
        err = abs((plane.offset_m - float(plane.normal @ origin)) / denom - range_m)
        if err <= best_err:
            best, best_err = plane, err
    return best


def _split_by_beam(mask: np.ndarray, beam_box_px: tuple[int, int, int, int],
                   step: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(parts of ``mask`` that reach into the beam's box, the other parts or None when there are
    none), as full-size uint8 masks; connected parts are found on the ``step`` grid."""
    mask_s = np.ascontiguousarray(mask[::step, ::step]).astype(np.uint8)
    count, labels = cv2.connectedComponents(mask_s, connectivity=8)
    u0, v0, u1, v1 = beam_box_px
    seen = np.unique(labels[-(-v0 // step):-(-v1 // step), -(-u0 // step):-(-u1 // step)])
    seen = seen[seen > 0]
    if len(seen) == count - 1:  # every part reaches into the beam
        return mask, None
    inside_s = np.isin(labels, seen)
    inside = np.zeros(mask.shape, np.uint8)
    inside[::step, ::step] = inside_s
    outside = np.zeros(mask.shape, np.uint8)
    outside[::step, ::step] = mask_s.astype(bool) & ~inside_s
    return inside, outside


def _radar_points(mask: np.ndarray, depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                  camera_from_radar: np.ndarray, config: GlassPointsConfig,
                  beam_box_px: tuple[int, int, int, int] | None, tracked_planes: tuple[Plane, ...] = (),
                  up_camera: np.ndarray | None = None) -> GlassPoints:
    if range_m is None:
        return EMPTY
    plane = boresight_plane(camera_from_radar, range_m)
    fitted = (frame_plane(mask, depth_m, camera, plane, config, range_m, camera_from_radar, up_camera)
              if config.plane_fit else None)
    plane = fitted or _tracked_at_range(tracked_planes, camera_from_radar, range_m, config) or plane
    step = config.pixel_stride
    v, u = np.nonzero(mask[::step, ::step])
    rays = pixel_rays(camera, u * step, v * step)
    denom = rays @ plane.normal
    ok = denom > 1e-6
    scale = plane.offset_m / denom[ok]
    keep = scale > 0
    points = rays[ok][keep] * scale[keep, None]
    seen = depth_m[::step, ::step][v, u][ok][keep]
    if beam_box_px is not None:
        u0, v0, u1, v1 = beam_box_px
        uu, vv = u[ok][keep] * step, v[ok][keep] * step
        in_beam = (uu >= u0) & (uu < u1) & (vv >= v0) & (vv < v1)
        if not _sees_through(seen[in_beam], points[in_beam, 2], config):
            return EMPTY
    elif not _sees_through(seen, points[:, 2], config):
        return EMPTY
    with np.errstate(invalid="ignore"):
        behind = ~(seen > 0) | (seen >= points[:, 2] - config.see_through_margin_m)
    if not behind.any():
        return EMPTY
    return GlassPoints(points[behind].astype(np.float32), plane)


def _sees_through(depth_m: np.ndarray, plane_z_m: np.ndarray, config: GlassPointsConfig,
                  empty_passes: bool = True) -> bool:
    """Does depth look past the plane at d_r over the mask? Glass is where it does (or reads nothing).

    When most glass pixels with valid depth end at or before the plane, the radar's echo comes from
    the surface depth sees (a wall behind a pane whose specular point is out of the beam): d_r is not
    the pane's range, and placing the mask there would put glass on that surface.
    """
    valid = depth_m > 0
    if valid.sum() < config.min_frame_points:
        return empty_passes
    past = depth_m[valid] > plane_z_m[valid] + config.see_through_margin_m
    return float(past.mean()) >= config.min_see_through_share


def fit_line_ransac(xy: np.ndarray, inlier_m: float, rng: np.random.Generator,
                    iterations: int = 64) -> tuple[np.ndarray, float, np.ndarray] | None:
    """RANSAC line fit of (N, 2) points, all hypotheses scored at once: (unit normal, offset, inliers)
    with normal . p = offset on the line; refined by least squares on the inliers."""
    n = len(xy)
    if n < 2:
        return None
    idx = rng.integers(0, n, size=(iterations, 2))
    d = xy[idx[:, 1]] - xy[idx[:, 0]]
    norms = np.hypot(d[:, 0], d[:, 1])
    ok = norms > 1e-6
    if not ok.any():
        return None
    normals = np.stack([-d[ok, 1], d[ok, 0]], axis=1) / norms[ok, None]
    return _refine_best(xy, normals, np.einsum("ij,ij->i", normals, xy[idx[ok, 0]]), inlier_m)


def framed_panes(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig, config: GlassPointsConfig,
                 world_from_camera: np.ndarray, height_band_m: tuple[float, float]) -> list[GlassPoints]:
    """Each connected part of ``mask`` (on the ``pixel_stride`` grid) on the vertical plane fitted to
    the valid depth in a ring around it within ``height_band_m`` (world z), when depth sees past it."""
    step = config.pixel_stride
    mask_s = np.ascontiguousarray(mask[::step, ::step]).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask_s, connectivity=8)
    d = depth_m[::step, ::step]
    r = math.ceil(config.ring_px / step)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * r + 1, 2 * r + 1))
    rotation, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    # Horizontal axes in the camera frame: world x and y.
    ex, ey = rotation[0], rotation[1]
    rng = np.random.default_rng(0)
    panes = []
    for label in range(1, count):
        x0, y0, w, h, area = stats[label]
        if area < config.min_frame_points:
            continue
        # The part's box with the ring around it.
        u0, v0 = max(0, x0 - r), max(0, y0 - r)
        u1, v1 = min(mask_s.shape[1], x0 + w + r), min(mask_s.shape[0], y0 + h + r)
        part = (labels[v0:v1, u0:u1] == label).astype(np.uint8)
        dd = d[v0:v1, u0:u1]
        with np.errstate(invalid="ignore"):
            ring = cv2.dilate(part, kernel).astype(bool) & ~part.astype(bool) & (dd > 0)
        v, u = np.nonzero(ring)
        if len(u) < config.min_frame_points:
            continue
        points = pixel_rays(camera, (u + u0) * step, (v + v0) * step) * dd[v, u].astype(np.float64)[:, None]
        z_world = points @ rotation[2] + origin[2]
        points = points[(z_world >= height_band_m[0]) & (z_world <= height_band_m[1])]
        if len(points) < config.min_frame_points:
            continue
        xy = np.stack([points @ ex, points @ ey], axis=1)  # world-aligned horizontal coordinates
        fit = fit_line_ransac(xy, config.plane_inlier_m, rng)
        if fit is None or fit[2].sum() < config.min_frame_points:
            continue
        n2, offset, _ = fit
        normal = n2[0] * ex + n2[1] * ey  # camera frame, horizontal in the world
        if offset < 0:
            normal, offset = -normal, -offset
        pv, pu = np.nonzero(part)
        rays = pixel_rays(camera, (pu + u0) * step, (pv + v0) * step)
        denom = rays @ normal
        ok = denom > 1e-6
        scale = offset / denom[ok]
        keep = (scale > 0) & (scale <= config.framed_max_range_m)
        if keep.sum() < config.min_frame_points:
            continue
        pane_points = rays[ok][keep] * scale[keep, None]
        seen = dd[pv, pu][ok][keep]
        if not _sees_through(seen, pane_points[:, 2], config, empty_passes=False):
            continue
        panes.append(GlassPoints(pane_points.astype(np.float32), Plane(normal, float(offset), "framed")))
    return panes


@functools.lru_cache(maxsize=8)
def _sampled_rays(fx: float, fy: float, cx: float, cy: float, shape: tuple[int, int],
                  step: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays (z = 1) of every ``step``-th pixel, (h, w, 3), and their lengths (h, w); read-only."""
    v, u = np.mgrid[0:shape[0], 0:shape[1]] * step
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(shape)], axis=-1)
    length = np.linalg.norm(rays, axis=-1)
    rays.flags.writeable = length.flags.writeable = False
    return rays, length


def points_on_tracked_panes(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig,
                            config: GlassPointsConfig, world_from_camera: np.ndarray, panes: list[tuple],
                            placed_camera: np.ndarray, reach_m: float, max_range_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Glass pixels this frame left unplaced, on the tracked panes their rays cross.

    panes: (theta_rad, d_m, s0_m, s1_m) of each confirmed vertical pane, world frame (the tracker's
    n(theta) . xy = d, extent s along t(theta)). Each ``pixel_stride``-th mask pixel not already in
    ``placed_camera`` ((N, 3) camera frame) goes on the nearest pane its ray crosses within ``reach_m``
    past the pane's ends and ``max_range_m`` of the camera, where depth sees past the pane or reads
    nothing. Returns the points (M, 3) in the world frame and the index of each one's pane (M,).
    """
    step = config.pixel_stride
    free = np.ascontiguousarray(mask[::step, ::step]).astype(bool)
    shape = free.shape
    if len(placed_camera):
        z = placed_camera[:, 2]
        u = np.rint((placed_camera[:, 0] / z * camera.fx + camera.cx) / step).astype(np.int64)
        v = np.rint((placed_camera[:, 1] / z * camera.fy + camera.cy) / step).astype(np.int64)
        ok = (u >= 0) & (u < shape[1]) & (v >= 0) & (v < shape[0])
        free[v[ok], u[ok]] = False
    v, u = np.nonzero(free)
    if not len(u) or not panes:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    grid_rays, grid_len = _sampled_rays(camera.fx, camera.fy, camera.cx, camera.cy, shape, step)
    rays_camera, ray_len = grid_rays[v, u], grid_len[v, u][:, None]
    rotation, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    rays_xy = rays_camera @ rotation[:2].T  # world x, y of each ray direction (camera z = 1)
    theta, d, s0, s1 = (np.array(c, np.float64) for c in zip(*panes))
    normals = np.stack([np.cos(theta), np.sin(theta)])  # (2, K)
    along = np.stack([-np.sin(theta), np.cos(theta)])
    denom, ray_along = rays_xy @ normals, rays_xy @ along  # (P, K)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (d - origin[:2] @ normals) / denom  # camera z-depth of each crossing
        s = origin[:2] @ along + t * ray_along  # where along each pane
        seen = depth_m[::step, ::step][v, u][:, None]
        ok = (np.abs(denom) > 1e-6) & (t > 0) & (t * ray_len <= max_range_m)
        ok &= (s >= s0 - reach_m) & (s <= s1 + reach_m)
        ok &= ~(seen > 0) | (seen > t + config.see_through_margin_m)
    t = np.where(ok, t, np.inf)
    best_pane = np.argmin(t, axis=1)
    best_t = t[np.arange(len(u)), best_pane]
    hit = np.isfinite(best_t)
    points = origin + best_t[hit, None] * (rays_camera[hit] @ rotation.T)
    return points, best_pane[hit]
