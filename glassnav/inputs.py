"""Checks and conversions of the arrays a nav loop hands to ``GlassCostmap.update``.

Each function raises :class:`InputError` naming the argument and the expected form, and never
modifies its input.
"""

from __future__ import annotations

import numpy as np

from glassnav.config import CameraConfig
from glassnav.errors import InputError


def _array(value: object, name: str) -> np.ndarray:
    if not isinstance(value, np.ndarray):
        try:
            value = np.asarray(value)
        except Exception:
            raise InputError(f"{name}: expected a numpy array, got {type(value).__name__}") from None
    return value


def check_rgb(rgb: object, camera: CameraConfig) -> np.ndarray:
    """uint8 (H, W, 3) in RGB order, H x W as in the camera intrinsics."""
    rgb = _array(rgb, "rgb")
    if rgb.dtype != np.uint8:
        raise InputError(f"rgb: expected dtype uint8, got {rgb.dtype}")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise InputError(f"rgb: expected shape (H, W, 3), got {rgb.shape}")
    _check_size(rgb.shape[:2], camera, "rgb")
    return rgb


def is_finite_number(value: object) -> bool:
    """A finite real number: a Python or numpy int or float, not a bool, not NaN or infinite."""
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
            and bool(np.isfinite(value)))


def is_uint16(dtype: np.dtype) -> bool:
    """16-bit unsigned in either byte order (a ROS image with is_bigendian = 1 gives '>u2')."""
    return dtype.kind == "u" and dtype.itemsize == 2


def depth_to_metres(depth: object, camera: CameraConfig) -> tuple[np.ndarray, int]:
    """Depth along camera z -> float32 (H, W) metres with 0 = no depth, and the count of non-finite pixels.

    uint16 is in sensor units of ``camera.depth_scale_m``, 0 = no depth. float32/float64 is metres;
    NaN and +-inf mean no return (ROS REP 117/118 depth images) and are counted, not rejected, as is
    float64 depth beyond float32's range (it becomes inf). Negative depth is an error.
    """
    depth = _array(depth, "depth")
    if depth.ndim != 2:
        raise InputError(f"depth: expected shape (H, W), got {depth.shape}")
    _check_size(depth.shape, camera, "depth")
    if is_uint16(depth.dtype):
        return depth.astype(np.float32) * np.float32(camera.depth_scale_m), 0
    if not (depth.dtype.kind == "f" and depth.dtype.itemsize in (4, 8)):
        raise InputError(f"depth: expected uint16 sensor units or float32/float64 metres, got dtype {depth.dtype}")
    with np.errstate(over="ignore"):  # > 3.4e38 m becomes inf: no return, counted below
        metres = depth.astype(np.float32)
    finite = np.isfinite(metres)
    nonfinite = int(metres.size - np.count_nonzero(finite))
    if nonfinite:
        metres = np.where(finite, metres, np.float32(0.0))
    if (metres < 0).any():
        raise InputError(f"depth: negative values (min {float(metres.min()):.3g} m); expected metres >= 0, "
                         "0 = no depth")
    return metres, nonfinite


def _check_size(shape: tuple[int, ...], camera: CameraConfig, name: str) -> None:
    if tuple(shape) != (camera.height, camera.width):
        raise InputError(f"{name}: expected {camera.height} x {camera.width} (H x W) to match the camera "
                         f"intrinsics and the other image, got {shape[0]} x {shape[1]}")


def check_stamp(stamp_ns: object, last_ns: int | None, name: str = "stamp_ns") -> int:
    """Integer nanoseconds after ``last_ns`` (when given): a repeated or out-of-order frame would count
    its evidence twice or in the wrong order. Raises InputError naming ``name``."""
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise InputError(f"{name}: expected integer nanoseconds, got {stamp_ns!r}")
    if last_ns is not None and stamp_ns <= last_ns:
        raise InputError(f"{name}: {int(stamp_ns)} is not after the last frame's {last_ns}; a repeated or "
                         "out-of-order frame is refused")
    return int(stamp_ns)

