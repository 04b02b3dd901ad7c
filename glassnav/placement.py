"""Glass placed without the radar's range: on the vertical plane of a mask part's frame, or on the
tracked panes the unplaced pixels' rays cross.

Panes stand vertical in frames (posts, sills, walls around a window, door frames), so the valid depth
in a ring around a mask part, within the obstacle height band, fits the pane's vertical plane as a
line in the horizontal plane (:func:`framed_panes`). Pixels that neither d_r nor a frame placed go
on the confirmed pane of the tracker their ray crosses (:func:`points_on_tracked_panes`). Either way
a pixel is glass only where depth sees past its plane or reads nothing.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np

from glassnav.config import CameraConfig, GlassPointsConfig
from glassnav.planes import GlassPoints, Plane, behind_plane, fit_line_ransac, pixel_rays, sees_through


def framed_panes(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig, config: GlassPointsConfig,
                 world_from_camera: np.ndarray, height_band_m: tuple[float, float]) -> list[GlassPoints]:
    """Each connected part of ``mask`` (on the ``pixel_stride`` grid) on the vertical plane fitted to
    the valid depth in a ring around it within ``height_band_m`` (world z), when depth sees past it;
    its pixels whose depth ends in front of the plane (a nearer object) are left out."""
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
        if not sees_through(seen, pane_points[:, 2], config, empty_passes=False):
            continue
        behind = behind_plane(seen, pane_points[:, 2], config)  # as at d_r: not a nearer object's pixels
        panes.append(GlassPoints(pane_points[behind].astype(np.float32), Plane(normal, float(offset), "framed")))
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
