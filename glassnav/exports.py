"""Exports of a finished :class:`GridMap` for ROS 2 Navigation (nav2), and reading them back.

- nav2 map_server maps (YAML + 8-bit PGM, trinary): what ``map_server`` serves and planners read.
- a keepout filter mask of the glass cells (grown by the robot's inscribed radius in
  :func:`write_all`), for nav2's ``KeepoutFilter``.
- the inflated costmap as a raw-mode PGM + YAML with the same georeferencing.
- a lossless ``.npz`` of the grid's arrays (loads with ``allow_pickle=False``).

Image row 0 is the TOP of the map (largest y), as map_server reads it; arrays in glassnav and in
``nav_msgs/OccupancyGrid`` have row 0 at the origin (lowest y), so every image is flipped on the
way out and back in. Every file is written atomically (temp file in the same folder, fsync,
``os.replace``): a reader never sees half a file, and a failed write leaves the old one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import secrets
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

import numpy as np

from glassnav.config import CostmapConfig
from glassnav.costmap import costmap_from_grid, costmap_to_occupancy_values, lethal_distance_m
from glassnav.errors import InputError, MapFileError
from glassnav.gridmap import GridMap
from glassnav.inputs import is_finite_number
from glassnav.pnm import MAX_QUANTUM, encode_pgm, load_image

#: Trinary pixels as nav2's map_saver writes them, and its thresholds.
OCCUPIED_PIXEL, FREE_PIXEL, UNKNOWN_PIXEL = 0, 254, 205
OCCUPIED_THRESH, FREE_THRESH = 0.65, 0.196
MAP_MODES = ("trinary", "scale", "raw")
NPZ_FORMAT_VERSION = 1



@dataclass(frozen=True)
class Nav2Map:
    """A map_server map as nav2 loads it. ``occupancy`` is (H, W) int8, row 0 at the lowest y:
    -1 unknown, 0..100 (only 0 and 100 in trinary mode)."""

    occupancy: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]  # lower-left corner of cell (0, 0), world frame
    yaw: float  # origin[2], radians
    image_path: Path
    mode: str = "trinary"

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape


# --- writing nav2 maps --------------------------------------------------------------------------


def occupancy_grid_array(grid: GridMap) -> np.ndarray:
    """(H, W) int8 -1/0/100 in ``nav_msgs/OccupancyGrid`` layout (row 0 at the origin, row-major):
    ``msg.data = occupancy_grid_array(grid).ravel().tolist()``."""
    _check_grid(grid)
    return np.ascontiguousarray(grid.occupancy(), dtype=np.int8)


def write_nav2_map(grid: GridMap, yaml_path, image_name: str | None = None) -> Path:
    """Write ``grid`` as a map_server map: ``yaml_path`` plus a trinary PGM beside it.

    Pixels as nav2's map_saver writes them: 0 occupied (depth obstacles and glass), 254 free,
    205 unknown. ``image_name`` defaults to the YAML's stem + ``.pgm``. Returns ``yaml_path``.
    """
    atomic_write_all(_nav2_map_files(grid, yaml_path, image_name))
    return Path(yaml_path)


def write_keepout_mask(grid: GridMap, yaml_path, image_name: str | None = None,
                       background: str = "unknown", margin_m: float = 0.0) -> Path:
    """Write a nav2 keepout filter mask: glass cells occupied (pixel 0), trinary mode, and with
    ``margin_m`` > 0 every cell whose centre lies within ``margin_m`` of a glass cell's centre.

    nav2 applies costmap filters after every layer, on the finished costmap, so no inflation layer
    ever sees the mask: a planner that checks only the robot centre could graze a pane marked by
    its cells alone. :func:`write_all` passes the costmap's inscribed radius as the margin, the
    band where nav2's own inflation would mark the centre as a collision (cost 253).

    Other cells are unknown (205) by default, not free: ``KeepoutFilter`` skips unknown mask
    cells but copies any known mask cost over an unknown costmap cell, so a free background would
    turn the costmap's unknown space free. ``background="free"`` writes 254 there instead.

    Use with nav2: serve the file with a second ``nav2_map_server/map_server`` (``yaml_filename``
    = this file, ``topic_name: keepout_filter_mask``); run ``nav2_map_server/costmap_filter_info_server``
    with ``type: 0`` (keepout), ``filter_info_topic: costmap_filter_info``, ``mask_topic:
    keepout_filter_mask``, ``base: 0.0``, ``multiplier: 1.0``; manage both with a lifecycle
    manager; and in the global (and local) costmap add ``filters: ["keepout_filter"]`` with
    ``keepout_filter: {plugin: "nav2_costmap_2d::KeepoutFilter", enabled: true,
    filter_info_topic: costmap_filter_info}``.
    """
    atomic_write_all(_keepout_files(grid, yaml_path, image_name, background, margin_m))
    return Path(yaml_path)


def write_costmap(grid: GridMap, config: CostmapConfig, path, image_name: str | None = None) -> Path:
    """Write :func:`costmap_from_grid` for nav2's map_server: an 8-bit PGM of the OccupancyGrid values
    nav2's costmap publisher gives those costs (0 free, 1..98 inflated, 99 inscribed, 100 lethal;
    unknown as 255) plus a ``mode: raw`` YAML at ``path`` with the grid's georeferencing.

    map_server in raw mode serves 0..100 as they are and 255 as unknown (-1), so the map topic
    carries what a costmap topic would: for viewing, and for planners that read costs from an
    OccupancyGrid. It is not a way back into costmap_2d: a static layer (``trinary_costmap:
    false``) scales values by 254 / 100 with truncation, so 100 comes back lethal but the
    inscribed 99 comes back 251, below 253. For nav2, give its static layer :func:`write_nav2_map`'s
    map and let its inflation layer inflate. The exact costs: :func:`costmap_from_grid` of
    ``map.npz``. The inflation parameters are YAML comments.
    """
    atomic_write_all(_costmap_files(grid, config, path, image_name))
    return Path(path)


Writes = list[tuple[Path, Callable[[IO[bytes]], object]]]


def _nav2_map_files(grid: GridMap, yaml_path, image_name: str | None) -> Writes:
    occupancy = occupancy_grid_array(grid)
    pixels = np.full(occupancy.shape, UNKNOWN_PIXEL, dtype=np.uint8)
    pixels[occupancy == 0] = FREE_PIXEL
    pixels[occupancy == 100] = OCCUPIED_PIXEL
    return _map_files(grid, yaml_path, image_name, pixels, "trinary")


def _keepout_files(grid: GridMap, yaml_path, image_name: str | None, background: str,
                   margin_m: float) -> Writes:
    if background not in ("unknown", "free"):
        raise InputError(f"background must be 'unknown' or 'free', got {background!r}")
    if not (is_finite_number(margin_m) and margin_m >= 0):
        raise InputError(f"margin_m must be a finite number of metres >= 0, got {margin_m!r}")
    _check_grid(grid)
    pixels = np.full(grid.shape, UNKNOWN_PIXEL if background == "unknown" else FREE_PIXEL,
                     dtype=np.uint8)
    glass = grid.glass_mask()
    if margin_m > 0:
        # the centre-to-centre distance and the test the costmap (and nav2) mark inscribed cells by
        glass = lethal_distance_m(glass, float(grid.resolution_m), margin_m) <= margin_m
    pixels[glass] = OCCUPIED_PIXEL
    return _map_files(grid, yaml_path, image_name, pixels, "trinary")


def _costmap_files(grid: GridMap, config: CostmapConfig, path, image_name: str | None) -> Writes:
    _check_grid(grid)
    values = costmap_to_occupancy_values(costmap_from_grid(grid, config))
    pixels = np.where(values < 0, 255, values).astype(np.uint8)
    comments = ["glassnav costmap: pixels are nav2 OccupancyGrid cost values (100 lethal, 99 inscribed, "
                "255 unknown) for map_server in raw mode; not a static layer's input (it reads 99 as 251)",
                f"inscribed_radius_m: {_yaml_float(config.inscribed_radius_m)}, inflation_radius_m: "
                f"{_yaml_float(config.inflation_radius_m)}, cost_scaling_factor: "
                f"{_yaml_float(config.cost_scaling_factor)}, inflate_unknown: "
                f"{str(bool(config.inflate_unknown)).lower()}"]
    return _map_files(grid, path, image_name, pixels, "raw", comments)


def _map_files(grid: GridMap, yaml_path, image_name: str | None, pixels: np.ndarray,
               mode: str, comments: list[str] | tuple = ()) -> Writes:
    """The image, then the YAML that names it (renamed in that order: a YAML on disk never names
    an image that is not there yet). ``grid`` has been checked by the caller."""
    yaml_path = Path(yaml_path)
    if yaml_path.suffix.lower() not in (".yaml", ".yml"):
        raise InputError(f"{yaml_path}: a map's metadata file must end in .yaml or .yml")
    name = _image_name(yaml_path, image_name)
    image = encode_pgm(pixels[::-1])
    x, y = (float(v) for v in grid.origin_xy_m)
    lines = [f"# {c}" for c in comments] + [
        f"image: {_yaml_str(name)}",
        f"mode: {mode}",
        f"resolution: {_yaml_float(grid.resolution_m)}",
        f"origin: [{_yaml_float(x)}, {_yaml_float(y)}, 0.0]",
        "negate: 0",
        f"occupied_thresh: {OCCUPIED_THRESH}",
        f"free_thresh: {FREE_THRESH}",
    ]
    text = ("\n".join(lines) + "\n").encode("utf-8")
    return [(yaml_path.parent / name, lambda f: f.write(image)), (yaml_path, lambda f: f.write(text))]


# --- reading nav2 maps --------------------------------------------------------------------------


def read_nav2_map(yaml_path) -> Nav2Map:
    """Load a map_server map with map_server's rules (``nav2_map_server/map_io.cpp``).

    ``shade`` is the pixel's mean channel value on 0..1; ``occ = shade`` if ``negate`` else
    ``1 - shade``. trinary: ``occ > occupied_thresh`` -> 100, ``occ < free_thresh`` -> 0, else -1
    (strict comparisons, as map_server; an alpha channel is averaged in as a fourth channel).
    scale: the same two thresholds, not fully opaque -> -1, between them
    ``rint((occ - free) / (occupied - free) * 100)``. raw: ``round(shade * 255)``, kept if in
    0..100, else -1. Reads 8/16-bit PGM (P5/P2, comments allowed) and, with OpenCV, PNG/BMP.
    """
    meta = _read_map_yaml(Path(yaml_path).expanduser())
    image = load_image(meta["image_path"])
    rgb_shade = image.rgb_sum / 3.0 / MAX_QUANTUM
    mode = meta["mode"]
    if mode == "trinary" and image.alpha is not None:
        shade = (image.rgb_sum + image.alpha) / 4.0 / MAX_QUANTUM
    else:
        shade = rgb_shade
    occ = shade if meta["negate"] else 1.0 - shade
    occ_th, free_th = meta["occupied_thresh"], meta["free_thresh"]
    if mode == "raw":
        percent = np.floor(rgb_shade * 255 + 0.5)  # std::round: half away from zero
        values = np.where((percent >= 0) & (percent <= 100), percent, -1)
    else:
        values = np.full(occ.shape, -1.0)
        if mode == "scale":
            with np.errstate(divide="ignore", invalid="ignore"):
                values = np.rint((occ - free_th) / (occ_th - free_th) * 100.0)
            values = np.nan_to_num(values, nan=-1.0, posinf=-1.0, neginf=-1.0)
        values = np.where(occ < free_th, 0, values)
        values = np.where(occ_th < occ, 100, values)
        if mode == "scale" and image.alpha is not None:
            values = np.where(image.alpha != MAX_QUANTUM, -1, values)
    occupancy = np.ascontiguousarray(values[::-1].astype(np.int8))
    return Nav2Map(occupancy=occupancy, resolution_m=meta["resolution"],
                   origin_xy_m=(meta["origin"][0], meta["origin"][1]), yaw=meta["origin"][2],
                   image_path=meta["image_path"], mode=mode)


def _read_map_yaml(path: Path) -> dict:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise MapFileError(f"{path}: cannot read map YAML ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise MapFileError(f"{path}: map YAML is not UTF-8 text") from None
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise MapFileError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(doc, dict):
        raise MapFileError(f"{path}: expected a mapping with image, resolution, origin, negate, "
                           f"occupied_thresh and free_thresh")
    image = doc.get("image")
    if not isinstance(image, str) or not image:
        raise MapFileError(f"{path}: 'image' must be a non-empty file name, got {image!r}")
    meta = {"image_path": Path(image) if os.path.isabs(image) else path.parent / image}
    meta["resolution"] = _yaml_number(doc, "resolution", path)
    if not meta["resolution"] > 0:
        raise MapFileError(f"{path}: 'resolution' must be positive, got {meta['resolution']}")
    origin = doc.get("origin")
    if not isinstance(origin, list) or len(origin) != 3:
        raise MapFileError(f"{path}: 'origin' must be a list of 3 numbers [x, y, yaw], got {origin!r}")
    meta["origin"] = [_yaml_number({"origin": v}, "origin", path) for v in origin]
    for key in ("occupied_thresh", "free_thresh"):
        meta[key] = _yaml_number(doc, key, path)
    mode = doc.get("mode", "trinary")
    if not isinstance(mode, str) or mode.lower() not in MAP_MODES:
        raise MapFileError(f"{path}: 'mode' must be one of {list(MAP_MODES)}, got {mode!r}")
    meta["mode"] = mode.lower()
    negate = doc.get("negate")
    if not isinstance(negate, int):  # bool is an int too; map_server takes either
        raise MapFileError(f"{path}: 'negate' must be 0/1 or true/false, got {negate!r}")
    meta["negate"] = bool(negate)
    return meta


def _yaml_number(doc: dict, key: str, path: Path) -> float:
    if key not in doc:
        raise MapFileError(f"{path}: missing '{key}'")
    value = doc[key]
    if isinstance(value, str):  # PyYAML reads YAML 1.2 floats such as 5e-2 as strings
        with contextlib.suppress(ValueError):
            value = float(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MapFileError(f"{path}: '{key}' must be a finite number, got {doc[key]!r}")
    return float(value)


# --- lossless .npz ------------------------------------------------------------------------------

_NPZ_SCALARS = ("resolution_m", "occupied_logodds", "free_logodds", "glass_threshold")


def save_npz(grid: GridMap, path, config_dict: dict | None = None) -> Path:
    """Save every array and threshold of ``grid`` (dtypes kept) with ``np.savez_compressed``.

    ``config_dict`` is stored as JSON in a 0-d unicode array ``config_json`` (no pickles).
    """
    return atomic_write_all(_npz_files(grid, path, config_dict))[0]


def _npz_files(grid: GridMap, path, config_dict: dict | None) -> Writes:
    _check_grid(grid)
    arrays = {"format_version": np.array(NPZ_FORMAT_VERSION, dtype=np.int64),
              "log_odds": np.asarray(grid.log_odds), "glass": np.asarray(grid.glass),
              "observed": np.asarray(grid.observed),
              "origin_xy_m": np.array(grid.origin_xy_m, dtype=np.float64)}
    for key in _NPZ_SCALARS:
        arrays[key] = np.array(float(getattr(grid, key)), dtype=np.float64)
    if config_dict is not None:
        try:
            arrays["config_json"] = np.array(json.dumps(config_dict, allow_nan=False), dtype=np.str_)
        except (TypeError, ValueError) as exc:
            raise InputError(f"config_dict must be JSON-serialisable: {exc}") from None
    return [(Path(path), lambda f: np.savez_compressed(f, **arrays))]


def load_npz(path) -> GridMap:
    """Read a :func:`save_npz` file back into a bit-identical :class:`GridMap`."""
    path = Path(path)
    arrays = _load_npz_arrays(path)
    missing = sorted({"log_odds", "glass", "observed", "origin_xy_m", *_NPZ_SCALARS} - set(arrays))
    if missing:
        raise MapFileError(f"{path}: missing array(s) {missing}")
    version = arrays.get("format_version")
    if version is not None and (version.shape != () or int(version) > NPZ_FORMAT_VERSION):
        raise MapFileError(f"{path}: format_version {version} is newer than this glassnav reads")
    log_odds, glass, observed = arrays["log_odds"], arrays["glass"], arrays["observed"]
    if log_odds.ndim != 2 or log_odds.dtype.kind != "f":
        raise MapFileError(f"{path}: log_odds must be a 2D float array, got {log_odds.dtype} "
                           f"{log_odds.shape}")
    if glass.shape != log_odds.shape or glass.dtype.kind != "f":
        raise MapFileError(f"{path}: glass must be float with shape {log_odds.shape}, got "
                           f"{glass.dtype} {glass.shape}")
    if observed.shape != log_odds.shape or observed.dtype != np.bool_:
        raise MapFileError(f"{path}: observed must be bool with shape {log_odds.shape}, got "
                           f"{observed.dtype} {observed.shape}")
    origin = arrays["origin_xy_m"]
    if origin.shape != (2,) or origin.dtype.kind != "f" or not np.isfinite(origin).all():
        raise MapFileError(f"{path}: origin_xy_m must be 2 finite floats, got {origin!r}")
    scalars = {}
    for key in _NPZ_SCALARS:
        value = arrays[key]
        if value.shape != () or value.dtype.kind != "f" or not np.isfinite(value):
            raise MapFileError(f"{path}: {key} must be a finite float scalar, got {value!r}")
        scalars[key] = float(value)
    if not scalars["resolution_m"] > 0:
        raise MapFileError(f"{path}: resolution_m must be positive, got {scalars['resolution_m']}")
    return GridMap(log_odds=log_odds, glass=glass, observed=observed,
                   origin_xy_m=(float(origin[0]), float(origin[1])), **scalars)


def read_npz_config(path) -> dict | None:
    """The ``config_dict`` stored by :func:`save_npz`, or None when none was stored."""
    path = Path(path)
    text = _load_npz_arrays(path).get("config_json")
    if text is None:
        return None
    if text.shape != () or text.dtype.kind != "U":
        raise MapFileError(f"{path}: config_json must be a 0-d unicode array")
    try:
        return json.loads(str(text))
    except json.JSONDecodeError as exc:
        raise MapFileError(f"{path}: config_json is not valid JSON: {exc}") from None


def _load_npz_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):
            raise MapFileError(f"{path}: a .npy array, not an .npz map archive")
        with npz:
            return {key: npz[key] for key in npz.files}
    except MapFileError:
        raise
    except OSError as exc:
        raise MapFileError(f"{path}: cannot read .npz map ({exc.strerror or exc})") from None
    except (ValueError, zipfile.BadZipFile, EOFError, KeyError) as exc:
        raise MapFileError(f"{path}: not a readable .npz map ({exc})") from None


# --- dispatch and bundles -----------------------------------------------------------------------


def load_map(path) -> GridMap | Nav2Map:
    """``.npz`` -> :func:`load_npz` (a GridMap); ``.yaml``/``.yml`` -> :func:`read_nav2_map`."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return load_npz(path)
    if suffix in (".yaml", ".yml"):
        return read_nav2_map(path)
    raise InputError(f"{path}: cannot tell the map format; expected a .npz, .yaml or .yml file")


def write_all(grid: GridMap, costmap_config: CostmapConfig, out_dir, stem: str = "map",
              config_dict: dict | None = None) -> dict[str, Path]:
    """Write every export into ``out_dir`` (created if needed) and return the paths by kind.

    ``{stem}.yaml`` + ``{stem}.pgm`` (nav2 map), ``glass_mask.yaml`` + ``.pgm`` (keepout mask of the
    glass cells and those within the costmap's inscribed radius of them),
    ``costmap.yaml`` + ``.pgm`` (the costs as nav2 OccupancyGrid values, for map_server), ``{stem}.npz`` (lossless grid + ``config_dict``).
    Keys: map_yaml, map_image, keepout_yaml, keepout_image, costmap_yaml, costmap_image, npz.
    """
    if not isinstance(stem, str) or not re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*", stem) \
            or stem in ("glass_mask", "costmap"):
        raise InputError(f"stem must be a plain file name other than glass_mask/costmap, got {stem!r}")
    if not isinstance(costmap_config, CostmapConfig):
        raise InputError(f"costmap_config must be a CostmapConfig, got {type(costmap_config).__name__}")
    costmap_config.validate()  # before its inscribed radius becomes the keepout margin
    _check_grid(grid)
    out = Path(out_dir)
    # Every file is made before any is renamed into place: a bad config or a full disk leaves the
    # folder's previous exports as they were, not half replaced.
    writes = (_nav2_map_files(grid, out / f"{stem}.yaml", None)
              + _keepout_files(grid, out / "glass_mask.yaml", None, "unknown", costmap_config.inscribed_radius_m)
              + _costmap_files(grid, costmap_config, out / "costmap.yaml", None)
              + _npz_files(grid, out / f"{stem}.npz", config_dict))
    out.mkdir(parents=True, exist_ok=True)
    written = atomic_write_all(writes)
    keys = ("map_image", "map_yaml", "keepout_image", "keepout_yaml", "costmap_image", "costmap_yaml", "npz")
    return dict(zip(keys, written))


# --- helpers ------------------------------------------------------------------------------------


def atomic_write(path, write: Callable[[IO[bytes]], object]) -> Path:
    """Create ``path`` whole or not at all: ``write(file)`` fills a temp file beside it, which is
    flushed, fsynced and moved over ``path`` with ``os.replace``. Returns ``path``."""
    return atomic_write_all([(Path(path), write)])[0]


def atomic_write_all(writes: list[tuple[Path, Callable[[IO[bytes]], object]]]) -> list[Path]:
    """:func:`atomic_write` for several files, staged: every temp file is written and fsynced
    before the first rename, so a failure while making any of them (a full disk, a bad argument)
    leaves all the targets as they were. The renames then follow in the order given, one after
    another; each file is whole at every instant, and only a kill between two renames can leave
    a mix of old and new files."""
    staged: list[tuple[Path, Path]] = []
    try:
        for path, write in writes:
            path = Path(path)
            staged.append((_write_temp(path, write), path))
        for tmp, path in staged:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise
    for folder in dict.fromkeys(path.parent for _, path in staged):
        fsync_path(folder)  # make the renames themselves durable where the OS allows
    return [path for _, path in staged]


def fsync_path(path) -> None:
    """fsync a file or folder by name; silently nothing where the OS cannot (folders on Windows)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_temp(path: Path, write: Callable[[IO[bytes]], object]) -> Path:
    """A new temp file beside ``path`` filled by ``write``, flushed and fsynced."""
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp"
        try:  # O_EXCL: never reuse someone's file; mode 0o666 lets the umask apply as for open()
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0), 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return tmp


def check_output_file(path, suffix: str, name: str) -> Path:
    """An output file path ending in ``suffix`` whose folder exists (InputError naming ``name`` else),
    so a mistyped option never writes over something else."""
    path = Path(path)
    if path.suffix != suffix or path.is_dir():
        raise InputError(f"{name} {path}: expected a file name ending in {suffix}")
    if not path.absolute().parent.is_dir():
        raise InputError(f"{name} {path}: no folder {path.absolute().parent} to write it in")
    return path


def write_json(path, data, default: Callable | None = None) -> Path:
    """``data`` as indented strict JSON (NaN and infinities as null), written atomically
    (:func:`atomic_write`); ``default`` as in :func:`json.dumps` (``str`` for paths and the like)."""
    text = (json.dumps(json_safe(data), indent=2, allow_nan=False, default=default) + "\n").encode()
    return atomic_write(path, lambda f: f.write(text))


def json_safe(value):
    """``value`` with every NaN and infinity (a metric of no frames, a stage never timed) as None:
    JSON has no NaN, and a file holding one is not JSON to most readers."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def _check_grid(grid: GridMap) -> None:
    if not isinstance(grid, GridMap):
        raise InputError(f"grid must be a glassnav GridMap, got {type(grid).__name__}")
    for name in ("log_odds", "glass", "observed"):
        if not isinstance(getattr(grid, name), np.ndarray):
            raise InputError(f"grid.{name} must be a numpy array, got {type(getattr(grid, name)).__name__}")
    log_odds = grid.log_odds
    if log_odds.ndim != 2 or 0 in log_odds.shape:
        raise InputError(f"grid.log_odds must be a non-empty 2D array, got shape {log_odds.shape}")
    for name in ("glass", "observed"):
        shape = getattr(grid, name).shape
        if shape != log_odds.shape:
            raise InputError(f"grid.{name} has shape {shape}, expected {log_odds.shape}")
    if grid.observed.dtype != np.bool_:
        raise InputError(f"grid.observed must be bool, got {grid.observed.dtype}")
    for name in ("log_odds", "glass"):
        if getattr(grid, name).dtype.kind != "f":
            raise InputError(f"grid.{name} must be a float array")
    for name in _NPZ_SCALARS:  # what load_npz asks of them, so every file written reads back
        if not is_finite_number(getattr(grid, name)):
            raise InputError(f"grid.{name} must be a finite number, got {getattr(grid, name)!r}")
    if not grid.resolution_m > 0:
        raise InputError(f"grid.resolution_m must be a positive number, got {grid.resolution_m!r}")
    try:
        origin = np.asarray(grid.origin_xy_m, dtype=np.float64)
    except (TypeError, ValueError):
        origin = np.zeros(0)
    if origin.shape != (2,) or not np.isfinite(origin).all():
        raise InputError(f"grid.origin_xy_m must be 2 finite numbers, got {grid.origin_xy_m!r}")


def _image_name(yaml_path: Path, image_name: str | None) -> str:
    name = f"{yaml_path.stem}.pgm" if image_name is None else image_name
    if (not isinstance(name, str) or not name.lower().endswith(".pgm") or name in (".pgm",)
            or "/" in name or "\\" in name or name == yaml_path.name):
        raise InputError(f"image_name must be a plain file name ending in .pgm (written beside "
                         f"the YAML), got {image_name!r}")
    return name


def _yaml_str(text: str) -> str:
    if re.fullmatch(r"[A-Za-z0-9_][A-Za-z0-9_.\-]*", text):
        return text
    return json.dumps(text)  # a JSON string is a valid YAML double-quoted scalar


def _yaml_float(value: float) -> str:
    """Shortest round-trip repr, spelled so both yaml-cpp and PyYAML read it as a float."""
    text = repr(float(value))
    if "e" in text and "." not in text.split("e")[0]:
        mantissa, exponent = text.split("e")
        text = f"{mantissa}.0e{exponent}"
    return text
