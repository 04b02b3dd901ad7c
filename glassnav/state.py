"""Checkpoints of a :class:`glassnav.GlassCostmap`: everything that changes per frame, in one ``.npz``.

What is saved: the 2D grid's tiles, the voxel map's blocks, the depth-only grid shown beside them, the
pane tracks (state, covariance, extent, lifecycle counters), the frame count and the last pose, plus
the configuration it was made with and any ``extra`` JSON the caller adds (replay puts its progress
there). Restoring into a costmap of the same configuration and feeding it the remaining frames gives
exactly the map an uninterrupted run gives. Arrays only, read with ``allow_pickle=False``; written
atomically (temp file, fsync, rename).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from glassnav.errors import CheckpointError
from glassnav.exports import atomic_write

FORMAT, VERSION = "glassnav-state", 1


def save_state(costmap, path, extra: dict | None = None) -> Path:
    """Write ``costmap``'s state (and ``extra``, JSON-able) to ``path``."""
    meta = {"format": FORMAT, "version": VERSION, "frames": costmap.frames,
            "world_from_base": costmap.world_from_base.tolist(), "config": costmap.config_dict(),
            "tracker": costmap.tracker.state() if costmap.tracker is not None else None, "extra": extra or {}}
    arrays = {"meta": np.frombuffer(json.dumps(meta).encode(), np.uint8)}
    for prefix, part in (("grid", costmap.grid), ("depth_only", costmap.depth_only), ("voxels", costmap.voxels)):
        if part is not None:
            arrays.update({f"{prefix}/{k}": v for k, v in part.state().items()})
    return atomic_write(Path(path), lambda f: np.savez(f, **arrays))


def load_state(costmap, path) -> dict:
    """Restore ``costmap`` from ``path``; returns the ``extra`` saved with it. Raises CheckpointError
    (the costmap unchanged) when the file is unreadable or was made with another configuration."""
    path = Path(path)
    arrays, meta = _read(path)
    differ = _differences(meta["config"], costmap.config_dict())
    if differ:
        raise CheckpointError(f"{path}: made with another configuration; differs in {', '.join(differ[:8])}")
    # Restore into fresh objects and swap them in at the end: a bad file leaves the costmap as it was.
    fresh = {}
    try:
        for name in ("grid", "depth_only", "voxels", "tracker"):
            part = getattr(costmap, name)
            if part is None:
                continue
            new = _empty_like(part)
            if name == "tracker":
                new.restore(meta["tracker"] or {"next_id": 0, "tracks": []})
            else:
                state = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith(name + "/")}
                if not state and name == "depth_only":  # kept only to show beside the map (a viewer is
                    continue  # attached now, not when the checkpoint was saved): it starts empty
                if not state:
                    raise CheckpointError(f"{path}: holds no {name} state, which this costmap keeps")
                new.restore(state)
            fresh[name] = new
        frames, world_from_base = int(meta["frames"]), np.array(meta["world_from_base"], np.float64).reshape(4, 4)
    except (ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: damaged state ({exc})") from None
    for name, part in fresh.items():
        setattr(costmap, name, part)
    costmap.frames, costmap._world_from_base = frames, world_from_base
    return meta["extra"]


def read_extra(path) -> dict:
    """The ``extra`` saved in the checkpoint at ``path``, restoring nothing (CheckpointError if unreadable)."""
    return _read(Path(path), maps=False)[1]["extra"]


def _read(path: Path, maps: bool = True) -> tuple[dict, dict]:
    """(arrays, meta) of a checkpoint file, its format and metadata checked; ``maps=False`` reads the
    metadata alone (the map arrays, which can be hundreds of MB, stay on disk)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in (data.files if maps else ["meta"])}
        meta = json.loads(arrays.pop("meta").tobytes().decode())
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: not a readable glassnav checkpoint ({exc})") from None
    if not isinstance(meta, dict) or any(k not in meta for k in ("config", "frames", "extra")):
        raise CheckpointError(f"{path}: not a glassnav checkpoint (its metadata lacks config, frames or extra)")
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise CheckpointError(f"{path}: expected {FORMAT} version {VERSION}, got {meta.get('format')!r} "
                              f"version {meta.get('version')!r}")
    return arrays, meta


def _empty_like(part):
    """A new, empty object of ``part``'s kind and configuration."""
    from glassnav.grid import OccupancyGrid

    if isinstance(part, OccupancyGrid):
        return OccupancyGrid(part.config, glass=part.glass_enabled)
    return type(part)(part.config)


def _differences(a, b, prefix: str = "") -> list[str]:
    """Dotted names of the fields where two config dicts differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for key in sorted(set(a) | set(b)):
            out += _differences(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        a, b = list(a), list(b)
    return [] if a == b else [prefix.rstrip(".")]
