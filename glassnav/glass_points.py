"""Back-projection of glass pixels at the radar range: 3D obstacle points where depth sees through.

The pane is the plane perpendicular to the radar boresight at d_r, unless the valid depth around the
mask (the window or door frame) fits a plane that agrees with d_r; then that plane is used, which gets
the pane's orientation right when the robot does not face it squarely.
"""

from __future__ import annotations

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
    plane: Plane | None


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
    offsets = np.einsum("ij,ij->i", normals, a)
    residuals = np.abs(points @ normals.T - offsets)  # (N, K)
    best = int(np.argmax((residuals < inlier_m).sum(axis=0)))
    inliers = residuals[:, best] < inlier_m
    if inliers.sum() < 3:
        return None
    # Least-squares refinement on the inliers.
    p = points[inliers]
    centroid = p.mean(axis=0)
    normal = np.linalg.svd(p - centroid, full_matrices=False)[2][-1]
    return normal, float(normal @ centroid), inliers


def frame_plane(mask: np.ndarray, depth_m: np.ndarray, camera: CameraConfig, reference: Plane,
                config: GlassPointsConfig, range_m: float, camera_from_radar: np.ndarray) -> Plane | None:
    """Fit the pane's plane to valid depth in a ring around the mask; None if not consistent with d_r."""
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
    return Plane(normal, offset, "frame")


def glass_points(mask: np.ndarray, depth_m: np.ndarray, range_m: float | None, camera: CameraConfig,
                 camera_from_radar: np.ndarray, config: GlassPointsConfig) -> GlassPoints:
    """Back-project every ``pixel_stride``-th glass pixel of ``mask`` (H, W) onto the pane plane."""
    if range_m is None or not mask.any():
        return EMPTY
    plane = boresight_plane(camera_from_radar, range_m)
    if config.plane_fit:
        plane = frame_plane(mask, depth_m, camera, plane, config, range_m, camera_from_radar) or plane
    step = config.pixel_stride
    v, u = np.nonzero(mask[::step, ::step])
    rays = pixel_rays(camera, u * step, v * step)
    denom = rays @ plane.normal
    ok = denom > 1e-6
    scale = plane.offset_m / denom[ok]
    keep = scale > 0
    points = rays[ok][keep] * scale[keep, None]
    if not _sees_through(depth_m[::step, ::step][v, u][ok][keep], points[:, 2], config):
        return EMPTY
    return GlassPoints(points.astype(np.float32), plane)


def _sees_through(depth_m: np.ndarray, plane_z_m: np.ndarray, config: GlassPointsConfig) -> bool:
    """Does depth look past the plane at d_r over the mask? Glass is where it does (or reads nothing).

    When most glass pixels with valid depth end at or before the plane, the radar's echo comes from
    the surface depth sees (a wall behind a pane whose specular point is out of the beam): d_r is not
    the pane's range, and placing the mask there would put glass on that surface.
    """
    valid = depth_m > 0
    if valid.sum() < config.min_frame_points:
        return True
    past = depth_m[valid] > plane_z_m[valid] + config.see_through_margin_m
    return float(past.mean()) >= config.min_see_through_share
