"""Metrics against hand-computed cases and against scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import (
    adjusted_mutual_info_score,
    adjusted_rand_score,
    normalized_mutual_info_score,
)
from sklearn.metrics.cluster import contingency_matrix
from sklearn.metrics.cluster._expected_mutual_info_fast import (
    expected_mutual_information as sklearn_emi,
)

from model.eval.metrics import (
    MetricsError,
    contingency,
    evaluate,
    expected_mutual_information,
    iou_matrix,
    mean_metrics,
)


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


def _random_labellings(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Return (pred, gt): random sizes and cluster counts, pred a noisy copy of gt with -1s."""
    n = int(rng.integers(2, 3_000))
    gt = rng.integers(0, int(rng.integers(2, 60)), size=n)
    noise = rng.integers(-1, int(rng.integers(1, 80)), size=n)
    pred = np.where(rng.random(n) < rng.random(), gt, noise)
    gt[0] = 1  # at least one annotated point
    return pred, gt


def test_scores_equal_scikit_learn_on_random_labellings() -> None:
    rng = np.random.default_rng(7)
    for _ in range(60):
        pred, gt = _random_labellings(rng)
        m = evaluate(pred, gt)
        keep = gt != 0
        t, p = gt[keep], pred[keep]
        assert abs(m["ari"] - adjusted_rand_score(t, p)) < 1e-10
        assert abs(m["ami"] - adjusted_mutual_info_score(t, p)) < 1e-10
        assert abs(m["nmi"] - normalized_mutual_info_score(t, p)) < 1e-10


def test_expected_mutual_information_equals_scikit_learn() -> None:
    rng = np.random.default_rng(3)
    cases = [_random_labellings(rng) for _ in range(60)]
    # one dominant cluster (mode far from 0, long walks both ways) and many singletons
    big = np.concatenate([np.zeros(5_000, int), np.arange(1, 300)])
    cases.append((rng.permutation(big), big))
    cases.append((np.arange(400) % 7, np.arange(400) // 3))
    for pred, gt in cases:
        table = contingency(pred, gt)
        ours = expected_mutual_information(table.gt_sizes, table.pred_sizes)
        theirs = sklearn_emi(contingency_matrix(gt, pred, sparse=True), len(gt))
        assert abs(ours - theirs) <= 1e-11 * max(1.0, abs(theirs))


def test_scores_equal_scikit_learn_at_a_hundred_thousand_points() -> None:
    rng = np.random.default_rng(1)
    sizes = rng.lognormal(0.0, 1.5, size=150)
    gt = rng.choice(np.arange(1, 151), size=100_000, p=sizes / sizes.sum())
    gt[rng.random(100_000) < 0.05] = 0
    pred = np.where(rng.random(100_000) < 0.5, gt, gt + 1000 * (gt % 3 == 0))
    noisy = rng.random(100_000) < 0.05
    pred[noisy] = rng.integers(-1, 300, size=int(noisy.sum()))
    m = evaluate(pred, gt)
    keep = gt != 0
    t, p = gt[keep], pred[keep]
    # both sides carry the rounding of log-gamma at ~1e5 in the expected mutual information
    assert abs(m["ari"] - adjusted_rand_score(t, p)) < 1e-12
    assert abs(m["ami"] - adjusted_mutual_info_score(t, p)) < 1e-10
    assert abs(m["nmi"] - normalized_mutual_info_score(t, p)) < 1e-12


def test_degenerate_partitions_follow_scikit_learn() -> None:
    gt = np.array([1, 1, 2, 2, 3])
    for pred in (np.zeros(5, int), np.array([4, 4, 4, 4, 4]), np.arange(5), gt * 3):
        m = evaluate(pred, gt)
        assert m["ari"] == pytest.approx(adjusted_rand_score(gt, pred), abs=1e-12)
        assert m["ami"] == pytest.approx(adjusted_mutual_info_score(gt, pred), abs=1e-12)
        assert m["nmi"] == pytest.approx(normalized_mutual_info_score(gt, pred), abs=1e-12)
    one = np.ones(4, int)
    assert evaluate(one * 9, one)["ami"] == 1.0 == evaluate(one * 9, one)["nmi"]


def test_precision_recall_miou_match_the_dense_iou_matrix() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        pred, gt = _random_labellings(rng)
        keep = gt != 0
        iou, _, pred_ids = iou_matrix(pred[keep], gt[keep])
        real = iou[:, pred_ids >= 0]
        matched = (real > 0.5).sum()
        m = evaluate(pred, gt)
        assert m["recall"] == matched / iou.shape[0]
        assert m["precision"] == (matched / real.shape[1] if real.shape[1] else 0.0)
        best = real.max(axis=1) if real.shape[1] else np.zeros(iou.shape[0])
        assert m["miou"] == pytest.approx(best.mean(), abs=1e-15)


def test_contingency_cells_count_every_point_once() -> None:
    rng = np.random.default_rng(2)
    for n_gt, n_pred in ((5, 9), (900, 1_000)):  # dense count and sort paths
        gt = rng.integers(1, n_gt + 1, size=2_000)
        pred = rng.integers(0, n_pred, size=2_000)
        table = contingency(pred, gt)
        assert table.n == 2_000 and table.counts.sum() == 2_000 and (table.counts > 0).all()
        pairs = set(
            zip(table.gt_ids[table.rows].tolist(), table.pred_ids[table.cols].tolist(), strict=True)
        )
        assert pairs == set(zip(gt.tolist(), pred.tolist(), strict=True))
        assert len(pairs) == len(table.counts)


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
