"""``glassnav replay``: build a map from a recorded session and write everything a planner needs.

Application layer around the core: reads frames, calls ``GlassCostmap.update``, shows progress, and
writes into the output folder the nav2 map, glass keepout mask, costmap, ``.npz``, the configuration
actually used (``config.json``) and ``summary.json`` (frames, skipped frames and why, stage timings).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from glassnav.config import GlassnavConfig
from glassnav.errors import CheckpointError, GlassnavError, InputError
from glassnav.exports import write_json
from glassnav.glass_costmap import GlassCostmap
from glassnav.readers import FrameFailure, open_recording
from glassnav.signals import StopOnSignal
from glassnav.state import read_extra

log = logging.getLogger("glassnav")

CHECKPOINT = "checkpoint.npz"
#: Every file a replay may write into its output folder (write_outputs, GlassCostmap.export and
#: exports.write_all with its default stem "map", the checkpoint): an input there would be written over.
OUTPUT_NAMES = ("config.json", "summary.json", CHECKPOINT, "map.yaml", "map.pgm", "map.npz", "glass_mask.yaml",
                "glass_mask.pgm", "costmap.yaml", "costmap.pgm", "voxels.ply", "voxels.bt")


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
    resumed_from: int = 0  # frames already done by the run this one resumed
    outputs: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def replay(session_path: str | os.PathLike, out_dir: str | os.PathLike, config: GlassnavConfig | None = None,
           no_glass: bool = False, strict: bool = False, progress: bool = True, visualizer=None,
           checkpoint_every: int = 0, resume: bool = False, config_path: str | os.PathLike | None = None
           ) -> ReplaySummary:
    """Replay every frame of a recording through :class:`GlassCostmap` and write the results.

    A frame that cannot be read or is rejected by ``update`` is skipped and counted (``strict``
    re-raises instead). Ctrl-C (or SIGTERM) stops after the current frame and still writes the map of
    the frames done so far. ``checkpoint_every`` N saves the costmap's state and the replay's progress
    to ``OUT/checkpoint.npz`` every N frames (and when stopped early); ``resume`` continues from it,
    giving the same map as an uninterrupted run. ``visualizer`` (glassnav.viz) is handed to the
    costmap, which logs every frame to it with the depth-only map of the same frames beside it.
    ``config_path``: the file ``config`` was read from (``--config``); like a ROS 2 bag's calibration
    file, it is refused when the replay would write over it (:func:`check_not_an_output`).
    """
    if config_path is not None:
        check_not_an_output(out_dir, config_path, "--config")
    session = session_path if hasattr(session_path, "frames") else open_recording(session_path)
    calibration = getattr(getattr(session, "options", None), "calibration", None)  # a bag's --calibration
    if calibration is not None:
        check_not_an_output(out_dir, calibration, "--calibration")
    config = session.apply_to(config or GlassnavConfig())
    if no_glass:
        config = dataclasses.replace(config, glass=False)
    costmap = GlassCostmap(config, visualizer=visualizer)
    out = Path(out_dir)
    root = Path(session.path).resolve()
    check_outside_recording(root, out, "--out")
    checkpoint = out / CHECKPOINT
    summary = ReplaySummary(session=str(root), reader=session.kind, segmenter=costmap.segmenter_source,
                            frames=len(session))
    recording = {"path": str(root), "reader": session.kind, "frames": len(session)}
    progress_state = {"consumed": 0, "timings": {}, "statuses": {}, "integrated": 0, "skipped": []}
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GlassnavError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
    if resume:
        if not checkpoint.is_file():
            raise CheckpointError(f"{checkpoint}: no checkpoint to resume from (replay with --checkpoint-every N)")
        progress_state = _resume_state(costmap, checkpoint, recording)
        summary.integrated, summary.skipped = progress_state["integrated"], progress_state["skipped"]
        summary.resumed_from = progress_state["consumed"]
    timings: dict[str, list[float]] = progress_state["timings"]
    statuses: Counter = Counter(progress_state["statuses"])
    consumed = progress_state["consumed"]

    def save_checkpoint() -> None:
        costmap.save_state(checkpoint, {"replay": {"consumed": consumed, "timings": timings, "statuses": dict(statuses),
                                                   "integrated": summary.integrated, "skipped": summary.skipped,
                                                   "recording": recording}})

    start = time.perf_counter()
    bar = _progress(len(session), progress)
    bar.update(consumed)
    with StopOnSignal() as stop:
        try:
            for frame in _frames_from(session, consumed):
                _apply(costmap, frame, strict, summary, statuses, timings)
                consumed += 1
                bar.update(1)
                if checkpoint_every and consumed % checkpoint_every == 0:
                    save_checkpoint()
                if stop.is_set():
                    summary.interrupted = True
                    log.warning("%s: writing the map of the %d frames done", stop.signal, summary.integrated)
                    break
        except KeyboardInterrupt:  # a second Ctrl-C, or one outside the main thread's handler
            summary.interrupted = True
            log.warning("interrupted: writing the map of the %d frames done", summary.integrated)
        finally:
            bar.close()
        if checkpoint_every and summary.interrupted:
            save_checkpoint()
    summary.wall_time_s = time.perf_counter() - start
    summary.statuses = dict(statuses)
    summary.reader_stats = session.stats()
    summary.timing_ms = {k: _stats(v) for k, v in timings.items()}
    write_outputs(costmap, out, summary)
    return summary


def check_outside_recording(recording, path, name: str) -> None:
    """Refuse an output ``path`` inside a recording's folder: a session folder, or the folder of a
    ROS 2 bag (its metadata.yaml beside the .db3 / .mcap given) — a replay never writes into one."""
    root = Path(recording).resolve()
    folder = root if root.is_dir() else root.parent if (root.parent / "metadata.yaml").is_file() else None
    target = Path(path).resolve()
    if folder is not None and (target == folder or folder in target.parents):
        raise InputError(f"{name} {path}: inside the recording {folder}; write elsewhere (a replay never writes "
                         f"into a recording)")


def check_not_an_output(out_dir, path, name: str) -> None:
    """Refuse an input file ``path`` (a --config or --calibration file) that a replay into ``out_dir``
    would write over: one of :data:`OUTPUT_NAMES` in that folder, directly or through a symbolic link."""
    out = Path(out_dir).resolve()
    given = Path(path)
    entries = {given.parent.resolve() / given.name, given.resolve()}  # the name given, and what it links to
    for output in OUTPUT_NAMES:
        if out / output in entries:
            raise InputError(f"{name} {path}: the replay into --out {out_dir} writes {out / output} over it; "
                             f"keep the file outside the output folder, or give --out another folder")


def _resume_state(costmap: GlassCostmap, checkpoint: Path, recording: dict) -> dict:
    """The replay progress saved in ``checkpoint``, once it is known to be this recording's; the
    costmap's state is restored only then (a checkpoint of another recording leaves it as it was)."""
    extra = read_extra(checkpoint)
    saved = extra.get("replay") if isinstance(extra, dict) else None
    if not isinstance(saved, dict):
        raise CheckpointError(f"{checkpoint}: holds no replay progress (a GlassCostmap.save_state file?)")
    made_from = saved.get("recording")
    if made_from != recording:
        raise CheckpointError(f"{checkpoint}: made from another recording ({_describe(made_from)}); this is "
                              f"{_describe(recording)}. Replay into a new --out, or without --resume")
    costmap.load_state(checkpoint)
    return saved


def _describe(recording) -> str:
    if not isinstance(recording, dict):
        return "not recorded"
    return f"{recording.get('reader')} {recording.get('path')}, {recording.get('frames')} frames"


def _frames_from(session, start: int):
    """The reader's frames from the ``start``-th on."""
    try:
        return session.frames(start=start)
    except TypeError:  # a reader without random access: read past the first ones
        return itertools.islice(session.frames(), start, None)


def _apply(costmap: GlassCostmap, frame, strict: bool, summary: ReplaySummary, statuses: Counter,
           timings: dict[str, list[float]]) -> None:
    """Integrate one frame, or count it as skipped (``strict``: re-raise)."""
    try:
        where = {"index": frame.index, **frame.where}
        if isinstance(frame, FrameFailure):
            raise frame.error
        result = costmap.update(frame.rgb, frame.depth, frame.radar, frame.world_from_base, frame.stamp_ns,
                                index=frame.index)
    except GlassnavError as exc:
        if strict:
            raise
        summary.skipped.append({**where, "reason": str(exc)})
        log.warning("skipped frame %d: %s", where["index"], exc)
        return
    summary.integrated += 1
    statuses[result.status] += 1
    for stage, ms in result.timings_ms.items():
        timings.setdefault(stage, []).append(round(ms, 4))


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
