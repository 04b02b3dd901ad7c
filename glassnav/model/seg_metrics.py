"""Binary glass-segmentation metrics, accumulated batch by batch.

A prediction is a glass probability p in [0, 1] per pixel (the sigmoid of the logit, or the radar
prior itself for the overlay baseline); it counts as glass where p >= ``threshold`` (0.5). Ground
truth g is 0/1. TP, FP, FN, TN are pixel counts. Two families of numbers are kept apart, because
papers mix them:

Dataset-level (the GlassFormer reference code; counts summed over all images first):
- ``iou``   = TP / (TP + FP + FN)                      (the paper's "mIoU" column)
- ``f1``    = 2 P R / (P + R), P = TP / (TP + FP), R = TP / (TP + FN)   (the paper's "F-measure")
- ``ber``   = 1 - (TPR + TNR) / 2, TPR = TP / (TP + FN), TNR = TN / (TN + FP)   (the paper's "BER")

Per image, then averaged over images (the glass-segmentation literature):
- ``miou``  = mean of TP / (TP + FP + FN)
- ``mae``   = mean of mean |p - g| (on the probability, not thresholded; the paper's "MAE")
- ``fbeta`` = mean of (1 + b2) P R / (b2 P + R), b2 = beta^2 = 0.3, at the fixed threshold 0.5
  (not the adaptive or maximum-over-thresholds F-beta some papers report)
- ``ber_x100`` = mean of 100 * (1 - (TPR + TNR) / 2)

Empty denominators: a ratio whose denominator is 0 has nothing to get wrong and counts as 1 (so an
image without glass predicted without glass has IoU 1, precision = recall = 1, TPR 1). F-measures with
P + R = 0 are 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

BETA2 = 0.3

DEFINITIONS = {
    "iou": "dataset-level IoU = TP / (TP + FP + FN), pixel counts summed over all images (as the reference code; the paper's mIoU)",
    "miou": "per-image IoU TP / (TP + FP + FN), averaged over images",
    "mae": "per-image mean |p - g| of the glass probability p (sigmoid of the logit; the mask itself for the radar overlay), averaged over images",
    "f1": "dataset-level F1 = 2PR / (P + R), P = TP / (TP + FP), R = TP / (TP + FN) over all pixels (as the reference; the paper's F-measure)",
    "fbeta": "per-image F-beta = (1 + b2) P R / (b2 P + R), b2 = 0.3, at the fixed threshold 0.5, averaged over images (glass-segmentation literature)",
    "ber": "dataset-level BER = 1 - (TPR + TNR) / 2 over all pixels (as the reference; the paper's BER)",
    "ber_x100": "per-image BER x 100 = 100 (1 - (TPR + TNR) / 2), averaged over images (literature)",
}


def _ratio(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    """num / den, 1 where den is 0 (nothing to get wrong)."""
    return torch.where(den > 0, num / den.clamp(min=1), torch.ones_like(num))


def _f_measure(precision: torch.Tensor, recall: torch.Tensor, beta2: float) -> torch.Tensor:
    den = beta2 * precision + recall
    return torch.where(den > 0, (1 + beta2) * precision * recall / den.clamp(min=1e-12), torch.zeros_like(den))


def confusion(prob: torch.Tensor, gt: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """Per-image counts (B, 4) float64: TP, FP, FN, TN; ``prob``, ``gt`` (B, ...) of the same shape."""
    pred = prob.reshape(prob.shape[0], -1) >= threshold
    g = gt.reshape(gt.shape[0], -1) > 0.5
    tp = (pred & g).sum(1)
    fp = (pred & ~g).sum(1)
    fn = (~pred & g).sum(1)
    tn = (~pred & ~g).sum(1)
    return torch.stack([tp, fp, fn, tn], dim=1).double()


def rates(counts: torch.Tensor, beta2: float = BETA2) -> dict[str, torch.Tensor]:
    """IoU, F1, F-beta, BER from counts (..., 4) = TP, FP, FN, TN, with the conventions of the module."""
    tp, fp, fn, tn = counts.unbind(-1)
    precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    tnr = _ratio(tn, tn + fp)
    return {"iou": _ratio(tp, tp + fp + fn), "f1": _f_measure(precision, recall, 1.0),
            "fbeta": _f_measure(precision, recall, beta2), "ber": 1.0 - 0.5 * (recall + tnr),
            "precision": precision, "recall": recall}


class SegMetrics:
    """Accumulates the module's metrics over batches. All state is a float64 vector of sums, so ranks
    of a distributed run can add theirs (``state`` / ``add_state``) and get exactly the single-process
    numbers."""

    # state layout: TP, FP, FN, TN (dataset sums), then sums over images of iou, mae, fbeta, ber, and n
    _N = 9

    def __init__(self, threshold: float = 0.5, beta2: float = BETA2):
        self.threshold = float(threshold)
        self.beta2 = float(beta2)
        self._state = torch.zeros(self._N, dtype=torch.float64)

    @torch.no_grad()
    def update(self, prob: torch.Tensor | np.ndarray, gt: torch.Tensor | np.ndarray) -> None:
        """Add a batch: ``prob`` glass probabilities in [0, 1] and ``gt`` 0/1, both (B, 1, H, W) or
        (B, H, W) (a single (H, W) image is taken as a batch of one)."""
        prob = torch.as_tensor(prob).detach().cpu().double()
        gt = torch.as_tensor(gt).detach().cpu().double()
        if prob.shape != gt.shape:
            raise ValueError(f"prob {tuple(prob.shape)} and gt {tuple(gt.shape)} must have the same shape")
        if prob.ndim == 2:
            prob, gt = prob[None], gt[None]
        counts = confusion(prob, gt, self.threshold)
        per_image = rates(counts, self.beta2)
        mae = (prob - gt).abs().reshape(prob.shape[0], -1).mean(1)
        self._state[:4] += counts.sum(0)
        self._state[4] += per_image["iou"].sum()
        self._state[5] += mae.sum()
        self._state[6] += per_image["fbeta"].sum()
        self._state[7] += per_image["ber"].sum()
        self._state[8] += prob.shape[0]

    def state(self) -> torch.Tensor:
        return self._state.clone()

    def add_state(self, state: torch.Tensor) -> None:
        self._state += state.to(torch.float64).cpu()

    def __len__(self) -> int:
        return int(self._state[8])

    def compute(self) -> dict[str, Any]:
        """The metrics as floats (see the module docstring), plus the pixel counts and ``n_images``."""
        n = float(self._state[8])
        dataset = rates(self._state[:4], self.beta2)
        # no image: every metric NaN (nothing was measured), not the 1.0 empty counts would give
        rate = (lambda key: float(dataset[key])) if n else (lambda key: float("nan"))
        mean = (lambda i: float(self._state[i]) / n) if n else (lambda i: float("nan"))
        tp, fp, fn, tn = (int(v) for v in self._state[:4])
        return {"iou": rate("iou"), "miou": mean(4), "mae": mean(5), "f1": rate("f1"),
                "fbeta": mean(6), "ber": rate("ber"), "ber_x100": 100.0 * mean(7),
                "precision": rate("precision"), "recall": rate("recall"),
                "tp": tp, "fp": fp, "fn": fn, "tn": tn, "n_images": int(n)}
