"""The Intel RealSense camera (a D455) through pyrealsense2, the optional extra ``glassnav[realsense]``.

:class:`RealSenseCamera` streams colour (rgb8) and depth (z16) from a device, or plays back a
recording the SDK wrote, and hands out one :class:`CameraFrame` per colour frame: the RGB image,
the depth image aligned to it by the SDK's ``rs.align(rs.stream.color)``, and the colour frame's
timestamp. :attr:`RealSenseCamera.camera_config` gives the colour intrinsics and the depth scale as
a :class:`glassnav.config.CameraConfig`, which is what every later stage expects of a depth image.

The conversions (intrinsics -> CameraConfig, SDK frames -> numpy arrays, ms -> ns) are small
functions that take SDK objects and return plain values. ``pyrealsense2`` is imported only when a
camera is opened or a frame converted; its absence raises MissingExtraError. Docs: docs/realsense.md.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np

from glassnav.config import CameraConfig
from glassnav.errors import ConfigError, GlassnavError, MissingExtraError

log = logging.getLogger("glassnav")

#: Depth scale assumed when a recording names none (no depth sensor option, no depth frame): the
#: D400 family's default depth unit, m per z16 step.
DEFAULT_DEPTH_SCALE_M = 0.001
#: How long the constructor waits for a first frame when a recording has to supply the depth scale.
FIRST_FRAME_TIMEOUT_MS = 5000
#: Slice of a playback read: how often the end of the recording is checked while waiting.
_PLAYBACK_POLL_MS = 50
#: How long close() waits for a playback to report that it stopped.
_STOP_TIMEOUT_S = 2.0


class CameraError(GlassnavError):
    """The camera or recording cannot be opened, stopped delivering frames, or sent an unexpected frame."""


class DeviceInfo(NamedTuple):
    """A connected RealSense device: its name (e.g. "Intel RealSense D455") and serial number."""

    name: str
    serial: str


# eq=False: the fields hold arrays; identity is what equality means.
@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One colour frame and the depth the SDK paired with it.

    stamp_ns: the colour frame's timestamp in ns, in the clock named by ``stamp_domain``:
    "global_time" (the device clock mapped onto the host's system clock, ns since the Unix epoch, like
    time.time_ns()), "system_time" (host time of arrival, ns since the epoch) or "hardware_clock" (the
    device's own clock, arbitrary origin). A playback gives the recorded timestamps unchanged.
    rgb: uint8 (H, W, 3), RGB. depth: uint16 (H, W) aligned to colour (same size and pixel grid as
    ``rgb``, unless the camera was opened with ``align=False``), in units of
    ``camera_config.depth_scale_m``; 0 means no depth. frame_number: the colour frame's counter.
    depth_stamp_ns / depth_frame_number: the same for the depth frame paired with it.
    """

    stamp_ns: int
    rgb: np.ndarray
    depth: np.ndarray
    frame_number: int
    stamp_domain: str
    depth_stamp_ns: int
    depth_frame_number: int


def camera_config_from_intrinsics(intrinsics: Any, depth_scale_m: float) -> CameraConfig:
    """A CameraConfig from an ``rs.intrinsics`` (width, height, fx, fy, ppx, ppy; pixels) and a depth
    scale in m per z16 step. Distortion coefficients are dropped: CameraConfig is a pinhole model.
    min/max_depth_m keep CameraConfig's defaults."""
    config = CameraConfig(width=int(intrinsics.width), height=int(intrinsics.height),
                          fx=float(intrinsics.fx), fy=float(intrinsics.fy),
                          cx=float(intrinsics.ppx), cy=float(intrinsics.ppy),
                          depth_scale_m=float(depth_scale_m))
    try:
        config.validate()
    except ConfigError as exc:
        raise CameraError(f"the camera reported unusable intrinsics or depth scale: {exc}") from None
    return config


def stamp_ns_from_ms(stamp_ms: float) -> int:
    """An SDK timestamp (float ms) as integer ns, split so that epoch-sized values keep their
    sub-microsecond digits (a float product ``ms * 1e6`` would round them to 256 ns steps)."""
    whole_ms = math.floor(stamp_ms)
    return int(whole_ms) * 1_000_000 + round((stamp_ms - whole_ms) * 1e6)


def rgb_from_frame(frame: Any) -> np.ndarray:
    """uint8 (H, W, 3) RGB copy of an SDK colour frame in rgb8 (the copy outlives the SDK frame)."""
    return _pixels(frame, "rgb8", np.uint8, 3)


def depth_from_frame(frame: Any) -> np.ndarray:
    """uint16 (H, W) copy of an SDK depth frame in z16, in the frame's depth units."""
    return _pixels(frame, "z16", np.uint16, None)


def list_devices() -> list[DeviceInfo]:
    """The RealSense devices connected to this machine, in the SDK's order."""
    rs = _rs()
    devices = []
    for device in rs.context().query_devices():
        devices.append(DeviceInfo(_info(rs, device, "name") or "", _info(rs, device, "serial_number") or ""))
    return devices


class RealSenseCamera:
    """A RealSense device or SDK recording streaming colour and depth; a context manager.

    Live: ``width`` x ``height`` at ``fps`` for both streams (a D455 offers 640x480 at 30 Hz for
    both), on the device with serial number ``serial`` (default: the first one found);
    ``record_to=PATH`` also records the session with the SDK's recorder (pyrealsense2 2.59 requires
    a ``.db3`` name). Playback: ``playback=PATH`` plays a recording instead (``.db3``, or a ROS 1
    ``.bag`` from an older SDK) with the streams and sizes it holds (``width``/``height``/``fps`` are
    not used) as fast as frames are read, so none is dropped; ``read`` returns None at its end.
    ``align=False`` leaves depth on its own pixel grid (:attr:`depth_camera_config`), which later
    stages of glassnav do not expect.
    """

    def __init__(self, width: int = 640, height: int = 480, fps: int = 30, serial: str | None = None,
                 playback: str | os.PathLike | None = None, align: bool = True, *,
                 record_to: str | os.PathLike | None = None):
        rs = _rs()
        self._rs = rs
        self.playback = None if playback is None else Path(playback)
        if self.playback is not None and (serial is not None or record_to is not None):
            raise CameraError("playback cannot be combined with serial or record_to")
        self.frames_read = 0
        self.repeated_frames_skipped = 0  # framesets whose colour frame had already been returned
        self._last_colour_number: int | None = None
        self._pending: Any = None  # a frameset read ahead by the constructor
        self._ended = False
        self._running = False
        self._warned_units = False
        self._warned_clock = False
        self._status = _PlaybackStatus(rs)
        self._playback_device: Any = None
        self._align = rs.align(rs.stream.color) if align else None

        self._pipeline = rs.pipeline()
        config = rs.config()
        if self.playback is not None:
            self.source = str(self.playback)
            if not self.playback.is_file():
                raise CameraError(f"{self.playback}: no such recording")
            config.enable_device_from_file(str(self.playback), repeat_playback=False)
            # 0: whatever the recording holds. The full overload is needed: with only a format,
            # pybind11 converts the format into a stream index.
            config.enable_stream(rs.stream.color, 0, 0, rs.format.rgb8, 0)
            config.enable_stream(rs.stream.depth, 0, 0, rs.format.z16, 0)
        else:
            self.source = f"RealSense {serial}" if serial else "RealSense"
            if serial is not None:
                config.enable_device(str(serial))
            config.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
            config.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
            if record_to is not None:
                config.enable_record_to_file(str(record_to))
        profile = self._start(config, width, height, fps, serial, record_to)
        try:
            device = profile.get_device()
            self.device_name = _info(rs, device, "name")
            self.serial = _info(rs, device, "serial_number")
            colour = profile.get_stream(rs.stream.color).as_video_stream_profile()
            depth = profile.get_stream(rs.stream.depth).as_video_stream_profile()
            depth_scale_m = self._depth_scale_m(device)
            self.camera_config = camera_config_from_intrinsics(colour.get_intrinsics(), depth_scale_m)
            self.depth_camera_config = camera_config_from_intrinsics(depth.get_intrinsics(), depth_scale_m)
        except BaseException:
            self.close()
            raise
        log.info("%s: colour %dx%d fx %.2f fy %.2f, depth %dx%d, depth scale %g m, %s",
                 self.source, self.camera_config.width, self.camera_config.height, self.camera_config.fx,
                 self.camera_config.fy, depth.width(), depth.height(), depth_scale_m,
                 "aligned to colour" if align else "not aligned")

    # -- lifetime ---------------------------------------------------------------------------------

    def _start(self, config: Any, width: int, height: int, fps: int, serial: str | None,
               record_to: str | os.PathLike | None) -> Any:
        """Resolve the device, hold a playback until both sensors run (non-real-time), start the pipeline."""
        try:
            resolved = config.resolve(self._pipeline)
        except RuntimeError as exc:
            if self.playback is not None:
                raise CameraError(f"{self.playback}: cannot play back a colour (rgb8) and depth (z16) "
                                  f"recording with pyrealsense2 {self._rs.__version__}: {exc}") from None
            device = f"with serial {serial}" if serial else "connected"
            raise CameraError(f"no RealSense device {device} streams colour {width}x{height} rgb8 and "
                              f"depth {width}x{height} z16 at {fps} Hz: {exc}") from None
        playback = resolved.get_device().as_playback() if self.playback is not None else None
        if playback is not None:
            # Real-time off: the reader waits for the consumer instead of dropping frames. The reader
            # starts with the first sensor the pipeline starts, so without a hold the other sensor's
            # first frames would be dropped. It announces "playing" before its first read; the
            # callback needs the GIL, which this thread holds until start() has started both sensors.
            playback.set_real_time(False)
            playback.set_status_changed_callback(self._status.update)
        try:
            profile = self._pipeline.start(config)  # reuses the resolved profile, so the same device
        except RuntimeError as exc:
            extra = f" recording to {record_to}" if record_to is not None else ""
            raise CameraError(f"{self.source}: cannot start streaming{extra}: {exc}") from None
        self._running = True
        self._playback_device = playback
        return profile

    def close(self) -> None:
        """Stop streaming (and finish the recording with ``record_to``). Safe to call twice."""
        if not self._running:
            return
        self._running = False
        self._pending = None
        try:
            self._pipeline.stop()
        except RuntimeError as exc:
            log.warning("%s: stopping the pipeline failed: %s", self.source, exc)
        if self._playback_device is not None:
            # The reader announces "stopped" through the Python callback; let it run before the
            # device can be destroyed, which waits for the reader while holding the GIL.
            if not self._status.stopped.wait(_STOP_TIMEOUT_S):
                log.warning("%s: the playback did not report stopping within %g s", self.source, _STOP_TIMEOUT_S)

    def __enter__(self) -> "RealSenseCamera":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # -- frames -----------------------------------------------------------------------------------

    def read(self, timeout_ms: int = 5000) -> CameraFrame | None:
        """The next colour frame with its aligned depth.

        Live: raises CameraError when no frame arrives within ``timeout_ms``. Playback: returns None
        at the end of the recording (and on every later call); raises CameraError only if the
        recording stalls for ``timeout_ms``. A frameset repeating an already returned colour frame
        (the SDK's syncer pads a set with the last frame of a stream) is skipped.
        """
        if not self._running:
            raise CameraError(f"{self.source}: read() after close()")
        deadline = time.monotonic() + timeout_ms / 1000.0
        while True:
            frameset = self._next_frameset(deadline, timeout_ms)
            if frameset is None:
                return None
            frame = self._convert(frameset)
            if frame is not None:
                self.frames_read += 1
                return frame
            if time.monotonic() > deadline:  # sets keep coming, none usable: a stream that died
                raise CameraError(f"{self.source}: no new colour frame with depth within {timeout_ms} ms "
                                  f"(framesets arrive without depth, or repeat the last colour frame)")

    def __iter__(self) -> Iterator[CameraFrame]:
        """Frames until the end of a playback (a live camera ends only by raising)."""
        while (frame := self.read()) is not None:
            yield frame

    def _next_frameset(self, deadline: float, timeout_ms: int) -> Any:
        if self._pending is not None:
            frameset, self._pending = self._pending, None
            return frameset
        if self._ended:
            return None
        if self._playback_device is None:
            ok, frameset = self._pipeline.try_wait_for_frames(max(1, int((deadline - time.monotonic()) * 1000)))
            if not ok:
                raise CameraError(f"{self.source}: no frame within {timeout_ms} ms")
            return frameset
        while True:
            # The playback flushes its last frames into the pipeline before it reports "stopped",
            # so an empty poll after "stopped" is the end of the recording.
            if self._status.stopped.is_set():
                frameset = self._pipeline.poll_for_frames()
                if frameset:
                    return frameset
                self._ended = True
                log.info("%s: end of recording after %d frames", self.source, self.frames_read)
                return None
            wait_ms = max(1, min(_PLAYBACK_POLL_MS, int((deadline - time.monotonic()) * 1000)))
            ok, frameset = self._pipeline.try_wait_for_frames(wait_ms)
            if ok:
                return frameset
            if time.monotonic() >= deadline:
                raise CameraError(f"{self.source}: playback gave no frame within {timeout_ms} ms")

    def _convert(self, frameset: Any) -> CameraFrame | None:
        """CameraFrame from a pipeline frameset, or None when its colour frame was already returned."""
        colour = frameset.get_color_frame()
        if not colour:
            return None
        number = int(colour.get_frame_number())
        if number == self._last_colour_number:
            self.repeated_frames_skipped += 1
            return None
        frames = self._align.process(frameset) if self._align is not None else frameset
        colour, depth = frames.get_color_frame(), frames.get_depth_frame()
        if not colour or not depth:
            return None
        depth_units = self._in_camera_units(depth, depth_from_frame(depth))
        self._last_colour_number = number
        domain = colour.get_frame_timestamp_domain().name
        if domain == "hardware_clock" and self.playback is None and not self._warned_clock:
            self._warned_clock = True
            log.warning("%s: frame stamps are on the camera's own clock (hardware_clock), not comparable "
                        "with host time; enable the depth sensor's global_time_enabled option", self.source)
        return CameraFrame(stamp_ns=stamp_ns_from_ms(colour.get_timestamp()), rgb=rgb_from_frame(colour),
                           depth=depth_units, frame_number=number, stamp_domain=domain,
                           depth_stamp_ns=stamp_ns_from_ms(depth.get_timestamp()),
                           depth_frame_number=int(depth.get_frame_number()))

    # -- depth scale ------------------------------------------------------------------------------

    def _depth_scale_m(self, device: Any) -> float:
        """The depth sensor's depth_units option; for a recording without it, the first depth
        frame's units, else DEFAULT_DEPTH_SCALE_M."""
        units = self._rs.option.depth_units
        try:
            sensor = device.first_depth_sensor()
        except RuntimeError:
            sensor = None
        # A played-back "Stereo Module" is a depth sensor even without the option, and then
        # get_depth_scale() answers 0.001 whatever the frames say; only the option is evidence.
        if sensor is not None and sensor.supports(units):
            return float(sensor.get_depth_scale())
        if self.playback is None:
            raise CameraError(f"{self.source}: the device has no depth sensor with a depth_units option")
        deadline = time.monotonic() + FIRST_FRAME_TIMEOUT_MS / 1000.0
        try:
            self._pending = self._next_frameset(deadline, FIRST_FRAME_TIMEOUT_MS)
        except CameraError:
            self._pending = None
        depth = self._pending.get_depth_frame() if self._pending is not None else None
        if depth:
            log.info("%s: no depth sensor recorded; depth scale from the first depth frame", self.source)
            return float(depth.get_units())
        log.warning("%s: the recording names no depth scale; assuming %g m", self.source, DEFAULT_DEPTH_SCALE_M)
        return DEFAULT_DEPTH_SCALE_M

    def _in_camera_units(self, depth: Any, raw: np.ndarray) -> np.ndarray:
        """``raw`` (uint16) in camera_config.depth_scale_m units: a frame whose units changed mid-stream is
        rescaled (beyond the uint16 range: no depth), with one warning, so a session keeps one depth scale."""
        try:
            units = float(depth.get_units())
        except RuntimeError:
            return raw
        scale = self.camera_config.depth_scale_m
        if math.isclose(units, scale, rel_tol=1e-5) or not (math.isfinite(units) and units > 0):
            return raw
        if not self._warned_units:
            self._warned_units = True
            log.warning("%s: depth frame %d is in %g m units, camera_config says %g m: rescaled", self.source,
                        depth.get_frame_number(), units, scale)
        rescaled = np.rint(raw.astype(np.float64) * (units / scale))
        return np.where(rescaled <= 65535, rescaled, 0).astype(np.uint16)


class _PlaybackStatus:
    """The last status a playback reported, set from the SDK's reading thread. Kept apart from the
    camera so that the callback the SDK holds does not keep the camera alive."""

    def __init__(self, rs: Any):
        self._stopped_status = rs.playback_status.stopped
        self.stopped = threading.Event()

    def update(self, status: Any) -> None:
        if status == self._stopped_status:
            self.stopped.set()


def _rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise MissingExtraError("pyrealsense2", "realsense") from None
    return rs


def _info(rs: Any, device: Any, field: str) -> str | None:
    """A camera_info field of a device, or None when the device does not report it."""
    key = getattr(rs.camera_info, field)
    return str(device.get_info(key)) if device.supports(key) else None


def _pixels(frame: Any, format_name: str, dtype: type, channels: int | None) -> np.ndarray:
    """A copy of a video frame's pixels, checked against the expected format and size."""
    rs = _rs()
    try:
        video = frame.as_video_frame()
        fmt = video.get_profile().format()
    except RuntimeError as exc:
        raise CameraError(f"expected a video frame in {format_name}, got {frame!r}: {exc}") from None
    if fmt != getattr(rs.format, format_name):
        raise CameraError(f"expected a {format_name} frame, got {fmt.name} (frame {video.get_frame_number()})")
    height, width = video.get_height(), video.get_width()
    data = np.asanyarray(video.get_data())
    shape = (height, width) if channels is None else (height, width, channels)
    if data.dtype != dtype or data.shape != shape:
        raise CameraError(f"{format_name} frame {video.get_frame_number()}: expected {np.dtype(dtype).name} "
                          f"{shape}, got {data.dtype.name} {data.shape}")
    return np.array(data, dtype=dtype, copy=True, order="C")
