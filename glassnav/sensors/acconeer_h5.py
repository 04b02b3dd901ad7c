"""Acconeer A121 recordings (.h5), read with h5py alone, and the ``glassnav radar`` command.

A recording holds sessions; a session holds groups of entries, one entry per sensor; an entry holds
frames of complex int16, shape (frames, sweeps, points), whose points are split into subsweeps,
each with its own start_point, step_length and profile. Everything is a dataset, JSON as strings::

    server_info                                  JSON with ticks_per_second
    sessions/session_N/session_config            JSON: groups -> sensor id -> sweeps_per_frame, subsweeps
    sessions/session_N/group_G/entry_E/metadata  JSON: base_step_length_m, subsweep_data_offset/_length
    sessions/session_N/group_G/entry_E/sensor_id
    sessions/session_N/group_G/entry_E/result/   frame, tick, temperature, data_saturated,
                                                 frame_delayed, calibration_needed (one per frame)

Files from library 5.x have a group ``session`` in place of ``sessions/session_0``.
:func:`read_recording` opens one entry as a :class:`RadarRecording`; its frames are read lazily, in
blocks, while it is open. Every problem with the file raises :class:`SessionError` naming the file,
the dataset and what was expected. Distances in metres from the sensor, amplitudes in sensor units.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import h5py
import numpy as np

from glassnav.config import PeakConfig, RadarConfig, finite_float
from glassnav.errors import ConfigError, InputError, SessionError
from glassnav.radar import RangeProfile, find_peaks, make_profile
from glassnav.sensors import RadarFlags

#: Longest JSON string read from a recording, bytes.
MAX_JSON_BYTES = 1 << 20
#: Frames read from the file at a time while iterating.
READ_BLOCK_FRAMES = 256
#: Most samples (sweeps x points) one frame may hold: the A121 SDK counts a frame's values in a uint16.
#: A header claiming more is corrupt, and reading a block of such frames would exhaust memory.
MAX_FRAME_SAMPLES = 65535
#: Most frames an entry may hold (46 hours at 100 Hz); the per-frame columns are read whole on opening.
MAX_FRAMES = 1 << 24
# Peaks are looked for from this many envelope widths (FWHM) of the subsweep's profile, or from its
# first point if that is farther. The direct leakage of PROFILE_4 reaches the noise floor by 0.76 m,
# four of its 0.19 m widths (the default PeakConfig.min_range_m); in distance-5to200_no_cr_cancel.h5
# (PROFILE_1, leakage not cancelled) it does so by 0.09 m, 2.3 widths, so four is on the safe side.
LEAKAGE_WIDTHS = 4.0

# What h5py raises on a damaged file or an unexpected object; all become SessionError.
_H5_ERRORS = (OSError, KeyError, ValueError, RuntimeError, TypeError)
_RESULT_COLUMNS = ("tick", "data_saturated", "frame_delayed", "calibration_needed", "temperature")
_PRF_NAME = re.compile(r"PRF_(\d+)_(\d+)_MHZ", re.IGNORECASE)


# eq=False: the fields hold arrays; identity is what equality means.
@dataclass(frozen=True, eq=False)
class RadarRecordingFrame(RadarFlags):
    """One recorded frame of one sensor.

    time_s: seconds since the entry's first frame (sensor clock: tick / ticks_per_second). tick: the
    server's tick as recorded. iq: per subsweep, complex64 (sweeps, points). temperature: degrees C
    as reported by the sensor (coarse). ``trusted`` is False when the data are saturated or the
    sensor asked for a new calibration; a delayed frame is late, not wrong.
    """

    index: int
    time_s: float
    tick: int
    iq: tuple[np.ndarray, ...]
    data_saturated: bool
    frame_delayed: bool
    calibration_needed: bool
    temperature: int


@dataclass(frozen=True, eq=False)
class RecordingSubsweep:
    """One subsweep: its points are ``frame[..., data_offset : data_offset + num_points]``.

    distances_m: (num_points,) read-only float64, (start_point + i * step_length) * base_step_length_m.
    profile: 1..5 (PROFILE_N), or None when not recorded. radar_config: a RadarConfig of this
    subsweep, or None when the session config lacks one of profile, hwaas, receiver_gain or prf.
    settings: the subsweep's JSON as recorded.
    """

    index: int
    data_offset: int
    start_point: int
    num_points: int
    step_length: int
    distances_m: np.ndarray
    profile: int | None
    radar_config: RadarConfig | None
    settings: dict[str, Any]


class RadarRecording:
    """One entry (one sensor) of an A121 recording; an open file, so ``close()`` it or use ``with``.

    ``len(recording)`` frames; ``recording[i]`` and ``frames()`` give :class:`RadarRecordingFrame`;
    ``profiles(k)`` gives the :class:`RangeProfile` of subsweep k per frame. ``time_s``: (frames,)
    seconds since the first frame. ``session_config``, ``metadata``, ``server_info``: the JSON as
    recorded; ``sensor_id``; ``subsweeps``: tuple of :class:`RecordingSubsweep`.
    """

    def __init__(self, path: Path, h5: h5py.File, where: tuple[int, int, int], names: tuple[str, str],
                 session_config: dict, metadata: dict, server_info: dict, sensor_id: int, sweeps_per_frame: int,
                 subsweeps: tuple[RecordingSubsweep, ...], columns: dict[str, np.ndarray]):
        self.path = path
        self.session, self.group, self.entry = where
        self.session_config, self.metadata, self.server_info = session_config, metadata, server_info
        self.sensor_id, self.sweeps_per_frame, self.subsweeps = sensor_id, sweeps_per_frame, subsweeps
        self.ticks_per_second = float(server_info["ticks_per_second"])
        self._h5 = h5
        self._session_name, entry_name = names
        self._frame_name = f"{entry_name}/result/frame"
        self._columns = columns
        tick = columns["tick"]
        self.time_s = (tick - tick[0]) / self.ticks_per_second if tick.size else np.zeros(0)
        self.time_s.flags.writeable = False

    def __len__(self) -> int:
        return int(self._columns["tick"].size)

    def __repr__(self) -> str:
        return (f"RadarRecording('{self.path}', session {self.session}, group {self.group}, entry "
                f"{self.entry}: {len(self)} frames, {len(self.subsweeps)} subsweep(s))")

    def __enter__(self) -> "RadarRecording":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._h5.close()

    def __getitem__(self, index: int) -> RadarRecordingFrame:
        n = len(self)
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise InputError(f"frame index: expected an integer, got {type(index).__name__}")
        if not -n <= index < n:
            raise IndexError(f"frame {index}: {self.path} has {n} frames in entry {self.entry}")
        index = int(index) % n
        return next(self.frames(index, index + 1))

    def __iter__(self) -> Iterator[RadarRecordingFrame]:
        return self.frames()

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[RadarRecordingFrame]:
        """Frames start..stop-1 (default: all) in order, read READ_BLOCK_FRAMES at a time."""
        start = max(0, start)
        stop = len(self) if stop is None else min(stop, len(self))
        for block in range(start, stop, READ_BLOCK_FRAMES):
            end = min(block + READ_BLOCK_FRAMES, stop)
            with self._reading(self._frame_name):
                iq = _to_complex(self._h5[self._frame_name][block:end])
            for i in range(block, end):
                yield self._frame(i, iq[i - block])

    def subsweep(self, k: int) -> RecordingSubsweep:
        """Subsweep ``k``; SessionError when the entry has no such subsweep."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < len(self.subsweeps):
            raise SessionError(f"no subsweep {k!r}: the entry has {len(self.subsweeps)} "
                               f"(0..{len(self.subsweeps) - 1})", path=str(self.path), field=self._frame_name)
        return self.subsweeps[int(k)]

    def profile_of(self, frame: RadarRecordingFrame, subsweep: int = 0) -> RangeProfile:
        """The RangeProfile of subsweep ``subsweep`` of ``frame``: sweeps averaged coherently
        (:func:`glassnav.radar.make_profile`). InputError for an all-zero (lost) frame."""
        config = self.radar_config(subsweep)
        return make_profile(frame.iq[subsweep], config, name=f"{self.path} frame {frame.index}")

    def profiles(self, subsweep: int = 0) -> Iterator[RangeProfile]:
        """One RangeProfile per frame of subsweep ``subsweep``, in order."""
        self.radar_config(subsweep)
        for frame in self.frames():
            yield self.profile_of(frame, subsweep)

    def radar_config(self, subsweep: int = 0) -> RadarConfig:
        """The RadarConfig of a subsweep; SessionError when the session config cannot give one."""
        sub = self.subsweep(subsweep)
        if sub.radar_config is None:
            raise SessionError(f"subsweep {subsweep}: expected profile, hwaas, receiver_gain and prf to "
                               f"build a RadarConfig, got {sorted(sub.settings)}", path=str(self.path),
                               field=f"{self._session_name}/session_config")
        return sub.radar_config

    def _frame(self, i: int, iq: np.ndarray) -> RadarRecordingFrame:
        c = self._columns
        parts = tuple(iq[:, s.data_offset:s.data_offset + s.num_points].copy() for s in self.subsweeps)
        return RadarRecordingFrame(
            index=i, time_s=float(self.time_s[i]), tick=int(c["tick"][i]), iq=parts,
            data_saturated=bool(c["data_saturated"][i]), frame_delayed=bool(c["frame_delayed"][i]),
            calibration_needed=bool(c["calibration_needed"][i]), temperature=int(c["temperature"][i]))

    @contextmanager
    def _reading(self, name: str) -> Iterator[None]:
        if not self._h5:
            raise SessionError("the recording is closed", path=str(self.path), field=name)
        with _reading(self.path, name):
            yield


def read_recording(path: str | Path, session: int = 0, group: int = 0, entry: int = 0) -> RadarRecording:
    """Open entry ``entry`` of group ``group`` of session ``session`` of an A121 .h5 recording.

    Reads the configuration, metadata and per-frame ticks and flags now, the IQ when frames are
    asked for. SessionError, naming the file and dataset, for a missing, non-HDF5, truncated or
    corrupt file, a missing dataset, an unexpected layout or an index out of range.
    """
    path = Path(path)
    for label, value in (("session", session), ("group", group), ("entry", entry)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise InputError(f"{label}: expected an integer index, got {value!r}")
    h5 = _open_h5(path)
    try:
        return _read_entry(_Reader(h5, path), int(session), int(group), int(entry))
    except BaseException:
        h5.close()
        raise


def min_range_for(sub: RecordingSubsweep) -> float:
    """Where peaks are looked for by default, metres: past the direct leakage of the subsweep's
    profile (LEAKAGE_WIDTHS envelope widths) and not before its first point."""
    leakage_m = LEAKAGE_WIDTHS * sub.radar_config.envelope_fwhm_m if sub.radar_config else 0.0
    return max(float(sub.distances_m[0]), leakage_m)


# --- reading ---------------------------------------------------------------------------------------

@contextmanager
def _reading(path: Path, name: str) -> Iterator[None]:
    try:
        yield
    except _H5_ERRORS as exc:
        raise SessionError(f"cannot read it: truncated or corrupt file? ({exc})", path=str(path),
                           field=name) from None


def _open_h5(path: Path) -> h5py.File:
    if not path.exists():
        raise SessionError("no such file", path=str(path))
    if not path.is_file():
        raise SessionError("not a file: expected an Acconeer A121 .h5 recording", path=str(path))
    try:
        is_hdf5 = h5py.is_hdf5(path)
    except OSError as exc:
        raise SessionError(f"cannot read it ({exc})", path=str(path)) from None
    if not is_hdf5:
        raise SessionError("not an HDF5 file: expected an Acconeer A121 .h5 recording", path=str(path))
    try:
        return h5py.File(path, "r")
    except _H5_ERRORS as exc:
        raise SessionError(f"cannot open it: truncated or corrupt HDF5 file ({exc})", path=str(path)) from None


class _Reader:
    """Datasets of an open file, each failure a SessionError naming the file and dataset."""

    def __init__(self, h5: h5py.File, path: Path):
        self.h5, self.path = h5, path

    def error(self, message: str, name: str) -> SessionError:
        return SessionError(message, path=str(self.path), field=name)

    def has(self, name: str) -> bool:
        with _reading(self.path, name):
            return name in self.h5

    def get(self, name: str, kind: type, expected: str) -> Any:
        with _reading(self.path, name):
            obj = self.h5.get(name)
        if obj is None:
            raise self.error(f"missing; expected {expected}", name)
        if not isinstance(obj, kind):
            raise self.error(f"expected {expected}, got an HDF5 {type(obj).__name__}", name)
        return obj

    def json(self, name: str) -> dict:
        ds = self.get(name, h5py.Dataset, "a JSON string dataset")
        info = h5py.check_string_dtype(ds.dtype)
        if ds.shape != () or info is None:
            raise self.error(f"expected one JSON string, got dtype {ds.dtype} and shape {ds.shape}", name)
        if info is not None and info.length is not None and info.length > MAX_JSON_BYTES:
            raise self.error(f"a {info.length}-byte string is longer than the {MAX_JSON_BYTES} bytes allowed", name)
        with _reading(self.path, name):
            text = ds[()]  # variable-length: no larger than the file, checked once read
        if len(text) > MAX_JSON_BYTES:
            raise self.error(f"a {len(text)}-byte string is longer than the {MAX_JSON_BYTES} bytes allowed", name)
        try:
            data = json.loads(text)
        except (ValueError, TypeError) as exc:
            raise self.error(f"not valid JSON ({exc})", name) from None
        except RecursionError:
            raise self.error("not valid JSON for a recording: nested too deeply", name) from None
        if not isinstance(data, dict):
            raise self.error(f"expected a JSON object, got {type(data).__name__}", name)
        return data

    def scalar_int(self, name: str) -> int:
        ds = self.get(name, h5py.Dataset, "an integer")
        if ds.dtype.kind not in "iu" or ds.size != 1:
            raise self.error(f"expected one integer, got dtype {ds.dtype} and shape {ds.shape}", name)
        with _reading(self.path, name):
            return int(np.asarray(ds[()]).reshape(-1)[0])

    def column(self, name: str, kinds: str, frames: int) -> np.ndarray:
        ds = self.get(name, h5py.Dataset, f"one value per frame ({frames},)")
        if ds.dtype.kind not in kinds or ds.shape != (frames,):
            raise self.error(f"expected one value per frame, shape ({frames},), got dtype {ds.dtype} "
                             f"and shape {ds.shape}", name)
        with _reading(self.path, name):
            return np.asarray(ds[()])


def _read_entry(f: _Reader, session: int, group: int, entry: int) -> RadarRecording:
    generation = "generation"
    if f.has(generation):
        with _reading(f.path, generation):
            value = f.h5[generation][()]
        if isinstance(value, bytes) and value != b"a121":
            raise f.error(f"expected an A121 recording ('a121'), got {value.decode(errors='replace')!r}", generation)
    server_info = f.json("server_info")
    tps = server_info.get("ticks_per_second")
    if isinstance(tps, bool) or not isinstance(tps, (int, float)) or not tps > 0:
        raise f.error(f"expected ticks_per_second > 0, got {tps!r}", "server_info")

    session_name = _session_group(f, session)
    group_name = _indexed_group(f, session_name, "group", group)
    entry_name = _indexed_group(f, group_name, "entry", entry)
    session_config = f.json(f"{session_name}/session_config")
    metadata = f.json(f"{entry_name}/metadata")
    sensor_id = f.scalar_int(f"{entry_name}/sensor_id")
    sensor = _sensor_config(f, session_config, group, (sensor_id, f"{entry_name}/sensor_id"),
                            f"{session_name}/session_config")

    frame_name = f"{entry_name}/result/frame"
    ds = f.get(frame_name, h5py.Dataset, "frames (frames, sweeps, points) of {real, imag}")
    _check_frame_dataset(f, ds, frame_name, sensor["sweeps_per_frame"])
    subsweeps = _subsweeps(f, sensor, metadata, f"{entry_name}/metadata", ds.shape[2])
    kinds = {"tick": "iu", "temperature": "iuf"}
    columns = {c: f.column(f"{entry_name}/result/{c}", kinds.get(c, "biu"), ds.shape[0]) for c in _RESULT_COLUMNS}
    bad = np.flatnonzero(~np.isfinite(columns["temperature"].astype(np.float64)))
    if len(bad):
        raise f.error(f"expected a finite temperature for every frame, got {columns['temperature'][bad[0]]} at "
                      f"frame {bad[0]} ({len(bad)} frame(s))", f"{entry_name}/result/temperature")
    columns["tick"] = _unwrap_ticks(columns["tick"])
    return RadarRecording(f.path, f.h5, (session, group, entry), (session_name, entry_name), session_config,
                          metadata, server_info, sensor_id, int(ds.shape[1]), subsweeps, columns)


def _session_group(f: _Reader, session: int) -> str:
    name = f"sessions/session_{session}"
    if session >= 0 and f.has(name):
        f.get(name, h5py.Group, "a session group")
        return name
    if session == 0 and f.has("session"):
        f.get("session", h5py.Group, "a session group (library 5.x layout)")
        return "session"
    count = 0
    while f.has(f"sessions/session_{count}"):
        count += 1
    if count == 0 and f.has("session"):
        count = 1
    if count == 0:
        raise f.error("missing: not an A121 recording? expected a group 'sessions/session_0' (or "
                      "'session' in files from library 5.x)", name)
    raise f.error(f"no session {session}: the file has {count} (0..{count - 1})", name)


def _indexed_group(f: _Reader, parent: str, kind: str, index: int) -> str:
    name = f"{parent}/{kind}_{index}"
    if index >= 0 and f.has(name):
        f.get(name, h5py.Group, f"a {kind} group")
        return name
    with _reading(f.path, parent):
        count = sum(1 for key in f.h5[parent] if re.fullmatch(rf"{kind}_\d+", key))
    raise f.error(f"no {kind} {index}: {parent} has {count} {kind}(s) ({kind}_0..{kind}_{count - 1})"
                  if count else f"missing: expected a group {kind}_0 in {parent}", name)


def _sensor_config(f: _Reader, session_config: dict, group: int, entry_sensor: tuple[int, str], name: str) -> dict:
    """The config of the entry's sensor (id, and the dataset that gave it) in group ``group``."""
    sensor_id, id_name = entry_sensor
    groups = session_config.get("groups")
    if not isinstance(groups, list) or not 0 <= group < len(groups) or not isinstance(groups[group], dict):
        raise f.error(f"expected 'groups', a list holding group {group} (a mapping of sensor id to "
                      "sensor config)", name)
    sensor = groups[group].get(str(sensor_id))
    if not isinstance(sensor, dict):
        raise f.error(f"group {group}: expected the config of sensor {sensor_id} (from {id_name}), "
                      f"got sensors {sorted(groups[group])}", name)
    spf = sensor.get("sweeps_per_frame")
    subs = sensor.get("subsweeps")
    if isinstance(spf, bool) or not isinstance(spf, int) or spf < 1:
        raise f.error(f"sensor {sensor_id}: expected sweeps_per_frame >= 1, got {spf!r}", name)
    if not isinstance(subs, list) or not subs or not all(isinstance(s, dict) for s in subs):
        raise f.error(f"sensor {sensor_id}: expected 'subsweeps', a non-empty list of objects", name)
    return sensor


def _check_frame_dataset(f: _Reader, ds: h5py.Dataset, name: str, sweeps: int) -> None:
    names = ds.dtype.names or ()
    parts_ok = "real" in names and "imag" in names and all(ds.dtype[p].kind in "iuf" for p in ("real", "imag"))
    if not (parts_ok or ds.dtype.kind == "c"):
        raise f.error(f"expected complex samples, a compound {{real, imag}} of int16, got dtype {ds.dtype}", name)
    if ds.ndim != 3 or ds.shape[1] != sweeps:
        raise f.error(f"expected shape (frames, {sweeps} sweeps (sweeps_per_frame), points), got {ds.shape}", name)
    if ds.shape[1] * ds.shape[2] > MAX_FRAME_SAMPLES or ds.shape[0] > MAX_FRAMES:
        raise f.error(f"shape {ds.shape} is not an A121 recording's: expected at most {MAX_FRAME_SAMPLES} samples "
                      f"(sweeps x points) per frame and {MAX_FRAMES} frames", name)


def _subsweeps(f: _Reader, sensor: dict, metadata: dict, name: str, points: int) -> tuple[RecordingSubsweep, ...]:
    settings = sensor["subsweeps"]
    base_m = metadata.get("base_step_length_m")
    if isinstance(base_m, bool) or not isinstance(base_m, (int, float)) or not base_m > 0:
        raise f.error(f"expected base_step_length_m > 0, got {base_m!r}", name)
    # Without offsets and lengths (not seen in real files) the subsweeps are taken to be back to back.
    lengths = metadata.get("subsweep_data_length", [s.get("num_points") for s in settings])
    offsets = metadata.get("subsweep_data_offset")
    if offsets is None and _int_list(lengths, len(settings)):
        offsets = [int(sum(lengths[:k])) for k in range(len(lengths))]
    if not (_int_list(offsets, len(settings)) and _int_list(lengths, len(settings))):
        raise f.error(f"expected subsweep_data_offset and subsweep_data_length, {len(settings)} integers "
                      f"each (one per subsweep of the session config), got {offsets!r} and {lengths!r}", name)
    out = []
    for k, (sub, offset, length) in enumerate(zip(settings, offsets, lengths)):
        start, num, step = (sub.get(key) for key in ("start_point", "num_points", "step_length"))
        if not (_int_list([start, num, step], 3) and num == length and num >= 1 and step >= 1):
            raise f.error(f"subsweep {k}: expected integers start_point, num_points = {length} (its data "
                          f"length), step_length >= 1, got {start!r}, {num!r}, {step!r}", name)
        if not 0 <= offset <= points - length:
            raise f.error(f"subsweep {k}: points {offset}..{offset + length - 1} lie outside the "
                          f"{points} points of a sweep", name)
        distances = (start + np.arange(num, dtype=np.float64) * step) * float(base_m)
        distances.flags.writeable = False
        config = _radar_config(sub, float(base_m), sensor["sweeps_per_frame"])
        out.append(RecordingSubsweep(k, offset, start, num, step, distances, _profile_number(sub), config, dict(sub)))
    return tuple(out)


def _radar_config(sub: dict, base_m: float, sweeps: int) -> RadarConfig | None:
    """RadarConfig of one subsweep's JSON, or None when a field is missing or out of range."""
    profile = _profile_number(sub)
    prf = sub.get("prf")
    match = _PRF_NAME.fullmatch(prf) if isinstance(prf, str) else None
    values = [profile, sub.get("hwaas"), sub.get("receiver_gain")]
    if match is None or not _int_list(values, 3):
        return None
    config = RadarConfig(start_point=sub["start_point"], num_points=sub["num_points"],
                         step_length=sub["step_length"], base_step_length_m=base_m, profile=profile,
                         sweeps_per_frame=sweeps, hwaas=values[1], receiver_gain=values[2],
                         prf_hz=float(f"{match[1]}.{match[2]}") * 1e6)
    try:
        config.validate()
    except ConfigError:
        return None
    return config


def _profile_number(sub: dict) -> int | None:
    """N of a subsweep's "PROFILE_N" (or a bare integer), None when absent or malformed."""
    profile = sub.get("profile")
    if isinstance(profile, str) and re.fullmatch(r"PROFILE_\d", profile):
        return int(profile[-1])
    return profile if isinstance(profile, int) and not isinstance(profile, bool) else None


def _int_list(values: object, n: int) -> bool:
    return (isinstance(values, list) and len(values) == n
            and all(isinstance(v, int) and not isinstance(v, bool) for v in values))


def _unwrap_ticks(tick: np.ndarray) -> np.ndarray:
    """int64 ticks that never decrease. The server's counter is 32-bit; recording clients unwrap it,
    so this only changes a file written without that: each step back is taken as one wrap."""
    tick = tick.astype(np.int64)
    if tick.size < 2 or np.all(np.diff(tick) >= 0):
        return tick
    wraps = np.concatenate(([0], np.cumsum(np.diff(tick) < 0)))
    return tick + wraps * (1 << 32)


def _to_complex(raw: np.ndarray) -> np.ndarray:
    """complex64 of a compound {real, imag} (or complex) array, same shape."""
    if raw.dtype.names is None:
        return raw.astype(np.complex64)
    out = np.empty(raw.shape, dtype=np.complex64)
    out.real, out.imag = raw["real"], raw["imag"]
    return out


# --- the `glassnav radar` command ------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``glassnav radar FILE.h5``."""
    parser.add_argument("recording", metavar="FILE.h5", help="an Acconeer A121 recording")
    parser.add_argument("--json", action="store_true", help="one JSON object per frame instead of text")
    parser.add_argument("--subsweep", type=int, default=0, metavar="K", help="subsweep to analyse (default 0)")
    parser.add_argument("--method", choices=("robust", "argmax"), default="robust",
                        help="peak finder (glassnav.radar.find_peaks; argmax: the paper's, whole range)")
    parser.add_argument("--min-range", type=finite_float, default=None, metavar="M",
                        help="look for peaks from M metres (default: past the direct leakage, "
                             f"{LEAKAGE_WIDTHS:g} envelope widths of the subsweep's profile, and not "
                             "before its first point)")
    for label in ("session", "group", "entry"):
        parser.add_argument(f"--{label}", type=int, default=0, help=f"{label} index (default 0)")


def run(args: argparse.Namespace) -> int:
    """Print one line per frame (or one JSON object with ``--json``): time since the first frame,
    flags (SATURATED stands out) and the peaks of the subsweep as (range m, amplitude, SNR dB),
    strongest first, from :func:`glassnav.radar.find_peaks` with the default PeakConfig but
    ``min_range_m`` (see ``--min-range``: the default 0.76 m is PROFILE_4's leakage and would hide
    the close targets of short-range recordings). A summary goes to stderr. Returns 0; problems
    with the file raise SessionError."""
    with read_recording(args.recording, args.session, args.group, args.entry) as rec:
        sub = rec.subsweep(args.subsweep)
        radar = rec.radar_config(args.subsweep)
        min_range_m = min_range_for(sub) if args.min_range is None else args.min_range
        peaks = dataclasses.replace(PeakConfig(), method=args.method, min_range_m=float(min_range_m))
        peaks.validate()
        print(f"{rec.path}: {len(rec)} frames; subsweep {sub.index} (of 0..{len(rec.subsweeps) - 1}): "
              f"{sub.distances_m[0]:.3f}..{sub.distances_m[-1]:.3f} m in {radar.bin_m * 1000:.1f} mm bins, "
              f"PROFILE_{radar.profile}, {rec.sweeps_per_frame} sweep(s); {args.method} peaks"
              + ("" if args.method == "argmax" else f" from {min_range_m:.3f} m"), file=sys.stderr)
        for frame in rec.frames():
            record = _frame_record(rec, frame, sub.index, peaks, radar)
            print(json.dumps(record) if args.json else _frame_text(record))
    return 0


def _frame_record(rec: RadarRecording, frame: RadarRecordingFrame, subsweep: int, peaks: PeakConfig,
                  radar: RadarConfig) -> dict[str, Any]:
    record: dict[str, Any] = {
        "frame": frame.index, "time_s": round(frame.time_s, 6), "tick": frame.tick,
        "data_saturated": frame.data_saturated, "frame_delayed": frame.frame_delayed,
        "calibration_needed": frame.calibration_needed, "temperature": frame.temperature,
        "trusted": frame.trusted, "peaks": []}
    try:
        detection = find_peaks(rec.profile_of(frame, subsweep), peaks, radar)
    except InputError as exc:  # an all-zero frame: a lost frame, not a broken file
        record["error"] = str(exc)
        return record
    record["peaks"] = [{"range_m": round(p.range_m, 5), "amplitude": round(p.amplitude, 1),
                        "snr_db": round(p.snr_db, 2) if math.isfinite(p.snr_db) else None}
                       for p in detection.peaks]
    return record


def _frame_text(record: dict[str, Any]) -> str:
    flags = [label for key, label in (("data_saturated", "SATURATED"), ("frame_delayed", "delayed"),
                                      ("calibration_needed", "calibration-needed")) if record[key]]
    if "error" in record:
        error = record["error"]  # "FILE frame N: why"; the line names the frame already
        peaks = ("no data (all samples zero)" if "all samples are zero" in error
                 else f"unusable frame ({error.rsplit(': ', 1)[-1]})")
    elif record["peaks"]:
        peaks = "  ".join(f"{p['range_m']:.4f} m ({p['amplitude']:.0f}, "
                          + ("inf" if p["snr_db"] is None else f"{p['snr_db']:.1f}") + " dB)"
                          for p in record["peaks"])
    else:
        peaks = "no reflector"
    return f"{record['frame']:5d} {record['time_s']:9.3f} s  {','.join(flags) or 'ok':<10}  {peaks}"
