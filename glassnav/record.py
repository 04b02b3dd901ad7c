"""``glassnav record OUT/``: live camera + radar into a session v1 folder (docs/session-format.md).

The camera drives the loop: each colour + depth frame is paired with the newest radar frame that
arrived no more than ``max_radar_age_ms`` before it (the radar runs in its own thread at its own
rate; arrival is the host clock, ``time.time_ns``, the clock XM125Radar stamps with, so a camera on
its own hardware clock or played back from a file pairs just as well) and written at once with the
camera's stamp.
Every frame is complete on disk (images, radar array) before its row reaches frames.csv, so an
interrupted recording lists only complete frames. Ctrl-C (SIGINT) or SIGTERM stop the loop between
frames; the folder is then closed cleanly. Radar flags go to ``radar_flags.csv`` beside frames.csv
(a saturated frame is recorded, and marked untrusted there); ``record.json`` holds the counts.

Sources are duck-typed, so tests and other sensors can stand in:

* camera: ``camera_config`` (CameraConfig), ``read()`` -> object with ``stamp_ns``, ``rgb`` uint8
  (H, W, 3) RGB, ``depth`` uint16 (H, W) aligned to rgb; None when a recording ends; ``close()``.
* radar: ``radar_config`` (RadarConfig), ``read()`` -> object with ``stamp_ns`` (host time of
  arrival, ``time.time_ns``), ``iq`` complex
  (sweeps, points), and optionally ``data_saturated``, ``frame_delayed``, ``calibration_needed``,
  ``temperature``; ``close()``.
"""

from __future__ import annotations

import csv
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from glassnav.errors import GlassnavError
from glassnav.exports import write_json
from glassnav.sensors import radar_trusted
from glassnav.session import SessionWriter
from glassnav.signals import StopOnSignal

log = logging.getLogger("glassnav")

FLAG_COLUMNS = ("index", "radar_stamp_ns", "data_saturated", "frame_delayed", "calibration_needed",
                "temperature", "trusted")


@dataclass
class RecordSummary:
    out: str
    frames: int = 0  # complete frames written and listed in frames.csv
    camera_frames: int = 0
    no_radar: int = 0  # camera frames dropped: no radar frame recent enough
    radar_frames: int = 0
    radar_untrusted: int = 0  # saturated or needing calibration
    out_of_order: int = 0  # camera frames dropped: stamped not after the last frame written
    stamp_domain: str = ""  # the clock of the camera's stamps (RealSense: global_time, system_time, hardware_clock)
    stopped_by: str = ""  # "signal", "frames", "seconds", "end of input", or an error message
    wall_time_s: float = 0.0
    options: dict = field(default_factory=dict)


class _LatestRadar:
    """Reads the radar in a thread and keeps the newest frame."""

    def __init__(self, radar):
        self.radar, self.frame, self.count, self.error = radar, None, 0, None
        self._lock, self._stop, self.first = threading.Lock(), threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name="glassnav-radar", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.radar.read()
            except Exception as exc:  # the sensor's own errors; reported by the main loop
                self.error = exc
                self.first.set()
                return
            with self._lock:
                self.frame, self.count = frame, self.count + 1
            self.first.set()

    def wait_first(self, timeout_s: float, stop: threading.Event) -> None:
        """Block until the radar's first frame (or its error, or ``stop``); GlassnavError after
        ``timeout_s`` without one."""
        deadline = time.monotonic() + timeout_s
        while not self.first.wait(0.05):
            if stop.is_set():
                return
            if time.monotonic() >= deadline:
                raise GlassnavError(f"radar: no frame within {timeout_s:g} s of starting it; check that it is "
                                    "connected and configured")

    def latest(self):
        with self._lock:
            return self.frame

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def record(out_dir: str | os.PathLike, camera, radar, base_from_camera=None, camera_from_radar=None,
           max_frames: int | None = None, max_seconds: float | None = None, max_radar_age_ms: float = 100.0,
           clock=time.monotonic, now_ns=time.time_ns, radar_start_timeout_s: float = 10.0) -> RecordSummary:
    """Record until ``max_frames``, ``max_seconds``, the end of the camera's input, or SIGINT/SIGTERM.

    The camera is first read once the radar has delivered a frame (at most ``radar_start_timeout_s``
    later), so its start-up does not cost the first camera frames (all of them, for a short playback).
    """
    out = Path(out_dir)
    if (out / "frames.csv").exists():
        raise GlassnavError(f"{out}: already holds a recording (frames.csv); choose an empty folder")
    base_from_camera = np.eye(4) if base_from_camera is None else np.asarray(base_from_camera, float)
    camera_from_radar = np.eye(4) if camera_from_radar is None else np.asarray(camera_from_radar, float)
    summary = RecordSummary(out=str(out), options={"max_frames": max_frames, "max_seconds": max_seconds,
                                                   "max_radar_age_ms": max_radar_age_ms})
    start = clock()
    try:
        writer = SessionWriter(out, camera.camera_config, radar.radar_config, base_from_camera, camera_from_radar)
    except OSError as exc:
        raise GlassnavError(f"{out}: cannot create the session folder ({exc.strerror or exc})") from None
    reader = _LatestRadar(radar)
    try:
        with StopOnSignal() as stop, writer, open(out / "radar_flags.csv", "x", newline="") as flags_file:
            flags = csv.writer(flags_file)
            flags.writerow(FLAG_COLUMNS)
            reader.wait_first(radar_start_timeout_s, stop)
            summary.stopped_by = _loop(writer, flags, flags_file, camera, reader, stop, summary, start, clock,
                                       now_ns, max_frames, max_seconds, max_radar_age_ms * 1e6)
    except BaseException as exc:
        summary.stopped_by = f"error: {exc}" if str(exc) else f"error: {type(exc).__name__}"
        raise
    finally:
        reader.stop()
        summary.radar_frames = reader.count
        summary.wall_time_s = clock() - start
        try:  # the summary beside the session; a failure here never hides the error that ended the recording
            write_json(out / "record.json", asdict(summary))
        except OSError as exc:
            log.warning("%s: cannot write record.json (%s); the recorded frames are kept", out, exc.strerror or exc)
    return summary


def _loop(writer, flags, flags_file, camera, reader, stop, summary, start, clock, now_ns, max_frames, max_seconds,
          max_age_ns) -> str:
    while True:
        if stop.is_set():
            return "signal"
        if max_frames is not None and summary.frames >= max_frames:
            return "frames"
        if max_seconds is not None and clock() - start >= max_seconds:
            return "seconds"
        if reader.error is not None:
            raise GlassnavError(f"radar stopped: {reader.error}") from reader.error
        frame = camera.read()
        arrived_ns = now_ns()
        if frame is None:
            return "end of input"
        summary.camera_frames += 1
        summary.stamp_domain = summary.stamp_domain or str(getattr(frame, "stamp_domain", "") or "")
        if not writer.accepts(int(frame.stamp_ns)):
            summary.out_of_order += 1  # a session's frames are in time order (a replay would skip it)
            log.warning("camera frame stamped %d ns, not after the last frame written (%d ns): dropped",
                        int(frame.stamp_ns), writer.last_stamp_ns)
            continue
        radar = reader.latest()
        if radar is None or abs(arrived_ns - int(radar.stamp_ns)) > max_age_ns:
            summary.no_radar += 1
            continue
        trusted = radar_trusted(radar)
        summary.radar_untrusted += not trusted
        # A signal only sets ``stop``: this frame is written whole before the loop looks again.
        index = writer.count
        writer.add(frame.rgb, frame.depth, np.asarray(radar.iq), None, stamp_ns=int(frame.stamp_ns))
        flags.writerow([index, int(radar.stamp_ns), int(bool(getattr(radar, "data_saturated", False))),
                        int(bool(getattr(radar, "frame_delayed", False))),
                        int(bool(getattr(radar, "calibration_needed", False))),
                        getattr(radar, "temperature", ""), int(trusted)])
        flags_file.flush()
        summary.frames += 1
