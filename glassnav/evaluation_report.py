"""The map-quality section of docs/benchmarks.md and its figures (``glassnav bench --only maps``).

Every built-in scene under every lighting condition, every method of :mod:`glassnav.evaluation` on
the same rendered frames; tables of the metrics, the goals checked on them, and PNG figures: the
ground truth and each method's map side by side per scene, and the per-stage time of the update.
"""

from __future__ import annotations

import datetime
import math
from pathlib import Path

import numpy as np

from glassnav.evaluation import METHODS, evaluate_scene
from glassnav.gridmap import GridMap
from glassnav.metrics import lookup

LABELS = {"depth_only": "depth only", "octomap": "OctoMap", "prior": "radar prior", "prior_tracker": "prior + tracker",
          "model": "segmenter", "model_tracker": "segmenter + tracker"}
FIGURE_METHODS = ("depth_only", "octomap", "prior", "model_tracker")


def bench_maps(size=(320, 240), lightings=None, scenes=None, max_frames=None, figures_dir=None,
               threads: int = 2) -> dict:
    """Run the evaluation; write figures into ``figures_dir`` when given. Returns the rows and paths."""
    from glassnav.segmenter import Segmenter, SegmenterConfig, resolve_model_path
    from glassnav.sim.library import builtin_names, resolve
    from glassnav.sim.scene import LIGHTING

    weights = resolve_model_path("default")
    segmenter = Segmenter.from_file(weights, SegmenterConfig(threads=threads)) if weights else None
    lightings = tuple(lightings or LIGHTING)
    rows, figures = [], {}
    for name in scenes or builtin_names():
        scene = resolve(name)  # a built-in name, generated_<seed> or a scene file
        # The scene's own lighting first, when asked for: the figure shows that one. Every scene runs
        # the same lightings, so each weighs the same in the means.
        shown = scene.lighting if scene.lighting in lightings else lightings[0]
        order = (shown,) + tuple(x for x in lightings if x != shown)
        scene_rows = evaluate_scene(scene, size, order, METHODS, segmenter, max_frames, keep_maps=True)
        if figures_dir is not None:
            figures[name] = map_figure(scene_rows, Path(figures_dir) / f"maps_{name}.png", shown)
        for r in scene_rows:
            r.pop("map"), r.pop("truth")
        rows += scene_rows
    if figures_dir is not None:
        figures["stages"] = stage_figure(rows, Path(figures_dir) / "stage_times.png")
    return {"rows": rows, "size": f"{size[0]}x{size[1]}", "max_frames": max_frames, "weights": weights.name if weights else None,
            "lightings": list(lightings), "figures": {k: str(v) for k, v in figures.items()},
            "scenes": None if scenes is None else list(scenes)}


def _on_truth(grid: GridMap, truth: GridMap) -> tuple[np.ndarray, np.ndarray]:
    """``grid``'s occupancy (-1/0/100) and glass mask sampled at ``truth``'s cell centres (unknown
    and no glass outside it)."""
    rc, inside = lookup(truth, np.ones(truth.shape, bool), grid)
    out = np.full(len(rc), -1, np.int8)
    occ = grid.occupancy()
    out[inside] = occ[rc[inside, 0], rc[inside, 1]]
    glass = np.zeros(len(rc), bool)
    glass[inside] = grid.glass_mask()[rc[inside, 0], rc[inside, 1]]
    return out.reshape(truth.shape), glass.reshape(truth.shape)


def _rgb(occupancy: np.ndarray, glass: np.ndarray) -> np.ndarray:
    img = np.full(occupancy.shape + (3,), 160, np.uint8)  # unknown grey
    img[occupancy == 0] = 255
    img[occupancy == 100] = 0
    img[glass & (occupancy == 100)] = (40, 90, 255)
    return img[::-1]  # north up


def map_figure(scene_rows: list[dict], path: Path, lighting: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = scene_rows[0]["truth"]
    panels = [("ground truth", _rgb(truth.occupancy(), truth.glass_mask()))]
    for method in FIGURE_METHODS:
        for r in scene_rows:
            if r["method"] == method and r["lighting"] in ("any", lighting):
                occ, glass = _on_truth(r["map"], truth)
                recall = "-" if math.isnan(r["glass_recall"]) else f"{r['glass_recall']:.0%}"
                panels.append((f"{LABELS[method]}\nglass {recall}", _rgb(occ, glass)))
                break
    fig, axes = plt.subplots(1, len(panels), figsize=(3.0 * len(panels), 3.4), squeeze=False)
    for ax, (title, img) in zip(axes[0], panels):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.suptitle(f"{scene_rows[0]['scene']} ({lighting}): black obstacle, blue glass, white free, grey unknown",
                 fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def stage_figure(rows: list[dict], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = ("validate", "radar", "prior", "segment", "glass_points", "tracking", "scan", "grid")
    methods = [m for m in ("depth_only", "prior", "prior_tracker", "model", "model_tracker")
               if any(r["method"] == m for r in rows)]
    med = {m: [float(np.median([r["timing_ms"].get(s, 0.0) for r in rows if r["method"] == m])) for s in stages]
           for m in methods}
    fig, ax = plt.subplots(figsize=(7, 3.2))
    left = np.zeros(len(methods))
    for k, stage in enumerate(stages):
        widths = np.array([med[m][k] for m in methods])
        ax.barh([LABELS[m] for m in methods], widths, left=left, label=stage)
        left += widths
    ax.set_xlabel("ms per frame (median over scenes and lightings)")
    ax.legend(fontsize=7, ncol=4, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _pct(x: float) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f}"


def maps_markdown(result: dict, command: str, machine: str, figure_link_prefix: str = "figures/") -> str:
    rows = result["rows"]
    lines = ["## Map quality: glassnav against the depth-only grid and OctoMap", "", f"Command: `{command}`  ",
             f"Machine: {machine}  ", f"Date: {datetime.date.today().isoformat()}", "",
             ("Every built-in scene" if result.get("scenes") is None else "Each of the scenes "
              + ", ".join(f"`{n}`" for n in result["scenes"]))
             + f", rendered at {result['size']} along its trajectory"
             + (f" ({result['max_frames']} frames spread along it)" if result.get("max_frames") else "")
             + "; the depth-only grid, "
             "OctoMap, the radar prior, the prior with the tracker, the segmenter "
             f"({result['weights'] or 'no shipped weights'}) and the segmenter with the tracker, all on the "
             "same frames. Depth and radar do not depend on the lighting in the simulator, so the first four "
             "are run once per scene (lighting `any`); the segmenter sees the RGB of each lighting. Definitions "
             "(observable cells, tolerances) are in `glassnav/evaluation.py`; all numbers in percent.", ""]
    lines += _summary(rows)
    lines += ["", "| scene | lighting | method | glass recall | opaque recall | false obstacles | IoU | unknown |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['lighting']} | {LABELS[r['method']]} | {_pct(r['glass_recall'])} | "
                     f"{_pct(r['opaque_recall'])} | {_pct(r['false_obstacles'])} | {_pct(r['iou'])} | "
                     f"{_pct(r['unknown'])} |")
    figs = result.get("figures", {})
    if figs:
        lines += ["", "Maps (ground truth, then " + ", ".join(LABELS[m] for m in FIGURE_METHODS)
                  + "; the scene's own lighting where it ran, else the first one run, named in each title):", ""]
        for name, path in figs.items():
            if name != "stages":
                lines.append(f"![{name}]({figure_link_prefix}{Path(path).name})")
        if "stages" in figs:
            lines += ["", f"Per-stage time of the update at {result['size']}:", "",
                      f"![stage times]({figure_link_prefix}{Path(figs['stages']).name})"]
    return "\n".join(lines + [""])


def _summary(rows: list[dict]) -> list[str]:
    """Means over every scene (and lighting) per method, and the goals."""
    lines = ["| method | glass recall | opaque recall | false obstacles | IoU | unknown | rows |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    means = {}
    for method in METHODS:
        sel = [r for r in rows if r["method"] == method]
        if not sel:
            continue
        m = {k: float(np.nanmean([r[k] for r in sel])) for k in ("glass_recall", "opaque_recall", "false_obstacles",
                                                                  "iou", "unknown")}
        means[method] = m
        lines.append(f"| {LABELS[method]} | {_pct(m['glass_recall'])} | {_pct(m['opaque_recall'])} | "
                     f"{_pct(m['false_obstacles'])} | {_pct(m['iou'])} | {_pct(m['unknown'])} | {len(sel)} |")
    best = means.get("model_tracker")
    base = means.get("depth_only")
    if best and base:
        ok_glass = _verdict(best["glass_recall"] >= 0.95, best["glass_recall"])
        ok_opaque = _verdict(best["opaque_recall"] >= base["opaque_recall"] - 0.01,
                             best["opaque_recall"], base["opaque_recall"])
        ok_false = _verdict(best["false_obstacles"] - base["false_obstacles"] <= 0.02,
                            best["false_obstacles"], base["false_obstacles"])
        lines += ["", "Goals for the segmenter + tracker (means above): glass recall 95 % or more "
                  f"({ok_glass}), opaque recall within 1 point of the depth-only grid ({ok_opaque}), at most 2 "
                  f"points more false obstacles than the depth-only grid ({ok_false})."]
    return lines


def _verdict(met: bool, *figures: float) -> str:
    """'met' / 'NOT met', or 'n/a' where a figure it rests on is NaN (nothing to count, e.g. no glass)."""
    return "n/a" if any(math.isnan(x) for x in figures) else "met" if met else "NOT met"
