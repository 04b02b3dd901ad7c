"""The live Acconeer XM125 (A121 radar) through acconeer-exptool, the optional extra ``glassnav[xm125]``.

The module must run Acconeer's exploration server firmware; it is reached over a serial port, USB,
or not at all with ``mock=True`` (exptool's simulated sensor: a target at 0.5 m). The session
configuration is an ``a121.SessionConfig`` JSON file; the default, ``xm125_paper.json`` beside this
module, is the GlassFormer paper's (Table I): start_point 120, 200 points, step_length 24, 3 sweeps
per frame, HWAAS 64, receiver_gain 13, PROFILE_4, PRF 8.7 MHz, 20 Hz.

:class:`XM125Radar` reads one frame per :meth:`XM125Radar.read` as an :class:`XM125Frame`, and when
the connection breaks (the client raises, the serial port vanishes) it reconnects a bounded number of
times before raising :class:`SensorError` naming the port. ``acconeer.exptool`` is imported only
when a radar is opened, and its absence raises MissingExtraError.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from glassnav.config import RadarConfig
from glassnav.errors import ConfigError, GlassnavError, InputError, MissingExtraError
from glassnav.sensors import RadarFlags

log = logging.getLogger("glassnav")

#: The paper's session configuration, in the JSON form ``a121.SessionConfig.from_json`` reads.
PAPER_CONFIG_PATH = Path(__file__).with_name("xm125_paper.json")
#: Largest session configuration file read, bytes.
MAX_CONFIG_BYTES = 1 << 20


class SensorError(GlassnavError):
    """A live sensor cannot be reached or stopped answering; the message names the port."""


# eq=False: the fields hold an array; identity is what equality means.
@dataclass(frozen=True, eq=False)
class XM125Frame(RadarFlags):
    """One frame as received.

    index: frames read since the radar was opened, from 0. stamp_ns: host time.time_ns() when the
    frame arrived. tick: the sensor's clock (unwrapped by the client); sensor_time_s: tick in
    seconds. iq: complex64 (sweeps_per_frame, num_points) on ``XM125Radar.radar_config``'s
    distances. temperature: degrees C from the sensor (coarse). ``trusted`` is False when the data
    are saturated (lower receiver_gain) or the sensor asks for a new calibration.
    """

    index: int
    stamp_ns: int
    tick: int
    sensor_time_s: float
    iq: np.ndarray
    data_saturated: bool
    frame_delayed: bool
    calibration_needed: bool
    temperature: int


@dataclass(frozen=True)
class SerialPortInfo:
    """A serial port as pyserial lists it (vid/pid: USB ids, None for a non-USB port)."""

    device: str
    description: str
    serial_number: str | None
    vid: int | None
    pid: int | None


def list_ports() -> list[SerialPortInfo]:
    """The serial ports of this machine, sorted by device name (pyserial)."""
    try:
        from serial.tools import list_ports as serial_list_ports
    except ImportError:
        raise MissingExtraError("pyserial", "xm125") from None
    ports = [SerialPortInfo(p.device, p.description or "", p.serial_number, p.vid, p.pid)
             for p in serial_list_ports.comports()]
    return sorted(ports, key=lambda p: p.device)


def load_session_config(path: str | os.PathLike | None = None) -> Any:
    """An ``a121.SessionConfig`` from a JSON file (default: the paper's); ConfigError naming the file."""
    a121 = _a121()
    path = PAPER_CONFIG_PATH if path is None else Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: {size} bytes, larger than the {MAX_CONFIG_BYTES} allowed for a session config")
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the XM125 session config ({exc.strerror})") from None
    try:
        config = a121.SessionConfig.from_json(text)
        config.validate()
    except Exception as exc:  # from_json raises JSON, key, type and validation errors alike
        raise ConfigError(f"{path}: not a valid a121.SessionConfig JSON ({type(exc).__name__}: {exc})") from None
    return config


class XM125Radar:
    """A connected XM125 streaming frames; a context manager. Connects in the constructor.

    config_path: a SessionConfig JSON (default: the paper's) with one group, one sensor and one
    subsweep. Connection: at most one of ``serial_port`` (e.g. "/dev/ttyUSB0", "COM3"),
    ``usb_device`` (True or the module's USB serial number) or ``mock=True``; none lets exptool find
    the module. A lost connection is retried ``max_reconnects`` times, ``reconnect_delay_s`` apart.
    """

    def __init__(self, config_path: str | os.PathLike | None = None, serial_port: str | None = None,
                 usb_device: str | bool | None = None, mock: bool = False, *, max_reconnects: int = 3,
                 reconnect_delay_s: float = 1.0):
        chosen = [name for name, v in (("serial_port", serial_port), ("usb_device", usb_device), ("mock", mock)) if v]
        if len(chosen) > 1:
            raise InputError(f"XM125Radar: choose one of serial_port, usb_device and mock, got {', '.join(chosen)}")
        if isinstance(max_reconnects, bool) or not isinstance(max_reconnects, int) or max_reconnects < 0:
            raise InputError(f"max_reconnects: expected an integer >= 0, got {max_reconnects!r}")
        if not reconnect_delay_s >= 0:
            raise InputError(f"reconnect_delay_s: expected seconds >= 0, got {reconnect_delay_s!r}")
        self._a121 = _a121()
        self._session_config = load_session_config(config_path)
        self._sensor_id = _single_sensor(self._session_config, config_path or PAPER_CONFIG_PATH)
        self._open_args = {"serial_port": serial_port, "usb_device": usb_device, "mock": True if mock else None}
        self.port = serial_port or (f"USB {usb_device}" if isinstance(usb_device, str) else
                                    "USB" if usb_device else "mock" if mock else "an auto-detected port")
        self.max_reconnects, self.reconnect_delay_s = max_reconnects, float(reconnect_delay_s)
        self.reconnects = 0  # successful reconnects since opening
        self.frames_read = 0
        self._client: Any = None
        self._closed = False
        self._warned: set[str] = set()
        self._connect()

    def __enter__(self) -> "XM125Radar":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"XM125Radar({self.port!r}, {state}, {self.frames_read} frames read)"

    @property
    def session_config(self) -> Any:
        """The ``a121.SessionConfig`` in use."""
        return self._session_config

    @property
    def radar_config(self) -> RadarConfig:
        """glassnav's RadarConfig of the session; base_step_length_m from the sensor's metadata."""
        sensor = self._session_config.groups[0][self._sensor_id]
        sub = sensor.subsweeps[0]
        return RadarConfig(start_point=sub.start_point, num_points=sub.num_points, step_length=sub.step_length,
                           base_step_length_m=float(self._metadata.base_step_length_m),
                           profile=int(sub.profile.value), sweeps_per_frame=sensor.sweeps_per_frame,
                           hwaas=sub.hwaas, receiver_gain=sub.receiver_gain, prf_hz=float(sub.prf.frequency))

    @property
    def ticks_per_second(self) -> int:
        return int(self._ticks_per_second)

    def read(self) -> XM125Frame:
        """The next frame; blocks until it arrives. Reconnects when the connection breaks and raises
        SensorError, naming the port, when that fails ``max_reconnects`` times."""
        if self._closed:
            raise SensorError(f"XM125 on {self.port}: the radar is closed")
        try:
            result = self._client.get_next()
        except Exception as exc:  # exptool raises link, serial, USB, protocol and client errors alike
            result = self._reconnect(exc)
        return self._frame(result, time.time_ns())

    def recalibrate(self) -> None:
        """Set the session up again, which calibrates the sensor (for ``calibration_needed``)."""
        if self._closed:
            raise SensorError(f"XM125 on {self.port}: the radar is closed")
        try:
            self._client.stop_session()
            self._setup()
        except Exception as exc:
            raise SensorError(f"XM125 on {self.port}: recalibration failed ({type(exc).__name__}: {exc})") from exc

    def close(self) -> None:
        """Stop the session and close the connection; closing twice is harmless."""
        self._closed = True
        self._drop_client()

    # --- connection ---------------------------------------------------------------------------

    def _connect(self) -> None:
        try:
            self._client = self._a121.Client.open(**self._open_args)
        except Exception as exc:
            raise SensorError(f"XM125 on {self.port}: cannot connect ({type(exc).__name__}: {exc}); "
                              f"serial ports here: {_port_names()}") from exc
        if not any(self._open_args.values()):  # auto-detected: name what was found
            self.port = _connected_port(self._client) or self.port
        try:
            self._ticks_per_second = self._client.server_info.ticks_per_second
            self._setup()
        except Exception as exc:
            self._drop_client()
            raise SensorError(f"XM125 on {self.port}: connected, but the session could not start "
                              f"({type(exc).__name__}: {exc})") from exc

    def _setup(self) -> None:
        metadata = self._client.setup_session(self._session_config)
        self._metadata = metadata[0][self._sensor_id] if isinstance(metadata, list) else metadata
        self._client.start_session()

    def _reconnect(self, error: Exception) -> Any:
        """Reconnect after ``error`` and return the next result, or raise SensorError."""
        for attempt in range(1, self.max_reconnects + 1):
            if self._closed:  # closed by another thread while this one was reading: never reopen
                raise SensorError(f"XM125 on {self.port}: the radar is closed")
            log.warning("XM125 on %s: %s (%s)%s; reconnecting, attempt %d of %d", self.port,
                        "connection lost" if attempt == 1 else "reconnect failed", _describe(error),
                        self._vanished(), attempt, self.max_reconnects)
            self._drop_client()
            time.sleep(self.reconnect_delay_s)
            if self._closed:
                raise SensorError(f"XM125 on {self.port}: the radar is closed")
            try:
                self._connect()
                result = self._client.get_next()
            except Exception as exc:
                # _connect's SensorError repeats the port; report what lies beneath it.
                error = exc.__cause__ if isinstance(exc, SensorError) and exc.__cause__ else exc
                continue
            self.reconnects += 1
            log.warning("XM125 on %s: reconnected", self.port)
            return result
        self.close()
        raise SensorError(f"XM125 on {self.port}: connection lost and {self.max_reconnects} reconnect "
                          f"attempt(s) failed, the last with {_describe(error)}{self._vanished()}; the radar "
                          "is closed") from error

    def _vanished(self) -> str:
        port = self._open_args["serial_port"]
        return "; the port has vanished" if port and port.startswith("/dev/") and not os.path.exists(port) else ""

    def _drop_client(self) -> None:
        client, self._client = self._client, None
        if client is None:
            return
        try:
            client.close()  # also stops a running session
        except Exception as exc:  # a client whose link is gone cannot be closed cleanly; nothing to do
            log.debug("XM125 on %s: closing the old client: %s", self.port, _describe(exc))

    # --- frames -------------------------------------------------------------------------------

    def _frame(self, result: Any, stamp_ns: int) -> XM125Frame:
        if isinstance(result, list):  # an extended session config: [group][sensor id]
            result = result[0][self._sensor_id]
        frame = XM125Frame(
            index=self.frames_read, stamp_ns=stamp_ns, tick=int(result.tick),
            sensor_time_s=int(result.tick) / self._ticks_per_second,
            iq=np.asarray(result.subframes[0], dtype=np.complex64),
            data_saturated=bool(result.data_saturated), frame_delayed=bool(result.frame_delayed),
            calibration_needed=bool(result.calibration_needed), temperature=int(result.temperature))
        self.frames_read += 1
        self._warn_flags(frame)
        return frame

    def _warn_flags(self, frame: XM125Frame) -> None:
        """Log each kind of flag the first time it is seen (every frame carries it too)."""
        for flag, advice in (("data_saturated", "lower receiver_gain"), ("frame_delayed", "lower the update rate"),
                             ("calibration_needed", "call recalibrate()")):
            if getattr(frame, flag) and flag not in self._warned:
                self._warned.add(flag)
                log.warning("XM125 on %s: frame %d is %s; %s", self.port, frame.index,
                            flag.replace("_", " "), advice)


def _a121() -> Any:
    try:
        from acconeer.exptool import a121
    except ImportError:
        raise MissingExtraError("acconeer-exptool", "xm125") from None
    return a121


def _single_sensor(config: Any, path: os.PathLike) -> int:
    """The sensor id of a session config with one group, one sensor and one subsweep."""
    groups = config.groups
    if len(groups) != 1 or len(groups[0]) != 1:
        raise ConfigError(f"{path}: XM125Radar reads one sensor, got {sum(len(g) for g in groups)} "
                          f"sensor config(s) in {len(groups)} group(s)")
    (sensor_id, sensor), = groups[0].items()
    if sensor.num_subsweeps != 1:
        raise ConfigError(f"{path}: XM125Radar reads one subsweep (glassnav's RadarConfig), got {sensor.num_subsweeps}")
    return int(sensor_id)


def _connected_port(client: Any) -> str | None:
    """The serial port or USB serial number an exptool client is connected through, if it says."""
    info = getattr(client, "client_info", None)
    serial, usb = getattr(info, "serial", None), getattr(info, "usb", None)
    if serial is not None and getattr(serial, "port", None):
        return str(serial.port)
    if usb is not None:
        number = getattr(usb, "serial_number", None)
        return f"USB {number}" if number else "USB"
    return None


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _port_names() -> str:
    try:
        names = [p.device for p in list_ports()]
    except Exception:  # listing ports only decorates an error message
        return "unknown"
    return ", ".join(names) or "none"
