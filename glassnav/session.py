"""Session format v1: a folder of PNG/NPY frames with a JSON header and a CSV index.

```
session.json  {"format": "glassnav-session", "version": 1, "camera": {...}, "radar": {...},
               "base_from_camera": 4x4, "camera_from_radar": 4x4}
frames.csv    index,stamp_ns,rgb,depth,radar,x,y,z,qx,qy,qz,qw  (pose = world_from_base, may be empty)
rgb/*.png     8-bit RGB          depth/*.png  16-bit, units of camera.depth_scale_m, 0 = no depth
radar/*.npy   float amplitude (num_points,) or complex IQ (sweeps, num_points)
gt/glass/*.png optional ground-truth glass masks, nonzero = glass, same stem as the rgb image
```
Docs: docs/session-format.md. Malformed files raise :class:`SessionError` naming file, line and field.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import logging
import math
import os
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from glassnav.config import MAX_IMAGE_SIDE, CameraConfig, GlassnavConfig, RadarConfig
from glassnav.errors import GlassnavError, InputError, SessionError
from glassnav.exports import fsync_path
from glassnav.geometry import check_rigid, matrix_to_quaternion, quaternion_to_matrix
from glassnav.inputs import _check_size, check_rgb, check_stamp, is_uint16

log = logging.getLogger("glassnav")

FORMAT, VERSION = "glassnav-session", 1
COLUMNS = ("index", "stamp_ns", "rgb", "depth", "radar", "x", "y", "z", "qx", "qy", "qz", "qw")
CAMERA_FIELDS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale_m")
RADAR_FIELDS = ("start_point", "num_points", "step_length", "base_step_length_m", "profile",
                "sweeps_per_frame", "hwaas", "receiver_gain", "prf_hz", "beamwidth_deg")
RADAR_REQUIRED = ("start_point", "num_points", "step_length", "base_step_length_m")
MAX_JSON_BYTES = 1 << 20
# Limits on what is read from disk, checked before anything is decoded: a PNG's header must say at
# most MAX_IMAGE_SIDE pixels a side (a small file can inflate to gigabytes), a .npy's header at most
# MAX_NPY_BYTES of data. An A121 frame holds at most 65535 values (1 MiB as complex128).
MAX_PNG_BYTES = 1 << 28
MAX_NPY_BYTES = 1 << 24
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@dataclass(frozen=True)
class FrameRecord:
    """One row of frames.csv; paths are relative to the session folder."""

    index: int
    stamp_ns: int
    rgb: str
    depth: str
    radar: str
    world_from_base: np.ndarray | None
    line: int


@dataclass(frozen=True)
class Frame:
    index: int
    stamp_ns: int
    rgb: np.ndarray  # uint8 (H, W, 3) RGB
    depth: np.ndarray  # uint16 (H, W)
    radar: np.ndarray  # float (num_points,) or complex (sweeps, num_points)
    world_from_base: np.ndarray | None
    gt_glass: np.ndarray | None  # bool (H, W) when the session has ground truth
    where: dict = dataclasses.field(default_factory=dict)  # where it came from, for reports: {"line": 7}


class Session:
    """A recorded session: ``len(session)`` frames, ``session[i]`` loads frame i from disk. Also a
    reader in the sense of :mod:`glassnav.readers` (``frames()``, ``stats()``)."""

    kind = "session"

    def __init__(self, root: Path, camera: CameraConfig, radar: RadarConfig, base_from_camera: np.ndarray,
                 camera_from_radar: np.ndarray, records: list[FrameRecord], radar_fields: tuple[str, ...] = RADAR_FIELDS):
        self.root, self.camera, self.radar = root, camera, radar
        self.base_from_camera, self.camera_from_radar, self.records = base_from_camera, camera_from_radar, records
        self.radar_fields = tuple(radar_fields)  # the radar fields session.json gives (the rest: the config's)

    @property
    def path(self) -> Path:
        return self.root

    def frames(self, start: int = 0):
        """Every frame in order from the ``start``-th; one whose files cannot be read, or whose stamp
        is not after every earlier row's (a row out of time order or repeated), comes as a FrameFailure."""
        from glassnav.readers import FrameFailure

        last_ns = None
        for i, rec in enumerate(self.records):
            late = last_ns is not None and rec.stamp_ns <= last_ns
            if not late:
                last_ns = rec.stamp_ns
            if i < start:
                continue
            if late:
                frame = FrameFailure(rec.index, SessionError(
                    f"stamp {rec.stamp_ns} ns is not after an earlier frame's {last_ns} ns; expected frames in "
                    "time order, each stamp once", path=str(self.root / "frames.csv"), line=rec.line,
                    field="stamp_ns"), {"line": rec.line})
            else:
                try:
                    frame = self[i]
                except GlassnavError as exc:
                    frame = FrameFailure(rec.index, exc, {"line": rec.line})
            yield frame

    def stats(self) -> dict:
        return {}

    @classmethod
    def open(cls, path: str | os.PathLike) -> "Session":
        root = Path(path)
        if root.name == "session.json":
            root = root.parent
        *header, radar_fields = _read_header(root / "session.json")
        records = _read_frames(root / "frames.csv", root)
        if not records:
            raise SessionError("no frames: expected a row per frame after the header", path=str(root / "frames.csv"))
        return cls(root, *header, records, radar_fields=radar_fields)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> Frame:
        rec = self.records[i]
        rgb = _read_png(self._file(rec, rec.rgb, "rgb"), rec, "rgb", np.uint8, 3)
        depth = _read_png(self._file(rec, rec.depth, "depth"), rec, "depth", np.uint16, None)
        radar = _read_npy(self._file(rec, rec.radar, "radar"), rec)
        gt_rel = f"gt/glass/{Path(rec.rgb).stem}.png"
        gt = None
        if (self.root / gt_rel).exists():
            gt = _read_png(self._file(rec, gt_rel, "gt"), rec, "gt", np.uint8, None) > 0
        return Frame(rec.index, rec.stamp_ns, rgb, depth, radar, rec.world_from_base, gt, {"line": rec.line})

    def _file(self, rec: FrameRecord, rel: str, field: str) -> Path:
        """The session's file ``rel``, checked again on reading: a symlink may lead out of the folder."""
        if not _inside(self.root, rel):
            raise SessionError(f"path {rel!r} points outside the session folder", path=str(self.root / rel),
                               line=rec.line, field=field)
        return self.root / rel

    def apply_to(self, config: GlassnavConfig) -> GlassnavConfig:
        """``config`` with this session's camera intrinsics, the radar fields its session.json gives and
        its extrinsics; the other radar fields stay as ``config`` has them. Where ``config`` set one of
        these to other than its default, the recording's value wins, with a warning."""
        recorded = {"camera": {k: getattr(self.camera, k) for k in CAMERA_FIELDS},
                    "radar": {k: getattr(self.radar, k) for k in self.radar_fields}}
        for section, default in (("camera", CameraConfig()), ("radar", RadarConfig())):
            for key, value in recorded[section].items():
                asked = getattr(getattr(config, section), key)
                if asked != getattr(default, key) and asked != value:
                    log.warning("%s: the recording's %s.%s = %s replaces the configuration's %s",
                                self.root, section, key, value, asked)
        camera = dataclasses.replace(config.camera, **recorded["camera"])
        radar = dataclasses.replace(config.radar, **recorded["radar"])
        return dataclasses.replace(config, camera=camera, radar=radar,
                                   base_from_camera=self.base_from_camera.tolist(),
                                   camera_from_radar=self.camera_from_radar.tolist())


# ---- reading ---------------------------------------------------------------------------------------
def _read_header(path: Path) -> tuple[CameraConfig, RadarConfig, np.ndarray, np.ndarray, tuple[str, ...]]:
    """Camera, radar (fields it lacks at their defaults), the two extrinsics, and the radar fields it gives."""
    if not path.is_file():
        raise SessionError("missing: a session folder holds session.json and frames.csv", path=str(path))
    if path.stat().st_size > MAX_JSON_BYTES:
        raise SessionError(f"larger than {MAX_JSON_BYTES} bytes; not a session header", path=str(path))
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        line = getattr(exc, "lineno", None)
        raise SessionError(f"not valid JSON ({getattr(exc, 'msg', exc)})", path=str(path), line=line) from None
    except RecursionError:
        raise SessionError("not a session header: JSON nested too deeply", path=str(path)) from None
    if not isinstance(data, dict):
        raise SessionError("expected a JSON object", path=str(path))
    if data.get("format") != FORMAT:
        raise SessionError(f"expected \"{FORMAT}\", got {data.get('format')!r}", path=str(path), field="format")
    if isinstance(data.get("version"), bool) or data.get("version") != VERSION:
        raise SessionError(f"unsupported version {data.get('version')!r}; this glassnav reads version {VERSION}",
                           path=str(path), field="version")
    camera = CameraConfig(**_section(data, "camera", CAMERA_FIELDS, CAMERA_FIELDS, path))
    radar_section = _section(data, "radar", RADAR_FIELDS, RADAR_REQUIRED, path)
    radar = RadarConfig(**radar_section)
    for section, obj in (("camera", camera), ("radar", radar)):
        try:
            obj.validate()
        except GlassnavError as exc:
            raise SessionError(str(exc), path=str(path), field=section) from None
    extrinsics = []
    for name in ("base_from_camera", "camera_from_radar"):
        if name not in data:
            raise SessionError("missing (a 4x4 rigid transform)", path=str(path), field=name)
        try:
            m = check_rigid(np.asarray(data[name], dtype=np.float64), name, error=SessionError)
        except (TypeError, ValueError):
            raise SessionError("expected a 4x4 matrix of numbers", path=str(path), field=name) from None
        except SessionError as exc:
            raise SessionError(str(exc), path=str(path), field=name) from None
        extrinsics.append(m)
    known = {"format", "version", "camera", "radar", "base_from_camera", "camera_from_radar"}
    if extra := sorted(set(data) - known):
        log.warning("%s: ignoring unknown field(s) %s", path, extra)
    return camera, radar, extrinsics[0], extrinsics[1], tuple(radar_section)


def _section(data: dict, name: str, fields: tuple, required: tuple, path: Path) -> dict:
    section = data.get(name)
    if not isinstance(section, dict):
        raise SessionError("missing or not an object", path=str(path), field=name)
    for key in required:
        if key not in section:
            raise SessionError("missing", path=str(path), field=f"{name}.{key}")
    types = {f.name: f.type for f in dataclasses.fields(CameraConfig if name == "camera" else RadarConfig)}
    out = {}
    for key, value in section.items():
        if key not in fields:
            log.warning("%s: ignoring unknown field %s.%s", path, name, key)
            continue
        want_int = types[key] in (int, "int")
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if not ok or (want_int and value != int(value)):
            kind = "an integer" if want_int else "a number"
            raise SessionError(f"expected {kind}, got {value!r}", path=str(path), field=f"{name}.{key}")
        out[key] = int(value) if want_int else float(value)
    return out


def _read_frames(path: Path, root: Path) -> list[FrameRecord]:
    if not path.is_file():
        raise SessionError("missing: a session folder holds session.json and frames.csv", path=str(path))
    records: list[FrameRecord] = []
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SessionError(f"cannot read it ({exc.strerror})", path=str(path)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SessionError(f"not UTF-8 text (byte {exc.start})", path=str(path),
                           line=raw[:exc.start].count(b"\n") + 1) from None
    if text and not text.endswith(("\n", "\r")) and "\n" in text:
        head, _, tail = text.rpartition("\n")
        # A row whose write never finished (disk full, power): SessionWriter ends every row with \r\n, so in
        # its files any unterminated last row is cut off (even one cut inside its last cell); in files from
        # elsewhere, one with too few cells.
        if head.endswith("\r") or len(next(csv.reader([tail]), [])) < len(COLUMNS):
            log.warning("%s, line %d: the last row is cut off (a write that did not finish); read without it",
                        path, head.count("\n") + 2)
            text = head + "\n"
    # A byte-order mark, as spreadsheets write, is not part of the first column's name.
    reader = csv.reader(io.StringIO(text.removeprefix("\ufeff"), newline=""))
    try:
        header = next(reader, None)
        if header is None:
            raise SessionError("empty; expected a header " + ",".join(COLUMNS), path=str(path), line=1)
        header = [h.strip() for h in header]
        if missing := [c for c in COLUMNS if c not in header]:
            raise SessionError(f"header lacks column(s) {missing}; expected {','.join(COLUMNS)}",
                               path=str(path), line=1)
        col = {c: header.index(c) for c in COLUMNS}
        for row in reader:
            line = reader.line_num  # the row's last line: a quoted cell may span several
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise SessionError(f"expected {len(header)} cells, got {len(row)}", path=str(path), line=line)
            records.append(_parse_row({c: row[i].strip() for c, i in col.items()}, path, line, root))
    except csv.Error as exc:  # e.g. a cell past the csv module's field size limit
        raise SessionError(f"not readable as CSV ({exc})", path=str(path), line=reader.line_num) from None
    return records


def _parse_row(cells: dict[str, str], path: Path, line: int, root: Path) -> FrameRecord:
    def integer(name: str) -> int:
        try:
            return int(cells[name])
        except ValueError:
            raise SessionError(f"expected an integer, got {cells[name]!r}", path=str(path), line=line,
                               field=name) from None

    for name in ("rgb", "depth", "radar"):
        rel = cells[name]
        if not rel or "\x00" in rel:
            raise SessionError(f"{'empty' if not rel else 'holds a NUL byte'}; expected a path relative to the "
                               "session folder", path=str(path), line=line, field=name)
        if not _inside(root, rel):
            raise SessionError(f"path {rel!r} points outside the session folder", path=str(path), line=line,
                               field=name)
    pose_cells = [cells[c] for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    pose = None
    if any(pose_cells):
        if not all(pose_cells):
            raise SessionError("pose cells must be all filled or all empty", path=str(path), line=line,
                               field="x..qw")
        try:
            x, y, z, qx, qy, qz, qw = (float(c) for c in pose_cells)
        except ValueError:
            raise SessionError("pose cells must be numbers", path=str(path), line=line, field="x..qw") from None
        if not all(math.isfinite(v) for v in (x, y, z, qx, qy, qz, qw)):
            raise SessionError("pose contains NaN or inf", path=str(path), line=line, field="x..qw")
        try:
            pose = np.eye(4)
            pose[:3, :3] = quaternion_to_matrix(qx, qy, qz, qw)
        except GlassnavError as exc:
            raise SessionError(str(exc), path=str(path), line=line, field="qx..qw") from None
        pose[:3, 3] = [x, y, z]
    return FrameRecord(integer("index"), integer("stamp_ns"), cells["rgb"], cells["depth"], cells["radar"], pose,
                       line)


def _inside(root: Path, rel: str) -> bool:
    """Whether the relative path ``rel`` names something inside ``root`` once symlinks are followed."""
    if "\x00" in rel or Path(rel).is_absolute():
        return False
    path = root / rel
    try:
        try:
            resolved = path.resolve(strict=True)
        except FileNotFoundError:  # missing (reading says so), or a link to nothing: resolved as far as it goes
            resolved = path.resolve()
        return resolved.is_relative_to(root.resolve())
    except (OSError, RuntimeError):  # a symlink loop (RuntimeError before Python 3.13), a name too long
        return False


def _check_file_size(path: Path, limit: int, where: dict) -> int:
    size = path.stat().st_size
    if size > limit:
        raise SessionError(f"{size} bytes, larger than the {limit} bytes allowed", **where)
    return size


def _read_png(path: Path, rec: FrameRecord, field: str, dtype: type, channels: int | None) -> np.ndarray:
    where = dict(path=str(path), line=rec.line, field=field)
    if not path.is_file():
        raise SessionError("file missing", **where)
    _check_file_size(path, MAX_PNG_BYTES, where)
    try:
        with open(path, "rb") as f:
            head = f.read(24)  # the signature, then the IHDR chunk: length, type, width, height
    except OSError as exc:
        raise SessionError(f"cannot read it ({exc.strerror})", **where) from None
    if len(head) < 24 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise SessionError("not a readable PNG (no PNG signature and IHDR header: corrupt or truncated)", **where)
    width, height = struct.unpack(">II", head[16:24])
    if not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
        raise SessionError(f"PNG header says {width} x {height} pixels; expected at most {MAX_IMAGE_SIDE} x "
                           f"{MAX_IMAGE_SIDE}", **where)
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise SessionError("not a readable PNG (corrupt or truncated)", **where)
    if image.dtype != dtype:
        raise SessionError(f"expected {np.dtype(dtype).itemsize * 8}-bit pixels, got {image.dtype}", **where)
    if channels == 3:
        if image.ndim != 3 or image.shape[2] not in (3, 4):
            raise SessionError(f"expected an RGB image, got shape {image.shape}", **where)
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    elif image.ndim != 2:
        if field == "gt":
            image = image[..., 0]
        else:
            raise SessionError(f"expected a single-channel image, got shape {image.shape}", **where)
    return image


def _read_npy(path: Path, rec: FrameRecord) -> np.ndarray:
    where = dict(path=str(path), line=rec.line, field="radar")
    if not path.is_file():
        raise SessionError("file missing", **where)
    size = path.stat().st_size
    try:  # the header first: its shape says how much memory loading would take
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version not in ((1, 0), (2, 0)):
                raise ValueError(f"format version {version[0]}.{version[1]}; expected 1.0 or 2.0")
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read_header(f)
            data_bytes = size - f.tell()
    except Exception as exc:  # numpy raises ValueError/OSError/EOFError for bad files
        raise SessionError(f"not a readable .npy array ({exc})", **where) from None
    if dtype.hasobject:
        raise SessionError(f"holds Python objects (dtype {dtype}); expected numbers (never unpickled)", **where)
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > MAX_NPY_BYTES:
        raise SessionError(f"header says shape {shape} of {dtype}, {nbytes} bytes; expected at most "
                           f"{MAX_NPY_BYTES} bytes", **where)
    if nbytes != data_bytes:
        raise SessionError(f"not a readable .npy array: its header says {nbytes} bytes of data, the file holds "
                           f"{data_bytes} (truncated or corrupt)", **where)
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError/OSError/EOFError for bad files
        raise SessionError(f"not a readable .npy array ({exc})", **where) from None
    if not isinstance(data, np.ndarray):
        raise SessionError("expected one array in a .npy file", **where)
    return data


# ---- writing ---------------------------------------------------------------------------------------
class SessionWriter:
    """Writes a session folder frame by frame; each frame is on disk before ``add`` returns. A folder
    that already holds a session (session.json or frames.csv) is refused: nothing recorded is overwritten."""

    def __init__(self, root: str | os.PathLike, camera: CameraConfig, radar: RadarConfig,
                 base_from_camera: np.ndarray, camera_from_radar: np.ndarray):
        self.root = Path(root)
        held = [n for n in ("session.json", "frames.csv") if (self.root / n).exists()]
        if held:
            raise SessionError(f"already holds a session ({', '.join(held)}); choose an empty or new folder",
                               path=str(self.root))
        self.camera, self.radar = camera, radar
        header = {"format": FORMAT, "version": VERSION,
                  "camera": {k: getattr(camera, k) for k in CAMERA_FIELDS},
                  "radar": {k: getattr(radar, k) for k in RADAR_FIELDS},
                  "base_from_camera": np.asarray(base_from_camera, float).tolist(),
                  "camera_from_radar": np.asarray(camera_from_radar, float).tolist()}
        try:
            self.root.mkdir(parents=True, exist_ok=True)
            # created exclusively: a second writer started on the same folder at the same time is refused
            with open(self.root / "frames.csv", "x", newline="") as f:
                csv.writer(f).writerow(COLUMNS)
                f.flush()
                os.fsync(f.fileno())
            with open(self.root / "session.json", "x") as f:
                f.write(json.dumps(header, indent=2) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except FileExistsError:
            raise SessionError("already holds a session (another writer made it just now); choose an empty or "
                               "new folder", path=str(self.root)) from None
        for sub in ("rgb", "depth", "radar"):
            (self.root / sub).mkdir(exist_ok=True)
        # rows go straight to the file (no buffer), so a row that fails to write can be cut off exactly
        self._fd = os.open(self.root / "frames.csv", os.O_WRONLY | os.O_APPEND | getattr(os, "O_BINARY", 0))
        self._rows_end = os.lseek(self._fd, 0, os.SEEK_END)  # where the last complete row ends
        self._unsynced: list[Path] = []  # files written since the last fsync
        self._last_stamp: int | None = None
        self.count = 0

    def accepts(self, stamp_ns: int) -> bool:
        """Whether a frame stamped ``stamp_ns`` comes after the last one written."""
        return self._last_stamp is None or stamp_ns > self._last_stamp

    def add(self, rgb: np.ndarray, depth: np.ndarray, radar: np.ndarray, world_from_base: np.ndarray | None = None,
            stamp_ns: int | None = None, gt_glass: np.ndarray | None = None) -> None:
        """rgb uint8 (H, W, 3) RGB; depth uint16 in ``camera.depth_scale_m`` units, or float metres
        (stored rounded to those units; 0, NaN, inf and negative as no depth); radar amplitude or complex IQ."""
        i = self.count
        name = f"{i:06d}"
        rgb = check_rgb(rgb, self.camera)
        depth = np.asarray(depth)
        if depth.ndim != 2:
            raise InputError(f"depth: expected an (H, W) array, got shape {depth.shape}")
        _check_size(depth.shape, self.camera, "depth")
        radar = np.asarray(radar)
        if radar.dtype.kind not in "iufc" or radar.ndim not in (1, 2) or radar.size == 0:
            raise InputError(f"radar: expected a 1-D or 2-D numeric array (amplitude or complex IQ), got "
                             f"{radar.dtype} {radar.shape}")
        if world_from_base is not None:
            world_from_base = check_rigid(np.asarray(world_from_base, float), "world_from_base")
        stamp = check_stamp(i * 50_000_000 if stamp_ns is None else stamp_ns, self._last_stamp)
        depth_units = _depth_units(depth, self.camera.depth_scale_m)
        files = [self.root / "rgb" / f"{name}.png", self.root / "depth" / f"{name}.png",
                 self.root / "radar" / f"{name}.npy"]
        _write_png(files[0], cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        _write_png(files[1], depth_units)
        np.save(files[2], radar, allow_pickle=False)
        if gt_glass is not None:
            (self.root / "gt" / "glass").mkdir(parents=True, exist_ok=True)
            files.append(self.root / "gt" / "glass" / f"{name}.png")
            _write_png(files[-1], np.asarray(gt_glass, bool).astype(np.uint8) * 255)
        self._unsynced += files
        pose = [""] * 7
        if world_from_base is not None:
            m = np.asarray(world_from_base, float)
            pose = [f"{v:.9g}" for v in (*m[:3, 3], *matrix_to_quaternion(m[:3, :3]))]
        text = io.StringIO()
        csv.writer(text).writerow([i, stamp, f"rgb/{name}.png", f"depth/{name}.png", f"radar/{name}.npy", *pose])
        row = text.getvalue().encode()
        try:
            written = 0
            while written < len(row):
                written += os.write(self._fd, row[written:])
        except OSError:  # a full disk: cut the part of the row that reached the file, so the session still opens
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, self._rows_end)
            raise
        self._rows_end += len(row)
        self._last_stamp = stamp
        self.count += 1

    @property
    def last_stamp_ns(self) -> int | None:
        """The stamp of the last frame written (None before the first)."""
        return self._last_stamp

    def close(self) -> None:
        """Close; every file written, and the folders holding them, are on disk first, then frames.csv,
        which names them (a power cut after close loses nothing)."""
        if self._fd is None:
            return
        for path in self._unsynced:
            fsync_path(path)
        for folder in {p.parent for p in self._unsynced} | {self.root}:
            fsync_path(folder)
        self._unsynced = []
        os.fsync(self._fd)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _depth_units(depth: np.ndarray, depth_scale_m: float) -> np.ndarray:
    """uint16 depth in sensor units from uint16 units or float metres; anything else is an InputError."""
    depth = np.asarray(depth)
    if is_uint16(depth.dtype):
        return depth.astype(np.uint16, copy=False)
    if depth.dtype.kind != "f":
        raise InputError(f"depth: expected uint16 sensor units or float metres, got {depth.dtype}")
    units = np.rint(np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) / depth_scale_m)
    if units.size and units.max() > np.iinfo(np.uint16).max:
        raise InputError(f"depth: {units.max() * depth_scale_m:.2f} m does not fit 16 bits of {depth_scale_m} m units")
    return np.clip(units, 0, None).astype(np.uint16)


def _write_png(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise GlassnavError(f"{path}: cannot write image")
