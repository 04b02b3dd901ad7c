"""Where segmentation models err: inside the radar beam or outside it, by what the prior says.

Takes a dataset written by ``glassnav simulate --dataset`` (its manifest holds each frame's d_r and
the config) and weights files. For every test frame it runs each model through
``glassnav.segmenter.Segmenter`` (threshold 0.5, as the evaluation tables) and counts true
positive, false positive and false negative pixels inside the radar's field of view at d_r
(``glassnav.prior.radar_roi``, the box the prior is built in) and outside it, per frame class:
``prior_on_glass``, ``false_prior`` (the prior lies all off the glass) and ``no_prior``, the last
split into frames with an echo (d_r found; what the camera sees in the beam explains it) and
frames without one.

A second table bounds what the radar can add: per model, its IoU over all frames, the share of
the glass pixels that lie in the beam, and the IoU it would reach if every pixel in the beam were
right and every pixel outside stayed as it is. A prior only covers the beam, so a fusion that
only corrects the beam cannot beat that bound. ``--subset`` keeps one lighting subset of
``glassnav evaluate`` (``low_light``, ``dark``, ...).

    python examples/beam_errors.py DATA --model gf=models/glassformer_b0_fast.safetensors \\
        --model rgb=models/segformer_rgb_b0_fast.safetensors
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from glassnav.config import CameraConfig, GlassnavConfig
from glassnav.model.data import read_frame, read_manifest
from glassnav.model.evaluate import SUBSETS, prior_category
from glassnav.prior import radar_roi
from glassnav.segmenter import Segmenter, SegmenterConfig


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("data_root")
    p.add_argument("--model", action="append", required=True, metavar="NAME=WEIGHTS")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--subset", default="mixed", choices=sorted(SUBSETS))
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    root = Path(args.data_root)
    manifest = read_manifest(root)
    if manifest is None or "config" not in manifest or "camera" not in manifest:
        raise SystemExit(f"{root}: no manifest.json with the config and camera (write it with glassnav simulate)")
    config = GlassnavConfig.from_dict(manifest["config"])
    camera = CameraConfig(**manifest["camera"])
    beamwidth_deg = config.prior.beamwidth_deg or config.radar.beamwidth_deg
    models = {}
    for spec in args.model:
        name, _, path = spec.partition("=")
        models[name] = Segmenter.from_file(path, SegmenterConfig("torch", args.threads, 0.5))
    counts: dict[tuple[str, str, str], np.ndarray] = {}  # (class, model, where) -> tp, fp, fn
    frames: dict[str, int] = {}
    lightings = SUBSETS[args.subset]
    for record in manifest["frames"]:
        if record["split"] != args.split or (lightings is not None and record.get("lighting") not in lightings):
            continue
        rgb, prior, gt = read_frame(root, args.split, record["file"])
        kind = prior_category(prior, gt)
        gt = gt > 0
        if kind == "no_prior":
            kind += ", no echo" if record.get("range_m") is None else ", echo"
        frames[kind] = frames.get(kind, 0) + 1
        beam = np.zeros_like(gt)
        roi = None if record.get("range_m") is None else radar_roi(
            camera, np.asarray(config.camera_from_radar), record["range_m"], beamwidth_deg, config.prior.mode)
        if roi is not None:
            u0, v0, u1, v1 = roi
            beam[v0:v1, u0:u1] = True
        for model_name, segmenter in models.items():
            mask = np.asarray(segmenter(rgb, prior), bool)
            for where, inside in (("beam", beam), ("outside", ~beam)):
                c = counts.setdefault((kind, model_name, where), np.zeros(3, np.int64))
                c += [(mask & gt & inside).sum(), (mask & ~gt & inside).sum(), (~mask & gt & inside).sum()]
    rows = []
    print("| frames | n | model | where | glass px | true pos | false pos | false neg | IoU |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for (kind, model_name, where), (tp, fp, fn) in sorted(counts.items()):
        row = {"frames": kind, "n": frames[kind], "model": model_name, "where": where, "glass_px": int(tp + fn),
               "tp": int(tp), "fp": int(fp), "fn": int(fn), "iou": tp / max(tp + fp + fn, 1)}
        rows.append(row)
        print(f"| {kind} | {row['n']} | {model_name} | {where} | {row['glass_px']} | {tp} | {fp} | {fn} | {row['iou']:.3f} |")
    print("\n| model | IoU | glass px in the beam | IoU with a perfect beam |")
    print("| --- | --- | --- | --- |")
    for model_name, b in beam_bounds(rows).items():
        print(f"| {model_name} | {b['iou']:.3f} | {b['beam_share']:.1%} | {b['perfect_beam_iou']:.3f} |")
    return rows


def beam_bounds(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Per model: IoU over every frame of ``rows``, the share of glass pixels in the beam, and the
    IoU with every beam pixel right (beam: TP = glass, no FP or FN; outside unchanged)."""
    out = {}
    for model_name in dict.fromkeys(r["model"] for r in rows):
        mine = [r for r in rows if r["model"] == model_name]
        tp, fp, fn = (sum(r[k] for r in mine) for k in ("tp", "fp", "fn"))
        beam_glass = sum(r["glass_px"] for r in mine if r["where"] == "beam")
        tp_o, fp_o, fn_o = (sum(r[k] for r in mine if r["where"] == "outside") for k in ("tp", "fp", "fn"))
        out[model_name] = {"iou": tp / max(tp + fp + fn, 1), "beam_share": beam_glass / max(tp + fn, 1),
                           "perfect_beam_iou": (tp_o + beam_glass) / max(tp_o + fp_o + fn_o + beam_glass, 1)}
    return out


if __name__ == "__main__":
    main()
