"""Scene format v1: walls, glass panes, boxes, lighting and a trajectory, as JSON.

Coordinates are metres in the world frame (z up); everything stands on a floor at z = 0 under a
ceiling. ``load_scene`` / ``parse_scene`` validate strictly: an unknown field or material is an
error naming it. Documented in docs/scene-format.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from glassnav.config import CameraConfig, RadarConfig
from glassnav.errors import ConfigError, GlassnavError
from glassnav.geometry import check_rigid

FORMAT, VERSION = "glassnav-scene", 1
MATERIALS = ("plaster", "concrete", "brick", "wood", "metal")
GLASS_KINDS = ("window", "door", "wall", "mirror")
LIGHTING = ("daylight", "indoor", "dim", "dark", "glare")
MAX_SCENE_BYTES = 4 << 20
MAX_TRAJECTORY_FRAMES = 1_000_000  # a day at 10 Hz is 864 000; more is a unit mistake (speed in mm/s?)
#: In-place turns and heading changes along a trajectory's segment run at most this fast.
MAX_YAW_RATE_DEG_S = 45.0
#: A scene's name names its dataset files: letters, digits, "_", "-" and ".", not starting with ".".
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,127}")


class SceneError(GlassnavError, ValueError):
    """A scene file is malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Wall:
    start: tuple[float, float]
    end: tuple[float, float]
    height_m: float = 2.6
    material: str = "plaster"


@dataclass(frozen=True)
class Glass:
    start: tuple[float, float]
    end: tuple[float, float]
    bottom_m: float = 0.0
    top_m: float = 2.2
    kind: str = "window"
    frame_m: float = 0.05  # opaque frame band around the pane (0: frameless)
    tint: tuple[float, float, float] = (0.92, 0.97, 0.96)  # per-channel transmission, 0..1


@dataclass(frozen=True)
class Box:
    center: tuple[float, float]
    size: tuple[float, float, float]
    yaw_deg: float = 0.0
    material: str = "wood"


@dataclass(frozen=True)
class Trajectory:
    waypoints: tuple[tuple[float, float, float], ...]  # x m, y m, yaw degrees
    speed_m_s: float = 0.5
    rate_hz: float = 10.0

    def segment_durations_s(self) -> np.ndarray:
        """(len(waypoints) - 1,) seconds per segment: its length at ``speed_m_s`` or its heading
        change at MAX_YAW_RATE_DEG_S, whichever takes longer."""
        length = np.linalg.norm(np.diff(np.asarray(self.waypoints, dtype=np.float64)[:, :2], axis=0), axis=1)
        return np.maximum(length / self.speed_m_s, np.abs(yaw_steps_rad(self)) / math.radians(MAX_YAW_RATE_DEG_S))


def yaw_steps_rad(trajectory: Trajectory) -> np.ndarray:
    """(len(waypoints) - 1,) heading change of each segment, the shorter way round, radians."""
    yaw = np.radians(np.asarray(trajectory.waypoints, dtype=np.float64)[:, 2])
    return (np.diff(yaw) + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Scene:
    name: str
    seed: int
    walls: tuple[Wall, ...] = ()
    glass: tuple[Glass, ...] = ()
    boxes: tuple[Box, ...] = ()
    lighting: str = "indoor"
    trajectory: Trajectory | None = None
    camera: CameraConfig | None = None
    radar: RadarConfig | None = None
    base_from_camera: tuple | None = None  # 4x4 as nested tuples
    camera_from_radar: tuple | None = None
    ceiling_m: float = 2.7

    def with_lighting(self, lighting: str) -> "Scene":
        if lighting not in LIGHTING:
            raise SceneError(f"lighting: expected one of {LIGHTING}, got {lighting!r}")
        return dataclasses.replace(self, lighting=lighting)

    def bounds_xy(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of every wall, pane, box and waypoint."""
        pts = [p for w in self.walls for p in (w.start, w.end)] + [p for g in self.glass for p in (g.start, g.end)]
        for b in self.boxes:
            r = 0.5 * math.hypot(b.size[0], b.size[1])
            pts += [(b.center[0] - r, b.center[1] - r), (b.center[0] + r, b.center[1] + r)]
        if self.trajectory:
            pts += [(x, y) for x, y, _ in self.trajectory.waypoints]
        a = np.asarray(pts or [(0.0, 0.0)], dtype=np.float64)
        return float(a[:, 0].min()), float(a[:, 1].min()), float(a[:, 0].max()), float(a[:, 1].max())

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": self.name, "seed": self.seed,
                               "lighting": self.lighting, "ceiling_m": self.ceiling_m}
        out["walls"] = [{"from": list(w.start), "to": list(w.end), "height": w.height_m, "material": w.material}
                        for w in self.walls]
        out["glass"] = [{"from": list(g.start), "to": list(g.end), "bottom": g.bottom_m, "top": g.top_m,
                         "kind": g.kind, "frame_m": g.frame_m, "tint": list(g.tint)} for g in self.glass]
        out["boxes"] = [{"center": list(b.center), "size": list(b.size), "yaw_deg": b.yaw_deg,
                         "material": b.material} for b in self.boxes]
        if self.trajectory:
            t = self.trajectory
            out["trajectory"] = {"waypoints": [list(w) for w in t.waypoints], "speed_m_s": t.speed_m_s,
                                 "rate_hz": t.rate_hz}
        if self.camera:
            out["camera"] = dataclasses.asdict(self.camera)
        if self.radar:
            out["radar"] = dataclasses.asdict(self.radar)
        for name in ("base_from_camera", "camera_from_radar"):
            if getattr(self, name) is not None:
                out[name] = [list(r) for r in getattr(self, name)]
        return out


# ---- parsing -------------------------------------------------------------------------------------
def load_scene(path: str | os.PathLike) -> Scene:
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: no such scene file")
    if path.stat().st_size > MAX_SCENE_BYTES:
        raise SceneError(f"{path}: larger than {MAX_SCENE_BYTES} bytes; not a scene file")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        line = getattr(exc, "lineno", "?")
        raise SceneError(f"{path}, line {line}: not valid JSON ({getattr(exc, 'msg', exc)})") from None
    except RecursionError:
        raise SceneError(f"{path}: JSON nested too deeply; not a scene file") from None
    try:
        return parse_scene(data)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None


def parse_scene(data: Any) -> Scene:
    """A scene from its JSON object; raises SceneError naming the offending field."""
    p = _Parser(data, "scene")
    if data.get("format") != FORMAT:
        raise SceneError(f"format: expected \"{FORMAT}\", got {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise SceneError(f"version: unsupported {data.get('version')!r}; this glassnav reads version {VERSION}")
    p.allow("format", "version", "name", "seed", "walls", "glass", "boxes", "lighting", "trajectory", "camera",
            "radar", "base_from_camera", "camera_from_radar", "ceiling_m")
    walls = tuple(_wall(_Parser(w, f"walls[{i}]")) for i, w in enumerate(p.list("walls")))
    glass = tuple(_glass(_Parser(g, f"glass[{i}]")) for i, g in enumerate(p.list("glass")))
    boxes = tuple(_box(_Parser(b, f"boxes[{i}]")) for i, b in enumerate(p.list("boxes")))
    lighting = p.choice("lighting", LIGHTING, "indoor")
    trajectory = _trajectory(_Parser(data["trajectory"], "trajectory")) if "trajectory" in data else None
    camera = _config(CameraConfig, data, "camera")
    radar = _config(RadarConfig, data, "radar")
    extrinsics = {}
    for name in ("base_from_camera", "camera_from_radar"):
        if name in data:
            try:
                m = check_rigid(np.asarray(data[name], dtype=np.float64), name, error=SceneError)
            except (TypeError, ValueError) as exc:
                raise SceneError(f"{name}: expected a 4x4 rigid transform ({exc})") from None
            extrinsics[name] = tuple(tuple(r) for r in m.tolist())
    ceiling = p.number("ceiling_m", 2.7, positive=True)
    tallest = max([w.height_m for w in walls] + [g.top_m for g in glass] + [b.size[2] for b in boxes] + [0.0])
    if tallest > ceiling + 1e-9:
        raise SceneError(f"ceiling_m: {ceiling} m is below the tallest element ({tallest} m)")
    seed = p.integer("seed", 0)
    if seed < 0:
        raise SceneError(f"seed: expected an integer >= 0, got {seed}")
    name = p.string("name", "unnamed")
    if not NAME_PATTERN.fullmatch(name):
        raise SceneError(f"name: {name!r} names the scene's dataset files; expected 1 to 128 letters, digits, "
                         "'_', '-' or '.', not starting with '.'")
    return Scene(name=name, seed=seed, walls=walls, glass=glass, boxes=boxes,
                 lighting=lighting, trajectory=trajectory, camera=camera, radar=radar, ceiling_m=ceiling, **extrinsics)


def _wall(p: "_Parser") -> Wall:
    p.allow("from", "to", "height", "material")
    w = Wall(p.point("from"), p.point("to"), p.number("height", 2.6, positive=True),
             p.choice("material", MATERIALS, "plaster"))
    p.nonzero_length(w.start, w.end)
    return w


def _glass(p: "_Parser") -> Glass:
    p.allow("from", "to", "bottom", "top", "kind", "frame_m", "tint")
    g = Glass(p.point("from"), p.point("to"), p.number("bottom", 0.0), p.number("top", 2.2, positive=True),
              p.choice("kind", GLASS_KINDS, "window"), p.number("frame_m", 0.05), p.tint("tint"))
    p.nonzero_length(g.start, g.end)
    if not 0 <= g.bottom_m < g.top_m:
        raise SceneError(f"{p.where}: expected 0 <= bottom < top, got bottom {g.bottom_m}, top {g.top_m}")
    width = math.hypot(g.end[0] - g.start[0], g.end[1] - g.start[1])
    if not 0 <= 2 * g.frame_m < min(width, g.top_m - g.bottom_m):
        raise SceneError(f"{p.where}.frame_m: {g.frame_m} m leaves no glass in a {width:.2f} m pane")
    return g


def _box(p: "_Parser") -> Box:
    p.allow("center", "size", "yaw_deg", "material")
    size = p.vector("size", 3)
    if min(size) <= 0:
        raise SceneError(f"{p.where}.size: every side must be positive, got {list(size)}")
    return Box(p.point("center"), size, p.number("yaw_deg", 0.0), p.choice("material", MATERIALS, "wood"))


def _trajectory(p: "_Parser") -> Trajectory:
    p.allow("waypoints", "speed_m_s", "rate_hz")
    raw = p.list("waypoints")
    if len(raw) < 2:
        raise SceneError(f"{p.where}.waypoints: expected at least two [x, y, yaw_deg], got {len(raw)}")
    points = tuple(_Parser({"w": w}, f"{p.where}.waypoints[{i}]").vector("w", 3) for i, w in enumerate(raw))
    trajectory = Trajectory(points, p.number("speed_m_s", 0.5, positive=True), p.number("rate_hz", 10.0, positive=True))
    frames = float(trajectory.segment_durations_s().sum()) * trajectory.rate_hz  # turns in place take time too
    if frames > MAX_TRAJECTORY_FRAMES:
        raise SceneError(f"{p.where}: speed_m_s {trajectory.speed_m_s} and rate_hz {trajectory.rate_hz} give about "
                         f"{frames:.3g} frames along its waypoints; expected at most {MAX_TRAJECTORY_FRAMES}")
    return trajectory


def _config(cls: type, data: dict, name: str):
    if name not in data:
        return None
    section = data[name]
    if not isinstance(section, dict):
        raise SceneError(f"{name}: expected an object")
    fields = {f.name for f in dataclasses.fields(cls)}
    if unknown := sorted(set(section) - fields):
        raise SceneError(f"{name}: unknown field(s) {unknown}; known: {sorted(fields)}")
    try:
        obj = cls(**section)
        obj.validate()
    except (TypeError, ConfigError) as exc:
        raise SceneError(f"{name}: {exc}") from None
    return obj


class _Parser:
    def __init__(self, data: Any, where: str):
        if not isinstance(data, dict):
            raise SceneError(f"{where}: expected an object, got {type(data).__name__}")
        self.data, self.where = data, where

    def allow(self, *names: str) -> None:
        if unknown := sorted(set(self.data) - set(names)):
            raise SceneError(f"{self.where}: unknown field(s) {unknown}; known: {sorted(names)}")

    def _get(self, name: str, default: Any) -> Any:
        if name not in self.data:
            if default is _REQUIRED:
                raise SceneError(f"{self.where}.{name}: missing")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = None, positive: bool = False) -> float:
        v = self._get(name, _REQUIRED if default is None else default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SceneError(f"{self.where}.{name}: expected a number, got {v!r}")
        if positive and v <= 0:
            raise SceneError(f"{self.where}.{name}: expected a positive number, got {v!r}")
        if not positive and v < 0 and name not in ("yaw_deg",):
            raise SceneError(f"{self.where}.{name}: expected a number >= 0, got {v!r}")
        return float(v)

    def integer(self, name: str, default: int) -> int:
        v = self._get(name, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise SceneError(f"{self.where}.{name}: expected an integer, got {v!r}")
        return v

    def string(self, name: str, default: str) -> str:
        v = self._get(name, default)
        if not isinstance(v, str):
            raise SceneError(f"{self.where}.{name}: expected a string, got {v!r}")
        return v

    def choice(self, name: str, options: tuple[str, ...], default: str) -> str:
        v = self._get(name, default)
        if v not in options:
            raise SceneError(f"{self.where}.{name}: unknown {name} {v!r}; expected one of {list(options)}")
        return v

    def vector(self, name: str, n: int) -> tuple[float, ...]:
        v = self._get(name, _REQUIRED)
        ok = isinstance(v, (list, tuple)) and len(v) == n and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
        if not ok:
            raise SceneError(f"{self.where}.{name}: expected {n} numbers, got {v!r}")
        return tuple(float(x) for x in v)

    def point(self, name: str) -> tuple[float, float]:
        return self.vector(name, 2)  # type: ignore[return-value]

    def tint(self, name: str) -> tuple[float, float, float]:
        if name not in self.data:
            return Glass.tint
        t = self.vector(name, 3)
        if not all(0 <= x <= 1 for x in t):
            raise SceneError(f"{self.where}.{name}: expected three transmissions in 0..1, got {list(t)}")
        return t  # type: ignore[return-value]

    def list(self, name: str) -> list:
        v = self._get(name, [])
        if not isinstance(v, list):
            raise SceneError(f"{self.where}.{name}: expected a list, got {type(v).__name__}")
        return v

    def nonzero_length(self, a: tuple, b: tuple) -> None:
        if math.hypot(b[0] - a[0], b[1] - a[1]) < 1e-3:
            raise SceneError(f"{self.where}: 'from' and 'to' are the same point")


_REQUIRED = object()
