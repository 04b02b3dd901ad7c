"""ROS 2 bag reader: bags written here with rosbags' own Writer, read back into glassnav frames."""

import argparse
import csv
import json
import math
import shutil

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from glassnav.config import GlassnavConfig, RadarConfig
from glassnav.errors import ConfigError, SessionError
from glassnav.geometry import matrix_to_quaternion, pose_matrix
from glassnav.readers import FrameFailure, open_recording
from glassnav.readers.rosbag import (RosbagTopics, add_arguments, align_depth_to_colour, nearest, open_rosbag,
                                     options_from_args)
from glassnav.session import Frame, Session

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
TOPICS = RosbagTopics()
PLUGINS = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 50_000_000
W, H = 16, 12
FX, FY, CX, CY = 14.5, 15.25, 7.5, 5.75
BASE_STEP_M = 0.00250227
START, STEP, N = 120, 24, 40
PEAK_INDEX = 17
OPTICAL_Q = (-0.5, 0.5, -0.5, 0.5)  # body axes (x forward, z up) -> optical (z forward, y down)
STATIC_TF = [("base_link", "camera_link", (0.2, 0.01, 0.3), (0.0, 0.0, math.sin(0.1), math.cos(0.1))),
             ("camera_link", "camera_color_frame", (0.0, 0.015, 0.0), (0.0, 0.0, 0.0, 1.0)),
             ("camera_color_frame", "camera_color_optical_frame", (0.0, 0.0, 0.0), OPTICAL_Q),
             ("camera_link", "radar_link", (0.01, -0.05, 0.02), OPTICAL_Q)]


# ---- writing bags ----------------------------------------------------------------------------------
def header(stamp_ns, frame_id=""):
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec),
                                     frame_id=frame_id)


def image_msg(stamp_ns, pixels, encoding, pad=0, big_endian=False):
    pixels = np.asarray(pixels)
    h, w = pixels.shape[:2]
    row = pixels.astype(pixels.dtype.newbyteorder(">" if big_endian else "<")).reshape(h, -1).view(np.uint8)
    data = np.concatenate([row, np.full((h, pad), 0xAB, np.uint8)], axis=1).ravel()
    return T["sensor_msgs/msg/Image"](header=header(stamp_ns, "camera_color_optical_frame"), height=h, width=w,
                                      encoding=encoding, is_bigendian=int(big_endian), step=row.shape[1] + pad,
                                      data=data)


def cloud_msg(stamp_ns, distances_m, amplitude):
    PF = T["sensor_msgs/msg/PointField"]
    names = ("x", "y", "z", "amplitude", "variance", "phase_std")
    points = np.zeros(len(distances_m), dtype=[(n, "<f4") for n in names])
    points["x"], points["amplitude"] = distances_m, amplitude
    points["variance"], points["phase_std"] = 0.5, 0.25
    return T["sensor_msgs/msg/PointCloud2"](
        header=header(stamp_ns, "radar_link"), height=1, width=len(points),
        fields=[PF(name=n, offset=4 * i, datatype=PF.FLOAT32, count=1) for i, n in enumerate(names)],
        is_bigendian=False, point_step=24, row_step=24 * len(points), data=points.view(np.uint8), is_dense=True)


def info_msg(stamp_ns, w, h, fx, fy, cx, cy, frame_id):
    return T["sensor_msgs/msg/CameraInfo"](
        header=header(stamp_ns, frame_id), height=h, width=w, distortion_model="plumb_bob", d=np.zeros(5),
        k=np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], float), r=np.eye(3).ravel(),
        p=np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], float), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def tf_msg(links, stamp_ns=0):
    V, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    transforms = [T["geometry_msgs/msg/TransformStamped"](
        header=header(stamp_ns, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=V(x=t[0], y=t[1], z=t[2]),
                                                   rotation=Q(x=q[0], y=q[1], z=q[2], w=q[3])))
        for parent, child, t, q in links]
    return T["tf2_msgs/msg/TFMessage"](transforms=transforms)


def odom_msg(stamp_ns, x, y, z, qx, qy, qz, qw, child="base_link"):
    G = "geometry_msgs/msg/"
    pose = T[G + "Pose"](position=T[G + "Point"](x=x, y=y, z=z),
                         orientation=T[G + "Quaternion"](x=qx, y=qy, z=qz, w=qw))
    zero = T[G + "Vector3"](x=0.0, y=0.0, z=0.0)
    return T["nav_msgs/msg/Odometry"](
        header=header(stamp_ns, "odom"), child_frame_id=child,
        pose=T[G + "PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T[G + "TwistWithCovariance"](twist=T[G + "Twist"](linear=zero, angular=zero), covariance=np.zeros(36)))


class Bag:
    """Messages to write: (topic, msgtype, bag timestamp, serialised bytes)."""

    def __init__(self):
        self.messages = []

    def add(self, topic, msg, bag_ns=None):
        if bag_ns is None:
            bag_ns = T0_NS if not hasattr(msg, "header") else msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self.messages.append((topic, msg.__msgtype__, bag_ns, TS.serialize_cdr(msg, msg.__msgtype__)))

    def drop(self, topic):
        self.messages = [m for m in self.messages if m[0] != topic]

    def on(self, topic):
        return [i for i, m in enumerate(self.messages) if m[0] == topic]

    def write(self, path, plugin="sqlite3"):
        with Writer(path, version=9, storage_plugin=PLUGINS[plugin]) as writer:
            conns = {}
            for topic, msgtype, bag_ns, raw in sorted(self.messages, key=lambda m: m[2]):
                if topic not in conns:
                    conns[topic] = writer.add_connection(topic, msgtype, typestore=TS)
                writer.write(conns[topic], bag_ns, raw)
        return path


def stamp(i):
    return T0_NS + i * PERIOD_NS


def radar_distances_m():
    return ((START + np.arange(N) * STEP) * BASE_STEP_M).astype(np.float32)


def content(i):
    """The known rgb, depth (a ramp), radar amplitude (a peak at PEAK_INDEX) and pose of frame i."""
    rng = np.random.default_rng(i)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[:H, :W]
    depth = (500 + 37 * u + 101 * v + 1000 * i).astype(np.uint16)
    amplitude = (50 + 2000 * np.exp(-0.5 * ((np.arange(N) - PEAK_INDEX) / 2.0) ** 2) + i).astype(np.float32)
    yaw = 0.2 * i
    pose = (0.1 * i, -0.05 * i, 0.0, 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    return rgb, depth, amplitude, pose


def standard_bag(n=3, colour_encoding="rgb8"):
    bag = Bag()
    bag.add(TOPICS.tf_static, tf_msg(STATIC_TF))
    bag.add(TOPICS.colour_info, info_msg(T0_NS, W, H, FX, FY, CX, CY, "camera_color_optical_frame"))
    for i in range(n):
        rgb, depth, amplitude, pose = content(i)
        bgr = rgb[..., ::-1]
        colour = {"rgb8": rgb, "bgr8": bgr, "bgra8": np.dstack([bgr, np.full((H, W), 7, np.uint8)])}
        bag.add(TOPICS.colour, image_msg(stamp(i), colour[colour_encoding], colour_encoding))
        bag.add(TOPICS.depth, image_msg(stamp(i) + 2_000_000, depth, "16UC1"))  # 2 ms later: within tolerance
        bag.add(TOPICS.radar, cloud_msg(stamp(i) - 5_000_000, radar_distances_m(), amplitude))
        bag.add(TOPICS.odom, odom_msg(stamp(i), *pose))
    return bag


def expected_extrinsics():
    m = {child: pose_matrix(*t, *q) for _, child, t, q in STATIC_TF}
    base_from_camera = m["camera_link"] @ m["camera_color_frame"] @ m["camera_color_optical_frame"]
    camera_from_radar = np.linalg.inv(m["camera_color_frame"] @ m["camera_color_optical_frame"]) @ m["radar_link"]
    return base_from_camera, camera_from_radar


def read_all(recording):
    return list(recording.frames())


# ---- reading ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("plugin", ["sqlite3", "mcap"])
def test_frames_come_back_bit_for_bit(tmp_path, plugin):
    path = standard_bag().write(tmp_path / "bag", plugin)
    rec = open_recording(path)
    assert rec.kind == "rosbag" and len(rec) == 3
    frames = read_all(rec)
    assert [type(f) for f in frames] == [Frame] * 3
    for i, frame in enumerate(frames):
        rgb, depth, amplitude, pose = content(i)
        assert frame.index == i and frame.stamp_ns == stamp(i)
        assert frame.where == {"stamp_ns": stamp(i), "topic": TOPICS.colour}
        assert frame.rgb.dtype == np.uint8 and np.array_equal(frame.rgb, rgb)
        assert frame.depth.dtype == np.uint16 and np.array_equal(frame.depth, depth)
        assert frame.radar.dtype == np.float64 and np.array_equal(frame.radar, amplitude.astype(np.float64))
        assert np.array_equal(frame.world_from_base, pose_matrix(*pose)) and frame.gt_glass is None
    assert rec.stats() == {"colour": 3, "frames": 3, "colour_no_depth": 0, "colour_no_radar": 0, "depth": 3,
                           "depth_unmatched": 0, "radar": 3, "radar_unmatched": 0, "no_pose": 0, "repeated_stamps": 0,
                           "unreadable": {},
                           "depth_topic": TOPICS.depth, "depth_aligned_here": False, "pose_source": "odom"}


def test_intrinsics_radar_grid_and_extrinsics(tmp_path):
    rec = open_rosbag(standard_bag().write(tmp_path / "bag"))
    cam = rec.camera
    assert (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, cam.depth_scale_m) == (W, H, FX, FY, CX, CY, 0.001)
    assert (rec.radar.start_point, rec.radar.step_length, rec.radar.num_points) == (START, STEP, N)
    assert rec.radar.base_step_length_m == BASE_STEP_M
    np.testing.assert_allclose(rec.radar.distances_m(), radar_distances_m(), atol=1e-6)
    frame = next(rec.frames())
    assert rec.radar.distances_m()[np.argmax(frame.radar)] == pytest.approx((START + PEAK_INDEX * STEP) * BASE_STEP_M)
    base_from_camera, camera_from_radar = expected_extrinsics()
    np.testing.assert_allclose(rec.base_from_camera, base_from_camera, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rec.camera_from_radar, camera_from_radar, rtol=0, atol=1e-9)
    config = rec.apply_to(GlassnavConfig(radar=RadarConfig(profile=2, hwaas=16)))
    assert (config.camera.fx, config.camera.width, config.camera.min_depth_m) == (FX, W, 0.4)
    assert (config.radar.start_point, config.radar.profile, config.radar.hwaas) == (START, 2, 16)
    np.testing.assert_allclose(config.base_from_camera, base_from_camera, atol=1e-9)
    config.validate()


@pytest.mark.parametrize("plugin, suffix", [("sqlite3", "db3"), ("mcap", "mcap")])
def test_a_single_file_opens_too(tmp_path, plugin, suffix):
    bag = standard_bag().write(tmp_path / "bag", plugin)
    rec = open_recording(bag / f"bag.{suffix}")
    assert len(rec) == 3 and isinstance(next(rec.frames()), Frame)


@pytest.mark.parametrize("encoding", ["bgr8", "bgra8"])
def test_bgr_colour_becomes_rgb(tmp_path, encoding):
    rec = open_rosbag(standard_bag(1, colour_encoding=encoding).write(tmp_path / "bag"))
    assert np.array_equal(next(rec.frames()).rgb, content(0)[0])


def test_float_depth_big_endian_and_row_padding(tmp_path):
    bag = standard_bag(3)
    for i, k in enumerate(bag.on(TOPICS.depth)):
        bag.messages.pop(k)
        depth = content(i)[1]
        if i == 0:  # metres as float32; NaN and negative are no depth
            depth_m = (depth.astype(np.float64) * 0.001).astype(np.float32)
            depth_m[0, 0], depth_m[0, 1] = np.nan, -1.0
            msg = image_msg(stamp(i), depth_m, "32FC1", pad=4)
        elif i == 1:
            msg = image_msg(stamp(i), depth, "16UC1", pad=6, big_endian=True)
        else:
            msg = image_msg(stamp(i), depth, "16UC1", pad=2)
        bag.messages.insert(k, (TOPICS.depth, msg.__msgtype__, stamp(i), TS.serialize_cdr(msg, msg.__msgtype__)))
    k = bag.on(TOPICS.colour)[2]
    msg = image_msg(stamp(2), content(2)[0], "rgb8", pad=5)
    bag.messages[k] = (TOPICS.colour, msg.__msgtype__, stamp(2), TS.serialize_cdr(msg, msg.__msgtype__))
    frames = read_all(open_rosbag(bag.write(tmp_path / "bag")))
    expected0 = content(0)[1].copy()
    expected0[0, :2] = 0
    assert np.array_equal(frames[0].depth, expected0)
    assert np.array_equal(frames[1].depth, content(1)[1])
    assert np.array_equal(frames[2].depth, content(2)[1]) and np.array_equal(frames[2].rgb, content(2)[0])


def test_a_colour_image_published_twice_is_one_frame(tmp_path):
    bag = standard_bag(3)
    bag.add(TOPICS.colour, image_msg(stamp(1), content(1)[0], "rgb8"))  # the same stamp again
    rec = open_rosbag(bag.write(tmp_path / "bag"))
    assert [f.stamp_ns for f in rec.frames()] == [stamp(0), stamp(1), stamp(2)]
    assert rec.stats()["repeated_stamps"] == 1 and rec.stats()["colour"] == 4


def test_sync_counts_what_matches_nothing(tmp_path):
    bag = standard_bag(4)
    k = bag.on(TOPICS.depth)[1]
    msg = image_msg(stamp(1) + 31_000_000, content(1)[1], "16UC1")  # past the 30 ms tolerance...
    bag.messages[k] = (TOPICS.depth, msg.__msgtype__, stamp(1), TS.serialize_cdr(msg, msg.__msgtype__))
    bag.add(TOPICS.radar, cloud_msg(stamp(9), radar_distances_m(), content(0)[2]))  # ...and a stray profile
    rec = open_rosbag(bag.write(tmp_path / "bag"))
    assert len(rec) == 3 and [f.stamp_ns for f in rec.frames()] == [stamp(0), stamp(2), stamp(3)]
    stats = rec.stats()
    assert (stats["colour"], stats["colour_no_depth"], stats["colour_no_radar"]) == (4, 1, 0)
    assert (stats["depth"], stats["depth_unmatched"], stats["radar"], stats["radar_unmatched"]) == (4, 1, 5, 2)
    wide = open_rosbag(tmp_path / "bag", tolerance_ms=40)
    assert len(wide) == 4 and wide.stats()["depth_unmatched"] == 0


def test_calibration_file_overrides_the_bag(tmp_path):
    base_from_camera = pose_matrix(0.1, 0.0, 0.5, *OPTICAL_Q)
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"camera": {"fx": 99.0, "depth_scale_m": 0.0005}, "radar": {"profile": 3},
                               "base_from_camera": base_from_camera.tolist()}))
    rec = open_rosbag(standard_bag().write(tmp_path / "bag"), calibration=cal)
    assert (rec.camera.fx, rec.camera.fy, rec.camera.depth_scale_m, rec.radar.profile) == (99.0, FY, 0.0005, 3)
    assert np.array_equal(rec.base_from_camera, base_from_camera)
    np.testing.assert_allclose(rec.camera_from_radar, expected_extrinsics()[1], atol=1e-9)  # still the bag's
    cal.write_text(json.dumps({"camera": {"fxx": 1.0}}))
    with pytest.raises(SessionError, match="camera.fxx"):
        open_rosbag(tmp_path / "bag", calibration=cal)
    # An absurd point count is refused before the grid of distances is made (10^13 would be 73 TiB).
    cal.write_text(json.dumps({"radar": {"num_points": 10**13}}))
    with pytest.raises(SessionError, match=r"radar.num_points: expected an integer in 1..65535"):
        open_rosbag(tmp_path / "bag", calibration=cal)


@pytest.mark.parametrize("value", [0, -0.0025])
def test_a_calibration_step_length_that_is_not_positive_is_named(tmp_path, value):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"radar": {"base_step_length_m": value}}))
    with pytest.raises(SessionError, match=rf"cal.json, field 'radar.base_step_length_m': expected a positive "
                                           rf"number, got {value}"):
        open_rosbag(standard_bag(2).write(tmp_path / "bag"), calibration=cal)


def _replace(bag, topic, i, msg):
    """Put ``msg`` in place of the i-th message on ``topic``, at the same bag time."""
    k = bag.on(topic)[i]
    bag.messages[k] = (topic, msg.__msgtype__, bag.messages[k][2], TS.serialize_cdr(msg, msg.__msgtype__))


def _cloud_x_twice(stamp_ns):
    """A range profile whose x PointField has count 2: two distances per point."""
    PF = T["sensor_msgs/msg/PointField"]
    points = np.zeros(N, dtype=[("x", "<f4", (2,)), ("amplitude", "<f4")])
    points["x"] = radar_distances_m()[:, None]
    points["amplitude"] = 1.0
    return T["sensor_msgs/msg/PointCloud2"](
        header=header(stamp_ns, "radar_link"), height=1, width=N,
        fields=[PF(name="x", offset=0, datatype=PF.FLOAT32, count=2),
                PF(name="amplitude", offset=8, datatype=PF.FLOAT32, count=1)],
        is_bigendian=False, point_step=12, row_step=12 * N, data=points.view(np.uint8), is_dense=True)


@pytest.mark.parametrize("case", ["nan", "inf", "x-count-2"])
def test_a_first_profile_without_one_finite_distance_per_point_is_named(tmp_path, case):
    bag = standard_bag(2)
    if case == "x-count-2":
        msg, got = _cloud_x_twice(stamp(0) - 5_000_000), "its x field holds 2 values per point"
    else:
        distances_m = radar_distances_m().copy()
        distances_m[3] = float(case)
        msg, got = cloud_msg(stamp(0) - 5_000_000, distances_m, content(0)[2]), "its x holds NaN or inf"
    _replace(bag, TOPICS.radar, 0, msg)
    path = bag.write(tmp_path / "bag")
    with pytest.raises(SessionError) as info:
        open_rosbag(path)
    assert str(info.value) == (f"{path}: {TOPICS.radar}: the first profile's x must be one finite distance (m) "
                               f"per point; {got}")


@pytest.mark.parametrize("name", ["tolerance_ms", "pose_tolerance_ms", "base_step_length_m"])
def test_infinite_tolerances_are_config_errors(tmp_path, name):
    path = standard_bag(2).write(tmp_path / "bag")
    with pytest.raises(ConfigError, match=f"{name} must be a finite, positive number, got inf"):
        open_rosbag(path, **{name: math.inf})


def test_missing_topics_and_extrinsics_are_named(tmp_path):
    bag = standard_bag()
    bag.drop(TOPICS.radar)
    with pytest.raises(SessionError, match="radar topic /acconeer/range_profile"):
        open_rosbag(bag.write(tmp_path / "a"))
    bag = standard_bag()
    bag.drop(TOPICS.colour_info)
    with pytest.raises(SessionError, match="camera/camera/color/camera_info"):
        open_rosbag(bag.write(tmp_path / "b"))
    bag = standard_bag()
    bag.drop(TOPICS.tf_static)
    with pytest.raises(SessionError, match="base_from_camera.*camera_from_radar.*--calibration"):
        open_rosbag(bag.write(tmp_path / "c"))
    rec = open_rosbag(tmp_path / "c", default_extrinsics=True)
    assert np.array_equal(rec.base_from_camera, np.asarray(GlassnavConfig().base_from_camera))
    with pytest.raises(SessionError, match="radar_link"):
        open_rosbag(standard_bag().write(tmp_path / "d"), radar_frame="radar_optical")
    bag = standard_bag()
    bag.drop(TOPICS.odom)
    with pytest.raises(SessionError, match="no poses.*/odom.*--pose-source none"):
        open_rosbag(bag.write(tmp_path / "e"))
    assert open_rosbag(tmp_path / "e", pose_source="none").stats()["pose_source"] == "none"


def test_a_corrupt_message_is_one_failure_and_the_rest_read(tmp_path):
    bag = standard_bag(3)
    k = bag.on(TOPICS.colour)[1]
    topic, msgtype, bag_ns, raw = bag.messages[k]
    bag.messages[k] = (topic, msgtype, bag_ns, raw[:60])  # the header survives, the pixels do not
    path = bag.write(tmp_path / "bag")
    frames = read_all(open_rosbag(path))
    assert [type(f) for f in frames] == [Frame, FrameFailure, Frame]
    failure = frames[1]
    assert isinstance(failure.error, SessionError) and failure.where == {"stamp_ns": stamp(1), "topic": TOPICS.colour}
    message = str(failure.error)
    assert str(path) in message and TOPICS.colour in message and f"at stamp {stamp(1)} ns" in message
    assert np.array_equal(frames[2].rgb, content(2)[0])


def test_a_profile_on_other_distances_fails_naming_its_stamp(tmp_path):
    bag = standard_bag(3)
    k = bag.on(TOPICS.radar)[2]
    bag.messages.pop(k)
    bag.add(TOPICS.radar, cloud_msg(stamp(2) - 5_000_000, radar_distances_m() + 0.0025, content(2)[2]))
    frames = read_all(open_rosbag(bag.write(tmp_path / "bag")))
    assert isinstance(frames[2], FrameFailure) and frames[2].where["topic"] == TOPICS.radar
    assert f"at stamp {stamp(2) - 5_000_000} ns: distances differ" in str(frames[2].error)


def test_poses_from_tf_are_interpolated_and_missing_ones_skipped(tmp_path):
    bag = standard_bag(5)
    bag.drop(TOPICS.odom)
    bag.add(TOPICS.tf_static, tf_msg([("map", "odom", (1.0, 2.0, 0.0), (0.0, 0.0, 0.0, 1.0))]))
    for i, yaw in ((0, 0.0), (2, 0.4)):  # frame 1 lies halfway; frame 4 is 100 ms past the last sample
        q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        bag.add(TOPICS.tf, tf_msg([("odom", "base_link", (0.2 * i, 0.0, 0.0), q)], stamp(i)))
    path = bag.write(tmp_path / "bag")
    rec = open_rosbag(path, world_frame="map", pose_tolerance_ms=60)
    frames = read_all(rec)
    assert rec.pose_source == "tf" and rec.stats()["no_pose"] == 1
    map_from_odom = pose_matrix(1.0, 2.0, 0.0, 0, 0, 0, 1)
    np.testing.assert_allclose(frames[1].world_from_base, map_from_odom @ pose_matrix(0.2, 0, 0, 0, 0, math.sin(0.1),
                                                                                         math.cos(0.1)), atol=1e-9)
    np.testing.assert_allclose(frames[2].world_from_base, map_from_odom @ pose_matrix(0.4, 0, 0, 0, 0, math.sin(0.2),
                                                                                         math.cos(0.2)), atol=1e-12)
    assert np.array_equal(frames[3].world_from_base, frames[2].world_from_base)  # the nearest, 50 ms off
    assert isinstance(frames[4], FrameFailure) and "no pose within 60 ms" in str(frames[4].error)
    kept = read_all(open_rosbag(path, world_frame="map", pose_tolerance_ms=60, missing_pose="keep_last"))
    assert isinstance(kept[4], Frame) and kept[4].world_from_base is None


@pytest.mark.parametrize("bad", ["nan-position", "inf-position", "non-unit-quaternion"])
def test_an_odometry_message_that_is_not_a_pose_is_dropped_and_interpolated_over(tmp_path, bad):
    bag = standard_bag(3)
    pose = list(content(1)[3])
    pose[{"nan-position": 0, "inf-position": 2, "non-unit-quaternion": 6}[bad]] = {
        "nan-position": math.nan, "inf-position": math.inf, "non-unit-quaternion": 2.0}[bad]
    _replace(bag, TOPICS.odom, 1, odom_msg(stamp(1), *pose))
    rec = open_rosbag(bag.write(tmp_path / "bag"))
    frames = read_all(rec)
    assert [type(f) for f in frames] == [Frame] * 3 and rec.stats()["unreadable"] == {TOPICS.odom: 1}
    halfway = pose_matrix(0.1, -0.05, 0.0, 0.0, 0.0, math.sin(0.1), math.cos(0.1))  # between frames 0 and 2
    np.testing.assert_allclose(frames[1].world_from_base, halfway, atol=1e-12)


def _tf_poses_bag(bad_link):
    """Poses from /tf only, each message also carrying a base_link -> wheel link. Message 1 holds
    ``bad_link`` after an odom -> base_link 0.4 m off the line through messages 0 and 2, so a frame 1
    at that pose tells a message kept in part from one dropped whole (a pose interpolated over it)."""
    bag = standard_bag(3)
    bag.drop(TOPICS.odom)
    for i in range(3):
        yaw = 0.2 * i
        links = [("odom", "base_link", (0.1 * i + 0.4 * (i == 1), 0.0, 0.0), (0.0, 0.0, math.sin(yaw / 2),
                                                                             math.cos(yaw / 2))),
                 bad_link if i == 1 else ("base_link", "wheel", (0.0, 0.1, 0.0), (0.0, 0.0, 0.0, 1.0))]
        bag.add(TOPICS.tf, tf_msg(links, stamp(i)))
    return bag


@pytest.mark.parametrize("bad_link", [("base_link", "wheel", (0.0, math.nan, 0.0), (0.0, 0.0, 0.0, 1.0)),
                                      ("base_link", "wheel", (0.0, 0.1, 0.0), (0.0, 0.0, 0.0, 3.0))],
                         ids=["nan-translation", "non-unit-quaternion"])
def test_a_tf_message_with_a_transform_that_is_not_rigid_is_dropped_whole(tmp_path, bad_link):
    rec = open_rosbag(_tf_poses_bag(bad_link).write(tmp_path / "bag"), pose_source="tf")
    frames = read_all(rec)
    assert [type(f) for f in frames] == [Frame] * 3 and rec.stats()["unreadable"] == {TOPICS.tf: 1}
    np.testing.assert_allclose(frames[1].world_from_base,
                               pose_matrix(0.1, 0.0, 0.0, 0.0, 0.0, math.sin(0.1), math.cos(0.1)), atol=1e-12)


@pytest.mark.parametrize("translation_m", [(math.nan, -0.05, 0.02), (0.01, math.inf, 0.02)])
def test_a_tf_static_transform_that_is_not_rigid_fails_the_bag_naming_the_frames(tmp_path, translation_m):
    bag = standard_bag(2)
    bag.drop(TOPICS.tf_static)
    links = [*STATIC_TF[:3], ("camera_link", "radar_link", translation_m, OPTICAL_Q)]
    bag.add(TOPICS.tf_static, tf_msg(links))
    path = bag.write(tmp_path / "bag")
    with pytest.raises(SessionError) as info:
        open_rosbag(path)
    assert str(info.value) == (f"{path}: {TOPICS.tf_static}: the transform camera_link -> radar_link is not rigid: "
                               f"translation {list(translation_m)} m: expected finite coordinates")


def test_odometry_of_another_child_frame_is_composed(tmp_path):
    bag = standard_bag(1)
    bag.drop(TOPICS.odom)
    bag.add(TOPICS.tf_static, tf_msg([("base_footprint", "base_link", (0.0, 0.0, 0.05), (0.0, 0.0, 0.0, 1.0))]))
    bag.add(TOPICS.odom, odom_msg(stamp(0), 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, child="base_footprint"))
    frame = next(open_rosbag(bag.write(tmp_path / "bag")).frames())
    np.testing.assert_allclose(frame.world_from_base[:3, 3], [1.0, 0.0, 0.05], atol=1e-12)


# ---- depth not aligned to colour ------------------------------------------------------------------
def raw_depth_bag(with_info=True):
    """Depth only as the raw image: a wall 0.87 m away seen by a depth camera 0.06 m to the colour
    camera's right with the colour intrinsics, so depth pixel u lands on colour pixel u + 1
    (FX * 0.06 / 0.87 = 1)."""
    bag = standard_bag(1)
    bag.drop(TOPICS.depth)
    bag.add(TOPICS.tf_static, tf_msg([
        ("camera_link", "camera_depth_frame", (0.0, -0.045, 0.0), (0.0, 0.0, 0.0, 1.0)),
        ("camera_depth_frame", "camera_depth_optical_frame", (0.0, 0.0, 0.0), OPTICAL_Q)]))
    if with_info:
        bag.add(TOPICS.depth_info, info_msg(stamp(0), W, H, FX, FY, CX, CY, "camera_depth_optical_frame"))
    bag.add(TOPICS.depth_raw, image_msg(stamp(0), np.full((H, W), 870, np.uint16), "16UC1"))
    return bag


def test_raw_depth_is_aligned_to_colour(tmp_path):
    rec = open_rosbag(raw_depth_bag().write(tmp_path / "bag"))
    assert rec.align and rec.stats()["depth_topic"] == TOPICS.depth_raw and rec.stats()["depth_aligned_here"]
    frame = next(rec.frames())
    expected = np.full((H, W), 870, np.uint16)
    expected[:, 0] = 0  # no depth pixel lands left of colour column 1
    assert np.array_equal(frame.depth, expected)


def test_alignment_of_the_same_camera_is_the_identity_and_upsampling_leaves_no_holes():
    from glassnav.config import CameraConfig

    colour = CameraConfig(width=20, height=10, fx=12.0, fy=12.0, cx=9.5, cy=4.5)
    depth = np.random.default_rng(1).integers(1, 4000, (10, 20)).astype(np.uint16)
    assert np.array_equal(align_depth_to_colour(depth, colour, np.eye(4), colour), depth)
    half = colour.scaled_to(10, 5)
    small = depth[::2, ::2]
    upsampled = np.kron(small, np.ones((2, 2), np.uint16))
    assert np.array_equal(align_depth_to_colour(small, half, np.eye(4), colour), upsampled)


def test_a_depth_camera_info_of_no_calibration_is_refused(tmp_path):
    bag = raw_depth_bag(with_info=False)
    bag.add(TOPICS.depth_info, info_msg(stamp(0), W, H, 0.0, 0.0, 0.0, 0.0, "camera_depth_optical_frame"))  # K zeros
    path = bag.write(tmp_path / "bag")
    with pytest.raises(SessionError) as info:
        open_rosbag(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and f"{TOPICS.depth_raw} cannot be aligned here: the camera_info on " \
        f"{TOPICS.depth_info} is not a calibrated camera's (camera.fx must be positive, got 0.0)" in message


def test_raw_depth_that_cannot_be_aligned_is_refused(tmp_path):
    with pytest.raises(SessionError, match=r"aligned_depth_to_color.*image_rect_raw.*depth/camera_info"):
        open_rosbag(raw_depth_bag(with_info=False).write(tmp_path / "a"))
    with pytest.raises(SessionError, match="align_depth is off"):
        open_rosbag(raw_depth_bag().write(tmp_path / "b"), align_depth=False)


# ---- options -----------------------------------------------------------------------------------
def test_command_line_options_become_open_rosbag_arguments(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert options_from_args(parser.parse_args([])) == {}
    args = parser.parse_args(["--topic-radar", "/r", "--sync-tolerance-ms", "12", "--calibration", "c.json",
                              "--base-frame", "base_footprint", "--camera-frame", "cam", "--radar-frame", "rad",
                              "--no-align-depth", "--pose-source", "tf"])
    assert options_from_args(args) == {"topics": {"radar": "/r"}, "tolerance_ms": 12.0, "calibration": "c.json",
                                       "base_frame": "base_footprint", "camera_frame": "cam", "radar_frame": "rad",
                                       "align_depth": False, "pose_source": "tf"}
    with pytest.raises(ConfigError, match="unknown rosbag option"):
        open_rosbag(tmp_path, tolerence_ms=3)
    with pytest.raises(ConfigError, match="unknown topic key"):
        open_rosbag(tmp_path, topics={"rader": "/r"})
    with pytest.raises(ConfigError, match="tolerance_ms"):
        open_rosbag(tmp_path, tolerance_ms=0)


def test_nearest_picks_within_tolerance():
    idx = nearest(np.array([0, 10, 20, 35]), np.array([21, 9, 100]), 3)
    assert idx.tolist() == [-1, 1, 0, -1]


# ---- end to end: a simulated session through a bag -------------------------------------------------
@pytest.mark.parametrize("plugin", ["sqlite3", "mcap"])
def test_a_bag_of_a_simulated_session_replays_to_the_same_map(tmp_path, plugin):
    from glassnav.replay import replay
    from glassnav.sim.simulate import simulate_session
    from tests.conftest import pane_scene

    sim = simulate_session(pane_scene(), tmp_path / "s", size=(320, 240))
    # The bag carries the amplitude profile as float32: the session it is compared with does too.
    session_dir = tmp_path / "amp"
    shutil.copytree(sim, session_dir)
    for npy in sorted((session_dir / "radar").glob("*.npy")):
        iq = np.load(npy)
        np.save(npy, np.abs(iq.astype(np.complex128).mean(axis=0)).astype(np.float32))
    session = Session.open(session_dir)
    with open(session_dir / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    bag = Bag()
    cam = session.camera
    bag.add(TOPICS.colour_info, info_msg(0, cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, "cam"))
    bag.add(TOPICS.tf_static, tf_msg([
        ("base_link", "camera_color_optical_frame", session.base_from_camera[:3, 3],
         matrix_to_quaternion(session.base_from_camera[:3, :3])),
        ("camera_color_optical_frame", "radar_link", session.camera_from_radar[:3, 3],
         matrix_to_quaternion(session.camera_from_radar[:3, :3]))]))
    distances_m = session.radar.distances_m().astype(np.float32)
    for i, row in enumerate(rows):
        frame = session[i]
        bag.add(TOPICS.colour, image_msg(frame.stamp_ns, frame.rgb, "rgb8"))
        bag.add(TOPICS.depth, image_msg(frame.stamp_ns, frame.depth, "16UC1"))
        bag.add(TOPICS.radar, cloud_msg(frame.stamp_ns, distances_m, frame.radar))
        pose = (float(row[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw"))  # as frames.csv holds it
        bag.add(TOPICS.odom, odom_msg(frame.stamp_ns, *pose))
    path = bag.write(tmp_path / "bag", plugin)
    # tf_static carries the extrinsics as quaternions; they come back to rounding...
    from_tf = open_rosbag(path)
    np.testing.assert_allclose(from_tf.base_from_camera, session.base_from_camera, atol=1e-12)
    np.testing.assert_allclose(from_tf.camera_from_radar, session.camera_from_radar, atol=1e-12)
    # ...and the calibration file (here the session's own header) carries them exactly.
    assert len(open_recording(path, calibration=session_dir / "session.json")) == len(session)
    from glassnav.cli import main

    assert main(["-q", "replay", str(path), "--out", str(tmp_path / "from_bag"), "--calibration",
                 str(session_dir / "session.json"), "--no-progress"]) == 0
    bag_summary = json.loads((tmp_path / "from_bag" / "summary.json").read_text())
    session_summary = replay(session_dir, tmp_path / "from_session", progress=False)
    assert bag_summary["reader"] == "rosbag"
    assert bag_summary["integrated"] == session_summary.integrated == len(session)
    with np.load(tmp_path / "from_bag" / "map.npz") as a, np.load(tmp_path / "from_session" / "map.npz") as b:
        for key in ("log_odds", "glass", "observed", "origin_xy_m"):
            assert np.array_equal(a[key], b[key]), key


def test_glassnav_replay_guesses_the_bag_and_counts_unmatched(tmp_path, capsys):
    from glassnav.cli import main

    bag = standard_bag(n=3)
    bag.add(TOPICS.radar, cloud_msg(stamp(9), radar_distances_m(), content(0)[2]))  # matches no colour frame
    path = bag.write(tmp_path / "bag")
    assert main(["-q", "replay", str(path), "--out", str(tmp_path / "o"), "--sync-tolerance-ms", "30"]) == 0
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["reader"] == "rosbag" and summary["integrated"] == 3
    assert summary["reader_stats"]["radar_unmatched"] == 1
    # Bag options on a session folder, or a forced reader that does not fit, are refused clearly.
    assert main(["-q", "replay", str(path), "--out", str(tmp_path / "p"), "--reader", "session"]) == 2
    assert "session.json" in capsys.readouterr().err
