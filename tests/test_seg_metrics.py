"""Segmentation metrics on hand-made 4 x 4 masks with numbers worked out by hand."""

import math

import numpy as np
import pytest
import torch

from glassnav.model.seg_metrics import DEFINITIONS, SegMetrics


def _cols(*cols: int, value: float = 1.0, rest: float = 0.0) -> np.ndarray:
    m = np.full((4, 4), rest, dtype=np.float32)
    m[:, list(cols)] = value
    return m


def _metrics(pairs) -> dict:
    acc = SegMetrics()
    for prob, gt in pairs:
        acc.update(torch.as_tensor(prob)[None, None], torch.as_tensor(gt)[None, None])
    return acc.compute()


def test_perfect_prediction():
    gt = _cols(0, 1)
    m = _metrics([(gt, gt)])
    assert (m["iou"], m["miou"], m["f1"], m["fbeta"]) == (1.0, 1.0, 1.0, 1.0)
    assert (m["mae"], m["ber"], m["ber_x100"]) == (0.0, 0.0, 0.0)
    assert (m["tp"], m["fp"], m["fn"], m["tn"], m["n_images"]) == (8, 0, 0, 8, 1)


def test_inverted_prediction_is_worst():
    gt = _cols(0, 1)
    m = _metrics([(1.0 - gt, gt)])
    assert (m["iou"], m["f1"], m["fbeta"], m["mae"], m["ber"], m["ber_x100"]) == (0.0, 0.0, 0.0, 1.0, 1.0, 100.0)


def test_half_of_the_glass_found():
    # glass in columns 0-1 (8 px); predicted glass (p = 0.7) in column 1 only, p = 0.2 elsewhere:
    # TP 4, FP 0, FN 4, TN 8 -> IoU 1/2, P 1, R 1/2, TNR 1
    gt, prob = _cols(0, 1), _cols(1, value=0.7, rest=0.2)
    m = _metrics([(prob, gt)])
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (4, 0, 4, 8)
    assert m["iou"] == pytest.approx(0.5) and m["miou"] == pytest.approx(0.5)
    assert m["f1"] == pytest.approx(2 / 3)                      # 2 * 1 * 0.5 / 1.5
    assert m["fbeta"] == pytest.approx(1.3 * 0.5 / (0.3 + 0.5))  # 0.8125
    assert m["ber"] == pytest.approx(0.25) and m["ber_x100"] == pytest.approx(25.0)
    # |p - g|: column 1 glass 0.3 (x4), column 0 glass 0.8 (x4), background 0.2 (x8) -> 6 / 16
    assert m["mae"] == pytest.approx(0.375)


def test_fbeta_weights_precision():
    # predicted columns 0-2 for glass in 0-1: TP 8, FP 4 -> P 2/3, R 1; beta^2 = 0.3 favours precision
    m = _metrics([(_cols(0, 1, 2), _cols(0, 1))])
    p, r = 2 / 3, 1.0
    assert m["fbeta"] == pytest.approx(1.3 * p * r / (0.3 * p + r))   # 0.722...
    assert m["f1"] == pytest.approx(0.8)
    assert m["fbeta"] < m["f1"]


def test_dataset_level_differs_from_per_image():
    # image A: half the glass found (above); image B: no glass, none predicted (IoU 1 by convention);
    # image C: all glass, none predicted
    a = (_cols(1), _cols(0, 1))
    b = (np.zeros((4, 4), np.float32), np.zeros((4, 4), np.float32))
    c = (np.zeros((4, 4), np.float32), np.ones((4, 4), np.float32))
    m = _metrics([a, b, c])
    assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (4, 0, 20, 24)
    assert m["iou"] == pytest.approx(4 / 24)
    assert m["miou"] == pytest.approx((0.5 + 1.0 + 0.0) / 3)
    assert m["f1"] == pytest.approx(2 * 4 / (2 * 4 + 20))
    assert m["fbeta"] == pytest.approx((0.8125 + 1.0 + 0.0) / 3)
    # dataset BER: TPR 4/24, TNR 1; per image: 0.25, 0 (nothing to miss), 0.5 (TPR 0, TNR 1)
    assert m["ber"] == pytest.approx(1 - 0.5 * (4 / 24 + 1))
    assert m["ber_x100"] == pytest.approx(100 * (0.25 + 0.0 + 0.5) / 3)
    assert m["mae"] == pytest.approx((0.25 + 0.0 + 1.0) / 3)


def test_batches_and_merged_states_equal_one_pass():
    rng = np.random.default_rng(0)
    prob = torch.from_numpy(rng.random((6, 1, 8, 8)))
    gt = torch.from_numpy((rng.random((6, 1, 8, 8)) > 0.6).astype(np.float32))
    whole = SegMetrics()
    whole.update(prob, gt)
    parts = [SegMetrics(), SegMetrics()]
    parts[0].update(prob[:2], gt[:2])
    parts[0].update(prob[2:4], gt[2:4])
    parts[1].update(prob[4:], gt[4:])
    merged = SegMetrics()
    for p in parts:
        merged.add_state(p.state())
    a, b = whole.compute(), merged.compute()
    assert a.keys() == b.keys() and len(merged) == 6
    for key in a:
        assert a[key] == pytest.approx(b[key], abs=1e-12)


def test_empty_accumulator_and_shape_check():
    m = SegMetrics().compute()
    assert m["n_images"] == 0 and m["tp"] == 0
    # nothing measured: every metric NaN, not the perfect score empty pixel counts would give
    for key in ("iou", "miou", "mae", "f1", "fbeta", "ber", "ber_x100", "precision", "recall"):
        assert math.isnan(m[key]), key
    with pytest.raises(ValueError):
        SegMetrics().update(torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 5))


def test_every_reported_metric_is_defined():
    assert set(DEFINITIONS) == {"iou", "miou", "mae", "f1", "fbeta", "ber", "ber_x100"}


def test_threshold_beta2_and_a_single_image():
    """prob 0.5 is glass at threshold 0.5 (>=), not at 0.6; beta^2 weights precision; an (H, W)
    image counts as a batch of one."""
    prob = torch.tensor([[0.5, 0.5], [0.0, 0.0]])
    gt = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # one hit, one false glass, one miss
    at_half, at_six = SegMetrics(threshold=0.5), SegMetrics(threshold=0.6)
    at_half.update(prob, gt)  # the (H, W) form: one image, not two of a row each
    at_six.update(prob[None], gt[None])
    assert at_half.compute()["iou"] == pytest.approx(1 / 3) and at_half.compute()["miou"] == pytest.approx(1 / 3)
    assert at_six.compute()["iou"] == 0.0
    gt = gt.reshape(1, 4)
    skewed = torch.tensor([[0.9, 0.0, 0.0, 0.0]])  # precision 1, recall 1/2
    for beta2, expected in ((0.3, 1.3 * 0.5 / (0.3 + 0.5)), (1.0, 2 * 0.5 / 1.5)):
        m = SegMetrics(beta2=beta2)
        m.update(skewed, gt)
        assert m.compute()["fbeta"] == pytest.approx(expected)
