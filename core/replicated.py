"""Statistics over study replicates: per-episode sums, a hierarchical bootstrap and verdicts.

Maths only, no I/O. A study has R replicates; replicate r has its own arms, and the arms of one
replicate ran the same test episode ids (the same seeds), so they are paired by episode id. A
statistic is a signed sum of per-replicate ratios sum(num) / sum(den) (`RATIOS`), e.g. one arm's
rate or a difference of two arms; its value is the mean over replicates of the per-replicate
values. Its interval comes from a two-level bootstrap: R replicates are drawn with replacement
and, for each draw, that replicate's episodes are resampled with one count vector shared by all
of its arms (so terms of one replicate stay paired), a fresh one for every draw.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pandas as pd

from core import metrics
from core.metrics import (
    EXPERT_STEPS_PER_EPISODE,
    QUERIES_PER_EPISODE,
    QUERYING_ACCURACY,
    QUERYING_NOT_OPTIMAL,
    SUCCESS_RATE,
    TERMINAL_AVOIDANCE,
    TableLike,
)

PER_EPISODE_COLUMNS: tuple[str, ...] = (
    "arm",
    "episode_id",
    "steps",
    "queries",
    "wrong",
    "not_optimal",
    "avoided",
    "success",
    "expert_steps",
)
HIERARCHICAL_COLUMNS: tuple[str, ...] = (
    "stat",
    "value",
    "ci_low",
    "ci_high",
    "n_replicates",
    "per_replicate",
    "n_episodes",
)
# metric -> (numerator column, denominator column; None: one per episode).
RATIOS: dict[str, tuple[str, str | None]] = {
    QUERYING_ACCURACY: ("wrong", "queries"),
    QUERYING_NOT_OPTIMAL: ("not_optimal", "queries"),
    TERMINAL_AVOIDANCE: ("avoided", None),
    SUCCESS_RATE: ("success", None),
    QUERIES_PER_EPISODE: ("queries", None),
    EXPERT_STEPS_PER_EPISODE: ("expert_steps", None),
}
CLAIMS: tuple[str, ...] = ("greater", "less", "not_less")
SUPPORTED, REFUTED, INCONCLUSIVE = "supported", "refuted", "inconclusive"

_ONES = ""  # the column key of the unit denominator in a replicate's stacked matrix


class Term(NamedTuple):
    """One signed ratio of a statistic: sign x (metric of the arm that `name` is in a replicate)."""

    sign: float
    name: str
    metric: str


Stats = Mapping[str, Sequence[Term]]


# ---------------------------------------------------------------------------------------------
# Per-episode sums


def per_episode(steps: TableLike, episodes: TableLike | None = None) -> pd.DataFrame:
    """One row per (arm, episode_id), sorted so, with the per-episode sums of `_Episodes.fold`;
    success comes from `episodes` when given (checked against the steps' raw reward, as in
    `summary_table`), columns the steps table lacks are NaN."""
    for table in (steps, episodes):
        if table is not None:
            metrics._require_single(table, "split")
            metrics._require_single(table, "study")
    parts: list[pd.DataFrame] = []
    for group in metrics._groups(steps):
        ep = metrics._Episodes.fold(steps, group.rows)
        success = ep.success
        if episodes is not None:
            from_episodes = metrics._success_per_episode(episodes, group.arm, ep.ids)
            if success is not None and not np.array_equal(success, from_episodes):
                raise ValueError(f"arm={group.arm!r}: success differs from the steps")
            success = from_episodes
        nan = np.full(ep.ids.size, np.nan)
        columns = {
            "steps": ep.steps,
            "queries": ep.queries,
            "wrong": ep.wrong,
            "not_optimal": ep.not_optimal,
            "avoided": ep.avoided,
            "success": success,
            "expert_steps": ep.expert_steps,
        }
        frame = {name: nan if v is None else v for name, v in columns.items()}
        parts.append(
            pd.DataFrame({"arm": group.arm, "episode_id": ep.ids.astype(np.int64), **frame})
        )
    if not parts:
        empty = {name: pd.Series(dtype=np.float64) for name in PER_EPISODE_COLUMNS}
        empty["arm"] = pd.Series(dtype=object)
        empty["episode_id"] = pd.Series(dtype=np.int64)
        return pd.DataFrame(empty, columns=list(PER_EPISODE_COLUMNS))
    out = pd.concat(parts, ignore_index=True)[list(PER_EPISODE_COLUMNS)]
    return out.astype({name: np.float64 for name in PER_EPISODE_COLUMNS[2:]})


# ---------------------------------------------------------------------------------------------
# Hierarchical bootstrap


@dataclass(frozen=True)
class _Replicate:
    """One replicate's needed per-episode columns, stacked, and how statistics combine them."""

    n_episodes: int
    matrix: np.ndarray  # (episodes, columns): numerators and denominators, a ones column last
    num: np.ndarray  # per (arm, metric) pair: its numerator's column in `matrix`
    den: np.ndarray  # per (arm, metric) pair: its denominator's column in `matrix`
    terms: tuple[tuple[np.ndarray, np.ndarray], ...]  # per statistic: (pair indices, signs)

    @classmethod
    def build(
        cls,
        per_ep: pd.DataFrame,
        replicate: int,
        arms: Mapping[str, str],
        stats: list[tuple[str, tuple[Term, ...]]],
    ) -> _Replicate:
        """Resolve names to this replicate's arms, check their episode ids agree, stack columns."""
        arm_col = metrics._column(per_ep, "arm").astype(str)
        episode_col = metrics._column(per_ep, "episode_id")
        pairs: dict[tuple[str, str], int] = {}
        terms = []
        for key, stat_terms in stats:
            idx, signs = [], []
            for term in stat_terms:
                if term.name not in arms:
                    raise ValueError(
                        f"replicate {replicate}: no arm for {term.name!r} (statistic {key!r})"
                    )
                idx.append(pairs.setdefault((str(arms[term.name]), term.metric), len(pairs)))
                signs.append(float(term.sign))
            terms.append((np.array(idx, dtype=np.int64), np.array(signs)))
        rows_of: dict[str, np.ndarray] = {}
        for arm in dict.fromkeys(arm for arm, _ in pairs):
            rows = np.flatnonzero(arm_col == arm)
            if rows.size == 0:
                raise ValueError(f"replicate {replicate}: arm {arm!r} has no episodes")
            rows = rows[np.argsort(episode_col[rows], kind="stable")]
            ids = episode_col[rows]
            if np.any(ids[1:] == ids[:-1]):
                raise ValueError(f"replicate {replicate}: arm {arm!r} has duplicate episode ids")
            first = next(iter(rows_of.values()), rows)
            if not np.array_equal(episode_col[first], ids):
                other = arm_col[first[0]]
                raise ValueError(
                    f"replicate {replicate}: arms {other!r} and {arm!r} ran different episode ids"
                )
            rows_of[arm] = rows
        columns: dict[tuple[str, str], int] = {}
        stacked: list[np.ndarray] = []
        num, den = [], []
        for arm, metric in pairs:
            for name, out in zip(RATIOS[metric], (num, den), strict=True):
                key = (arm, name if name is not None else _ONES)
                if key not in columns:
                    columns[key] = len(stacked)
                    if name is None:
                        stacked.append(np.ones(rows_of[arm].size))
                    else:
                        if name not in per_ep.columns:
                            raise ValueError(f"missing column {name!r}")
                        values = per_ep[name].to_numpy(dtype=np.float64, na_value=np.nan)
                        stacked.append(values[rows_of[arm]])
                out.append(columns[key])
        n = next(iter(rows_of.values())).size
        return cls(
            n_episodes=int(n),
            matrix=np.column_stack(stacked) if stacked else np.zeros((n, 0)),
            num=np.array(num, dtype=np.int64),
            den=np.array(den, dtype=np.int64),
            terms=tuple(terms),
        )

    def values(self, counts: np.ndarray | None) -> np.ndarray:
        """(resamples, statistics) values under episode `counts`; None: the point, one row."""
        sums = self.matrix.sum(axis=0)[None, :] if counts is None else counts @ self.matrix
        ratios = metrics._ratio(sums[:, self.num], sums[:, self.den])
        out = np.empty((sums.shape[0], len(self.terms)))
        for s, (idx, signs) in enumerate(self.terms):
            out[:, s] = (ratios[:, idx] * signs).sum(axis=1)
        return out


def _check_stats(stats: Stats) -> list[tuple[str, tuple[Term, ...]]]:
    """(key, terms) per statistic, terms as `Term`s; an empty statistic or unknown metric fails."""
    out = []
    for key, terms in stats.items():
        checked = tuple(Term(*term) for term in terms)
        if not checked:
            raise ValueError(f"statistic {key!r} has no terms")
        for term in checked:
            if term.metric not in RATIOS:
                raise ValueError(f"statistic {key!r}: unknown metric {term.metric!r}")
        out.append((str(key), checked))
    return out


def hierarchical(
    per_ep: pd.DataFrame,
    arm_of: Mapping[int, Mapping[str, str]],
    stats: Stats,
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Per statistic: the mean over replicates (in sorted key order of `arm_of`) of its
    per-replicate value, a replicate-then-episode bootstrap percentile CI, and the values."""
    if n_resamples < 0 or not 0.0 < confidence < 1.0:
        raise ValueError("need n_resamples >= 0 and 0 < confidence < 1")
    if not arm_of:
        raise ValueError("need at least one replicate")
    checked = _check_stats(stats)
    order = sorted(arm_of)
    reps = [_Replicate.build(per_ep, r, arm_of[r], checked) for r in order]
    n_reps, n_stats = len(reps), len(checked)
    per_rep = np.vstack([rep.values(None) for rep in reps])  # (replicates, statistics)
    low = high = np.full(n_stats, np.nan)
    if n_resamples and n_stats:
        # Counts come from `seed`'s own stream, as in `bootstrap_ratio` (so R = 1 reproduces
        # it exactly); which replicate each slot draws comes from an independent child stream.
        count_rng = np.random.default_rng(seed)
        pick_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        total = np.zeros((n_resamples, n_stats))
        for _slot in range(n_reps):
            pick = pick_rng.integers(0, n_reps, size=n_resamples)
            for i, rep in enumerate(reps):
                rows = np.flatnonzero(pick == i)
                if rows.size:  # fresh counts only for the resamples that drew this replicate
                    counts = metrics.bootstrap_counts(rep.n_episodes, rows.size, count_rng)
                    total[rows] += rep.values(counts)
        bounds = [metrics._percentiles(total[:, s] / n_reps, confidence) for s in range(n_stats)]
        low, high = np.array(bounds).T
    n_total = sum(rep.n_episodes for rep in reps)
    records = [
        {
            "stat": key,
            "value": float(np.mean(per_rep[:, s])),
            "ci_low": float(low[s]),
            "ci_high": float(high[s]),
            "n_replicates": n_reps,
            "per_replicate": [float(v) for v in per_rep[:, s]],
            "n_episodes": n_total,
        }
        for s, (key, _) in enumerate(checked)
    ]
    frame = pd.DataFrame.from_records(records, columns=list(HIERARCHICAL_COLUMNS))
    return frame.astype({"value": "float64", "ci_low": "float64", "ci_high": "float64"})


def pooled_stats(names: Iterable[str], metrics: Iterable[str]) -> dict[str, tuple[Term, ...]]:
    """One single-term statistic per (name, metric), keyed f"{name}:{metric}"."""
    wanted = list(metrics)
    return {f"{name}:{m}": (Term(1.0, name, m),) for name in names for m in wanted}


def difference_stats(pairs: Iterable[tuple[str, str, str]]) -> dict[str, tuple[Term, ...]]:
    """Per (a, b, metric): metric of a minus metric of b, keyed f"{a}-{b}:{metric}"."""
    return {f"{a}-{b}:{m}": (Term(1.0, a, m), Term(-1.0, b, m)) for a, b, m in pairs}


# ---------------------------------------------------------------------------------------------
# Verdicts


def verdict(ci_low: float, ci_high: float, claim: str, *, margin: float = 0.0) -> str:
    """Verdict on a claim about a difference from its CI: "greater" (> 0) is supported if
    ci_low > 0 and refuted if ci_high < 0; "less" (< 0) the mirror; "not_less" (>= -margin) is
    supported if ci_low > -margin and refuted if ci_high < -margin; otherwise, or with a NaN
    bound, "inconclusive". `margin` (>= 0) is only for "not_less"."""
    if claim not in CLAIMS:
        raise ValueError(f"unknown claim {claim!r}; expected one of {CLAIMS}")
    if math.isnan(margin) or margin < 0 or (margin and claim != "not_less"):
        raise ValueError(f"margin must be >= 0 and is only for 'not_less', got {margin!r}")
    if math.isnan(ci_low) or math.isnan(ci_high):
        return INCONCLUSIVE
    if claim == "less":
        ci_low, ci_high = -ci_high, -ci_low
    threshold = -margin if claim == "not_less" else 0.0
    if ci_low > threshold:
        return SUPPORTED
    if ci_high < threshold:
        return REFUTED
    return INCONCLUSIVE
