"""Class-agnostic instance segmentation metrics (docs/accuracy.md). No torch here.

Only points with a ground-truth instance (gt != 0) are scored. Predicted label -1 (a point
the method did not process) counts as one "unassigned" group for ARI/AMI/NMI and can never
match a ground-truth instance.

Every score comes from one sparse contingency table (`contingency`: the non-zero cells of
ground-truth instance x predicted segment), built with one sort of the points. ARI, NMI and
the mutual information follow scikit-learn's formulas on that table; the expected mutual
information of AMI (`expected_mutual_information`) is the same exact sum over hypergeometric
cell counts that scikit-learn evaluates term by term, computed here vectorized over the
distinct pairs of margins, walking each pair's terms outwards from its mode and stopping
when a proven bound on the remaining tail (the hypergeometric law is log-concave) drops
below 1e-17 nats in total. So the numbers equal scikit-learn's to float rounding, and
2M points with 2,000 instances take seconds instead of minutes (bench/metrics.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import gammaln

METRIC_KEYS = ("ari", "ami", "nmi", "precision", "recall", "miou")
COUNT_KEYS = ("instances_true", "instances_pred")
IOU_THRESHOLD = 0.5
EMI_TAIL_NATS = 1e-17  # bound on the total of the expected-MI terms left out
_EPS = float(np.finfo(np.float64).eps)
_PAIRS_PER_CHUNK = 1 << 18  # margin pairs evaluated at once (about 400 bytes each)
_DENSE_CELLS = 1 << 23  # largest table counted densely (64 MiB of int64)
_FIRST_BLOCK = 8  # terms per pair in the first block (most pairs need about 10)
_MAX_BLOCK = 1024  # most hypergeometric terms per pair and walk step


class MetricsError(ValueError):
    """Raised when labels cannot be scored; str(e) says why."""


@dataclass(frozen=True)
class Contingency:
    """Non-zero cells of the ground-truth x prediction table over the scored points.

    `rows[k]`, `cols[k]` index `gt_ids` and `pred_ids`; `counts[k]` is the number of points
    with that (instance, segment) pair. `gt_sizes` and `pred_sizes` are the margins.
    """

    gt_ids: np.ndarray
    pred_ids: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    counts: np.ndarray
    gt_sizes: np.ndarray
    pred_sizes: np.ndarray

    @property
    def n(self) -> int:
        """Return the number of points in the table."""
        return int(self.gt_sizes.sum())


def _dense_ids(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return (unique values, index of every element into them)."""
    unique, inverse = np.unique(values, return_inverse=True)
    return unique, inverse.reshape(-1)


def contingency(pred: np.ndarray, gt: np.ndarray) -> Contingency:
    """Return the sparse contingency table of two aligned (N,) integer labellings.

    Every point is counted; callers pass only the annotated points.
    """
    gt_ids, g = _dense_ids(np.asarray(gt).reshape(-1))
    pred_ids, p = _dense_ids(np.asarray(pred).reshape(-1))
    n_g, n_p = len(gt_ids), len(pred_ids)
    key = g.astype(np.int64) * n_p + p
    if n_g * n_p <= min(4 * len(key), _DENSE_CELLS):  # a dense count is cheaper than a sort
        dense = np.bincount(key, minlength=n_g * n_p)
        cells = np.flatnonzero(dense)
        counts = dense[cells]
    else:
        cells, counts = np.unique(key, return_counts=True)
    return Contingency(
        gt_ids=gt_ids,
        pred_ids=pred_ids,
        rows=cells // n_p,
        cols=cells % n_p,
        counts=counts.astype(np.int64),
        gt_sizes=np.bincount(g, minlength=n_g).astype(np.int64),
        pred_sizes=np.bincount(p, minlength=n_p).astype(np.int64),
    )


def iou_matrix(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return (IoU (G,P) float64, gt ids (G,), pred ids (P,)) over the points given.

    Every point is counted; callers pass only the annotated points. The matrix is dense
    (G x P); `evaluate` itself only uses the non-zero cells.
    """
    table = contingency(pred, gt)
    iou = np.zeros((len(table.gt_ids), len(table.pred_ids)))
    iou[table.rows, table.cols] = _cell_iou(table)
    return iou, table.gt_ids, table.pred_ids


def _cell_iou(table: Contingency) -> np.ndarray:
    """Return the IoU of every non-zero cell of the table."""
    union = table.gt_sizes[table.rows] + table.pred_sizes[table.cols] - table.counts
    return table.counts / union


def adjusted_rand_index(table: Contingency) -> float:
    """Return the adjusted Rand index (scikit-learn's pair-confusion formula, exact ints)."""
    n = table.n
    sum_squares = int(np.sum(table.counts**2))
    c01 = int(np.sum(table.pred_sizes**2)) - sum_squares
    c10 = int(np.sum(table.gt_sizes**2)) - sum_squares
    c11 = sum_squares - n
    c00 = n * n - c01 - c10 - sum_squares
    if c01 == 0 and c10 == 0:
        return 1.0
    return 2.0 * (c11 * c00 - c10 * c01) / ((c11 + c10) * (c10 + c00) + (c11 + c01) * (c01 + c00))


def entropy(sizes: np.ndarray) -> float:
    """Return the entropy (nats) of a labelling given its cluster sizes."""
    sizes = np.asarray(sizes, dtype=np.float64)
    if sizes.size <= 1:
        return 0.0
    total = sizes.sum()
    return float(-np.sum((sizes / total) * (np.log(sizes) - np.log(total))))


def mutual_information(table: Contingency) -> float:
    """Return the mutual information (nats) of the two labellings in the table."""
    if len(table.gt_sizes) == 1 or len(table.pred_sizes) == 1:
        return 0.0
    n = table.n
    share = table.counts / n
    outer = table.gt_sizes[table.rows] * table.pred_sizes[table.cols]
    log_outer = -np.log(outer) + 2.0 * np.log(n)
    terms = share * (np.log(table.counts) - np.log(n)) + share * log_outer
    terms = np.where(np.abs(terms) < _EPS, 0.0, terms)
    return float(max(terms.sum(), 0.0))


def expected_mutual_information(gt_sizes: np.ndarray, pred_sizes: np.ndarray) -> float:
    """Return the expected mutual information (nats) of two random labellings with these margins.

    EMI = sum over (a, b) margin pairs of E[(n/N) log(N n / (a b))] with n hypergeometric
    (N points, a of one cluster, b drawn). Pairs with equal margins share one evaluation;
    each pair's terms are summed outwards from the mode until the log-concave tail bound
    leaves less than EMI_TAIL_NATS over all pairs together.
    """
    a_all = np.asarray(gt_sizes, dtype=np.int64)
    b_all = np.asarray(pred_sizes, dtype=np.int64)
    if a_all.size <= 1 or b_all.size <= 1:
        return 0.0
    n = int(a_all.sum())
    if int(b_all.sum()) != n:
        raise MetricsError(f"margins sum to {n} and {int(b_all.sum())} points")
    a_vals, a_count = np.unique(a_all, return_counts=True)
    b_vals, b_count = np.unique(b_all, return_counts=True)
    tolerance = EMI_TAIL_NATS / (float(a_all.size) * float(b_all.size))
    rows_per_chunk = max(1, _PAIRS_PER_CHUNK // len(b_vals))
    total = 0.0
    for start in range(0, len(a_vals), rows_per_chunk):
        a = np.repeat(a_vals[start : start + rows_per_chunk], len(b_vals))
        b = np.tile(b_vals, len(a) // len(b_vals))
        weight = np.repeat(a_count[start : start + rows_per_chunk], len(b_vals)) * np.tile(
            b_count, len(a) // len(b_vals)
        )
        total += float(np.dot(weight.astype(np.float64), _pair_emi(a, b, n, tolerance)))
    return total


def _pair_emi(a: np.ndarray, b: np.ndarray, n: int, tolerance: float) -> np.ndarray:
    """Return E[(k/n) log(n k / (a b))] for k ~ Hypergeometric(n, a, b), per pair (a, b)."""
    af, bf = a.astype(np.float64), b.astype(np.float64)
    low = np.maximum(0, a + b - n)
    high = np.minimum(a, b)
    mode = np.clip((a + 1) * (b + 1) // (n + 2), low, high)
    # log p(mode) = lnC(a, m) + lnC(n-a, b-m) - lnC(n, b), close large terms paired first;
    # at m = 0 (most pairs) lnC(a, 0) = 0 exactly, so only (n-a)! (n-b)! / (n! (n-a-b)!) is left
    log_p = (gammaln(n - af + 1) - gammaln(n + 1.0)) + (
        gammaln(n - bf + 1) - gammaln(n - af - bf + mode + 1)
    )
    inside = np.flatnonzero(mode > 0)
    m, ai, bi = mode[inside].astype(np.float64), af[inside], bf[inside]
    log_p[inside] += (gammaln(ai + 1) - gammaln(ai - m + 1)) + (
        gammaln(bi + 1) - gammaln(bi - m + 1) - gammaln(m + 1)
    )
    p_mode = np.exp(log_p)
    log_scale = np.log(n) - np.log(af) - np.log(bf)  # f(k) = k/n (log k + log_scale)
    # |f(k)| <= k/n * bound_log for every k in [low, high]
    bound_log = np.log(np.maximum(high, 1)) + np.abs(log_scale)
    out = _term(mode.astype(np.float64), log_scale, n) * p_mode
    for direction, room in ((1, mode < high), (-1, mode > np.maximum(low, 1))):
        live = np.flatnonzero(room)  # pairs with terms on that side of the mode (f(0) = 0)
        out[live] += _walk(
            a[live],
            b[live],
            n,
            mode[live],
            p_mode[live],
            log_scale[live],
            bound_log[live],
            direction,
            tolerance,
        )
    return out


def _term(k: np.ndarray, log_scale: np.ndarray, n: int) -> np.ndarray:
    """Return f(k) = (k/n) log(n k / (a b)); 0 for k <= 0."""
    kk = np.maximum(k, 1.0)
    return np.where(k > 0, (kk / n) * (np.log(kk) + log_scale), 0.0)


def _walk(
    a: np.ndarray,
    b: np.ndarray,
    n: int,
    mode: np.ndarray,
    p_mode: np.ndarray,
    log_scale: np.ndarray,
    bound_log: np.ndarray,
    direction: int,
    tolerance: float,
) -> np.ndarray:
    """Return, per pair, the sum of p(k) f(k) over k beyond the mode in one direction.

    Terms come in blocks (4, 8, ... up to _MAX_BLOCK per pair) from the ratio recurrence
    p(k+1)/p(k) = (a-k)(b-k) / ((k+1)(n-a-b+k+1)), which reaches exactly 0 past the support.
    A pair stops once its tail is below `tolerance`: past the mode the ratios r keep
    falling, so the tail is at most p r/(1-r) (k + 1/(1-r)) bound_log / n.
    """
    total = np.zeros(len(a))
    live = np.arange(len(a))
    k, p = mode.astype(np.float64), p_mode
    # up: p(k)/p(k-1) = (u-k)(v-k) / (k (c+k)); down: p(k)/p(k+1) = (k+1)(c+k+1) / ((u-k-1)(v-k-1))
    u, v, c = a + 1.0, b + 1.0, float(n) - a - b
    scale, bound = log_scale, bound_log
    block = _FIRST_BLOCK
    while live.size:
        ks = k[:, None] + np.arange(direction, direction * (block + 1), direction, dtype=np.float64)
        if direction > 0:
            ratio = (u[:, None] - ks) * (v[:, None] - ks)
            ratio /= ks * (c[:, None] + ks)
            weight = ks * (np.log(ks) + scale[:, None])  # k >= 1 here
        else:
            ratio = (ks + 1) * (c[:, None] + ks + 1)
            ratio /= (u[:, None] - ks - 1) * (v[:, None] - ks - 1)
            positive = np.maximum(ks, 1.0)  # f(k) = 0 for k <= 0
            weight = np.maximum(ks, 0.0) * (np.log(positive) + scale[:, None])
        np.maximum(ratio, 0.0, out=ratio)  # 0 past the support, and every term after it
        probs = np.cumprod(ratio, axis=1)
        probs *= p[:, None]
        total[live] += np.einsum("ij,ij->i", probs, weight) / n
        p, r, k = probs[:, -1], ratio[:, -1], ks[:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            tail = p * r / (1 - r) * (np.abs(k) + 1 / (1 - r)) * bound / n
        keep = (p > 0) & ((r >= 1) | (tail > tolerance))
        live, k, p, u, v, c, scale, bound = (x[keep] for x in (live, k, p, u, v, c, scale, bound))
        block = min(2 * block, _MAX_BLOCK, max(4, _PAIRS_PER_CHUNK * 4 // max(live.size, 1)))
    return total


def adjusted_mutual_information(table: Contingency) -> float:
    """Return the adjusted mutual information (arithmetic normalisation, as scikit-learn)."""
    n_true, n_pred = len(table.gt_sizes), len(table.pred_sizes)
    if n_true == n_pred == 1:
        return 1.0
    if n_true == 1 or n_pred == 1:
        return 0.0
    mi = mutual_information(table)
    emi = expected_mutual_information(table.gt_sizes, table.pred_sizes)
    normalizer = (entropy(table.gt_sizes) + entropy(table.pred_sizes)) / 2
    denominator = normalizer - emi
    denominator = min(denominator, -_EPS) if denominator < 0 else max(denominator, _EPS)
    numerator = mi - emi
    numerator = min(numerator, -_EPS) if numerator < 0 else max(numerator, _EPS)
    return float(numerator / denominator)


def normalized_mutual_information(table: Contingency) -> float:
    """Return the normalized mutual information (arithmetic normalisation, as scikit-learn)."""
    if len(table.gt_sizes) == len(table.pred_sizes) == 1:
        return 1.0
    mi = mutual_information(table)
    if mi == 0:
        return 0.0
    return float(mi / ((entropy(table.gt_sizes) + entropy(table.pred_sizes)) / 2))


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
    table = contingency(pred[annotated].astype(np.int64), gt[annotated].astype(np.int64))
    real = table.pred_ids[table.cols] >= 0  # the -1 group is not a predicted instance
    iou = _cell_iou(table)[real]
    n_true = len(table.gt_ids)
    n_pred = int(np.count_nonzero(table.pred_ids >= 0))
    matched = int(np.count_nonzero(iou > IOU_THRESHOLD))
    best = np.zeros(n_true)
    np.maximum.at(best, table.rows[real], iou)
    return {
        "ari": adjusted_rand_index(table),
        "ami": adjusted_mutual_information(table),
        "nmi": normalized_mutual_information(table),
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
