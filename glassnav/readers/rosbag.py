"""ROS 2 bags (sqlite3 ``.db3`` or MCAP; a bag folder with metadata.yaml or a single file) as recorded
with the GlassFormer ROS 2 driver, read into :class:`glassnav.session.Frame`.

Topics (all configurable, :class:`RosbagTopics`): the colour image and its camera_info, the depth image
aligned to colour (or the raw depth image, aligned here), the XM125 range profile as a PointCloud2
(x = distance, field ``amplitude``), poses from /odom or /tf, extrinsics from /tf_static or a
calibration file. Colour frames are the reference: each takes the depth and radar messages nearest to
it by header stamp within ``tolerance_ms``; what matches nothing is counted in :meth:`stats`.

The bag is read twice: :func:`open_rosbag` reads the header stamps (from the first bytes of each
message, without decoding images), the camera_info, odometry and transforms; :meth:`frames` streams the
images and profiles and decodes only the messages a frame uses. Docs: docs/rosbag.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
from collections import Counter, defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from glassnav.config import CameraConfig, GlassnavConfig, RadarConfig, positive_float
from glassnav.errors import ConfigError, GlassnavError, SessionError
from glassnav.geometry import check_rigid, pose_matrix
from glassnav.config import MAX_RADAR_POINTS
from glassnav.session import CAMERA_FIELDS, RADAR_FIELDS, Frame
from glassnav.readers.ros_messages import (_check_size, _grid_text, _intrinsics, _span_text, _stamp_ns, _typestore,
                                           align_depth_to_colour, decode_point_cloud, header_stamp_ns,
                                           image_to_depth, image_to_rgb)
from glassnav.readers.transforms import _Series, _TfTree, nearest

log = logging.getLogger("glassnav")

POSE_SOURCES = ("auto", "odom", "tf", "none")
MISSING_POSE = ("skip", "keep_last")
RADAR_GRID_ATOL_M = 1e-4  # distances are float32: 0.1 mm is far above their rounding, far below a step
CALIBRATION_KEYS = ("camera", "radar", "base_from_camera", "camera_from_radar")
# Calibration fields that are sizes, focal lengths, scales or steps: 0 or less is never a calibration
# (and base_step_length_m divides the first profile's distances).
CALIBRATION_POSITIVE = ("width", "height", "fx", "fy", "depth_scale_m", "num_points", "step_length",
                        "base_step_length_m", "sweeps_per_frame", "prf_hz", "beamwidth_deg")
_MSGTYPES = {"colour": "sensor_msgs/msg/Image", "depth": "sensor_msgs/msg/Image",
             "depth_raw": "sensor_msgs/msg/Image", "colour_info": "sensor_msgs/msg/CameraInfo",
             "depth_info": "sensor_msgs/msg/CameraInfo", "radar": "sensor_msgs/msg/PointCloud2",
             "odom": "nav_msgs/msg/Odometry", "tf": "tf2_msgs/msg/TFMessage",
             "tf_static": "tf2_msgs/msg/TFMessage"}


@dataclass
class RosbagTopics:
    """Topic names; the defaults are the realsense2_camera and GlassFormer driver defaults."""

    colour: str = "/camera/camera/color/image_raw"
    colour_info: str = "/camera/camera/color/camera_info"
    depth: str = "/camera/camera/aligned_depth_to_color/image_raw"  # preferred when the bag has it
    depth_raw: str = "/camera/camera/depth/image_rect_raw"  # not aligned to colour: aligned here
    depth_info: str = "/camera/camera/depth/camera_info"
    radar: str = "/acconeer/range_profile"
    odom: str = "/odom"
    tf: str = "/tf"
    tf_static: str = "/tf_static"


@dataclass
class RosbagOptions:
    """Everything :func:`open_rosbag` takes besides the path."""

    topics: RosbagTopics = field(default_factory=RosbagTopics)
    tolerance_ms: float = 30.0  # colour <-> depth / radar header stamps
    pose_source: str = "auto"  # "odom", "tf" (world_frame -> base_frame), "none" (static rig) or "auto"
    pose_tolerance_ms: float = 100.0
    missing_pose: str = "skip"  # a frame without a pose: "skip" (FrameFailure) or "keep_last" (pose None)
    world_frame: str = "odom"
    base_frame: str = "base_link"
    camera_frame: str = "camera_color_optical_frame"  # the colour camera, OpenCV axes
    depth_frame: str = "camera_depth_optical_frame"  # when depth camera_info has no frame_id
    radar_frame: str = "radar_link"  # boresight along +z, like glassnav's radar frame
    calibration: str | os.PathLike | None = None  # session.json-style file overriding the bag's
    base_step_length_m: float = 0.00250227
    align_depth: bool = True  # align depth_raw to colour when the bag has no aligned depth
    default_extrinsics: bool = False  # use GlassnavConfig's extrinsics where bag and calibration lack them

    def validate(self) -> "RosbagOptions":
        if self.pose_source not in POSE_SOURCES:
            raise ConfigError(f"pose_source must be one of {', '.join(POSE_SOURCES)}, got {self.pose_source!r}")
        if self.missing_pose not in MISSING_POSE:
            raise ConfigError(f"missing_pose must be one of {', '.join(MISSING_POSE)}, got {self.missing_pose!r}")
        for name in ("tolerance_ms", "pose_tolerance_ms", "base_step_length_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < math.inf:
                raise ConfigError(f"{name} must be a finite, positive number, got {value!r}")
        return self


def open_rosbag(path: str | os.PathLike, **options) -> "RosbagRecording":
    """Open a ROS 2 bag. ``options``: the fields of :class:`RosbagOptions`; ``topics`` may be a
    RosbagTopics or a mapping of the names to change, e.g. ``{"radar": "/xm125/profile"}``."""
    known = {f.name for f in dataclasses.fields(RosbagOptions)}
    if unknown := sorted(set(options) - known):
        raise ConfigError(f"unknown rosbag option(s) {unknown}; known: {sorted(known)}")
    topics = options.get("topics")
    if isinstance(topics, dict):
        names = {f.name for f in dataclasses.fields(RosbagTopics)}
        if bad := sorted(set(topics) - names):
            raise ConfigError(f"unknown topic key(s) {bad}; known: {sorted(names)}")
        options["topics"] = RosbagTopics(**topics)
    elif topics is None:
        options.pop("topics", None)
    return RosbagRecording(Path(path), RosbagOptions(**options).validate())


# ---- the reader ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Planned:
    """One colour frame and the messages it takes: keys are (topic, ordinal in the bag)."""

    index: int
    stamp_ns: int
    colour: tuple[str, int]
    depth: tuple[str, int]
    radar: tuple[str, int]
    depth_stamp_ns: int
    radar_stamp_ns: int
    world_from_base: np.ndarray | None


class RosbagRecording:
    """A ROS 2 bag as a glassnav recording (see :mod:`glassnav.readers`).

    Attributes after opening: ``camera`` (CameraConfig), ``radar`` (RadarConfig), ``base_from_camera``
    and ``camera_from_radar`` (4x4), ``depth_topic`` (the depth topic read), ``align`` (True when
    the depth is the raw image, aligned to colour here), ``pose_source`` ("odom", "tf" or "none").

    Depth: the aligned topic is used when the bag has it. Otherwise the raw depth image is aligned to
    colour here (each depth pixel's footprint is projected into the colour image, nearest depth wins)
    when the bag holds the depth camera_info and /tf_static links the depth and colour optical frames,
    which realsense2_camera records; without those, or with ``align_depth=False``, opening fails with
    a SessionError naming what is missing, because unaligned depth would put glass in the wrong pixels.

    Poses: a frame with no pose within ``pose_tolerance_ms`` is a FrameFailure (``missing_pose="skip"``)
    rather than a frame integrated at a stale pose; ``"keep_last"`` yields it with world_from_base None.
    """

    kind = "rosbag"

    def __init__(self, path: Path, options: RosbagOptions):
        self.path, self.options = path, options
        if not path.exists():
            raise SessionError("no such file or folder", path=str(path))
        self._typestore = _typestore()
        self._calibration = _read_calibration(options.calibration) if options.calibration is not None else {}
        self._scan()

    # ---- the reader interface ----------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._plan)

    def stats(self) -> dict[str, Any]:
        return dict(self._stats)

    def apply_to(self, config: GlassnavConfig) -> GlassnavConfig:
        """``config`` with the bag's intrinsics, radar grid (and any calibration radar fields) and
        extrinsics; the other camera and radar fields stay as ``config`` has them."""
        camera = dataclasses.replace(config.camera, **{k: getattr(self.camera, k) for k in CAMERA_FIELDS})
        radar = dataclasses.replace(config.radar, **self._radar_fields)
        return dataclasses.replace(config, camera=camera, radar=radar,
                                   base_from_camera=self.base_from_camera.tolist(),
                                   camera_from_radar=self.camera_from_radar.tolist())

    def frames(self) -> Iterator[Frame | Any]:
        """Every matched colour frame in stamp order; one that cannot be read is a FrameFailure, and so
        is every frame left when the bag cannot be read past some message (damaged since it was opened)."""
        from glassnav.readers import FrameFailure

        last_use: dict[tuple[str, int], int] = {}
        for j, plan in enumerate(self._plan):
            for key in (plan.colour, plan.depth, plan.radar):
                last_use[key] = j
        cache: dict[tuple[str, int], bytes] = {}
        ordinals: Counter = Counter()
        nxt = 0
        broken = None
        try:
            with self._open() as reader:
                # The same connections as the first read, so that messages come in the same order.
                conns = [c for c in reader.connections if c.topic in self._read_topics]
                for conn, _, raw in self._messages(reader, conns):
                    key = (conn.topic, ordinals[conn.topic])
                    ordinals[conn.topic] += 1
                    if key not in last_use:
                        continue
                    cache[key] = raw
                    while nxt < len(self._plan) and all(k in cache for k in self._keys(self._plan[nxt])):
                        plan = self._plan[nxt]
                        yield self._frame(plan, cache, FrameFailure)
                        for k in self._keys(plan):
                            if last_use[k] == nxt:
                                del cache[k]
                        nxt += 1
        except SessionError as exc:  # from _open or _messages: the frames left cannot be read
            broken = exc
        for plan in self._plan[nxt:]:
            error = broken or self._error(self.options.topics.colour, plan.stamp_ns, "a message of this frame was "
                                          "not found on the second read of the bag (was the bag modified?)")
            yield FrameFailure(plan.index, error, {"stamp_ns": plan.stamp_ns, "topic": self.options.topics.colour})

    # ---- one frame ---------------------------------------------------------------------------------
    @staticmethod
    def _keys(plan: _Planned) -> tuple:
        return plan.colour, plan.depth, plan.radar

    def _frame(self, plan: _Planned, cache: dict, failure: type) -> Any:
        topics = self.options.topics
        if plan.world_from_base is None and self.pose_source != "none" and self.options.missing_pose == "skip":
            topic = topics.odom if self.pose_source == "odom" else topics.tf
            error = self._error(topic, plan.stamp_ns, f"no pose within {self.options.pose_tolerance_ms:g} ms "
                                f"of the colour frame ({self.pose_source})")
            return failure(plan.index, error, {"stamp_ns": plan.stamp_ns, "topic": topic})
        steps = ((plan.colour, plan.stamp_ns, self._decode_colour),
                 (plan.depth, plan.depth_stamp_ns, self._decode_depth),
                 (plan.radar, plan.radar_stamp_ns, self._decode_radar))
        out = []
        for key, stamp_ns, decode in steps:
            topic = key[0]
            try:
                out.append(decode(self._deserialize(cache[key], topic)))
            except ValueError as exc:
                error = self._error(topic, stamp_ns, str(exc))
                return failure(plan.index, error, {"stamp_ns": stamp_ns, "topic": topic})
        rgb, depth, radar = out
        return Frame(plan.index, plan.stamp_ns, rgb, depth, radar, plan.world_from_base, None,
                     {"stamp_ns": plan.stamp_ns, "topic": topics.colour})

    def _decode_colour(self, msg) -> np.ndarray:
        rgb = image_to_rgb(msg)
        _check_size(rgb, self.camera, "colour image")
        return rgb

    def _decode_depth(self, msg) -> np.ndarray:
        depth = image_to_depth(msg, self.camera.depth_scale_m)
        if self.align:
            _check_size(depth, self._depth_camera, "raw depth image")
            depth = align_depth_to_colour(depth, self._depth_camera, self._colour_from_depth, self.camera)
        _check_size(depth, self.camera, "depth image")
        return depth

    def _decode_radar(self, msg) -> np.ndarray:
        points = decode_point_cloud(msg, required=("x", "amplitude"))
        distances_m = points["x"].astype(np.float64)
        expected_m = self._radar_distances_m
        if distances_m.shape != expected_m.shape or not np.allclose(distances_m, expected_m, rtol=0.0,
                                                                    atol=RADAR_GRID_ATOL_M):
            raise ValueError(f"distances differ from the radar configuration of the first message "
                             f"({_grid_text(self._radar_fields)}, {expected_m.size} points); "
                             f"this message has {distances_m.size} points from {_span_text(distances_m)}")
        return points["amplitude"].astype(np.float64)

    def _deserialize(self, raw: bytes, topic: str):
        try:
            return self._typestore.deserialize_cdr(raw, self._msgtypes[topic])
        except Exception as exc:  # the CDR decoder raises several types on truncated or corrupt data
            raise ValueError(f"cannot decode {self._msgtypes[topic]} ({type(exc).__name__}: {exc})") from None

    def _error(self, topic: str, stamp_ns: int, message: str) -> SessionError:
        return SessionError(f"{topic} at stamp {stamp_ns} ns: {message}", path=str(self.path))

    def _messages(self, reader, conns) -> Iterator[tuple]:
        """``reader.messages``, a damaged bag's error (raised while reading on) as a SessionError."""
        messages = reader.messages(connections=conns)
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # the storage plugins raise many types on a damaged file
                raise SessionError(f"not a readable ROS 2 bag: reading its messages failed "
                                   f"({type(exc).__name__}: {exc})", path=str(self.path)) from None
            yield item

    @contextmanager
    def _open(self):
        from rosbags.rosbag2 import Reader

        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as exc:  # rosbags raises FileNotFoundError, ReaderError, sqlite3 and yaml errors
            raise SessionError(f"not a readable ROS 2 bag ({exc})", path=str(self.path)) from None
        try:
            yield reader
        finally:
            reader.close()

    # ---- the first read: stamps, calibration, poses --------------------------------------------------
    def _scan(self) -> None:
        topics = self.options.topics
        with self._open() as reader:
            counts = {c.topic: 0 for c in reader.connections}
            self._msgtypes = {}
            for c in reader.connections:
                counts[c.topic] += c.msgcount
                self._msgtypes[c.topic] = c.msgtype
            present = {t for t, n in counts.items() if n > 0}
            self.depth_topic = topics.depth if topics.depth in present else topics.depth_raw
            self.align = self.depth_topic != topics.depth
            for role in ("colour", "radar"):
                if getattr(topics, role) not in present:
                    raise self._missing(f"no messages on the {role} topic {getattr(topics, role)}", present)
            if self.depth_topic not in present:
                raise self._missing(f"no messages on the depth topic {topics.depth} (nor {topics.depth_raw})",
                                    present)
            roles = {getattr(topics, f.name): f.name for f in dataclasses.fields(RosbagTopics)}
            roles[self.depth_topic] = "depth"
            for topic, role in roles.items():
                want = _MSGTYPES["depth_raw" if topic == topics.depth_raw else role]
                if topic in present and self._msgtypes[topic] != want:
                    raise SessionError(f"topic {topic} holds {self._msgtypes[topic]}, expected {want}",
                                       path=str(self.path))
            wanted = {topics.colour, self.depth_topic, topics.radar, topics.colour_info, topics.depth_info,
                      topics.odom, topics.tf, topics.tf_static}
            scan = _Scan(self, topics)
            self._read_topics = wanted
            conns = [c for c in reader.connections if c.topic in wanted]
            for conn, _, raw in self._messages(reader, conns):
                scan.add(conn.topic, raw)
        self._settle(scan)

    def _missing(self, message: str, present: set[str]) -> SessionError:
        return SessionError(f"{message}; the bag has {', '.join(sorted(present)) or 'no messages'}",
                            path=str(self.path))

    def _settle(self, scan: "_Scan") -> None:
        topics, cal = self.options.topics, self._calibration
        scan.tree.finish()
        # Camera: camera_info, then the calibration file's fields over it.
        fields: dict[str, Any] = {"depth_scale_m": 0.001}
        if scan.colour_info is not None:
            fields.update(_intrinsics(scan.colour_info))
        fields.update(cal.get("camera", {}))
        if missing := [k for k in CAMERA_FIELDS if k not in fields]:
            raise SessionError(f"no camera intrinsics: {topics.colour_info} has no readable message and the "
                               f"calibration file gives no camera.{', camera.'.join(missing)}", path=str(self.path))
        self.camera = CameraConfig(**fields)
        # Radar grid from the first profile's distances.
        self._radar_fields, self._radar_distances_m = self._radar_grid(scan.first_distances_m, cal.get("radar", {}))
        self.radar = RadarConfig(**self._radar_fields)
        try:
            self.camera.validate()
            self.radar.validate()
        except GlassnavError as exc:
            raise SessionError(str(exc), path=str(self.path)) from None
        self._settle_extrinsics(scan.tree)
        if self.align:
            self._settle_alignment(scan)
        self._settle_plan(scan)

    def _radar_grid(self, distances_m: np.ndarray | None, overrides: dict) -> tuple[dict, np.ndarray]:
        topic = self.options.topics.radar
        if distances_m is None:
            raise SessionError(f"no readable PointCloud2 with fields x and amplitude on {topic}",
                               path=str(self.path))
        if distances_m.ndim != 1 or not np.all(np.isfinite(distances_m)):
            got = (f"its x field holds {int(np.prod(distances_m.shape[1:]))} values per point"
                   if distances_m.ndim != 1 else "its x holds NaN or inf")
            raise SessionError(f"{topic}: the first profile's x must be one finite distance (m) per point; "
                               f"{got}", path=str(self.path))
        if distances_m.size < 2:
            raise SessionError(f"{topic}: a profile of {distances_m.size} point(s) gives no step length",
                               path=str(self.path))
        base_m = float(overrides.get("base_step_length_m", self.options.base_step_length_m))
        grid = {"start_point": int(round(distances_m[0] / base_m)),
                "step_length": int(round((distances_m[1] - distances_m[0]) / base_m)),
                "num_points": int(distances_m.size), "base_step_length_m": base_m}
        fields = {**grid, **overrides}
        if not isinstance(fields["num_points"], int) or not 0 < fields["num_points"] <= MAX_RADAR_POINTS:
            raise SessionError(f"radar.num_points: expected an integer in 1..{MAX_RADAR_POINTS} (an A121 frame), "
                               f"got {fields['num_points']!r}", path=str(self.path))
        expected_m = RadarConfig(**{k: fields[k] for k in grid}).distances_m()
        if fields["step_length"] < 1 or expected_m.shape != distances_m.shape or not np.allclose(
                distances_m, expected_m, rtol=0.0, atol=RADAR_GRID_ATOL_M):
            raise SessionError(f"{topic}: the first profile's distances ({_span_text(distances_m)}, "
                               f"{distances_m.size} points) are not {_grid_text(fields)}; set "
                               "base_step_length_m or the calibration file's radar fields", path=str(self.path))
        return fields, expected_m

    def _settle_extrinsics(self, tree: "_TfTree") -> None:
        opts, cal = self.options, self._calibration
        defaults = GlassnavConfig()
        chains = {"base_from_camera": (opts.base_frame, opts.camera_frame),
                  "camera_from_radar": (opts.camera_frame, opts.radar_frame)}
        missing = []
        for name, (target, source) in chains.items():
            if name in cal:
                matrix = cal[name]
            else:
                matrix, why = tree.lookup(target, source)
                if matrix is None and opts.default_extrinsics:
                    log.warning("%s: %s not in the bag (%s); using glassnav's default", self.path, name, why)
                    matrix = np.asarray(getattr(defaults, name), dtype=np.float64)
                elif matrix is None:
                    missing.append(f"{name} ({target} <- {source}: {why})")
                    continue
            setattr(self, name, matrix)
        if missing:
            raise SessionError(f"no extrinsic for {'; '.join(missing)}; known frames: "
                               f"{', '.join(sorted(tree.frames())) or 'none'}. Pass calibration=FILE "
                               "(--calibration) with base_from_camera / camera_from_radar, the frame names "
                               "(--base-frame, --camera-frame, --radar-frame), or default_extrinsics=True",
                               path=str(self.path))

    def _settle_alignment(self, scan: "_Scan") -> None:
        opts, topics = self.options, self.options.topics
        problems = []
        if not opts.align_depth:
            problems.append("align_depth is off")
        if scan.depth_info is None:
            problems.append(f"no readable camera_info on {topics.depth_info}")
        else:
            depth_fields = _intrinsics(scan.depth_info)
            self._depth_camera = CameraConfig(**depth_fields, depth_scale_m=self.camera.depth_scale_m)
            try:  # as the colour camera_info: a K of zeros (an uncalibrated driver) would align no pixel
                self._depth_camera.validate()
            except GlassnavError as exc:
                problems.append(f"the camera_info on {topics.depth_info} is not a calibrated camera's ({exc})")
            depth_frame = scan.depth_info.header.frame_id.lstrip("/") or opts.depth_frame
            self._colour_from_depth, why = scan.tree.lookup(opts.camera_frame, depth_frame)
            if self._colour_from_depth is None:
                problems.append(f"no {topics.tf_static} chain {opts.camera_frame} <- {depth_frame} ({why})")
        if problems:
            raise SessionError(f"the bag has no depth aligned to colour ({topics.depth}) and {topics.depth_raw} "
                               f"cannot be aligned here: {'; '.join(problems)}. Record with "
                               "realsense2_camera align_depth.enable:=true, or give the depth topics' names",
                               path=str(self.path))
        log.info("%s: aligning %s to the colour image", self.path, topics.depth_raw)

    def _settle_plan(self, scan: "_Scan") -> None:
        opts, topics = self.options, self.options.topics
        tol_ns = int(round(opts.tolerance_ms * 1e6))
        colour = scan.stamps(topics.colour)
        depth, radar = scan.stamps(self.depth_topic), scan.stamps(topics.radar)
        colour = colour[np.argsort(colour[:, 0], kind="stable")] if len(colour) else colour
        n_colour = len(colour)
        later = np.r_[True, np.diff(colour[:, 0]) > 0] if len(colour) else np.zeros(0, bool)
        repeated = int((~later).sum())
        if repeated:  # the same stamp twice (a republished image): the first is kept, as in a session
            colour = colour[later]
            log.warning("%s: %d colour message(s) repeat an earlier one's stamp; left out", self.path, repeated)
        d_idx = nearest(colour[:, 0], depth[:, 0], tol_ns)
        r_idx = nearest(colour[:, 0], radar[:, 0], tol_ns)
        ok = (d_idx >= 0) & (r_idx >= 0)
        self.pose_source = self._pick_pose_source(scan)
        pose_tol_ns = int(round(opts.pose_tolerance_ms * 1e6))
        self._plan, no_pose = [], 0
        for (stamp_ns, ordinal), di, ri in zip(colour[ok], d_idx[ok], r_idx[ok]):
            pose = self._pose_at(scan, int(stamp_ns), pose_tol_ns)
            no_pose += pose is None and self.pose_source != "none"
            self._plan.append(_Planned(len(self._plan), int(stamp_ns), (topics.colour, int(ordinal)),
                                       (self.depth_topic, int(depth[di, 1])), (topics.radar, int(radar[ri, 1])),
                                       int(depth[di, 0]), int(radar[ri, 0]), pose))
        self._stats = {
            "colour": int(n_colour), "frames": len(self._plan),
            "colour_no_depth": int((d_idx < 0).sum()), "colour_no_radar": int((r_idx < 0).sum()),
            "depth": int(len(depth)), "depth_unmatched": int(len(depth) - len(set(d_idx[ok].tolist()))),
            "radar": int(len(radar)), "radar_unmatched": int(len(radar) - len(set(r_idx[ok].tolist()))),
            "no_pose": int(no_pose), "repeated_stamps": repeated, "unreadable": dict(scan.unreadable),
            "depth_topic": self.depth_topic,
            "depth_aligned_here": self.align, "pose_source": self.pose_source,
        }
        if not self._plan:
            raise SessionError(f"no colour frame has both a depth and a radar message within "
                               f"{opts.tolerance_ms:g} ms "
                               f"({self._stats['colour']} colour, {self._stats['depth']} depth, "
                               f"{self._stats['radar']} radar messages)", path=str(self.path))

    def _pick_pose_source(self, scan: "_Scan") -> str:
        opts, topics = self.options, self.options.topics
        has_odom = len(scan.odom) > 0
        has_tf = scan.tree.lookup(opts.world_frame, opts.base_frame, any_time=True)[0] is not None
        source = opts.pose_source
        if source == "auto":
            source = "odom" if has_odom else "tf" if has_tf else ""
            if not source:
                raise SessionError(f"no poses: no {topics.odom} messages and {topics.tf} has no chain "
                                   f"{opts.world_frame} -> {opts.base_frame}; pass pose_source='none' "
                                   "(--pose-source none) for a rig that does not move", path=str(self.path))
        elif source == "odom" and not has_odom:
            raise SessionError(f"pose_source 'odom' but no readable {topics.odom} messages", path=str(self.path))
        elif source == "tf" and not has_tf:
            raise SessionError(f"pose_source 'tf' but {topics.tf} has no chain {opts.world_frame} -> "
                               f"{opts.base_frame}", path=str(self.path))
        if source == "odom":
            self._odom = scan.odom_series(opts.base_frame, self.path)
        return source

    def _pose_at(self, scan: "_Scan", stamp_ns: int, tol_ns: int) -> np.ndarray | None:
        if self.pose_source == "odom":
            series, child_from_base = self._odom
            sample = series.at(stamp_ns, tol_ns)
            return None if sample is None else sample @ child_from_base
        if self.pose_source == "tf":
            return scan.tree.lookup(self.options.world_frame, self.options.base_frame, stamp_ns, tol_ns)[0]
        return None


class _Scan:
    """What the first read of the bag collects."""

    def __init__(self, recording: RosbagRecording, topics: RosbagTopics):
        self.recording, self.topics = recording, topics
        self.synced = {topics.colour, recording.depth_topic, topics.radar}
        self._stamps: dict[str, list[tuple[int, int]]] = defaultdict(list)
        self._ordinals: Counter = Counter()
        self.unreadable: Counter = Counter()
        self.colour_info = self.depth_info = None
        self.first_distances_m: np.ndarray | None = None
        self.odom: list[tuple[int, str, np.ndarray]] = []
        self.tree = _TfTree()

    def add(self, topic: str, raw: bytes) -> None:
        if topic in self.synced:
            ordinal = self._ordinals[topic]
            self._ordinals[topic] += 1
            try:
                self._stamps[topic].append((header_stamp_ns(raw), ordinal))
            except ValueError:
                self.unreadable[topic] += 1
                return
            if topic == self.topics.radar and self.first_distances_m is None:
                try:
                    msg = self.recording._deserialize(raw, topic)
                    self.first_distances_m = decode_point_cloud(msg, ("x", "amplitude"))["x"].astype(np.float64)
                except ValueError as exc:
                    log.warning("%s: %s: %s", self.recording.path, topic, exc)
            return
        try:
            msg = self.recording._deserialize(raw, topic)
            if topic == self.topics.colour_info and self.colour_info is None:
                self.colour_info = msg
            elif topic == self.topics.depth_info and self.depth_info is None:
                self.depth_info = msg
            elif topic == self.topics.odom:
                pose = _rigid(msg.pose.pose.position, msg.pose.pose.orientation, "position")
                self.odom.append((_stamp_ns(msg.header.stamp), msg.child_frame_id.lstrip("/"), pose))
            elif topic in (self.topics.tf, self.topics.tf_static):
                self._add_transforms(topic, msg)
        except SessionError:  # a /tf_static transform that is not rigid: the bag's extrinsics are wrong
            raise
        except (ValueError, GlassnavError) as exc:  # undecodable, a NaN or inf coordinate, a non-unit quaternion
            self.unreadable[topic] += 1
            log.warning("%s: %s: skipping a message: %s", self.recording.path, topic, exc)

    def _add_transforms(self, topic: str, msg) -> None:
        """All the transforms of one TFMessage or none: one that is not rigid drops the message from
        /tf (ValueError) and fails the bag on /tf_static (SessionError naming the frames)."""
        static = topic == self.topics.tf_static
        links = []
        for t in msg.transforms:
            parent, child = t.header.frame_id.lstrip("/"), t.child_frame_id.lstrip("/")
            try:
                pose = _rigid(t.transform.translation, t.transform.rotation, "translation")
            except (ValueError, GlassnavError) as exc:
                if static:
                    raise SessionError(f"{topic}: the transform {parent} -> {child} is not rigid: {exc}",
                                       path=str(self.recording.path)) from None
                raise ValueError(f"the transform {parent} -> {child}: {exc}") from None
            links.append((parent, child, pose, None if static else _stamp_ns(t.header.stamp)))
        for link in links:
            self.tree.add(*link)

    def stamps(self, topic: str) -> np.ndarray:
        """(n, 2) int64: header stamp (ns) and ordinal of every readable message on ``topic``."""
        return np.asarray(self._stamps.get(topic, []), dtype=np.int64).reshape(-1, 2)

    def odom_series(self, base_frame: str, path: Path) -> tuple["_Series", np.ndarray]:
        """The odometry as a series of world_from_child and the static child_from_base."""
        base_frame = base_frame.lstrip("/")
        child = next((c for _, c, _ in self.odom if c), base_frame)
        child_from_base = np.eye(4)
        if child != base_frame:
            child_from_base, why = self.tree.lookup(child, base_frame)
            if child_from_base is None:
                raise SessionError(f"{self.topics.odom} gives the pose of {child}, not of {base_frame}, and "
                                   f"{self.topics.tf_static} does not link them ({why}); set base_frame "
                                   f"(--base-frame {child})", path=str(path))
        series = _Series()
        for stamp_ns, _, pose in self.odom:
            series.add(stamp_ns, pose)
        series.finish()
        return series, child_from_base


def _rigid(translation, rotation, what: str) -> np.ndarray:
    """The 4x4 of a geometry_msgs Point / Vector3 (metres) and Quaternion: ValueError naming ``what``
    for a NaN or inf coordinate, InputError (from pose_matrix) for a quaternion not of unit length."""
    xyz_m = (translation.x, translation.y, translation.z)
    if not all(math.isfinite(v) for v in xyz_m):
        raise ValueError(f"{what} {list(xyz_m)} m: expected finite coordinates")
    return pose_matrix(*xyz_m, rotation.x, rotation.y, rotation.z, rotation.w)


# ---- calibration file ------------------------------------------------------------------------------
def _read_calibration(path: str | os.PathLike) -> dict[str, Any]:
    """A session.json-style file (JSON, or YAML by suffix) with any of camera (fields of the camera
    section), radar (fields of the radar section), base_from_camera, camera_from_radar."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SessionError(f"cannot read the calibration file ({exc.strerror})", path=str(path)) from None
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as exc:  # json and yaml raise different types
        raise SessionError(f"not valid {'YAML' if path.suffix.lower() in ('.yaml', '.yml') else 'JSON'} ({exc})",
                           path=str(path)) from None
    if not isinstance(data, dict):
        raise SessionError("expected an object", path=str(path))
    if unknown := sorted(set(data) - set(CALIBRATION_KEYS) - {"format", "version"}):
        raise SessionError(f"unknown field(s) {unknown}; a calibration file holds {', '.join(CALIBRATION_KEYS)}",
                           path=str(path))
    out: dict[str, Any] = {}
    for name, cls, known in (("camera", CameraConfig, CAMERA_FIELDS), ("radar", RadarConfig, RADAR_FIELDS)):
        if name in data:
            out[name] = _calibration_section(data[name], name, cls, known, path)
    for name in ("base_from_camera", "camera_from_radar"):
        if name in data:
            try:
                out[name] = check_rigid(np.asarray(data[name], dtype=np.float64), name, error=SessionError)
            except (TypeError, ValueError):
                raise SessionError("expected a 4x4 matrix of numbers", path=str(path), field=name) from None
            except SessionError as exc:
                raise SessionError(str(exc), path=str(path), field=name) from None
    return out


def _calibration_section(section: Any, name: str, cls: type, known: tuple, path: Path) -> dict[str, Any]:
    if not isinstance(section, dict):
        raise SessionError("expected an object", path=str(path), field=name)
    types = {f.name: f.type for f in dataclasses.fields(cls)}
    out = {}
    for key, value in section.items():
        if key not in known:
            raise SessionError(f"unknown field; known: {', '.join(known)}", path=str(path), field=f"{name}.{key}")
        want_int = types[key] in (int, "int")
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        positive = key in CALIBRATION_POSITIVE
        if not ok or (want_int and value != int(value)) or (positive and not value > 0):
            raise SessionError(f"expected {'a positive ' if positive else 'an ' if want_int else 'a '}"
                               f"{'integer' if want_int else 'number'}, got {value!r}",
                               path=str(path), field=f"{name}.{key}")
        out[key] = int(value) if want_int else float(value)
    return out


# ---- command line ----------------------------------------------------------------------------------
_TOPIC_FLAGS = {f.name: "--topic-" + f.name.replace("_", "-") for f in dataclasses.fields(RosbagTopics)}
_OPTION_FLAGS = {
    "tolerance_ms": ("--sync-tolerance-ms", positive_float, "colour <-> depth/radar stamp tolerance (default 30)"),
    "pose_source": ("--pose-source", POSE_SOURCES, "where poses come from (default auto: /odom, else /tf)"),
    "pose_tolerance_ms": ("--pose-tolerance-ms", positive_float, "pose interpolation / nearest tolerance (default 100)"),
    "missing_pose": ("--missing-pose", MISSING_POSE, "a frame without a pose: skip it (default) or keep_last"),
    "calibration": ("--calibration", str, "session.json-style file: camera, radar, base_from_camera, "
                    "camera_from_radar, overriding the bag's"),
    "world_frame": ("--world-frame", str, "tf frame of the map (default odom)"),
    "base_frame": ("--base-frame", str, "tf frame of the robot base (default base_link)"),
    "camera_frame": ("--camera-frame", str, "tf frame of the colour camera (default camera_color_optical_frame)"),
    "depth_frame": ("--depth-frame", str, "tf frame of raw depth (default camera_depth_optical_frame)"),
    "radar_frame": ("--radar-frame", str, "tf frame of the radar, boresight +z (default radar_link)"),
    "base_step_length_m": ("--base-step-length-m", float, "A121 base step (default 0.00250227)"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ROS 2 bag replay; every default is None so that only what is given is passed."""
    group = parser.add_argument_group("ROS 2 bags")
    for name, flag in _TOPIC_FLAGS.items():
        group.add_argument(flag, dest=f"rosbag_topic_{name}", metavar="TOPIC", default=None,
                           help=f"default {getattr(RosbagTopics, name)}")
    for name, (flag, kind, help_text) in _OPTION_FLAGS.items():
        if isinstance(kind, tuple):
            group.add_argument(flag, dest=f"rosbag_{name}", choices=kind, default=None, help=help_text)
        else:
            group.add_argument(flag, dest=f"rosbag_{name}", type=kind, default=None, help=help_text)
    group.add_argument("--no-align-depth", dest="rosbag_align_depth", action="store_const", const=False,
                       default=None, help="refuse raw (unaligned) depth instead of aligning it to colour")
    group.add_argument("--default-extrinsics", dest="rosbag_default_extrinsics", action="store_const", const=True,
                       default=None, help="glassnav's default extrinsics where bag and calibration lack them")


def options_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The keyword arguments of :func:`open_rosbag` that ``args`` sets (from :func:`add_arguments`)."""
    options: dict[str, Any] = {}
    topics = {name: v for name in _TOPIC_FLAGS if (v := getattr(args, f"rosbag_topic_{name}", None)) is not None}
    if topics:
        options["topics"] = topics
    for name in (*_OPTION_FLAGS, "align_depth", "default_extrinsics"):
        if (value := getattr(args, f"rosbag_{name}", None)) is not None:
            options[name] = value
    return options
