"""Rigid transforms and poses. Matrices are 4x4 ``target_from_source`` in metres."""

from __future__ import annotations

import math

import numpy as np

from glassnav.errors import InputError

RIGID_TOL = 1e-4
#: A pose farther than this from the world origin is taken as corrupt (an uninitialised or overflowed
#: odometry value), not a place: no map glassnav keeps spans 1000 km, and the grid's int64 cell
#: indices overflow near 1e17 m.
MAX_TRANSLATION_M = 1e6


def check_rigid(matrix: np.ndarray, name: str, error: type[Exception] = InputError) -> np.ndarray:
    """Return ``matrix`` as float64 (4, 4) or raise ``error`` naming ``name`` if it is not rigid."""
    m = np.asarray(matrix)
    if m.shape != (4, 4):
        raise error(f"{name}: expected a 4x4 rigid transform, got shape {m.shape}")
    if not np.issubdtype(m.dtype, np.number) or np.iscomplexobj(m):
        raise error(f"{name}: expected a real 4x4 matrix, got dtype {m.dtype}")
    m = m.astype(np.float64)
    if not np.all(np.isfinite(m)):
        raise error(f"{name}: contains NaN or inf")
    r = m[:3, :3]
    if (not np.allclose(m[3], [0, 0, 0, 1], atol=RIGID_TOL)
            or not np.allclose(r.T @ r, np.eye(3), atol=RIGID_TOL) or np.linalg.det(r) < 0):
        raise error(f"{name}: not a rigid transform (rotation must be orthonormal with det +1 and "
                    "the last row [0, 0, 0, 1])")
    return m


def from_xy_yaw(x: float, y: float, yaw: float) -> np.ndarray:
    """Planar pose (metres, radians) -> 4x4 world_from_base."""
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = [x, y]
    return m


def quaternion_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Unit quaternion (x, y, z, w) -> 3x3 rotation. Raises InputError if far from unit length."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise InputError(f"quaternion: expected unit length, got norm {n:.6g}")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """3x3 rotation -> unit quaternion (x, y, z, w) with w >= 0."""
    r = np.asarray(r, dtype=np.float64)
    k = np.array([
        [r[0, 0] - r[1, 1] - r[2, 2], r[1, 0] + r[0, 1], r[2, 0] + r[0, 2], r[2, 1] - r[1, 2]],
        [r[1, 0] + r[0, 1], r[1, 1] - r[0, 0] - r[2, 2], r[2, 1] + r[1, 2], r[0, 2] - r[2, 0]],
        [r[2, 0] + r[0, 2], r[2, 1] + r[1, 2], r[2, 2] - r[0, 0] - r[1, 1], r[1, 0] - r[0, 1]],
        [r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1], r[0, 0] + r[1, 1] + r[2, 2]],
    ]) / 3.0
    vals, vecs = np.linalg.eigh(k)
    x, y, z, w = vecs[:, np.argmax(vals)]
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    return float(x), float(y), float(z), float(w)


def pose_matrix(x: float, y: float, z: float, qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(qx, qy, qz, qw)
    m[:3, 3] = [x, y, z]
    return m


def as_world_from_base(pose: object, name: str = "pose") -> np.ndarray:
    """Accept a 4x4 rigid matrix or a planar (x, y, yaw) of real numbers and return a float64 4x4
    world_from_base whose position lies within MAX_TRANSLATION_M of the origin."""
    try:
        arr = np.asarray(pose)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a 4x4 matrix or (x, y, yaw), got {type(pose).__name__}") from None
    if arr.dtype.kind not in "iuf":  # complex would lose its imaginary part, bool and text are not poses
        raise InputError(f"{name}: expected a 4x4 matrix or (x, y, yaw) of real numbers, got "
                         f"{type(pose).__name__} of dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if arr.shape == (3,):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{name}: (x, y, yaw) contains NaN or inf")
        m = from_xy_yaw(*arr)
    elif arr.shape == (4, 4):
        m = check_rigid(arr, name)
    else:
        raise InputError(f"{name}: expected a 4x4 matrix or (x, y, yaw), got shape {arr.shape}")
    if np.abs(m[:3, 3]).max() > MAX_TRANSLATION_M:
        raise InputError(f"{name}: position {m[:3, 3].tolist()} m; expected within {MAX_TRANSLATION_M:g} m of "
                         "the world origin (a corrupt pose?)")
    return m


def transform_points(target_from_source: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) points in the source frame -> (N, 3) in the target frame."""
    return points @ target_from_source[:3, :3].T + target_from_source[:3, 3]


def yaw_of(world_from_base: np.ndarray) -> float:
    return math.atan2(world_from_base[1, 0], world_from_base[0, 0])


def segment_points(a, b, step_m: float) -> np.ndarray:
    """(N, 2) points from a to b (both included), at most ``step_m`` apart."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / step_m)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def depth_points_world(depth_m: np.ndarray, camera, world_from_camera: np.ndarray, stride: int = 1) -> np.ndarray:
    """Every ``stride``-th depth pixel (rows and columns) within the camera's valid range as a world
    point, (N, 3) float64 metres. depth_m: (H, W) metres along camera z; camera: a CameraConfig."""
    z = np.asarray(depth_m)[::stride, ::stride]
    v, u = np.nonzero((z > 0) & (z >= camera.min_depth_m) & (z <= camera.max_depth_m))  # 0 = no depth
    zz = z[v, u].astype(np.float64)
    points = np.column_stack([(u * stride - camera.cx) / camera.fx * zz, (v * stride - camera.cy) / camera.fy * zz, zz])
    return transform_points(np.asarray(world_from_camera, np.float64), points)
