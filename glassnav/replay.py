"""``glassnav replay``: build a map from a recorded session and write everything a planner needs.

Application layer around the core: reads frames, calls ``GlassCostmap.update``, shows progress, and
writes into the output folder the nav2 map, glass keepout mask, costmap, ``.npz``, the configuration
actually used (``config.json``) and ``summary.json`` (frames, skipped frames and why, stage timings).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from glassnav.config import GlassnavConfig
from glassnav.errors import GlassnavError
from glassnav.exports import write_json
from glassnav.glass_costmap import GlassCostmap
from glassnav.readers import FrameFailure, open_recording

log = logging.getLogger("glassnav")


@dataclass
class ReplaySummary:
    session: str
    reader: str = "session"  # which reader read it (glassnav.readers)
    segmenter: str = ""  # the weights file used, or "radar prior"
    frames: int = 0
    integrated: int = 0
    skipped: list[dict] = field(default_factory=list)  # {"index", where (e.g. "line"), "reason"}
    statuses: dict[str, int] = field(default_factory=dict)  # integrated frames by FrameResult.status
    timing_ms: dict[str, dict[str, float]] = field(default_factory=dict)  # stage -> median/p95/mean
    cells: dict[str, int] = field(default_factory=dict)  # occupied/free/unknown/glass in the final map
    voxels: dict[str, int] = field(default_factory=dict)  # occupied/glass voxels, memory (3D map kept)
    reader_stats: dict = field(default_factory=dict)  # reader-specific counts (unmatched messages, ...)
    wall_time_s: float = 0.0
    interrupted: bool = False
    outputs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def replay(session_path: str | os.PathLike, out_dir: str | os.PathLike, config: GlassnavConfig | None = None,
           no_glass: bool = False, strict: bool = False, progress: bool = True, visualizer=None) -> ReplaySummary:
    """Replay every frame of a session through :class:`GlassCostmap` and write the results.

    A frame that cannot be read or is rejected by ``update`` is skipped and counted (``strict``
    re-raises instead). Ctrl-C stops early and still writes the map of the frames done so far.
    ``visualizer`` (glassnav.viz) is handed to the costmap, which logs every frame to it with the
    depth-only map of the same frames beside the glass-aware one.
    """
    session = session_path if hasattr(session_path, "frames") else open_recording(session_path)
    config = session.apply_to(config or GlassnavConfig())
    if no_glass:
        config = dataclasses.replace(config, glass=False)
    costmap = GlassCostmap(config, visualizer=visualizer)
    summary = ReplaySummary(session=str(session.path), reader=session.kind, segmenter=costmap.segmenter_source,
                            frames=len(session))
    timings: dict[str, list[float]] = {}
    statuses: Counter = Counter()
    start = time.perf_counter()
    bar = _progress(len(session), progress)
    try:
        for frame in session.frames():
            try:
                if isinstance(frame, FrameFailure):
                    where = {"index": frame.index, **frame.where}
                    raise frame.error
                where = {"index": frame.index, **frame.where}
                result = costmap.update(frame.rgb, frame.depth, frame.radar, frame.world_from_base, frame.stamp_ns)
            except GlassnavError as exc:
                if strict:
                    raise
                summary.skipped.append({**where, "reason": str(exc)})
                log.warning("skipped frame %d: %s", where["index"], exc)
            else:
                summary.integrated += 1
                statuses[result.status] += 1
                for stage, ms in result.timings_ms.items():
                    timings.setdefault(stage, []).append(ms)
            bar.update(1)
    except KeyboardInterrupt:
        summary.interrupted = True
        log.warning("interrupted: writing the map of the %d frames done", summary.integrated)
    finally:
        bar.close()
    summary.wall_time_s = time.perf_counter() - start
    summary.statuses = dict(statuses)
    summary.reader_stats = session.stats()
    summary.timing_ms = {k: _stats(v) for k, v in timings.items()}
    write_outputs(costmap, Path(out_dir), summary)
    return summary


def write_outputs(costmap: GlassCostmap, out_dir: Path, summary: ReplaySummary) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    config_dict = costmap.config_dict()
    paths = costmap.export(out_dir)
    if costmap.grid is not None:
        grid = costmap.grid_map()
        occupancy = grid.occupancy()
        summary.cells = {"occupied": int((occupancy == 100).sum()), "free": int((occupancy == 0).sum()),
                         "unknown": int((occupancy == -1).sum()), "glass": int(grid.glass_mask().sum())}
    if costmap.voxels is not None:
        occupied, is_glass = costmap.voxels.occupied()
        summary.voxels = {"occupied": int(len(occupied)), "glass": int(is_glass.sum()),
                          "memory_bytes": int(costmap.voxels.memory_bytes())}
    write_json(out_dir / "config.json", config_dict)
    summary.outputs = {k: str(v) for k, v in paths.items()}
    summary.outputs.update(config=str(out_dir / "config.json"), summary=str(out_dir / "summary.json"))
    write_json(out_dir / "summary.json", summary.to_dict())


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean())}


def _progress(total: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", disable=not enabled, leave=False)
