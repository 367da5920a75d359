"""Metrics against hand-computed cases and against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import (
    adjusted_mutual_info_score,
    adjusted_rand_score,
    normalized_mutual_info_score,
)

from model.metrics import MetricsError, evaluate, iou_matrix, mean_metrics


def test_hand_computed_case_with_unannotated_points() -> None:
    gt = np.array([1, 1, 1, 1, 2, 2, 2, 2, 0, 0])
    pred = np.array([0, 0, 0, 1, 1, 1, 1, 1, 5, 5])
    m = evaluate(pred, gt)
    # IoU(gt1, p0) = 3/4, IoU(gt2, p1) = 4/5; label 5 lies only on unannotated points.
    assert m["precision"] == 1.0 and m["recall"] == 1.0
    assert m["miou"] == pytest.approx((0.75 + 0.8) / 2)
    assert m["instances_true"] == 2 and m["instances_pred"] == 2


def test_iou_of_exactly_one_half_is_not_a_match() -> None:
    gt = np.array([1, 1, 1, 1, 2, 2, 2, 2])
    pred = np.array([0, 0, 0, 0, 1, 1, 2, 2])
    m = evaluate(pred, gt)
    assert m["precision"] == pytest.approx(1 / 3)
    assert m["recall"] == pytest.approx(1 / 2)
    assert m["miou"] == pytest.approx(0.75)


def test_permuted_perfect_labels_score_one() -> None:
    gt = np.repeat(np.arange(1, 6), 20)
    pred = (gt * 7) % 5 + 100
    m = evaluate(pred, gt)
    for key in ("ari", "ami", "nmi", "precision", "recall", "miou"):
        assert m[key] == pytest.approx(1.0)


def test_partition_scores_equal_scikit_learn_on_annotated_points() -> None:
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 12, size=5_000)
    pred = np.where(rng.random(5_000) < 0.7, gt, rng.integers(0, 30, size=5_000))
    m = evaluate(pred, gt)
    keep = gt != 0
    assert m["ari"] == pytest.approx(adjusted_rand_score(gt[keep], pred[keep]))
    assert m["ami"] == pytest.approx(adjusted_mutual_info_score(gt[keep], pred[keep]))
    assert m["nmi"] == pytest.approx(normalized_mutual_info_score(gt[keep], pred[keep]))


def test_iou_matrix_matches_a_loop() -> None:
    rng = np.random.default_rng(1)
    gt = rng.integers(1, 6, size=400)
    pred = rng.integers(0, 9, size=400)
    iou, gt_ids, pred_ids = iou_matrix(pred, gt)
    for i, g in enumerate(gt_ids):
        for j, p in enumerate(pred_ids):
            a, b = gt == g, pred == p
            assert iou[i, j] == pytest.approx((a & b).sum() / (a | b).sum())


def test_unprocessed_points_never_match() -> None:
    gt = np.array([1, 1, 1, 2, 2, 2])
    pred = np.array([-1, -1, -1, 0, 0, 0])
    m = evaluate(pred, gt)
    assert m["instances_pred"] == 1
    assert m["recall"] == 0.5 and m["precision"] == 1.0
    assert m["miou"] == pytest.approx(0.5)


def test_mean_metrics_averages_scenes() -> None:
    rows = [
        {"scene": "a", "ari": 0.5, "miou": 1.0, "points": 10},
        {"scene": "b", "ari": 1.0, "miou": 0.0, "points": 30},
    ]
    assert mean_metrics(rows) == {"ari": 0.75, "miou": 0.5, "points": 20.0}


@pytest.mark.parametrize(
    ("pred", "gt", "message"),
    [
        (np.zeros(3), np.ones(4), "3 predicted labels for 4"),
        (np.zeros(3), np.zeros(3), "no annotated points"),
    ],
)
def test_bad_input(pred: np.ndarray, gt: np.ndarray, message: str) -> None:
    with pytest.raises(MetricsError, match=message):
        evaluate(pred, gt)
    with pytest.raises(MetricsError, match="no scenes"):
        mean_metrics([])
