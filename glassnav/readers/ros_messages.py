"""Decoding ROS 2 messages into numpy, vectorised: Image (colour and depth, row padding, byte order),
PointCloud2 (the radar profile), CameraInfo; and aligning a depth image to the colour camera."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from glassnav.config import CameraConfig

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


def header_stamp_ns(raw: bytes) -> int:
    """header.stamp of a CDR-serialised message that starts with a std_msgs/Header, in ns.

    The stamp is the first field after the 4-byte encapsulation header (int32 sec, uint32 nanosec),
    so the first read of a bag need not decode images to synchronise them.
    """
    if len(raw) < 12 or raw[0] != 0 or raw[1] > 3:
        raise ValueError("too short or not CDR to hold a header stamp")
    sec, nanosec = struct.unpack_from("<iI" if raw[1] & 1 else ">iI", raw, 4)
    return sec * 1_000_000_000 + nanosec


def image_to_rgb(msg) -> np.ndarray:
    """sensor_msgs/Image rgb8, bgr8, rgba8 or bgra8 -> uint8 (H, W, 3) RGB."""
    if msg.encoding not in COLOUR_ENCODINGS:
        raise ValueError(f"colour encoding {msg.encoding!r} not supported; expected one of "
                         f"{', '.join(COLOUR_ENCODINGS)}")
    channels = 4 if msg.encoding.endswith("a8") else 3
    pixels = image_pixels(msg, np.dtype(np.uint8), channels)
    order = [2, 1, 0] if msg.encoding.startswith("bgr") else [0, 1, 2]
    return np.ascontiguousarray(pixels[..., order])


def image_to_depth(msg, depth_scale_m: float) -> np.ndarray:
    """sensor_msgs/Image 16UC1/mono16 (units of ``depth_scale_m``) or 32FC1 (metres) -> uint16 (H, W)
    in units of ``depth_scale_m``. 32FC1 NaN, inf, <= 0 or past the uint16 range become 0 (no depth)."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise ValueError(f"depth encoding {msg.encoding!r} not supported; expected one of "
                         f"{', '.join(DEPTH_ENCODINGS)}")
    if msg.encoding == "32FC1":
        depth_m = image_pixels(msg, np.dtype(np.float32), 1)[..., 0].astype(np.float64)
        with np.errstate(invalid="ignore"):
            units = np.round(depth_m / depth_scale_m)
            units[~(np.isfinite(units) & (units > 0) & (units <= 65535))] = 0
        return units.astype(np.uint16)
    return image_pixels(msg, np.dtype(np.uint16), 1)[..., 0].copy()


def image_pixels(msg, dtype: np.dtype, channels: int) -> np.ndarray:
    """(H, W, channels) native-order array of an Image's pixels, honouring ``step`` (row padding)
    and ``is_bigendian``."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row_bytes = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h < 1 or w < 1:
        raise ValueError(f"empty image {w}x{h}")
    if step < row_bytes:
        raise ValueError(f"step {step} is shorter than a row of {w} {msg.encoding} pixels ({row_bytes} bytes)")
    if data.size < (h - 1) * step + row_bytes:
        raise ValueError(f"{data.size} bytes of data, {w}x{h} at step {step} needs {h * step}")
    rows = np.lib.stride_tricks.as_strided(data, shape=(h, row_bytes), strides=(step, 1), writeable=False)
    order = ">" if msg.is_bigendian else "<"
    pixels = np.ascontiguousarray(rows).view(dtype.newbyteorder(order)).reshape(h, w, channels)
    return pixels.astype(dtype.newbyteorder("="), copy=False)


def decode_point_cloud(msg, required: tuple[str, ...] = ()) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> structured array (width * height,) with one field per PointField,
    decoded in one ``np.frombuffer``; honours point_step, row_step and is_bigendian."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _POINT_FIELD_TYPES:
            raise ValueError(f"PointField {f.name!r} has unknown datatype {f.datatype}")
        code = order + _POINT_FIELD_TYPES[f.datatype]
        names.append(f.name)
        formats.append(code if f.count <= 1 else (code, (f.count,)))
        offsets.append(f.offset)
    if missing := [n for n in required if n not in names]:
        raise ValueError(f"PointCloud2 lacks field(s) {', '.join(missing)}; it has {', '.join(names) or 'none'}")
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})
    except (ValueError, TypeError) as exc:
        raise ValueError(f"PointCloud2 fields do not fit point_step {msg.point_step} ({exc})") from None
    w, h, row_step = int(msg.width), int(msg.height), int(msg.row_step)
    row_bytes = w * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if h > 1 and row_step != row_bytes:
        if row_step < row_bytes or data.size < h * row_step:
            raise ValueError(f"row_step {row_step} and {data.size} bytes do not hold {h} rows of {w} points")
        data = np.ascontiguousarray(data[:h * row_step].reshape(h, row_step)[:, :row_bytes])
    if data.size < w * h * dtype.itemsize:
        raise ValueError(f"{data.size} bytes of data, {w * h} points of {dtype.itemsize} bytes need "
                         f"{w * h * dtype.itemsize}")
    return np.frombuffer(data, dtype=dtype, count=w * h)


def align_depth_to_colour(depth: np.ndarray, depth_camera: CameraConfig, colour_from_depth: np.ndarray,
                          colour_camera: CameraConfig) -> np.ndarray:
    """Depth image (uint16, units of depth_camera.depth_scale_m) -> the same depth as the colour
    camera sees it: uint16 (colour H, W), along colour z, 0 where no depth pixel lands.

    Each depth pixel's footprint (its corners at its depth) is projected into the colour image and
    fills the colour pixels whose centres it covers, so upsampling leaves no holes; where footprints
    overlap the nearest depth wins.
    """
    scale = depth_camera.depth_scale_m
    v, u = np.nonzero(depth)
    z = depth[v, u].astype(np.float64) * scale
    x = (u - depth_camera.cx) * (z / depth_camera.fx)
    y = (v - depth_camera.cy) * (z / depth_camera.fy)
    half_x, half_y = 0.5 * z / depth_camera.fx, 0.5 * z / depth_camera.fy  # half a depth pixel at z
    r, t = colour_from_depth[:3, :3], colour_from_depth[:3, 3]
    centre = [r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i] for i in range(3)]
    half = [r[i, 0] * half_x + r[i, 1] * half_y for i in range(3)]

    def project(p: list) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(divide="ignore", invalid="ignore"):
            return (colour_camera.fx * p[0] / p[2] + colour_camera.cx,
                    colour_camera.fy * p[1] / p[2] + colour_camera.cy)

    uc, vc = project(centre)
    ua, va = project([c - h for c, h in zip(centre, half)])
    ub, vb = project([c + h for c, h in zip(centre, half)])
    zc = centre[2]
    units = np.round(zc / scale)
    keep = np.isfinite(ua + va + ub + vb) & (zc > 0) & (units >= 1) & (units < 65535)
    w, h = colour_camera.width, colour_camera.height
    spans = []
    for lo_edge, hi_edge, mid, size in ((np.minimum(ua, ub), np.maximum(ua, ub), uc, w),
                                        (np.minimum(va, vb), np.maximum(va, vb), vc, h)):
        lo, hi = np.ceil(lo_edge[keep]), np.ceil(hi_edge[keep]) - 1  # pixel centres inside [lo_edge, hi_edge)
        empty = hi < lo  # a footprint smaller than a colour pixel: the pixel under its centre
        lo[empty] = hi[empty] = np.round(mid[keep][empty])
        spans.append((np.clip(lo, 0, size).astype(np.int64), np.clip(hi, -1, size - 1).astype(np.int64)))
    (u0, u1), (v0, v1) = spans
    values = units[keep].astype(np.uint16)
    out = np.full(h * w, 65535, dtype=np.uint16)
    if values.size:
        for dv in range(int(max(0, (v1 - v0).max())) + 1):
            for du in range(int(max(0, (u1 - u0).max())) + 1):
                sel = (v0 + dv <= v1) & (u0 + du <= u1)
                np.minimum.at(out, (v0[sel] + dv) * w + u0[sel] + du, values[sel])
    out[out == 65535] = 0  # 65535 marks "unset" (a reading that far was dropped above)
    return out.reshape(h, w)


def _intrinsics(info) -> dict[str, Any]:
    k = np.asarray(info.k, dtype=np.float64)
    return {"width": int(info.width), "height": int(info.height), "fx": float(k[0]), "fy": float(k[4]),
            "cx": float(k[2]), "cy": float(k[5])}


def _check_size(image: np.ndarray, camera: CameraConfig, what: str) -> None:
    if image.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"{what} is {image.shape[1]}x{image.shape[0]}, the camera_info says "
                         f"{camera.width}x{camera.height}")


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _grid_text(fields: dict) -> str:
    return (f"start_point {fields['start_point']}, step_length {fields['step_length']} x "
            f"base_step_length_m {fields['base_step_length_m']}")


def _span_text(distances_m: np.ndarray) -> str:
    return f"{distances_m[0]:.4f} m to {distances_m[-1]:.4f} m" if distances_m.size else "nothing"


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)
