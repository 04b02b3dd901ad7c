"""Bad input, one documented outcome each (docs/reliability.md): ``GlassCostmap.update`` and every reader
(session folder, ROS 2 bag, Acconeer .h5). A rejected frame leaves the map bit for bit as it was; replay
skips and counts a bad frame and integrates the others, unless ``strict``."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import struct
import warnings

import cv2
import h5py
import numpy as np
import pytest

from glassnav import GlassCostmap, GlassnavConfig
from glassnav import session as session_module
from glassnav.config import CameraConfig, ModelConfig, RadarConfig
from glassnav.errors import InputError, ModelError, SessionError
from glassnav.geometry import from_xy_yaw
from glassnav.radar import RangeProfile, synthetic_iq
from glassnav.readers import FrameFailure, open_recording
from glassnav.readers.rosbag import open_rosbag
from glassnav.replay import replay
from glassnav.sensors import acconeer_h5
from glassnav.sensors.acconeer_h5 import read_recording
from glassnav.session import Frame, Session
from tests import test_rosbag as rb
from tests.test_acconeer_h5 import INT16_COMPLEX, PAPER_SUBSWEEP, _rewrite, cli, paper_frames, write_recording
from tests.test_glass_costmap import _same, _snapshot
from tests.test_session import _edit_header, _edit_row, _write

CAMERA = CameraConfig().scaled_to(32, 24)
# The radar prior as the glass mask: these tests are about input handling, not the network.
CONFIG = dataclasses.replace(GlassnavConfig(), camera=CAMERA, model=ModelConfig(path="none"))


# ---- GlassCostmap.update ---------------------------------------------------------------------------
def good_frame():
    """rgb, depth, radar, pose of a frame that marks glass: a wall 4 m away seen through a pane the
    radar finds at 2 m."""
    rgb = np.random.default_rng(0).integers(0, 256, (CAMERA.height, CAMERA.width, 3), dtype=np.uint8)
    depth = np.full((CAMERA.height, CAMERA.width), 4000, np.uint16)
    iq = synthetic_iq(2.0, 1000.0, RadarConfig(), rng=0)
    return rgb, depth, iq, from_xy_yaw(0.5, 0.0, 0.1)


@pytest.fixture
def mapped():
    """A costmap after one good frame (glass and free space in it) and that frame."""
    costmap = GlassCostmap(CONFIG)
    frame = good_frame()
    costmap.update(*frame)
    assert costmap.grid_map().glass.max() > 0 and costmap.grid_map().log_odds.min() < 0
    return costmap, frame


SHEAR = np.eye(4)
SHEAR[0, 1] = 0.3
MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])
LAST_ROW = np.eye(4)
LAST_ROW[3, 0] = 0.5
INF_POSE = np.eye(4)
INF_POSE[0, 3] = np.inf
FAR_POSE = np.eye(4)
FAR_POSE[0, 3] = 1e9
H, W = CAMERA.height, CAMERA.width

# name: (make(rgb, depth, radar, pose) -> the arguments of update, error type, words the message holds).
# Not here as tests/test_glass_costmap.py covers them: float32/gray/short rgb, short/int32/negative/3-D
# depth, short/NaN/zero/text radar, 2*I, 3x3 and NaN poses.
BAD_UPDATES = {
    "rgb-float64-with-nan": (lambda r, d, a, p: (np.full(r.shape, np.nan), d, a, p), InputError,
                             ["rgb", "uint8", "float64"]),
    "rgb-uint16": (lambda r, d, a, p: (r.astype(np.uint16) * 256, d, a, p), InputError, ["rgb", "uint8", "uint16"]),
    "rgb-bool": (lambda r, d, a, p: (r > 127, d, a, p), InputError, ["rgb", "uint8", "bool"]),
    "rgb-complex": (lambda r, d, a, p: (r.astype(np.complex64), d, a, p), InputError, ["rgb", "uint8", "complex64"]),
    "rgb-none": (lambda r, d, a, p: (None, d, a, p), InputError, ["rgb", "uint8", "object"]),
    "rgb-rgba": (lambda r, d, a, p: (np.dstack([r, r[..., :1]]), d, a, p), InputError,
                 ["rgb", "(H, W, 3)", f"({H}, {W}, 4)"]),
    "rgb-transposed": (lambda r, d, a, p: (r.transpose(1, 0, 2).copy(), d, a, p), InputError,
                       ["rgb", f"expected {H} x {W}", f"got {W} x {H}"]),
    "rgb-and-depth-twice-the-camera": (lambda r, d, a, p: (np.kron(r, np.ones((2, 2, 1), np.uint8)),
                                                           np.kron(d, np.ones((2, 2), np.uint16)), a, p),
                                       InputError, ["rgb", f"expected {H} x {W}", "intrinsics"]),
    "depth-float16": (lambda r, d, a, p: (r, d.astype(np.float16), a, p), InputError, ["depth", "float16", "uint16"]),
    "depth-uint8": (lambda r, d, a, p: (r, (d // 100).astype(np.uint8), a, p), InputError, ["depth", "uint8"]),
    "depth-bool": (lambda r, d, a, p: (r, d > 0, a, p), InputError, ["depth", "bool"]),
    "depth-complex": (lambda r, d, a, p: (r, d.astype(np.complex128), a, p), InputError, ["depth", "complex128"]),
    "depth-flattened": (lambda r, d, a, p: (r, d.ravel(), a, p), InputError, ["depth", "(H, W)", f"({H * W},)"]),
    "depth-none": (lambda r, d, a, p: (r, None, a, p), InputError, ["depth", "(H, W)", "()"]),
    "depth-negative-among-nan": (lambda r, d, a, p: (r, np.where(np.eye(H, W) > 0, -0.5, np.nan), a, p), InputError,
                                 ["depth", "negative", "-0.5"]),
    "radar-inf": (lambda r, d, a, p: (r, d, np.where(np.arange(200) == 7, np.inf, a), p), InputError,
                  ["radar", "NaN or inf"]),
    "radar-all-zero-iq": (lambda r, d, a, p: (r, d, np.zeros((3, 200), np.complex64), p), InputError,
                          ["radar", "all samples are zero"]),
    "radar-negative-amplitude": (lambda r, d, a, p: (r, d, -np.abs(a).mean(axis=0), p), InputError,
                                 ["radar", "amplitude", ">= 0"]),
    "radar-bool": (lambda r, d, a, p: (r, d, np.ones(200, bool), p), InputError, ["radar", "dtype bool"]),
    "radar-int16-compound": (lambda r, d, a, p: (r, d, np.zeros((3, 200), INT16_COMPLEX), p), InputError,
                             ["radar", "compound {real, imag}"]),
    "radar-3d-iq": (lambda r, d, a, p: (r, d, a[None], p), InputError, ["radar", "3-D complex", "(1, 3, 200)"]),
    "radar-no-sweeps": (lambda r, d, a, p: (r, d, a[:0], p), InputError, ["radar", "(0, 200)"]),
    "radar-real-iq-2d": (lambda r, d, a, p: (r, d, np.abs(a), p), InputError, ["radar", "2-D real"]),
    "radar-profile-of-another-grid": (lambda r, d, a, p: (r, d, RangeProfile(np.arange(200) * 0.01 + 0.1,
                                                                             np.ones(200)), p),
                                      InputError, ["radar", "distances do not match"]),
    "radar-none": (lambda r, d, a, p: (r, d, None, p), InputError, ["radar", "dtype object"]),
    "pose-mirror": (lambda r, d, a, p: (r, d, a, MIRROR), InputError, ["pose", "not a rigid transform", "det +1"]),
    "pose-shear": (lambda r, d, a, p: (r, d, a, SHEAR), InputError, ["pose", "not a rigid transform"]),
    "pose-last-row": (lambda r, d, a, p: (r, d, a, LAST_ROW), InputError, ["pose", "[0, 0, 0, 1]"]),
    "pose-inf": (lambda r, d, a, p: (r, d, a, INF_POSE), InputError, ["pose", "NaN or inf"]),
    "pose-complex": (lambda r, d, a, p: (r, d, a, p.astype(np.complex128)), InputError,
                     ["pose", "real numbers", "complex128"]),
    "pose-bool": (lambda r, d, a, p: (r, d, a, np.eye(4, dtype=bool)), InputError, ["pose", "real numbers", "bool"]),
    "pose-xy-only": (lambda r, d, a, p: (r, d, a, (1.0, 2.0)), InputError, ["pose", "(x, y, yaw)", "(2,)"]),
    "pose-1e20-m-away": (lambda r, d, a, p: (r, d, a, (1e20, 0.0, 0.0)), InputError,
                         ["pose", "within 1e+06 m", "corrupt pose"]),
    "pose-matrix-1e9-m-away": (lambda r, d, a, p: (r, d, a, FAR_POSE), InputError, ["pose", "within 1e+06 m"]),
}


@pytest.mark.parametrize("case", list(BAD_UPDATES))
def test_update_rejects_bad_input_and_leaves_the_map_alone(mapped, case):
    costmap, frame = mapped
    make, error, needles = BAD_UPDATES[case]
    before, pose_before = _snapshot(costmap), costmap.world_from_base
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rejected without a numpy warning (a lost imaginary part, an overflow)
        with pytest.raises(error) as info:
            costmap.update(*make(*frame))
    message = str(info.value)
    assert all(needle in message for needle in needles), message
    assert _same(before, _snapshot(costmap))
    assert costmap.frames == 1 and np.array_equal(costmap.world_from_base, pose_before)


def test_a_segmenter_mask_of_the_wrong_shape_is_a_model_error_and_leaves_the_map_alone():
    calls = []

    def segmenter(rgb, prior):
        calls.append(1)
        return prior if len(calls) == 1 else np.zeros((4, 4), bool)

    costmap = GlassCostmap(CONFIG, segmenter=segmenter)
    frame = good_frame()
    costmap.update(*frame)
    before = _snapshot(costmap)
    with pytest.raises(ModelError, match=rf"segmenter returned a mask of shape \(4, 4\), expected \({H}, {W}\)"):
        costmap.update(*frame)
    assert _same(before, _snapshot(costmap)) and costmap.frames == 1


def test_depth_beyond_float32_reads_as_no_depth_and_is_counted():
    rgb, depth, iq, pose = good_frame()
    metres = depth.astype(np.float64) * 1e-3
    metres[:3] = 1e300
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no overflow warning on the way
        result = GlassCostmap(CONFIG).update(rgb, metres, iq, pose)
    assert result.depth_nonfinite == 3 * W
    assert np.all(result.depth_m[:3] == 0) and np.all(result.depth_m[3:] == np.float32(4.0))


@pytest.mark.parametrize("depth", [np.full((H, W), 1e6, np.float32), np.full((H, W), 65535, np.uint16)],
                         ids=["float-1e6-m", "uint16-max"])
def test_absurd_depth_is_past_the_camera_range_so_no_depth(depth):
    rgb, _, iq, pose = good_frame()
    costmap = GlassCostmap(CONFIG)
    result = costmap.update(rgb, depth, iq, pose)
    assert result.status == "no_depth" and result.depth_valid_fraction == 0.0 and result.depth_nonfinite == 0
    assert not costmap.grid_map().log_odds.any()  # no depth evidence anywhere


def test_saturated_radar_finds_no_reflector_so_glass_is_neither_added_nor_released(mapped):
    costmap, (rgb, depth, _, pose) = mapped
    glass_before = costmap.grid_map().glass.copy()
    saturated = np.full((3, 200), 32767 + 32767j, np.complex64)  # every sample at int16 full scale
    result = costmap.update(rgb, depth, saturated, pose)
    assert result.detection.peaks == () and result.range_m is None and not result.glass_mask.any()
    assert np.array_equal(costmap.grid_map().glass, glass_before)
    fresh = GlassCostmap(CONFIG)
    fresh.update(rgb, depth, saturated, pose)
    assert not fresh.grid_map().glass.any() and fresh.grid_map().log_odds.any()  # depth still integrated


def test_a_finite_pose_glitch_far_from_the_map_does_not_break_the_map(mapped):
    """100 km away, the map would need 4e12 cells: the frame is refused and changes nothing."""
    costmap, (rgb, depth, iq, _) = mapped
    before, frames = _snapshot(costmap), costmap.frames
    with pytest.raises(InputError, match="pose"):
        costmap.update(rgb, depth, iq, (1e5, 1e5, 0.0))
    assert _same(before, _snapshot(costmap)) and costmap.frames == frames


def test_a_pose_a_hair_below_a_cell_boundary_is_integrated():
    rgb, depth, iq, _ = good_frame()
    costmap = GlassCostmap(CONFIG)
    costmap.update(rgb, depth, iq, (0.0, -1e-8, -1.0))  # facing -y, 10 nm below the row at y = 0
    assert costmap.frames == 1


# ---- session folders: opening -----------------------------------------------------------------------
def _edit_json(root, edit):
    path = root / "session.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _symlink_out(root, rel, tmp_path):
    """Replace ``rel`` (a file or folder of the session) by a symlink to a copy outside it."""
    target, outside = root / rel, tmp_path / "outside" / rel
    outside.parent.mkdir(parents=True, exist_ok=True)
    if target.is_dir():
        shutil.copytree(target, outside)
        shutil.rmtree(target)
    else:
        shutil.copyfile(target, outside)
        target.unlink()
    os.symlink(outside, target)


def _symlink_loop(root):
    (root / "rgb" / "000000.png").unlink()
    os.symlink(root / "rgb" / "loop_b.png", root / "rgb" / "loop_a.png")
    os.symlink(root / "rgb" / "loop_a.png", root / "rgb" / "loop_b.png")
    _edit_row(root, 2, "rgb", "rgb/loop_a.png")


def _write_text(root, name, text):
    (root / name).write_bytes(text if isinstance(text, bytes) else text.encode())


CSV_HEADER = "index,stamp_ns,rgb,depth,radar,x,y,z,qx,qy,qz,qw\n"

# name: (mutate(root, tmp_path), words the SessionError names). Session.open fails on all of these.
# Not here as tests/test_session.py covers them: a missing or empty session.json, version 2, another
# format, missing camera fields or extrinsics, a non-rigid extrinsic, invalid JSON, a non-integer
# stamp, an empty path, '..', half a pose, a non-unit quaternion, a missing header column.
BAD_SESSIONS = {
    "frames-csv-missing": (lambda r, t: (r / "frames.csv").unlink(), ["frames.csv", "missing"]),
    "frames-csv-0-bytes": (lambda r, t: _write_text(r, "frames.csv", b""), ["frames.csv", "line 1", "empty"]),
    "empty-session-header-only": (lambda r, t: _write_text(r, "frames.csv", CSV_HEADER), ["frames.csv", "no frames"]),
    "frames-csv-not-utf8": (lambda r, t: _write_text(r, "frames.csv", CSV_HEADER.encode() + b"0,0,rgb/\xff.png\n"),
                            ["frames.csv", "line 2", "not UTF-8"]),
    "frames-csv-cell-past-the-csv-limit": (lambda r, t: _write_text(r, "frames.csv",
                                                                   f'{CSV_HEADER}"{"a" * 200_000}"\n'),
                                           ["frames.csv", "line 2", "not readable as CSV"]),
    "frames-csv-too-few-cells": (lambda r, t: _write_text(r, "frames.csv", CSV_HEADER + "0,0,rgb/000000.png\n"),
                                 ["line 2", "expected 12 cells, got 3"]),
    "path-absolute": (lambda r, t: _edit_row(r, 3, "radar", "/etc/passwd"),
                      ["frames.csv", "line 3", "field 'radar'", "outside the session folder"]),
    "path-nul-byte": (lambda r, t: _edit_row(r, 2, "rgb", "rgb/\x00.png"), ["line 2", "field 'rgb'", "NUL byte"]),
    "path-symlinked-file-leads-out": (lambda r, t: _symlink_out(r, "depth/000001.png", t),
                                      ["line 3", "field 'depth'", "outside the session folder"]),
    "path-symlinked-folder-leads-out": (lambda r, t: _symlink_out(r, "radar", t),
                                        ["line 2", "field 'radar'", "outside the session folder"]),
    "path-symlink-loop": (lambda r, t: _symlink_loop(r), ["line 2", "field 'rgb'", "outside the session folder"]),
    "index-not-an-integer": (lambda r, t: _edit_row(r, 2, "index", "first"), ["line 2", "field 'index'", "integer"]),
    "pose-nan": (lambda r, t: _edit_row(r, 4, "x", "nan"), ["line 4", "field 'x..qw'", "NaN or inf"]),
    "pose-text": (lambda r, t: _edit_row(r, 4, "y", "north"), ["line 4", "field 'x..qw'", "numbers"]),
    "json-nested-too-deeply": (lambda r, t: _write_text(r, "session.json", "[" * 100_000 + "]" * 100_000),
                               ["session.json", "nested too deeply"]),
    "json-larger-than-1-mib": (lambda r, t: _edit_json(r, lambda d: d.update(notes="x" * (1 << 20))),
                               ["session.json", "larger than 1048576 bytes"]),
    "json-not-utf8": (lambda r, t: _write_text(r, "session.json", (r / "session.json").read_text().encode("utf-16")),
                      ["session.json", "not valid JSON"]),
    "json-a-list": (lambda r, t: _write_text(r, "session.json", "[1, 2]"), ["session.json", "expected a JSON object"]),
    "json-version-true": (lambda r, t: _edit_header(r, version=True), ["field 'version'", "unsupported version True"]),
    "json-version-text": (lambda r, t: _edit_header(r, version="1"), ["field 'version'", "unsupported version '1'"]),
    "json-version-missing": (lambda r, t: _edit_header(r, version=None),
                             ["field 'version'", "unsupported version None"]),
    "json-camera-fx-text": (lambda r, t: _edit_json(r, lambda d: d["camera"].update(fx="fast")),
                            ["field 'camera.fx'", "expected a number"]),
    "json-camera-100000-wide": (lambda r, t: _edit_json(r, lambda d: d["camera"].update(width=100_000)),
                                ["field 'camera'", "at most 8192 x 8192", "100000 x 48"]),
    "json-radar-10-million-points": (lambda r, t: _edit_json(r, lambda d: d["radar"].update(num_points=10**7)),
                                     ["field 'radar", "num_points", "at most 65535"]),
    "json-extrinsic-not-numbers": (lambda r, t: _edit_header(r, base_from_camera=[["a"] * 4] * 4),
                                   ["field 'base_from_camera'", "4x4 matrix of numbers"]),
}


@pytest.mark.parametrize("case", list(BAD_SESSIONS))
def test_a_malformed_session_is_one_session_error_naming_where(tmp_path, case):
    root = tmp_path / "s"
    _write(root)
    mutate, needles = BAD_SESSIONS[case]
    mutate(root, tmp_path)
    with pytest.raises(SessionError) as info:
        Session.open(root)
    message = str(info.value)
    assert all(needle in message for needle in needles), message


# ---- session folders: one bad frame -----------------------------------------------------------------
FRAME = 1  # the frame spoiled: the second row of frames.csv, line 3


def _file(root, kind, ext="png"):
    folder = "gt/glass" if kind == "gt" else kind
    return root / folder / f"{FRAME:06d}.{ext}"


def _truncate(path, fraction=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])


def _flip_byte(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def _png_claims_size(path, width, height):
    """Patch the IHDR chunk to claim another size (its CRC no longer matches: never decoded)."""
    data = bytearray(path.read_bytes())
    data[16:24] = struct.pack(">II", width, height)
    path.write_bytes(bytes(data))


def _png(path, image):
    assert cv2.imwrite(str(path), image)


def _npy_header_only(path, shape):
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<c8", "fortran_order": False, "shape": shape})
        f.write(b"\0" * 64)


def _npz_as_npy(path):
    np.savez(path.with_suffix(".npz"), a=np.ones(200))
    os.replace(path.with_suffix(".npz"), path)


# name: (mutate(root, tmp_path), error type with strict=True, words the skip reason holds). Replay skips
# the frame, counts it in summary.skipped and integrates the other two. Not here as tests/test_session.py
# and tests/test_replay.py cover them: a missing rgb, a broken depth PNG, a non-.npy radar file, a
# pickled radar array, an all-zero radar frame.
BAD_FRAMES = {
    "depth-missing": (lambda r, t: _file(r, "depth").unlink(), SessionError, ["field 'depth'", "file missing"]),
    "radar-missing": (lambda r, t: _file(r, "radar", "npy").unlink(), SessionError, ["field 'radar'", "file missing"]),
    "rgb-0-bytes": (lambda r, t: _file(r, "rgb").write_bytes(b""), SessionError, ["field 'rgb'", "not a readable PNG"]),
    "rgb-truncated": (lambda r, t: _truncate(_file(r, "rgb")), SessionError, ["field 'rgb'", "not a readable PNG"]),
    "rgb-cut-inside-its-header": (lambda r, t: _file(r, "rgb").write_bytes(_file(r, "rgb").read_bytes()[:20]),
                                  SessionError, ["field 'rgb'", "not a readable PNG"]),
    "rgb-corrupt-pixels": (lambda r, t: _flip_byte(_file(r, "rgb"), 100), SessionError,
                           ["field 'rgb'", "not a readable PNG"]),
    "rgb-a-jpeg": (lambda r, t: _file(r, "rgb").write_bytes(cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))[1]),
                   SessionError, ["field 'rgb'", "no PNG signature"]),
    "rgb-header-claims-100000x100000": (lambda r, t: _png_claims_size(_file(r, "rgb"), 100_000, 100_000), SessionError,
                                        ["field 'rgb'", "PNG header says 100000 x 100000", "at most 8192 x 8192"]),
    "rgb-16-bit": (lambda r, t: _png(_file(r, "rgb"), np.zeros((48, 64, 3), np.uint16)), SessionError,
                   ["field 'rgb'", "expected 8-bit pixels, got uint16"]),
    "rgb-grayscale": (lambda r, t: _png(_file(r, "rgb"), np.zeros((48, 64), np.uint8)), SessionError,
                      ["field 'rgb'", "expected an RGB image"]),
    "depth-8-bit": (lambda r, t: _png(_file(r, "depth"), np.zeros((48, 64), np.uint8)), SessionError,
                    ["field 'depth'", "expected 16-bit pixels, got uint8"]),
    "depth-3-channels": (lambda r, t: _png(_file(r, "depth"), np.zeros((48, 64, 3), np.uint16)), SessionError,
                         ["field 'depth'", "single-channel"]),
    "gt-header-claims-20000x20000": (lambda r, t: _png_claims_size(_file(r, "gt"), 20_000, 20_000), SessionError,
                                     ["field 'gt'", "PNG header says 20000 x 20000"]),
    "gt-symlink-leads-out": (lambda r, t: _symlink_out(r, f"gt/glass/{FRAME:06d}.png", t), SessionError,
                             ["field 'gt'", "outside the session folder"]),
    "radar-0-bytes": (lambda r, t: _file(r, "radar", "npy").write_bytes(b""), SessionError,
                      ["field 'radar'", "not a readable .npy"]),
    "radar-truncated": (lambda r, t: _truncate(_file(r, "radar", "npy")), SessionError,
                        ["field 'radar'", "header says 4800 bytes of data, the file holds"]),
    "radar-header-claims-8-tb": (lambda r, t: _npy_header_only(_file(r, "radar", "npy"), (10**12,)), SessionError,
                                 ["field 'radar'", "shape (1000000000000,)", "at most 16777216 bytes"]),
    "radar-an-npz": (lambda r, t: _npz_as_npy(_file(r, "radar", "npy")), SessionError,
                     ["field 'radar'", "not a readable .npy", "magic string"]),
    "rgb-smaller-than-the-camera": (lambda r, t: _png(_file(r, "rgb"), np.zeros((24, 32, 3), np.uint8)), InputError,
                                    ["rgb: expected 48 x 64", "got 24 x 32"]),
    "depth-size-differs-from-rgb": (lambda r, t: _png(_file(r, "depth"), np.zeros((48, 32), np.uint16)), InputError,
                                    ["depth: expected 48 x 64", "got 48 x 32"]),
    "radar-nan": (lambda r, t: np.save(_file(r, "radar", "npy"), np.full((3, 200), np.nan, np.complex64)), InputError,
                  ["radar: contains NaN or inf"]),
    "radar-bool": (lambda r, t: np.save(_file(r, "radar", "npy"), np.ones(200, bool)), InputError,
                   ["radar:", "dtype bool"]),
    "radar-100-points": (lambda r, t: np.save(_file(r, "radar", "npy"), np.ones(100)), InputError,
                         ["radar:", "shape (100,)", "radar.num_points is 200"]),
    "radar-int16-compound": (lambda r, t: np.save(_file(r, "radar", "npy"), np.zeros((3, 200), INT16_COMPLEX)),
                             InputError, ["radar:", "compound {real, imag}"]),
    "stamp-repeats-the-previous": (lambda r, t: _edit_row(r, 3, "stamp_ns", "0"), SessionError,
                                   ["field 'stamp_ns'", "stamp 0 ns is not after an earlier frame's 0 ns"]),
    "stamp-before-the-previous": (lambda r, t: (_edit_row(r, 2, "stamp_ns", "500"), _edit_row(r, 3, "stamp_ns", "200")),
                                  SessionError,
                                  ["field 'stamp_ns'", "stamp 200 ns is not after an earlier frame's 500"]),
}


@pytest.mark.parametrize("case", list(BAD_FRAMES))
def test_a_bad_frame_is_skipped_counted_and_the_others_integrated(tmp_path, case):
    root = tmp_path / "s"
    _write(root)
    mutate, strict_error, needles = BAD_FRAMES[case]
    mutate(root, tmp_path)
    summary = replay(root, tmp_path / "out", progress=False)
    assert summary.frames == 3 and summary.integrated == 2
    assert [(s["index"], s["line"]) for s in summary.skipped] == [(FRAME, FRAME + 2)]
    reason = summary.skipped[0]["reason"]
    assert all(needle in reason for needle in needles), reason
    written = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert written["skipped"] == summary.skipped and (tmp_path / "out" / "map.npz").is_file()
    with pytest.raises(strict_error):
        replay(root, tmp_path / "strict", progress=False, strict=True)


def test_a_symlink_made_after_opening_is_refused_on_reading(tmp_path):
    root = tmp_path / "s"
    _write(root)
    session = Session.open(root)
    _symlink_out(root, "rgb/000000.png", tmp_path)
    with pytest.raises(SessionError, match=r"line 2, field 'rgb': path 'rgb/000000.png' points outside"):
        session[0]
    assert [type(f) for f in session.frames()] == [FrameFailure, Frame, Frame]


@pytest.mark.parametrize("limit, kind, needle", [("MAX_PNG_BYTES", "rgb", "field 'rgb'"),
                                                 ("MAX_NPY_BYTES", "radar", "field 'radar'")])
def test_files_past_the_size_limits_are_refused_before_decoding(tmp_path, monkeypatch, limit, kind, needle):
    root = tmp_path / "s"
    _write(root, n=1)
    monkeypatch.setattr(session_module, limit, 1000)  # the frame's files are larger
    with pytest.raises(SessionError, match=rf"{needle}: .*(larger than the 1000 bytes allowed|at most 1000 bytes)"):
        Session.open(root)[0]


def test_a_missing_pose_in_the_middle_keeps_the_previous_pose(tmp_path):
    """frames.csv: an empty pose keeps the previous one (docs/session-format.md), bit for bit as if the
    previous pose were written again."""
    root = tmp_path / "s"
    _write(root)  # the second frame has no pose
    filled = tmp_path / "filled"
    shutil.copytree(root, filled)
    rows = [r.split(",") for r in (filled / "frames.csv").read_text().splitlines()]
    assert rows[2][5:] == [""] * 7
    rows[2][5:] = rows[1][5:]
    (filled / "frames.csv").write_text("\n".join(",".join(r) for r in rows) + "\n")
    a, b = replay(root, tmp_path / "a", progress=False), replay(filled, tmp_path / "b", progress=False)
    assert a.integrated == b.integrated == 3 and a.skipped == []
    with np.load(tmp_path / "a" / "map.npz") as x, np.load(tmp_path / "b" / "map.npz") as y:
        for key in ("log_odds", "glass", "observed", "origin_xy_m"):
            assert np.array_equal(x[key], y[key]), key


# ---- ROS 2 bags -------------------------------------------------------------------------------------
def _replace(bag, topic, k, msg):
    """Put ``msg`` in place of the k-th message on ``topic``, at the same bag time."""
    i = bag.on(topic)[k]
    bag.messages[i] = (topic, msg.__msgtype__, bag.messages[i][2], rb.TS.serialize_cdr(msg, msg.__msgtype__))


def _colour(i, pixels, encoding):
    return rb.image_msg(rb.stamp(i), pixels, encoding)


def _depth(i, pixels, encoding="16UC1"):
    return rb.image_msg(rb.stamp(i) + 2_000_000, pixels, encoding)


def _radar(i, amplitude):
    return rb.cloud_msg(rb.stamp(i) - 5_000_000, rb.radar_distances_m(), amplitude)


def _short_image(i):
    msg = _colour(i, rb.content(i)[0], "rgb8")
    return rb.T["sensor_msgs/msg/Image"](header=msg.header, height=msg.height, width=msg.width, encoding=msg.encoding,
                                         is_bigendian=msg.is_bigendian, step=msg.step, data=msg.data[:100])


def _cloud_without_amplitude(i):
    PF = rb.T["sensor_msgs/msg/PointField"]
    x = rb.radar_distances_m()
    return rb.T["sensor_msgs/msg/PointCloud2"](
        header=rb.header(rb.stamp(i) - 5_000_000, "radar_link"), height=1, width=len(x),
        fields=[PF(name="x", offset=0, datatype=PF.FLOAT32, count=1)], is_bigendian=False, point_step=4,
        row_step=4 * len(x), data=x.view(np.uint8), is_dense=True)


def _bent_odom(bag):
    _replace(bag, rb.TOPICS.odom, FRAME, rb.odom_msg(rb.stamp(FRAME), 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0))


# name: (spoil(bag) for frame 1, open_rosbag options, error type with strict=True, words of the reason).
# Not here as tests/test_rosbag.py covers them: a truncated message, a profile on other distances, a
# pose missing past the tolerance (and one in the middle, interpolated), NaN and negative 32FC1 depth.
BAD_BAG_FRAMES = {
    "colour-mono8": (lambda b: _replace(b, rb.TOPICS.colour, FRAME,
                                        _colour(FRAME, rb.content(FRAME)[0][..., 0], "mono8")),
                     {}, SessionError, [rb.TOPICS.colour, "colour encoding 'mono8' not supported"]),
    "depth-8UC1": (lambda b: _replace(b, rb.TOPICS.depth, FRAME, _depth(FRAME, rb.content(FRAME)[1].astype(np.uint8),
                                                                        "8UC1")),
                   {}, SessionError, [rb.TOPICS.depth, "depth encoding '8UC1' not supported"]),
    "colour-smaller-than-camera-info": (lambda b: _replace(b, rb.TOPICS.colour, FRAME,
                                                           _colour(FRAME, rb.content(FRAME)[0][:6, :8], "rgb8")),
                                        {}, SessionError, ["colour image is 8x6, the camera_info says 16x12"]),
    "depth-size-differs-from-colour": (lambda b: _replace(b, rb.TOPICS.depth, FRAME,
                                                          _depth(FRAME, rb.content(FRAME)[1][:, :8])),
                                       {}, SessionError, ["depth image is 8x12, the camera_info says 16x12"]),
    "colour-pixels-cut-short": (lambda b: _replace(b, rb.TOPICS.colour, FRAME, _short_image(FRAME)),
                                {}, SessionError, ["100 bytes of data, 16x12 at step 48"]),
    "radar-no-amplitude-field": (lambda b: _replace(b, rb.TOPICS.radar, FRAME, _cloud_without_amplitude(FRAME)),
                                 {}, SessionError, ["PointCloud2 lacks field(s) amplitude"]),
    "radar-nan": (lambda b: _replace(b, rb.TOPICS.radar, FRAME, _radar(FRAME, np.full(rb.N, np.nan, np.float32))),
                  {}, InputError, ["radar: contains NaN or inf"]),
    "radar-all-zero": (lambda b: _replace(b, rb.TOPICS.radar, FRAME, _radar(FRAME, np.zeros(rb.N, np.float32))),
                       {}, InputError, ["radar: all samples are zero"]),
    "odom-non-unit-quaternion": (_bent_odom, {"pose_tolerance_ms": 30}, SessionError,
                                 [rb.TOPICS.odom, "no pose within 30 ms"]),
}


@pytest.mark.parametrize("case", list(BAD_BAG_FRAMES))
def test_a_bad_bag_frame_is_skipped_counted_and_the_others_integrated(tmp_path, case):
    spoil, options, strict_error, needles = BAD_BAG_FRAMES[case]
    bag = rb.standard_bag(3)
    spoil(bag)
    path = bag.write(tmp_path / "bag")
    summary = replay(open_rosbag(path, **options), tmp_path / "out", progress=False)
    assert summary.frames == 3 and summary.integrated == 2
    assert [s["index"] for s in summary.skipped] == [FRAME]
    reason = summary.skipped[0]["reason"]
    assert all(needle in reason for needle in needles), reason
    if case == "odom-non-unit-quaternion":
        assert summary.reader_stats["unreadable"] == {rb.TOPICS.odom: 1}
    with pytest.raises(strict_error):
        replay(open_rosbag(path, **options), tmp_path / "strict", progress=False, strict=True)


def _data_file(path):
    return next(p for p in path.iterdir() if p.suffix in (".db3", ".mcap"))


def _huge_camera_info(tmp_path):
    bag = rb.standard_bag(1)
    _replace(bag, rb.TOPICS.colour_info, 0, rb.info_msg(rb.T0_NS, 100_000, 12, rb.FX, rb.FY, rb.CX, rb.CY,
                                                      "camera_color_optical_frame"))
    return bag.write(tmp_path / "bag")


def _spoilt(tmp_path, plugin, spoil):
    path = rb.standard_bag(2).write(tmp_path / "bag", plugin)
    spoil(path)
    return path


# name: make(tmp_path) -> the path to open, and the words of the SessionError. Not here as
# tests/test_rosbag.py covers them: missing topics, intrinsics, extrinsics and poses.
BAD_BAGS = {
    "no-such-path": (lambda t: t / "absent", ["absent", "no such file or folder"]),
    "empty-bag": (lambda t: rb.Bag().write(t / "bag"), ["no messages on the colour topic", "the bag has no messages"]),
    "metadata-empty": (lambda t: _spoilt(t, "sqlite3", lambda p: (p / "metadata.yaml").write_text("")),
                       ["not a readable ROS 2 bag"]),
    "metadata-not-yaml": (lambda t: _spoilt(t, "sqlite3", lambda p: (p / "metadata.yaml").write_text("a: [1, 2\n")),
                          ["not a readable ROS 2 bag", "YAML"]),
    "db3-missing": (lambda t: _spoilt(t, "sqlite3", lambda p: _data_file(p).unlink()), ["not a readable ROS 2 bag"]),
    "db3-0-bytes": (lambda t: _spoilt(t, "sqlite3", lambda p: _data_file(p).write_bytes(b"")),
                    ["not a readable ROS 2 bag"]),
    "db3-truncated": (lambda t: _spoilt(t, "sqlite3", lambda p: _truncate(_data_file(p))),
                      ["not a readable ROS 2 bag", "malformed"]),
    "mcap-truncated": (lambda t: _spoilt(t, "mcap", lambda p: _truncate(_data_file(p))), ["not a readable ROS 2 bag"]),
    "camera-info-100000-wide": (_huge_camera_info, ["100000 x 12 pixels", "at most 8192 x 8192"]),
}


@pytest.mark.parametrize("case", list(BAD_BAGS))
def test_a_bag_that_cannot_be_opened_is_one_session_error(tmp_path, case):
    make, needles = BAD_BAGS[case]
    with pytest.raises(SessionError) as info:
        open_recording(make(tmp_path))
    message = str(info.value)
    assert all(needle in message for needle in needles), message


def _messages_failing_after(n):
    """rosbags' Reader.messages, raising as its MCAP reader does on a damaged record after ``n`` messages."""
    from rosbags.rosbag2 import Reader

    real = Reader.messages

    def messages(self, *args, **kwargs):
        for i, item in enumerate(real(self, *args, **kwargs)):
            if i == n:
                raise OverflowError("Python int too large to convert to C ssize_t")
            yield item

    return messages


def test_a_bag_unreadable_past_some_message_fails_to_open(tmp_path, monkeypatch):
    path = rb.standard_bag(3).write(tmp_path / "bag", "mcap")
    monkeypatch.setattr("rosbags.rosbag2.Reader.messages", _messages_failing_after(5))
    with pytest.raises(SessionError, match="not a readable ROS 2 bag: reading its messages failed .OverflowError"):
        open_rosbag(path)


def test_a_bag_damaged_after_opening_fails_the_frames_left_and_replay_goes_on(tmp_path, monkeypatch):
    path = rb.standard_bag(5).write(tmp_path / "bag", "mcap")
    rec = open_rosbag(path)
    monkeypatch.setattr("rosbags.rosbag2.Reader.messages", _messages_failing_after(10))
    kinds = [type(f) for f in rec.frames()]
    read = kinds.index(FrameFailure)
    assert 0 < read < 5 and kinds == [Frame] * read + [FrameFailure] * (5 - read)
    summary = replay(rec, tmp_path / "out", progress=False)
    assert summary.integrated == read and [s["index"] for s in summary.skipped] == list(range(read, 5))
    assert all("reading its messages failed (OverflowError" in s["reason"] for s in summary.skipped)
    with pytest.raises(SessionError):
        replay(rec, tmp_path / "strict", progress=False, strict=True)


@pytest.mark.parametrize("plugin", ["sqlite3", "mcap"])
def test_corrupt_bytes_in_a_bag_give_session_errors_or_frame_failures_only(tmp_path, plugin):
    """64 random bytes written over a bag at 24 places: it opens and yields frames or FrameFailures,
    or fails to open with SessionError."""
    source = rb.standard_bag(5).write(tmp_path / "source", plugin)
    size = _data_file(source).stat().st_size
    rng = np.random.default_rng(1)
    outcomes = set()
    for k, offset in enumerate(np.linspace(0, size - 64, 24).astype(int)):
        path = tmp_path / f"bag{k}"
        shutil.copytree(source, path)
        with open(_data_file(path), "r+b") as fh:
            fh.seek(offset)
            fh.write(rng.integers(0, 256, 64, dtype=np.uint8).tobytes())
        try:
            frames = list(open_recording(path).frames())
        except SessionError as exc:
            assert str(path) in str(exc)
            outcomes.add("refused")
        else:
            assert all(isinstance(f, (Frame, FrameFailure)) for f in frames)
            outcomes.add("read")
    assert outcomes == {"refused", "read"}


# ---- Acconeer .h5 recordings ------------------------------------------------------------------------
ENTRY = "sessions/session_0/group_0/entry_0"


def _declared_only(path, shape, columns_frames=None):
    """Replace the frame dataset (and the per-frame columns) by chunked ones of ``shape`` with no data."""
    with h5py.File(path, "a") as h5:
        del h5[f"{ENTRY}/result/frame"]
        h5.create_dataset(f"{ENTRY}/result/frame", shape=shape, dtype=INT16_COMPLEX,
                          chunks=(1, min(shape[1], 64), min(shape[2], 64)))
        for name, dtype in (("tick", np.int64), ("temperature", np.int64), ("data_saturated", bool),
                            ("frame_delayed", bool), ("calibration_needed", bool)):
            del h5[f"{ENTRY}/result/{name}"]
            h5.create_dataset(f"{ENTRY}/result/{name}", shape=(shape[0],), dtype=dtype, chunks=(1024,))


def test_a_frame_dataset_of_absurd_size_is_refused_before_reading(tmp_path):
    wide = dict(PAPER_SUBSWEEP, num_points=100_000, step_length=1)
    path = write_recording(tmp_path / "wide.h5", np.ones((2, 3, 100_000), np.complex64), [wide])
    with pytest.raises(SessionError, match=r"result/frame'?: shape \(2, 3, 100000\) is not an A121 recording's: "
                                           r"expected at most 65535 samples"):
        read_recording(path)
    path = write_recording(tmp_path / "long.h5", paper_frames(2))
    _declared_only(path, (10**11, 3, 200))
    assert path.stat().st_size < 1 << 20  # 10^11 frames declared, none stored
    with pytest.raises(SessionError, match=r"shape \(100000000000, 3, 200\) .* 16777216 frames"):
        read_recording(path)


def test_nan_samples_are_an_unusable_frame_named_and_the_others_read(tmp_path, capsys):
    frames = paper_frames(3)
    path = write_recording(tmp_path / "nan.h5", frames)
    with h5py.File(path, "a") as h5:  # a float recording, which Acconeer's clients never write
        del h5[f"{ENTRY}/result/frame"]
        floats = np.zeros(frames.shape, [("real", "<f4"), ("imag", "<f4")])
        floats["real"], floats["imag"] = frames.real, frames.imag
        floats["real"][1, 0, 7] = np.nan
        h5[f"{ENTRY}/result/frame"] = floats
    with read_recording(path) as rec:
        with pytest.raises(InputError, match=rf"{path} frame 1: contains NaN or inf"):
            rec.profile_of(rec[1])
        assert rec.profile_of(rec[2]).amplitude.shape == (200,)
    assert acconeer_h5.run(cli([str(path)])) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and "unusable frame (contains NaN or inf)" in lines[1]
    assert [float(lines[i].split()[4]) for i in (0, 2)] == [pytest.approx(2.0, abs=0.01)] * 2  # metres


def test_a_0_byte_h5_is_not_hdf5(tmp_path):
    path = tmp_path / "empty.h5"
    path.write_bytes(b"")
    with pytest.raises(SessionError, match="not an HDF5 file"):
        read_recording(path)


def test_json_nested_too_deeply_in_a_recording_is_a_session_error(tmp_path):
    path = write_recording(tmp_path / "deep.h5", paper_frames(2))
    _rewrite(path, "sessions/session_0/session_config", "[" * 100_000 + "]" * 100_000)
    with pytest.raises(SessionError, match="session_config'?: not valid JSON for a recording: nested too deeply"):
        read_recording(path)


# ---- scene files ------------------------------------------------------------------------------------
def test_a_scene_names_no_file():
    from glassnav.sim.scene import SceneError, parse_scene
    from tests.conftest import PANE_SCENE

    for where, scene in (("scene", {**PANE_SCENE, "texture": "/etc/passwd"}),
                         ("walls[0]", {**PANE_SCENE, "walls": [{**PANE_SCENE["walls"][0], "texture": "../x.png"}]})):
        with pytest.raises(SceneError, match=rf"{re.escape(where)}: unknown field\(s\) \['texture'\]"):
            parse_scene(scene)


def test_a_scene_file_nested_too_deeply_is_a_scene_error(tmp_path):
    from glassnav.sim.scene import SceneError, load_scene

    path = tmp_path / "deep.json"
    path.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(SceneError):
        load_scene(path)
