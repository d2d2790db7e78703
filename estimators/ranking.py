"""Ranking metrics of scores against bool labels: AUROC and average precision, tie-aware.

The one implementation: `core.metrics` (the report, with its episode bootstrap) and the risk
fit's held-out figures (`estimators.risk.train`) both use it. Ties are grouped: AUROC gives a
tied (positive, negative) pair half credit (average ranks), AP is sklearn's step-wise sum over
distinct thresholds. NaN scores raise; either class empty gives NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

# What the single-set metrics take: scores (and weights) and labels, as sequences or arrays.
Floats = Sequence[float] | np.ndarray
Bools = Sequence[bool] | np.ndarray


def _padded_cumsum(values: np.ndarray) -> np.ndarray:
    """Row-wise cumulative sums with a leading zero column, so that sums of any slice are
    differences of two columns."""
    out = np.zeros((values.shape[0], values.shape[1] + 1), dtype=values.dtype)
    np.cumsum(values, axis=1, out=out[:, 1:])
    return out


@dataclass(frozen=True)
class Ranking:
    """Sorted-score bookkeeping, fixed once, for AUROC and AP under many weightings.

    Steps belong to units (episodes, for the bootstrap) and a weighting gives each unit a
    weight. Only the tie groups that hold a positive ("positive groups", k = 0..m-1 from the
    highest score down) contribute, so per weighting we need, for each positive group, its
    positive weight, the negative weight strictly above it and the negative weight tied with
    it: slices of three cumulative sums (positives, negatives, tied negatives in score order).
    """

    pos_unit: np.ndarray  # unit of each positive step, in descending score order
    neg_unit: np.ndarray  # unit of each negative step, in descending score order
    tie_unit: np.ndarray  # unit of each negative step that ties with a positive group
    pos_start: np.ndarray  # positive group k is positives [pos_start[k], pos_end[k])
    pos_end: np.ndarray
    neg_above: np.ndarray  # negatives [0, neg_above[k]) lie strictly above group k
    tie_start: np.ndarray  # tied negatives of group k are [tie_start[k], tie_end[k])
    tie_end: np.ndarray

    @classmethod
    def build(cls, scores: np.ndarray, labels: np.ndarray, unit: np.ndarray) -> Ranking:
        """Sort once; the same ranking serves the point estimate and every resample."""
        scores = np.asarray(scores, dtype=np.float64)
        if np.isnan(scores).any():
            raise ValueError("scores contain NaN")
        order = np.argsort(-scores, kind="stable")
        s, positive, unit = scores[order], np.asarray(labels, bool)[order], unit[order]
        group = np.cumsum(np.concatenate(([True], s[1:] != s[:-1]))) - 1
        pos_groups = np.unique(group[positive])
        m = np.arange(pos_groups.size)
        k_pos = np.searchsorted(pos_groups, group[positive])
        # A negative lies strictly above every positive group after the ones at or above it.
        g_neg = group[~positive]
        a = np.searchsorted(pos_groups, g_neg)
        padded = np.append(pos_groups, -1)  # sentinel: `a` may point one past the last group
        tie = padded[a] == g_neg
        bucket = a + tie
        return cls(
            pos_unit=unit[positive],
            neg_unit=unit[~positive],
            tie_unit=unit[~positive][tie],
            pos_start=np.searchsorted(k_pos, m, "left"),
            pos_end=np.searchsorted(k_pos, m, "right"),
            neg_above=np.searchsorted(bucket, m, "right"),
            tie_start=np.searchsorted(a[tie], m, "left"),
            tie_end=np.searchsorted(a[tie], m, "right"),
        )

    def stats(self, unit_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """AUROC and AP per row of `unit_weights` (rows x units); NaN where one class is empty."""
        cum_pos = _padded_cumsum(unit_weights[:, self.pos_unit])
        cum_neg = _padded_cumsum(unit_weights[:, self.neg_unit])
        cum_tie = _padded_cumsum(unit_weights[:, self.tie_unit])
        n_pos, n_neg = cum_pos[:, -1].astype(np.float64), cum_neg[:, -1].astype(np.float64)
        tp = cum_pos[:, self.pos_end] - cum_pos[:, self.pos_start]
        tp_to_k = cum_pos[:, self.pos_end]
        above = cum_neg[:, self.neg_above]
        tied = cum_tie[:, self.tie_end] - cum_tie[:, self.tie_start]
        # A positive beats the negatives below its group and half of those tied with it.
        beaten = n_neg[:, None].astype(tp.dtype) - above - 0.5 * tied
        u = (tp * beaten).sum(axis=1, dtype=np.float64)
        # AP (sklearn's): sum over thresholds of recall increment x precision at that threshold.
        seen = tp_to_k + above + tied
        precision = np.divide(tp_to_k, seen, out=np.zeros_like(seen), where=seen > 0)
        ap_sum = (tp * precision).sum(axis=1, dtype=np.float64)
        both = (n_pos > 0) & (n_neg > 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            auroc = np.where(both, u / (n_pos * n_neg), np.nan)
            ap = np.where(both, ap_sum / n_pos, np.nan)
        return auroc, ap


def _check_ranking_input(
    scores: np.ndarray, labels: np.ndarray, weights: np.ndarray | None
) -> None:
    if scores.shape != labels.shape or scores.ndim != 1:
        raise ValueError("scores and labels must be 1-D and of equal length")
    if weights is not None and (weights.shape != scores.shape or (weights < 0).any()):
        raise ValueError("weights must be non-negative and match scores")


def ranking_metrics(
    scores: Floats, labels: Bools, weights: Floats | None = None
) -> tuple[float, float]:
    """(AUROC, AP) with each step its own unit, weighted by `weights` (default 1)."""
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(labels, dtype=bool)
    w = np.ones(s.shape) if weights is None else np.asarray(weights, dtype=np.float64)
    _check_ranking_input(s, y, w)
    if s.size == 0:
        return float("nan"), float("nan")
    auc, ap = Ranking.build(s, y, np.arange(s.size)).stats(w[None, :])
    return float(auc[0]), float(ap[0])


def auroc(scores: Floats, labels: Bools, weights: Floats | None = None) -> float:
    """Mann-Whitney AUROC with average ranks for ties (optionally weighted); NaN if one class."""
    return ranking_metrics(scores, labels, weights)[0]


def average_precision(scores: Floats, labels: Bools, weights: Floats | None = None) -> float:
    """Average precision as sklearn defines it (step-wise, ties grouped); NaN if one class."""
    return ranking_metrics(scores, labels, weights)[1]
