"""RealSenseCamera without a camera: the SDK's software device makes known colour and depth frames,
the SDK's own recorder writes them to a .db3 recording in tmp_path, and RealSenseCamera plays it back."""

import gc
import sqlite3
import sys
from decimal import Decimal

import numpy as np
import pytest

from glassnav.errors import MissingExtraError
from glassnav.sensors.realsense import (
    CameraError, DeviceInfo, RealSenseCamera, camera_config_from_intrinsics, depth_from_frame, list_devices,
    rgb_from_frame, stamp_ns_from_ms)

rs = pytest.importorskip("pyrealsense2")

WIDTH, HEIGHT = 32, 24
DEPTH_UNITS_M = 0.0005  # not the D400 default (0.001), so the scale must come from the recording
T0_MS = 1_700_000_000_123.456  # a global_time-like stamp: ms since the Unix epoch
PERIOD_MS = 1000.0 / 30.0


def intrinsics(width, height, fx, fy, ppx, ppy):
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = width, height, fx, fy, ppx, ppy
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    return intr


COLOUR_INTRINSICS = intrinsics(WIDTH, HEIGHT, 30.0, 31.0, 15.25, 11.75)
# The same camera at half the size: (c + 0.5) / 2 - 0.5 for the principal point.
HALF_INTRINSICS = intrinsics(WIDTH // 2, HEIGHT // 2, 15.0, 15.5, 7.375, 5.625)


def colour_pattern(k, height=HEIGHT, width=WIDTH):
    """uint8 (H, W, 3): R = frame index, G = column, B = row, plus a per-frame checkerboard in R."""
    v, u = np.mgrid[0:height, 0:width]
    rgb = np.stack([10 * k + 100 * ((u + v + k) % 2), 3 * u, 5 * v], axis=-1)
    return rgb.astype(np.uint8)


def depth_pattern(k, height=HEIGHT, width=WIDTH):
    """uint16 (H, W): a ramp between 0.5 and 1.4 m (units of DEPTH_UNITS_M) that moves with the frame."""
    v, u = np.mgrid[0:height, 0:width]
    return (1000 + 40 * u + 25 * v + 100 * k).astype(np.uint16)


def video_stream(stream, uid, intr, fmt, bpp):
    s = rs.video_stream()
    s.type, s.index, s.uid = stream, 0, uid
    s.width, s.height, s.fps, s.bpp, s.fmt, s.intrinsics = intr.width, intr.height, 30, bpp, fmt, intr
    return s


def push(sensor, profile, pixels, bpp, stamp_ms, number, depth_units_m=None):
    frame = rs.software_video_frame()
    frame.pixels = np.ascontiguousarray(pixels)
    frame.bpp, frame.stride = bpp, pixels.shape[1] * bpp
    frame.timestamp, frame.domain, frame.frame_number = stamp_ms, rs.timestamp_domain.global_time, number
    frame.profile = profile
    if depth_units_m is not None:
        frame.depth_units = depth_units_m
    sensor.on_video_frame(frame)


def record(path, colours, depths, colour_intr=COLOUR_INTRINSICS, depth_intr=COLOUR_INTRINSICS, *,
           depth_units_option=True, compress=None, depth_per_colour=1):
    """Record colour/depth frame pairs (stamps T0_MS + k * PERIOD_MS) from a software device.

    Depth and colour share an identity extrinsic. The recorder is created before the sensors open;
    each pair is pushed and waited for through a syncer, and deleting the recorder closes the file.
    With ``depth_per_colour=2`` depth runs at twice the colour rate (depths holds twice as many).
    """
    device = rs.software_device()
    device.register_info(rs.camera_info.name, "Software D455")
    device.register_info(rs.camera_info.serial_number, "000111222333")
    depth_sensor, colour_sensor = device.add_sensor("Stereo Module"), device.add_sensor("RGB Camera")
    depth_profile = depth_sensor.add_video_stream(
        video_stream(rs.stream.depth, 0, depth_intr, rs.format.z16, 2)).as_video_stream_profile()
    colour_profile = colour_sensor.add_video_stream(
        video_stream(rs.stream.color, 1, colour_intr, rs.format.rgb8, 3)).as_video_stream_profile()
    if depth_units_option:
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNITS_M)
    identity = rs.extrinsics()
    identity.rotation, identity.translation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(colour_profile, identity)
    # The syncer pairs frames by timestamp using the frames' actual-fps metadata (fps * 1000).
    depth_sensor.set_metadata(rs.frame_metadata_value.actual_fps, 30000 * depth_per_colour)
    colour_sensor.set_metadata(rs.frame_metadata_value.actual_fps, 30000)

    recorder = rs.recorder(str(path), device) if compress is None else rs.recorder(str(path), device, compress)
    depth_sensor.open(depth_profile)
    colour_sensor.open(colour_profile)
    syncer = rs.syncer()
    depth_sensor.start(syncer)
    colour_sensor.start(syncer)
    for k, colour in enumerate(colours):
        for j in range(depth_per_colour):
            i = k * depth_per_colour + j
            push(depth_sensor, depth_profile, depths[i], 2, T0_MS + i * PERIOD_MS / depth_per_colour, i,
                 DEPTH_UNITS_M)
        push(colour_sensor, colour_profile, colour, 3, T0_MS + k * PERIOD_MS, k)
        syncer.wait_for_frames(2000)
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()
    del recorder, syncer, depth_sensor, colour_sensor, device
    gc.collect()
    assert path.stat().st_size > 0
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Five frame pairs, depth and colour with the same intrinsics."""
    path = tmp_path_factory.mktemp("realsense") / "five.db3"
    return record(path, [colour_pattern(k) for k in range(5)], [depth_pattern(k) for k in range(5)])


def play_all(path, **kwargs):
    with RealSenseCamera(playback=path, **kwargs) as camera:
        frames = list(camera)
        assert camera.read() is None  # and stays at the end
        return camera, frames


def neighbourhood_values(depth, y, x):
    """The values of depth's 3x3 neighbourhood around (y, x)."""
    return depth[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].ravel()


def assert_aligned_from(aligned, source, to_source):
    """Every pixel of ``aligned`` is 0 (no depth pixel's footprint reached it) or the value of a depth
    pixel next to the one it maps to (``to_source``: colour (y, x) -> depth (y, x)); 90 % are filled.

    rs.align projects the corners of each depth pixel's footprint and rounds them to colour pixels;
    where the corners fall on pixel borders, float rounding can shift a footprint by one pixel,
    drop a row or column (holes) or let a neighbour (the nearer one) win.
    """
    assert aligned.shape == (HEIGHT, WIDTH)
    for y, x in zip(*np.nonzero(aligned)):
        assert aligned[y, x] in neighbourhood_values(source, *to_source(y, x)), (y, x)
    assert np.count_nonzero(aligned) >= 0.9 * aligned.size


# -- pure conversions ---------------------------------------------------------------------------------


def test_camera_config_from_intrinsics():
    config = camera_config_from_intrinsics(COLOUR_INTRINSICS, 0.001)
    assert (config.width, config.height) == (WIDTH, HEIGHT)
    assert (config.fx, config.fy, config.cx, config.cy) == (30.0, 31.0, 15.25, 11.75)
    assert config.depth_scale_m == 0.001
    with pytest.raises(CameraError, match="fx"):
        camera_config_from_intrinsics(intrinsics(WIDTH, HEIGHT, 0.0, 31.0, 15.0, 11.0), 0.001)
    with pytest.raises(CameraError, match="depth_scale_m"):
        camera_config_from_intrinsics(COLOUR_INTRINSICS, 0.0)


@pytest.mark.parametrize("stamp_ms", [0.0, 1000.0, 33.333333333333336, T0_MS, T0_MS + 7 * PERIOD_MS])
def test_stamp_ns_from_ms_is_the_exact_value_rounded_to_ns(stamp_ms):
    exact_ns = (Decimal(stamp_ms) * 1_000_000).to_integral_value()
    assert stamp_ns_from_ms(stamp_ms) == int(exact_ns)


def test_frame_conversions_on_software_frames():
    device = rs.software_device()
    depth_sensor, colour_sensor = device.add_sensor("Depth"), device.add_sensor("Colour")
    depth_profile = depth_sensor.add_video_stream(
        video_stream(rs.stream.depth, 0, COLOUR_INTRINSICS, rs.format.z16, 2)).as_video_stream_profile()
    colour_profile = colour_sensor.add_video_stream(
        video_stream(rs.stream.color, 1, COLOUR_INTRINSICS, rs.format.rgb8, 3)).as_video_stream_profile()
    queue = rs.frame_queue(4, keep_frames=True)
    for sensor, profile in ((depth_sensor, depth_profile), (colour_sensor, colour_profile)):
        sensor.open(profile)
        sensor.start(queue)
    push(depth_sensor, depth_profile, depth_pattern(2), 2, T0_MS, 7, DEPTH_UNITS_M)
    depth_frame = queue.wait_for_frame(2000)
    push(colour_sensor, colour_profile, colour_pattern(3), 3, T0_MS, 8)
    colour_frame = queue.wait_for_frame(2000)

    rgb, depth = rgb_from_frame(colour_frame), depth_from_frame(depth_frame)
    assert rgb.dtype == np.uint8 and rgb.shape == (HEIGHT, WIDTH, 3)
    assert depth.dtype == np.uint16 and depth.shape == (HEIGHT, WIDTH)
    np.testing.assert_array_equal(rgb, colour_pattern(3))
    np.testing.assert_array_equal(depth, depth_pattern(2))
    assert rgb.flags.owndata and depth.flags.owndata  # copies: safe after the SDK reuses its buffers
    with pytest.raises(CameraError, match="rgb8"):
        rgb_from_frame(depth_frame)
    with pytest.raises(CameraError, match="z16"):
        depth_from_frame(colour_frame)
    del depth_frame, colour_frame
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()


# -- playback of software-device recordings -----------------------------------------------------------


def test_playback_returns_every_frame_with_the_recorded_values(recording):
    camera, frames = play_all(recording)
    assert len(frames) == 5 and camera.frames_read == 5
    assert [f.frame_number for f in frames] == [0, 1, 2, 3, 4]
    assert [f.depth_frame_number for f in frames] == [0, 1, 2, 3, 4]  # same stamps, paired
    config = camera.camera_config
    assert (config.width, config.height) == (WIDTH, HEIGHT)
    assert (config.fx, config.fy, config.cx, config.cy) == (30.0, 31.0, 15.25, 11.75)
    # The recorder stores the option as text with 6 decimals, read back as a float32.
    assert config.depth_scale_m == pytest.approx(DEPTH_UNITS_M, rel=1e-6)
    assert camera.device_name == "Software D455" and camera.serial == "000111222333"

    stamps = [f.stamp_ns for f in frames]
    assert stamps == [stamp_ns_from_ms(T0_MS + k * PERIOD_MS) for k in range(5)]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert [f.depth_stamp_ns for f in frames] == stamps
    assert {f.stamp_domain for f in frames} == {"global_time"}
    for k, frame in enumerate(frames):
        assert frame.rgb.dtype == np.uint8 and frame.depth.dtype == np.uint16
        np.testing.assert_array_equal(frame.rgb, colour_pattern(k))
        # Same intrinsics and an identity extrinsic: each depth pixel maps onto its own colour pixel.
        assert_aligned_from(frame.depth, depth_pattern(k), lambda y, x: (y, x))
        assert np.mean(frame.depth == depth_pattern(k)) >= 0.95


def test_playback_without_alignment_returns_the_recorded_depth(recording):
    camera, frames = play_all(recording, align=False)
    assert len(frames) == 5
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.rgb, colour_pattern(k))
        np.testing.assert_array_equal(frame.depth, depth_pattern(k))  # lossless PNG in the recording


def test_depth_at_half_size_is_aligned_to_the_colour_grid(tmp_path):
    depths = [depth_pattern(k, HEIGHT // 2, WIDTH // 2) for k in range(3)]
    path = record(tmp_path / "half.db3", [colour_pattern(k) for k in range(3)], depths,
                  depth_intr=HALF_INTRINSICS)
    camera, frames = play_all(path)
    assert len(frames) == 3
    assert (camera.camera_config.width, camera.camera_config.height) == (WIDTH, HEIGHT)
    depth_config = camera.depth_camera_config
    assert (depth_config.width, depth_config.height, depth_config.fx, depth_config.cx) == (16, 12, 15.0, 7.375)
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.rgb, colour_pattern(k))
        assert_aligned_from(frame.depth, depths[k], lambda y, x: (y // 2, x // 2))

    _, raw = play_all(path, align=False)
    for k, frame in enumerate(raw):
        np.testing.assert_array_equal(frame.depth, depths[k])


def test_one_frame_per_colour_frame_when_depth_runs_faster(tmp_path):
    colours = [colour_pattern(k) for k in range(3)]
    depths = [depth_pattern(i) for i in range(6)]
    path = record(tmp_path / "fast_depth.db3", colours, depths, depth_per_colour=2)
    camera, frames = play_all(path)
    assert [f.frame_number for f in frames] == [0, 1, 2]
    assert camera.repeated_frames_skipped > 0  # the syncer repeated colour frames next to new depth
    for k, frame in enumerate(frames):
        np.testing.assert_array_equal(frame.rgb, colours[k])
        assert frame.depth_frame_number in (2 * k, 2 * k + 1)  # one of the two within its period
        assert frame.depth_stamp_ns == stamp_ns_from_ms(T0_MS + frame.depth_frame_number * PERIOD_MS / 2)


def test_uncompressed_recording_plays_back(tmp_path):
    path = record(tmp_path / "raw.db3", [colour_pattern(k) for k in range(2)], [depth_pattern(k) for k in range(2)],
                  compress=False)
    _, frames = play_all(path, align=False)
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[1].rgb, colour_pattern(1))
    np.testing.assert_array_equal(frames[1].depth, depth_pattern(1))


def test_depth_scale_from_the_frames_when_no_depth_sensor_was_recorded(tmp_path):
    path = record(tmp_path / "no_units.db3", [colour_pattern(k) for k in range(2)],
                  [depth_pattern(k) for k in range(2)], depth_units_option=False)
    camera, frames = play_all(path)
    assert camera.camera_config.depth_scale_m == pytest.approx(DEPTH_UNITS_M, rel=1e-6)
    assert len(frames) == 2  # the frame read ahead for the scale is returned too
    np.testing.assert_array_equal(frames[0].rgb, colour_pattern(0))


# -- the recording format (facts docs/realsense.md states for pyrealsense2 2.59) ---------------------


def test_recorder_writes_a_rosbag2_sqlite_file(recording, tmp_path):
    assert recording.read_bytes()[:16] == b"SQLite format 3\x00"
    assert not (recording.parent / "metadata.yaml").exists()
    with sqlite3.connect(recording) as db:
        topics = dict(db.execute("SELECT name, type FROM topics"))
        counts = dict(db.execute("SELECT t.name, COUNT(*) FROM messages m JOIN topics t ON m.topic_id = t.id "
                                 "GROUP BY t.name"))
    assert topics["/device_0/sensor_1/Color_0/image/data/compressed"] == "sensor_msgs/msg/CompressedImage"
    assert topics["/device_0/sensor_0/Depth_0/image/data/compressedDepth"] == "sensor_msgs/msg/CompressedImage"
    assert counts["/device_0/sensor_0/Depth_0/image/data/compressedDepth"] == 5
    with pytest.raises(RuntimeError, match=r"\.db3"):
        rs.recorder(str(tmp_path / "legacy.bag"), rs.software_device())


# -- errors -------------------------------------------------------------------------------------------


def test_missing_or_unreadable_recording(tmp_path):
    with pytest.raises(CameraError, match="no such recording"):
        RealSenseCamera(playback=tmp_path / "absent.db3")
    junk = tmp_path / "junk.db3"
    junk.write_text("not a recording")
    with pytest.raises(CameraError, match="junk.db3"):
        RealSenseCamera(playback=junk)
    with pytest.raises(CameraError, match="serial"):
        RealSenseCamera(playback=junk, serial="123")


def test_read_after_close(recording):
    camera = RealSenseCamera(playback=recording)
    assert camera.read() is not None
    camera.close()
    camera.close()
    with pytest.raises(CameraError, match="close"):
        camera.read()


def test_list_devices_returns_name_serial_pairs():
    devices = list_devices()  # no camera on a CI machine: usually empty
    assert isinstance(devices, list)
    assert all(isinstance(d, DeviceInfo) and len(d) == 2 for d in devices)


def test_missing_pyrealsense2_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # makes `import pyrealsense2` fail
    with pytest.raises(MissingExtraError, match=r"glassnav\[realsense\]"):
        RealSenseCamera()
    with pytest.raises(MissingExtraError, match="pyrealsense2"):
        list_devices()


def test_a_stream_that_keeps_sending_unusable_framesets_times_out():
    """A dead depth stream: the SDK's syncer keeps handing colour-only sets; read() gives up at its
    deadline instead of skipping them forever (so record can stop)."""
    import time

    class Colour:
        def __init__(self, n):
            self.n = n

        def __bool__(self):
            return True

        def get_frame_number(self):
            return self.n

    class ColourOnly:
        def __init__(self, n):
            self.n = n

        def get_color_frame(self):
            return Colour(self.n)

        def get_depth_frame(self):
            return None

    class Pipeline:
        n = 0

        def try_wait_for_frames(self, ms):
            time.sleep(0.005)
            Pipeline.n += 1
            if Pipeline.n > 1000:  # read() never gave up: fail instead of hanging the suite
                raise AssertionError("read() ignored its deadline")
            return True, ColourOnly(Pipeline.n)

    camera = object.__new__(RealSenseCamera)
    camera.__dict__.update(_running=True, _pending=None, _ended=False, _playback_device=None, _pipeline=Pipeline(),
                           _align=None, _last_colour_number=None, frames_read=0, repeated_frames_skipped=0,
                           source="RealSense test")
    start = time.monotonic()
    with pytest.raises(CameraError, match="no new colour frame with depth within 100 ms"):
        camera.read(timeout_ms=100)
    assert time.monotonic() - start < 2.0 and Pipeline.n > 2


def test_depth_in_other_units_mid_stream_is_rescaled_to_the_sessions(caplog):
    from types import SimpleNamespace

    from glassnav.config import CameraConfig

    camera = object.__new__(RealSenseCamera)
    camera.__dict__.update(camera_config=CameraConfig(depth_scale_m=0.001), _warned_units=False, source="test")
    raw = np.array([[0, 1000, 40000]], np.uint16)
    finer = SimpleNamespace(get_units=lambda: 0.0005, get_frame_number=lambda: 7)  # 0.5 mm units
    coarser = SimpleNamespace(get_units=lambda: 0.002, get_frame_number=lambda: 8)
    same = SimpleNamespace(get_units=lambda: 0.001, get_frame_number=lambda: 9)
    assert camera._in_camera_units(finer, raw).tolist() == [[0, 500, 20000]]
    assert camera._in_camera_units(coarser, raw).tolist() == [[0, 2000, 0]]  # 80 m does not fit: no depth
    assert camera._in_camera_units(same, raw) is raw
    assert sum("rescaled" in r.message for r in caplog.records) == 1
