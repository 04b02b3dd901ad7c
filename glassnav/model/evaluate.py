"""``glassnav evaluate DATA_ROOT``: the paper's table (IoU, MAE, F-measure, BER) for models and the
radar-overlay baseline on the test split, for all test frames ("mixed") and the low-light subset
(manifest lighting ``dim`` or ``dark``).

Each model sees its input as its card says (colour order, scale, mean/std, ``input_size`` [H, W], the
size it was trained at), the frame fitted to it as the nav loop's segmenter fits it (its aspect ratio
kept, or letterboxed for the original weights, the padding cut off the logits); its logits are
resized back to the label size (bilinear, align_corners=False) before the sigmoid and the metrics, so every model is scored on the same full-resolution labels.
``radar_overlay`` takes the radar prior mask itself as the glass probability (the paper's baseline).
Writes OUT/results.md (table + metric definitions + the setup) and OUT/results.json.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from glassnav.config import non_negative_int, positive_int
from glassnav.errors import ConfigError, GlassnavError, InputError
from glassnav.exports import write_json
from glassnav.model.data import LOW_LIGHT, list_frames, normalise_rgb, read_frame, read_manifest, resize_mask, resize_rgb
from glassnav.model.seg_metrics import DEFINITIONS, SegMetrics
from glassnav.segmenter import network_view
from glassnav.sim.scene import LIGHTING

RADAR_OVERLAY = "radar_overlay"
#: Subsets of the test split: name -> the manifest lightings it keeps (None: every frame); each
#: lighting's name is a subset too (``dark``: the dark frames only).
SUBSETS: dict[str, tuple[str, ...] | None] = {"mixed": None, "low_light": LOW_LIGHT, **{x: (x,) for x in LIGHTING}}
#: Subsets by what the radar prior says on each frame, from the masks themselves: it overlaps the
#: glass, it is all off the glass (a false echo), or it is empty. ``A:B`` is the frames in both.
PRIOR_SUBSETS = ("prior_on_glass", "false_prior", "no_prior")
SHIPPED = ("glassformer_b0_fast", "segformer_rgb_b0_fast")
COLUMNS = (("iou", "IoU"), ("miou", "mIoU/img"), ("mae", "MAE"), ("f1", "F1"), ("fbeta", "F-beta 0.3"),
           ("ber", "BER"), ("ber_x100", "BER x100/img"))


def default_models(models_dir: str | os.PathLike | None = None) -> dict[str, Any]:
    """The shipped models found in ``models_dir`` (default: the repository's models/ or
    $GLASSNAV_MODELS), then the radar overlay."""
    if models_dir is None:
        from glassnav.segmenter import models_dir as shipped_dir

        models_dir = shipped_dir()
    found: dict[str, Any] = {}
    for name in SHIPPED:
        path = Path(models_dir) / f"{name}.safetensors"
        if path.is_file():
            found[name] = str(path)
    found[RADAR_OVERLAY] = RADAR_OVERLAY
    return found


def _resolve(spec: Any) -> tuple[nn.Module | None, dict[str, Any], str]:
    """(model or None for the overlay, card, description) for a path, a module or 'radar_overlay'."""
    if isinstance(spec, str) and spec == RADAR_OVERLAY:
        return None, {}, RADAR_OVERLAY
    if isinstance(spec, nn.Module):
        card = getattr(spec, "card", None) or getattr(spec, "default_card", None)
        if not card or "input_size" not in card:
            raise InputError(f"{type(spec).__name__}: a module to evaluate needs a card (default_card) with input_size")
        return spec, dict(card), f"<{type(spec).__name__} {card.get('variant', '')}>"
    if isinstance(spec, (str, os.PathLike)):
        from glassnav.model import load_card, load_model

        path = Path(spec)
        if not path.exists():
            raise InputError(f"{path}: no such model file")
        model = load_model(path)
        card = load_card(path, missing_ok=True)  # a malformed card is an error, not the default's
        if card is None:
            card = dict(getattr(model, "default_card", {}) or {})
        return model, dict(card), str(path)
    raise InputError(f"model: expected a path, an nn.Module or {RADAR_OVERLAY!r}, got {type(spec).__name__}")


def _runs(batch: list[tuple[np.ndarray, ...]]) -> list[tuple[int, int]]:
    """[start, end) runs of consecutive frames of one image size, so each run stacks into a tensor."""
    runs, start = [], 0
    for i in range(1, len(batch) + 1):
        if i == len(batch) or batch[i][0].shape != batch[start][0].shape:
            runs.append((start, i))
            start = i
    return runs


@torch.no_grad()
def _probabilities(model: nn.Module, card: dict[str, Any], rgb: list[np.ndarray], radar: list[np.ndarray],
                   device: torch.device) -> torch.Tensor:
    """(B, H, W) glass probability at the label size for a run of same-size frames."""
    view = network_view(rgb[0].shape[0], rgb[0].shape[1], card)
    x = np.stack([normalise_rgb(view.place(im, resize_rgb).astype(np.float32) / 255.0, card) for im in rgb])
    m = np.stack([view.place(r, resize_mask) for r in radar]).astype(np.float32)[:, None]
    logits = view.crop(model(torch.from_numpy(x).to(device), torch.from_numpy(m).to(device)).float())
    logits = F.interpolate(logits, size=rgb[0].shape[:2], mode="bilinear", align_corners=False)
    return torch.sigmoid(logits)[:, 0].cpu()


def evaluate(data_root: str | os.PathLike, models: dict[str, Any] | None = None,
             splits: tuple[str, ...] | list[str] = ("mixed", "low_light"), out: str | os.PathLike | None = None,
             data_split: str = "test", batch_size: int = 8, device: str = "auto", threads: int = 0,
             progress: bool = False, thresholds: tuple[float, ...] = (),
             empty_prior: bool = False) -> dict[str, Any]:
    """Metrics of every model on every subset of ``data_split``.

    ``models``: name -> a model file, an ``nn.Module`` with a ``default_card``, or ``'radar_overlay'``
    (default: :func:`default_models`). ``splits``: subsets of the test split, ``'mixed'`` (all frames)
    and / or ``'low_light'`` (manifest lighting dim or dark; empty without a manifest), or one
    lighting's name (``'dark'``). ``thresholds``: also count pixels at these probability
    thresholds (``"sweep"``: subset -> model -> threshold -> precision, recall, IoU, F2), to pick
    the threshold for the nav loop, where a missed glass pixel (the camera then clears the cell)
    costs more than a false one. ``empty_prior``: the models get an empty radar prior (an ablation:
    how much of their score is the radar's); the radar overlay keeps the real one.
    Returns ``{"metrics": {subset: {model: {...}}}, "frames": {subset: n}, "table": markdown,
    "definitions", "setup"}``; with ``out`` also writes out/results.md and out/results.json."""
    root = Path(data_root)
    parts = {s: s.split(":") for s in splits}
    unknown = [s for s in splits if any(p not in SUBSETS and p not in PRIOR_SUBSETS for p in parts[s])]
    if unknown:
        raise ConfigError(f"evaluate: unknown subset(s) {unknown}; known: {sorted(SUBSETS) + list(PRIOR_SUBSETS)}, "
                          "or two joined by ':'")
    models = dict(models) if models else default_models()
    if not models:
        raise ConfigError("evaluate: no models")
    if threads:
        torch.set_num_threads(threads)
    dev = torch.device("cuda" if device == "cuda" or (device == "auto" and torch.cuda.is_available()) else "cpu")

    manifest = read_manifest(root)
    names = list_frames(root, data_split, manifest=manifest)
    if not names:
        raise InputError(f"{root}: no frames in {data_split}/ (images + radar_mask + gt_masks)")
    lighting = {r["file"]: r.get("lighting") for r in (manifest or {}).get("frames", [])
                if r.get("split") == data_split}
    members = {s: np.array([all(p in PRIOR_SUBSETS or SUBSETS[p] is None or lighting.get(n) in SUBSETS[p]
                                for p in parts[s]) for n in names]) for s in splits}
    by_prior = {s: [p for p in parts[s] if p in PRIOR_SUBSETS] for s in splits}  # known once the masks are read

    resolved = {name: _resolve(spec) for name, spec in models.items()}
    for model, _, _ in resolved.values():
        if model is not None:
            model.to(dev).eval()
    metrics = {s: {name: SegMetrics() for name in models} for s in splits}
    sweep = {s: {name: np.zeros((len(thresholds), 3), np.int64) for name in models} for s in splits}  # tp fp fn

    from tqdm import tqdm

    for first in tqdm(range(0, len(names), batch_size), unit="batch", disable=not progress):
        batch = [read_frame(root, data_split, n) for n in names[first:first + batch_size]]
        for start, end in _runs(batch):
            rgb, radar, gt = (list(v) for v in zip(*batch[start:end]))
            if any(by_prior.values()):
                category = np.array([prior_category(r, g) for r, g in zip(radar, gt)])
                for s, wanted in by_prior.items():
                    for p in wanted:
                        members[s][first + start:first + end] &= category == p
            gt_t = torch.from_numpy(np.stack(gt).astype(np.float32))
            model_radar = [np.zeros_like(r) for r in radar] if empty_prior else radar
            for name, (model, card, _) in resolved.items():
                prob = (torch.from_numpy(np.stack(radar).astype(np.float32)) if model is None
                        else _probabilities(model, card, rgb, model_radar, dev))
                for s in splits:
                    keep = torch.from_numpy(members[s][first + start:first + end])
                    if keep.any():
                        metrics[s][name].update(prob[keep], gt_t[keep])
                        truth = gt_t[keep] > 0.5
                        for k, t in enumerate(thresholds):
                            pred = prob[keep] >= t
                            sweep[s][name][k] += [int((pred & truth).sum()), int((pred & ~truth).sum()),
                                                  int((~pred & truth).sum())]

    results = {s: {name: m.compute() for name, m in per.items()} for s, per in metrics.items()}
    counts = {s: int(members[s].sum()) for s in splits}
    setup = {"data_root": str(root.resolve()), "data_split": data_split, "manifest": manifest is not None,
             "threshold": 0.5, "beta2": 0.3, "device": str(dev), "torch": torch.__version__,
             "empty_prior": bool(empty_prior),
             "models": {name: {"source": desc, "card": _plain(card)} for name, (_, card, desc) in resolved.items()}}
    report = {"metrics": results, "frames": counts, "definitions": DEFINITIONS, "setup": setup}
    if thresholds:
        report["sweep"] = {s: {name: {f"{t:g}": _sweep_row(c) for t, c in zip(thresholds, per[name])}
                               for name in per} for s, per in sweep.items()}
    report["table"] = markdown_table(results, counts)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.md").write_text(markdown_report(report))
        write_json(out / "results.json", report, default=str)
    return report


def prior_category(radar: np.ndarray, gt: np.ndarray) -> str:
    """One of PRIOR_SUBSETS for a frame's radar prior and ground-truth masks."""
    prior = radar > 0
    if not prior.any():
        return "no_prior"
    return "prior_on_glass" if (prior & (gt > 0)).any() else "false_prior"


def _sweep_row(counts: np.ndarray) -> dict[str, float]:
    tp, fp, fn = (float(v) for v in counts)
    p, r = tp / max(tp + fp, 1.0), tp / max(tp + fn, 1.0)
    return {"precision": p, "recall": r, "iou": tp / max(tp + fp + fn, 1.0),
            "f2": 5 * p * r / max(4 * p + r, 1e-12)}


def _plain(card: dict[str, Any]) -> dict[str, Any]:
    """The card without its (long) training record, for the report."""
    return {k: v for k, v in card.items() if k != "training"}


def markdown_table(results: dict[str, dict[str, dict[str, Any]]], counts: dict[str, int]) -> str:
    """One row per (subset, model); subsets without frames are left out."""
    head = "| subset | model | frames | " + " | ".join(label for _, label in COLUMNS) + " |"
    lines = [head, "| " + " | ".join(["---"] * (3 + len(COLUMNS))) + " |"]
    for subset, per_model in results.items():
        if counts.get(subset, 0) == 0:
            continue
        for name, m in per_model.items():
            cells = [f"{m[key]:.2f}" if key == "ber_x100" else f"{m[key]:.4f}" for key, _ in COLUMNS]
            lines.append(f"| {subset} | {name} | {m['n_images']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def markdown_report(report: dict[str, Any]) -> str:
    setup = report["setup"]
    parts = [f"# Glass segmentation: {setup['data_root']} ({setup['data_split']} split)", "", report["table"],
             "Definitions (threshold 0.5 on the glass probability; TP, FP, FN, TN are pixel counts):", ""]
    parts += [f"- {label}: {DEFINITIONS[key]}" for key, label in COLUMNS]
    parts += ["- mixed: every test frame; low_light: frames whose manifest lighting is dim or dark; a lighting's "
              "name: that lighting's frames; prior_on_glass / false_prior / no_prior: frames whose radar prior "
              "overlaps the glass / lies all off it / is empty; A:B: frames in both", "",
              "The paper's columns: mIoU = IoU here, F-measure = F1, BER = BER (dataset-level, as the reference "
              "code computes them); F-beta 0.3 and BER x100/img are the per-image literature versions.", "",
              "Models:", ""]
    if setup.get("empty_prior"):
        parts[-2:-2] = ["The models were given an EMPTY radar prior (an ablation); the radar overlay the real one.", ""]
    for name, m in setup["models"].items():
        card = m["card"]
        detail = (f"input {card.get('input_size')} (H, W), {card.get('rgb_order')}, scale {card.get('scale')}, "
                  f"mean {card.get('mean')}, std {card.get('std')}, radar {card.get('radar')}") if card else \
            "the radar prior mask as the prediction"
        parts.append(f"- {name}: {m['source']}: {detail}")
    empty = [s for s, n in report["frames"].items() if n == 0]
    if empty:
        parts += ["", f"No frames in subset(s) {empty} (a low-light subset needs manifest.json lighting tags)."]
    return "\n".join(parts) + "\n"


# --- command line ------------------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``glassnav evaluate``."""
    p = parser
    p.add_argument("data_root", help="dataset folder in the reference layout (with manifest.json for low light)")
    p.add_argument("--model", action="append", default=None, metavar="NAME=PATH",
                   help=f"a model to score (repeatable); PATH alone names it by its file stem; "
                        f"{RADAR_OVERLAY!r} is the baseline (default: the shipped models and the overlay)")
    p.add_argument("--no-overlay", action="store_true", help=f"leave out {RADAR_OVERLAY} when --model is given")
    p.add_argument("--out", default="runs/evaluate", help="folder for results.md and results.json")
    p.add_argument("--split", default="test", choices=("train", "val", "test"), help="data split to score")
    p.add_argument("--subsets", default="mixed,low_light",
                   help="comma list of mixed, low_light, lighting names (daylight, ..., dark) and prior_on_glass, "
                        "false_prior, no_prior (what the radar prior says); A:B is the frames in both")
    p.add_argument("--batch-size", type=positive_int, default=8)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=non_negative_int, default=0, help="CPU threads (0: torch's default)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    p.add_argument("--empty-prior", action="store_true",
                   help="give the models an empty radar prior (how much of their score is the radar's)")
    p.add_argument("--thresholds", help="comma list of probability thresholds to sweep (precision, recall, "
                                        "IoU, F2 each), e.g. 0.2,0.3,0.4,0.5")


def models_from_args(specs: list[str] | None, overlay: bool = True) -> dict[str, Any]:
    if not specs:
        return default_models()
    models: dict[str, Any] = {}
    for spec in specs:
        if spec == RADAR_OVERLAY:
            models[RADAR_OVERLAY] = RADAR_OVERLAY
            continue
        name, sep, path = spec.partition("=")
        if not sep:
            name, path = Path(spec).stem, spec
        if not name or not path:
            raise ConfigError(f"--model: expected NAME=PATH, got {spec!r}")
        if name in models:
            raise ConfigError(f"--model: the name {name!r} is given twice ({models[name]}, {path}); name each once")
        models[name] = path
    if overlay:
        models.setdefault(RADAR_OVERLAY, RADAR_OVERLAY)
    return models


def _threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise ConfigError(f"--thresholds: expected probabilities in [0, 1], got {text.strip()!r}")
    return value


def run(args: argparse.Namespace) -> int:
    models = models_from_args(args.model, overlay=not args.no_overlay)
    subsets = tuple(s.strip() for s in args.subsets.split(",") if s.strip())
    thresholds = tuple(_threshold(t) for t in args.thresholds.split(",")) if args.thresholds else ()
    report = evaluate(args.data_root, models, subsets, out=args.out, data_split=args.split,
                      batch_size=args.batch_size, device=args.device, threads=args.threads,
                      progress=args.progress, thresholds=thresholds, empty_prior=args.empty_prior)
    print(report["table"], end="")
    for subset, per in report.get("sweep", {}).items():
        for name, rows in per.items():
            cells = "; ".join(f"{t}: P {r['precision']:.3f} R {r['recall']:.3f} IoU {r['iou']:.3f} F2 {r['f2']:.3f}"
                              for t, r in rows.items())
            print(f"{subset} {name} thresholds: {cells}")
    print(f"wrote {Path(args.out) / 'results.md'} and {Path(args.out) / 'results.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m glassnav.model.evaluate", description=__doc__.split("\n")[0])
    add_arguments(parser)
    try:
        return run(parser.parse_args(argv))
    except GlassnavError as exc:
        print(f"glassnav: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
