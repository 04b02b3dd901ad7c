"""Property-based tests: whatever arrays reach ``GlassCostmap.update`` and whatever bytes lie in a session
folder, only glassnav's own errors come out, a rejected frame leaves the map as it was, and the grid stays
within its clamping bounds.

Profiles: ``ci`` (the default, a few dozen examples per test, reproducible) and ``long`` (2000 examples,
fresh ones each run), chosen with GLASSNAV_HYPOTHESIS_PROFILE::

    GLASSNAV_HYPOTHESIS_PROFILE=long python -m pytest -q tests/test_properties.py
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from glassnav import GlassCostmap, GlassnavConfig
from glassnav.config import CameraConfig, ModelConfig, RadarConfig
from glassnav.errors import GlassnavError
from glassnav.geometry import quaternion_to_matrix
from glassnav.radar import synthetic_iq
from glassnav.session import Frame, Session
from tests.test_glass_costmap import _same, _snapshot
from tests.test_session import _write

_SLOW = [HealthCheck.too_slow, HealthCheck.data_too_large]
settings.register_profile("ci", max_examples=40, deadline=None, derandomize=True, suppress_health_check=_SLOW)
settings.register_profile("long", max_examples=2000, deadline=None, suppress_health_check=_SLOW)
PROFILE = settings.get_profile(os.environ.get("GLASSNAV_HYPOTHESIS_PROFILE", "ci"))

CAMERA = CameraConfig().scaled_to(32, 24)
# The radar prior as the glass mask: these properties are about input handling, not the network.
CONFIG = dataclasses.replace(GlassnavConfig(), camera=CAMERA, model=ModelConfig(path="none"))
H, W = CAMERA.height, CAMERA.width
N = RadarConfig().num_points
DTYPES = (np.uint8, np.uint16, np.int32, np.float32, np.float64, np.bool_, np.complex128)
NASTY = (math.nan, math.inf, -math.inf, 0.0, -0.0, 1e300, -1e300, 3.5e38, 1e-310, -1.0)


# ---- strategies: arrays of every kind ----------------------------------------------------------------
def elements(dtype, low: float, high: float):
    """Values of ``dtype``: for floats mostly in [low, high], else anything at all (NaN, inf, huge,
    negative, subnormal); integers, bools and complex over their whole range, NaN and inf included."""
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        width = dtype.itemsize * 8
        nasty = [v for v in NASTY if width == 64 or not math.isfinite(v)
                 or (abs(v) <= float(np.finfo(np.float32).max) and float(np.float32(v)) == v)]
        return st.one_of(st.floats(low, high, width=width), st.sampled_from(nasty), st.floats(width=width))
    return hnp.from_dtype(dtype)


def arrays(dtypes, shapes, low: float, high: float):
    return st.tuples(st.sampled_from(dtypes), shapes).flatmap(
        lambda ds: hnp.arrays(ds[0], ds[1], elements=elements(ds[0], low, high)))


ODD_SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=8)
RGB = st.one_of(arrays((np.uint8,), st.just((H, W, 3)), 0, 255),
                arrays(DTYPES, st.sampled_from([(H, W, 3), (H, W), (H, W, 4), (W, H, 3)]), 0, 255),
                arrays(DTYPES, ODD_SHAPES, 0, 255))
DEPTH = st.one_of(st.integers(0, 65535).map(lambda mm: np.full((H, W), mm, np.uint16)),  # a wall
                  arrays((np.uint16, np.float32, np.float64), st.just((H, W)), 0.0, 8.0),
                  arrays(DTYPES, st.sampled_from([(H, W), (H, W, 1), (W, H), (H * W,)]), 0.0, 8.0),
                  arrays(DTYPES, ODD_SHAPES, 0.0, 8.0))
RADAR = st.one_of(st.builds(lambda r, a, seed: synthetic_iq(r, a, RadarConfig(), rng=seed),  # a reflector
                            st.floats(0.3, 12.0), st.floats(0.0, 1e5), st.integers(0, 2**32 - 1)),
                  arrays((np.complex128, np.float32, np.float64, np.int32), st.sampled_from([(N,), (3, N), (1, N)]),
                         0.0, 1e4),
                  arrays(DTYPES, st.sampled_from([(N,), (3, N), (0, N), (N - 1,), (2, 3, N)]), 0.0, 1e4),
                  arrays(DTYPES, ODD_SHAPES, 0.0, 1e4))


# Positions near the map (within 20 m, including a hair off a cell boundary) or far from it (a pose
# glitch the map's cell budget refuses, or past the 1e6 m limit).
NEAR = st.one_of(st.floats(-20, 20), st.sampled_from([1e-8, -1e-8, 5e3, -1e5]))


@st.composite
def rigid(draw):
    """A 4x4 rigid transform within 20 m of the origin, perhaps nudged (within or past the tolerance)
    and cast to another dtype."""
    q = np.array(draw(st.tuples(*[st.floats(-1, 1)] * 4)))
    q = q / np.linalg.norm(q) if np.linalg.norm(q) > 0.1 else np.array([0.0, 0.0, 0.0, 1.0])
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(*q)
    m[:3, 3] = draw(st.tuples(*[NEAR] * 3))
    m[:3, :3] += draw(st.sampled_from([0.0, 1e-6, 1e-2]))
    return m.astype(draw(st.sampled_from([np.float64, np.float32, np.int32, np.complex128, np.bool_])))


POSITION = st.one_of(NEAR, st.sampled_from([math.nan, math.inf, -math.inf, 2e6, -1e30, 1e300]))


def pose_elements(dtype):
    """Pose array values: within 20 of zero, or anything finite (where the dtype holds it)."""
    dtype = np.dtype(dtype)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        far = [v for v in (int(info.min), int(info.max)) if abs(v) > 1e6]
        near = st.integers(max(-20, int(info.min)), min(20, int(info.max)))
        return st.one_of(near, st.sampled_from(far)) if far else near
    if dtype.kind == "f":
        return st.one_of(elements(dtype, -20, 20), hnp.from_dtype(dtype))
    return hnp.from_dtype(dtype)


POSE_ARRAYS = st.tuples(st.sampled_from(DTYPES), st.sampled_from([(4, 4), (3,), (3, 3), (2,)])).flatmap(
    lambda ds: hnp.arrays(ds[0], ds[1], elements=pose_elements(ds[0])))
POSE = st.one_of(st.none(), st.tuples(POSITION, POSITION, st.floats()), rigid(), POSE_ARRAYS)


def pane_frame(wall_m: float, pane_at: float, amplitude: float, seed: int, pose) -> tuple:
    """A frame that marks glass: a wall ``wall_m`` away seen through a pane the radar finds at a
    fraction ``pane_at`` of the way."""
    rgb = np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), round(wall_m * 1000), np.uint16)
    iq = synthetic_iq(0.5 + pane_at * (wall_m - 0.8), amplitude, RadarConfig(), rng=seed)
    return rgb, depth, iq, pose


PANE_FRAME = st.builds(pane_frame, st.floats(1.5, 5.5), st.floats(0.0, 1.0), st.floats(200.0, 1e5),
                       st.integers(0, 2**32 - 1), POSE)
FRAME = st.one_of(st.tuples(RGB, DEPTH, RADAR, POSE), PANE_FRAME)


@settings(PROFILE)
@given(st.lists(st.tuples(FRAME, st.integers(1, 6)), min_size=1, max_size=3))
def test_update_raises_only_glassnav_errors_and_keeps_the_grid_in_bounds(frames):
    """Each frame is applied 1-6 times in a row, so that accepted ones reach the clamps."""
    costmap = GlassCostmap(CONFIG)
    grid = CONFIG.grid
    for frame, times in frames:
        for _ in range(times):
            before, count, pose = _snapshot(costmap), costmap.frames, costmap.world_from_base
            try:
                costmap.update(*frame)
            except GlassnavError:
                assert _same(before, _snapshot(costmap)), "a rejected frame changed the map"
                assert costmap.frames == count and np.array_equal(costmap.world_from_base, pose)
                break
            m = costmap.grid_map()
            assert np.all((m.log_odds >= grid.clamp_min) & (m.log_odds <= grid.clamp_max))
            assert np.all((m.glass >= 0.0) & (m.glass <= grid.glass_clamp_max))


# ---- session folders ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A good three-frame session (64 x 48) to spoil a copy of."""
    root = tmp_path_factory.mktemp("template") / "s"
    _write(root)
    return root


def _json_values():
    scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=8))
    return st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                        max_leaves=12)


@st.composite
def session_json(draw, good: dict):
    """session.json text: the good header with one field (or a camera/radar field) replaced, JSON of
    any shape, or any text or bytes."""
    kind = draw(st.sampled_from(["field", "field", "json", "text", "bytes"]))
    if kind == "field":
        header = json.loads(json.dumps(good))
        section = draw(st.sampled_from([None, "camera", "radar"]))
        target = header if section is None else header[section]
        key = draw(st.one_of(st.sampled_from(sorted(target)), st.text(max_size=6)))
        if draw(st.booleans()):
            target.pop(key, None)
        else:
            target[key] = draw(st.one_of(_json_values(), st.integers(-10**12, 10**12), st.floats()))
        return json.dumps(header)
    if kind == "json":
        return json.dumps(draw(_json_values()))
    if kind == "text":
        return draw(st.text(max_size=200))
    return draw(st.binary(max_size=200))


CELLS = st.one_of(st.sampled_from(["0", "1", "-1", "1e400", "nan", "inf", "", "0.5", "3", "1_000", "٣",
                                   "99999999999999999999999", "rgb/000000.png", "depth/000000.png",
                                   "radar/000000.npy", "gt/glass/000001.png", "session.json", "frames.csv", ".",
                                   "..", "../s/rgb/000000.png", "/etc/passwd", "rgb", "rgb/missing.png",
                                   "rgb/../depth/000000.png", "\x00", '"', "a,b", "\n"]),
                  st.text(max_size=12))


@st.composite
def frames_csv(draw, good: str):
    """frames.csv text: the good rows with a few cells replaced and rows dropped, repeated or swapped,
    rows of random cells under the good header, or any text or bytes."""
    kind = draw(st.sampled_from(["cells", "cells", "rows", "text", "bytes"]))
    lines = good.splitlines()
    header = lines[0].split(",")
    if kind == "cells":
        rows = [line.split(",") for line in lines[1:]]
        rows = draw(st.lists(st.sampled_from(rows), min_size=0, max_size=5))
        rows = [list(r) for r in rows]
        for _ in range(draw(st.integers(0, 4))):
            if rows:
                row = rows[draw(st.integers(0, len(rows) - 1))]
                row[draw(st.integers(0, len(row) - 1))] = draw(CELLS)
        return "\n".join(",".join(r) for r in [header, *rows]) + draw(st.sampled_from(["\n", "", "\n\n", "\r\n"]))
    if kind == "rows":
        rows = draw(st.lists(st.lists(CELLS, max_size=14), max_size=4))
        return "\n".join(",".join(r) for r in [draw(st.permutations(header)), *rows]) + "\n"
    if kind == "text":
        return draw(st.text(max_size=300))
    return draw(st.binary(max_size=300))


def _write_file(path: Path, content) -> None:
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)


def _read_everything(root: Path) -> None:
    """Open the session and read every frame, both ways: only GlassnavError may come out."""
    try:
        session = Session.open(root)
    except GlassnavError:
        return
    GlassCostmap(session.apply_to(CONFIG))  # what it says about the camera and radar is usable
    for i, frame in enumerate(session.frames()):
        assert isinstance(frame, Frame) or isinstance(frame.error, GlassnavError)
        try:
            session[i]
        except GlassnavError:
            pass


@settings(PROFILE)
@given(data=st.data())
def test_any_session_json_and_frames_csv_give_glassnav_errors_only(template, data):
    good_json = json.loads((template / "session.json").read_text())
    good_csv = (template / "frames.csv").read_text()
    header = data.draw(st.one_of(st.none(), session_json(good_json)), label="session.json")
    index = data.draw(st.one_of(st.none(), frames_csv(good_csv)), label="frames.csv")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        shutil.copytree(template, root)
        if header is not None:
            _write_file(root / "session.json", header)
        if index is not None:
            _write_file(root / "frames.csv", index)
        _read_everything(root)


FILES = ["rgb/000000.png", "depth/000000.png", "radar/000000.npy", "gt/glass/000000.png"]


@st.composite
def spoilt(draw, good: bytes):
    """``good`` truncated, with bytes overwritten, or replaced by random bytes."""
    kind = draw(st.sampled_from(["truncate", "overwrite", "overwrite", "random"]))
    if kind == "truncate":
        return good[:draw(st.integers(0, len(good)))]
    if kind == "random":
        return draw(st.binary(max_size=512))
    data = bytearray(good)
    for _ in range(draw(st.integers(1, 8))):
        at = draw(st.integers(0, len(data) - 1))
        chunk = draw(st.binary(min_size=1, max_size=16))
        data[at:at + len(chunk)] = chunk
    return bytes(data)


@settings(PROFILE)
@given(data=st.data())
def test_any_bytes_in_a_frame_file_give_glassnav_errors_only(template, data):
    name = data.draw(st.sampled_from(FILES), label="file")
    content = data.draw(spoilt((template / name).read_bytes()), label="content")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "s"
        shutil.copytree(template, root)
        (root / name).write_bytes(content)
        session = Session.open(root)
        try:
            frame = session[0]
        except GlassnavError:
            return
        assert frame.rgb.dtype == np.uint8 and frame.rgb.ndim == 3 and frame.rgb.shape[2] == 3
        assert frame.depth.dtype == np.uint16 and frame.depth.ndim == 2
