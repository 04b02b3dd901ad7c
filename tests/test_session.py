import json
import os
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from glassnav.config import CameraConfig, RadarConfig
from glassnav.errors import InputError, SessionError
from glassnav.geometry import from_xy_yaw
from glassnav.session import Session, SessionWriter


def _write(root, n=3, camera=None):
    camera = camera or CameraConfig(width=64, height=48, fx=40.0, fy=40.0, cx=32.0, cy=24.0)
    rng = np.random.default_rng(0)
    poses = [from_xy_yaw(0.1 * i, 0.0, 0.05 * i) for i in range(n)]
    with SessionWriter(root, camera, RadarConfig(), np.eye(4), np.eye(4)) as w:
        for i, pose in enumerate(poses):
            rgb = rng.integers(0, 255, (camera.height, camera.width, 3), dtype=np.uint8)
            depth = rng.integers(0, 6000, (camera.height, camera.width), dtype=np.uint16)
            iq = (rng.normal(size=(3, 200)) + 1j * rng.normal(size=(3, 200))).astype(np.complex64)
            w.add(rgb, depth, iq, pose if i != 1 else None, stamp_ns=1000 * i, gt_glass=depth > 3000)
    return poses


def test_write_then_read_round_trip(tmp_path):
    poses = _write(tmp_path / "s")
    session = Session.open(tmp_path / "s")
    assert len(session) == 3
    assert session.camera.width == 64 and session.radar.num_points == 200
    f0, f1 = session[0], session[1]
    assert f0.rgb.dtype == np.uint8 and f0.rgb.shape == (48, 64, 3)
    assert f0.depth.dtype == np.uint16
    assert f0.radar.dtype == np.complex64 and f0.radar.shape == (3, 200)
    assert f1.world_from_base is None  # empty pose cells
    assert session[2].world_from_base == pytest.approx(poses[2], abs=1e-8)
    assert f0.stamp_ns == 0 and session[2].stamp_ns == 2000
    assert np.array_equal(f0.gt_glass, f0.depth > 3000)


def test_rgb_is_stored_in_rgb_order(tmp_path):
    camera = CameraConfig(width=4, height=2, fx=2.0, fy=2.0, cx=2.0, cy=1.0)
    rgb = np.zeros((2, 4, 3), np.uint8)
    rgb[..., 0] = 200  # pure red
    with SessionWriter(tmp_path, camera, RadarConfig(), np.eye(4), np.eye(4)) as w:
        w.add(rgb, np.zeros((2, 4), np.uint16), np.ones(200))
    assert cv2.imread(str(tmp_path / "rgb" / "000000.png"))[0, 0].tolist() == [0, 0, 200]  # BGR on disk
    assert Session.open(tmp_path)[0].rgb[0, 0].tolist() == [200, 0, 0]


def test_writer_never_overwrites_a_session(tmp_path):
    _write(tmp_path / "s", n=2)
    before = (tmp_path / "s" / "frames.csv").read_bytes()
    with pytest.raises(SessionError, match="already holds a session"):
        SessionWriter(tmp_path / "s", CameraConfig(), RadarConfig(), np.eye(4), np.eye(4))
    assert (tmp_path / "s" / "frames.csv").read_bytes() == before and len(Session.open(tmp_path / "s")) == 2


def test_writer_refuses_what_it_could_not_read_back_and_writes_nothing_for_it(tmp_path):
    camera = CameraConfig(width=4, height=2, fx=2.0, fy=2.0, cx=2.0, cy=1.0)
    rgb, depth, radar = np.zeros((2, 4, 3), np.uint8), np.zeros((2, 4), np.uint16), np.ones(200)
    bad = [({"stamp_ns": 1.7e18}, "stamp_ns: expected integer nanoseconds"), ({"stamp_ns": 50}, "not after"),
           ({"stamp_ns": 100}, "stamp_ns: 100 is not after the last frame's 100"),
           ({"rgb": np.full((2, 4, 3), 0.5, np.float32)}, "rgb: expected dtype uint8"),
           ({"rgb": np.zeros((3, 4, 3), np.uint8)}, "rgb: expected 2 x 4"),
           ({"depth": np.zeros((2, 5), np.uint16)}, "depth: expected 2 x 4"),
           ({"radar": np.array([object()] * 3)}, "radar: expected a 1-D or 2-D numeric array"),
           ({"radar": np.ones((2, 3, 4))}, "radar: expected a 1-D or 2-D numeric array"),
           ({"world_from_base": np.full((4, 4), np.nan)}, "world_from_base"),
           ({"world_from_base": np.diag([2.0, 2.0, 2.0, 1.0])}, "world_from_base")]
    with SessionWriter(tmp_path / "s", camera, RadarConfig(), np.eye(4), np.eye(4)) as w:
        w.add(rgb, depth, radar, stamp_ns=100)
        for change, message in bad:
            args = {"rgb": rgb, "depth": depth, "radar": radar, "world_from_base": None, "stamp_ns": 200, **change}
            with pytest.raises(InputError, match=re.escape(message)):
                w.add(**args)
        w.add(rgb, depth, radar, stamp_ns=np.int64(200))
    session = Session.open(tmp_path / "s")
    assert len(session) == 2 and [r.stamp_ns for r in session.records] == [100, 200]
    assert sorted(p.name for p in (tmp_path / "s" / "rgb").iterdir()) == ["000000.png", "000001.png"]


def test_a_row_cut_off_by_a_full_disk_is_taken_back_and_the_session_opens(tmp_path, monkeypatch):
    import glassnav.session as session_module

    camera = CameraConfig(width=4, height=2, fx=2.0, fy=2.0, cx=2.0, cy=1.0)
    frame = (np.zeros((2, 4, 3), np.uint8), np.zeros((2, 4), np.uint16), np.ones(200))
    real_write = os.write

    def disk_fills(fd, data):  # the first 12 bytes of the row reach the disk, then it is full
        real_write(fd, data[:12])
        raise OSError(28, "No space left on device")

    with SessionWriter(tmp_path / "s", camera, RadarConfig(), np.eye(4), np.eye(4)) as w:
        for i in range(3):
            w.add(*frame, stamp_ns=i)
        monkeypatch.setattr(session_module.os, "write", disk_fills)
        with pytest.raises(OSError, match="No space left"):
            w.add(*frame, stamp_ns=3)
        monkeypatch.setattr(session_module.os, "write", real_write)
        w.add(*frame, world_from_base=from_xy_yaw(1.0, 2.0, 0.7), stamp_ns=4)  # space again: after the whole rows
    session = Session.open(tmp_path / "s")
    assert [r.stamp_ns for r in session.records] == [0, 1, 2, 4] and [r.index for r in session.records] == [0, 1, 2, 3]
    data = (tmp_path / "s" / "frames.csv").read_bytes()
    last = data.rstrip(b"\r\n").rsplit(b"\r\n", 1)[-1]
    assert len(last.split(b",")) == 12 and len(last.split(b",")[-1]) > 3  # the last cell holds qw, a number
    for cut in (b"3,3,rgb/000003.png,dep", last[:-3]):  # a power cut in a row, or inside its last cell (qw)
        (tmp_path / "s" / "frames.csv").write_bytes(data + cut)
        assert len(Session.open(tmp_path / "s")) == 4


def test_two_writers_never_share_a_folder(tmp_path, monkeypatch):
    """Another writer creates frames.csv after this one looked: the exclusive create refuses it."""
    camera = CameraConfig(width=4, height=2, fx=2.0, fy=2.0, cx=2.0, cy=1.0)
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "frames.csv").write_text("theirs")
    monkeypatch.setattr(Path, "exists", lambda self: False)  # the check ran before the other writer's create
    with pytest.raises(SessionError, match="another writer made it just now"):
        SessionWriter(tmp_path / "s", camera, RadarConfig(), np.eye(4), np.eye(4))
    monkeypatch.undo()
    assert (tmp_path / "s" / "frames.csv").read_text() == "theirs" and not (tmp_path / "s" / "session.json").exists()


def test_writer_stores_float_metres_in_sensor_units(tmp_path):
    camera = CameraConfig(width=4, height=2, fx=2.0, fy=2.0, cx=2.0, cy=1.0)  # depth_scale_m 0.001
    depth_m = np.array([[2.7, 0.0, np.nan, np.inf], [-1.0, 0.0004, 0.0006, 65.5]], np.float32)
    with SessionWriter(tmp_path / "s", camera, RadarConfig(), np.eye(4), np.eye(4)) as w:
        w.add(np.zeros((2, 4, 3), np.uint8), depth_m, np.ones(200))
        with pytest.raises(InputError, match="depth: 70.00 m does not fit"):
            w.add(np.zeros((2, 4, 3), np.uint8), np.full((2, 4), 70.0), np.ones(200))
        with pytest.raises(InputError, match="depth: expected uint16 sensor units or float metres, got int32"):
            w.add(np.zeros((2, 4, 3), np.uint8), np.zeros((2, 4), np.int32), np.ones(200))
    session = Session.open(tmp_path / "s")
    assert len(session) == 1  # the rejected frames left nothing behind
    assert session[0].depth.tolist() == [[2700, 0, 0, 0], [0, 0, 1, 65500]]


def _edit_header(root, **changes):
    path = root / "session.json"
    data = json.loads(path.read_text())
    for key, value in changes.items():
        if value is None:
            data.pop(key)
        else:
            data[key] = value
    path.write_text(json.dumps(data))


def test_radar_fields_a_session_leaves_out_come_from_the_config(tmp_path, caplog):
    from glassnav.config import GlassnavConfig

    _write(tmp_path, n=1)
    data = json.loads((tmp_path / "session.json").read_text())
    data["radar"] = {k: data["radar"][k] for k in ("start_point", "num_points", "step_length", "base_step_length_m")}
    _edit_header(tmp_path, radar=data["radar"])
    asked = GlassnavConfig.from_dict({"radar": {"beamwidth_deg": 25.0, "profile": 2}, "camera": {"fx": 99.0}})
    used = Session.open(tmp_path).apply_to(asked)
    assert (used.radar.beamwidth_deg, used.radar.profile, used.radar.num_points) == (25.0, 2, 200)
    assert used.camera.fx == 40.0  # the recording's intrinsics win, and say so
    assert "the recording's camera.fx = 40.0 replaces the configuration's 99.0" in caplog.text


@pytest.mark.parametrize("changes, needle", [
    ({"version": 2}, "field 'version'"),
    ({"format": "other"}, "field 'format'"),
    ({"camera": {"width": 64}}, "camera.height"),
    ({"base_from_camera": None}, "base_from_camera"),
    ({"camera_from_radar": (2 * np.eye(4)).tolist()}, "camera_from_radar"),
])
def test_malformed_header_names_the_field(tmp_path, changes, needle):
    _write(tmp_path, n=1)
    _edit_header(tmp_path, **changes)
    with pytest.raises(SessionError, match=needle) as info:
        Session.open(tmp_path)
    assert "session.json" in str(info.value)


def test_invalid_json_names_the_line(tmp_path):
    _write(tmp_path, n=1)
    (tmp_path / "session.json").write_text('{\n  "format": "glassnav-session",\n  "version": 1,,\n}')
    with pytest.raises(SessionError, match="line 3"):
        Session.open(tmp_path)


def test_empty_header_and_missing_files(tmp_path):
    with pytest.raises(SessionError, match="session.json"):
        Session.open(tmp_path)
    _write(tmp_path, n=1)
    (tmp_path / "session.json").write_text("")
    with pytest.raises(SessionError, match="not valid JSON"):
        Session.open(tmp_path)


def _edit_row(root, line, column, value):
    path = root / "frames.csv"
    rows = [r.split(",") for r in path.read_text().splitlines()]
    rows[line - 1][rows[0].index(column)] = value
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")


@pytest.mark.parametrize("column, value, needle", [
    ("stamp_ns", "soon", "line 4, field 'stamp_ns'"),
    ("rgb", "", "line 4, field 'rgb'"),
    ("depth", "../../etc/passwd", "outside the session folder"),
    ("qw", "", "line 4, field 'x..qw'"),
    ("qw", "3.0", "unit length"),
])
def test_malformed_row_names_line_and_field(tmp_path, column, value, needle):
    _write(tmp_path)
    _edit_row(tmp_path, 4, column, value)  # the third frame, which has a pose
    with pytest.raises(SessionError, match=needle):
        Session.open(tmp_path)


def test_missing_header_column(tmp_path):
    _write(tmp_path)
    path = tmp_path / "frames.csv"
    path.write_text(path.read_text().replace("stamp_ns", "time"))
    with pytest.raises(SessionError, match="line 1"):
        Session.open(tmp_path)


def test_missing_and_corrupt_frame_files_are_named(tmp_path):
    _write(tmp_path)
    (tmp_path / "rgb" / "000001.png").unlink()
    (tmp_path / "depth" / "000002.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    (tmp_path / "radar" / "000000.npy").write_bytes(b"not numpy")
    session = Session.open(tmp_path)
    with pytest.raises(SessionError, match=r"000000.npy.*line 2.*not a readable .npy"):
        session[0]
    with pytest.raises(SessionError, match=r"000001.png.*file missing"):
        session[1]
    with pytest.raises(SessionError, match=r"000002.png.*not a readable PNG"):
        session[2]


def test_pickled_radar_is_refused(tmp_path):
    _write(tmp_path, n=1)
    np.save(tmp_path / "radar" / "000000.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(SessionError, match="npy"):
        Session.open(tmp_path)[0]


def test_unknown_fields_are_ignored_with_a_warning(tmp_path, caplog):
    _write(tmp_path, n=1)
    _edit_header(tmp_path, description="hallway")
    Session.open(tmp_path)
    assert "description" in caplog.text
