"""Class-agnostic instance segmentation metrics (method spec section 6). No torch here.

Only points with a ground-truth instance (gt != 0) are scored. Predicted label -1 (a point
the method did not process) counts as one "unassigned" group for ARI/AMI/NMI and can never
match a ground-truth instance.
"""

from __future__ import annotations

import numpy as np
from sklearn.metrics import (
    adjusted_mutual_info_score,
    adjusted_rand_score,
    normalized_mutual_info_score,
)

METRIC_KEYS = ("ari", "ami", "nmi", "precision", "recall", "miou")
COUNT_KEYS = ("instances_true", "instances_pred")
IOU_THRESHOLD = 0.5


class MetricsError(ValueError):
    """Raised when labels cannot be scored; str(e) says why."""


def _dense_ids(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (unique values, index of every element into them)."""
    unique, inverse = np.unique(values, return_inverse=True)
    return unique, inverse.reshape(-1)


def iou_matrix(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (IoU (G,P) float64, gt ids (G,), pred ids (P,)) over the points given.

    Every point is counted; callers pass only the annotated points. The matrix is dense,
    which is fine for the tens to thousands of segments of one scene.
    """
    gt_ids, g = _dense_ids(gt)
    pred_ids, p = _dense_ids(pred)
    n_g, n_p = len(gt_ids), len(pred_ids)
    intersection = np.bincount(g * n_p + p, minlength=n_g * n_p).reshape(n_g, n_p)
    size_g = np.bincount(g, minlength=n_g)
    size_p = np.bincount(p, minlength=n_p)
    union = size_g[:, None] + size_p[None, :] - intersection
    return intersection / union, gt_ids, pred_ids


def evaluate(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Return ari, ami, nmi, precision, recall, miou, instances_true, instances_pred.

    `pred` are predicted instance labels (any integers, -1 = unprocessed) and `gt` the
    ground-truth instance ids with 0 = unannotated, both (N,) and aligned. Points with
    gt == 0 are excluded. Precision and recall count matches at IoU > 0.5 (such a match is
    unique); miou is the mean over ground-truth instances of the best IoU of any segment.
    """
    pred = np.asarray(pred).reshape(-1)
    gt = np.asarray(gt).reshape(-1)
    if pred.shape != gt.shape:
        raise MetricsError(f"{len(pred)} predicted labels for {len(gt)} ground-truth labels")
    annotated = gt != 0
    if not annotated.any():
        raise MetricsError("no annotated points (every ground-truth id is 0); nothing to score")
    pred, gt = pred[annotated].astype(np.int64), gt[annotated].astype(np.int64)
    iou, _, pred_ids = iou_matrix(pred, gt)
    real = pred_ids >= 0  # the -1 group is not a predicted instance
    iou_real = iou[:, real]
    n_true, n_pred = iou.shape[0], int(real.sum())
    matched = int((iou_real > IOU_THRESHOLD).sum())
    best = iou_real.max(axis=1) if n_pred else np.zeros(n_true)
    return {
        "ari": float(adjusted_rand_score(gt, pred)),
        "ami": float(adjusted_mutual_info_score(gt, pred, average_method="arithmetic")),
        "nmi": float(normalized_mutual_info_score(gt, pred, average_method="arithmetic")),
        "precision": matched / n_pred if n_pred else 0.0,
        "recall": matched / n_true,
        "miou": float(best.mean()),
        "instances_true": float(n_true),
        "instances_pred": float(n_pred),
    }


def mean_metrics(rows: list[dict]) -> dict[str, float]:
    """Return the mean over scenes of every numeric key the rows share (metrics, counts...)."""
    if not rows:
        raise MetricsError("no scenes to average")
    keys = [
        k
        for k, v in rows[0].items()
        if isinstance(v, int | float | np.integer | np.floating)
        and not isinstance(v, bool)
        and all(k in row for row in rows)
    ]
    return {k: float(np.mean([float(row[k]) for row in rows])) for k in keys}
