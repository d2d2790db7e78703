"""Headline metrics from result rows alone: ratios with episode-bootstrap CIs, AUROC and AUPRC.

Maths only, no I/O: every function takes tables (pyarrow or pandas) with the columns of
`core.results` and returns numbers or a tidy pandas DataFrame. The bootstrap resamples
EPISODES (steps of one episode are not independent): per-episode numerators and denominators are
summed under a matrix of resample counts, so all metrics of one arm share the same resamples,
and a fresh generator per arm means arms with the same episode count draw the same episode
positions (a paired bootstrap when they ran the same episode ids).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pyarrow as pa

# The one AUROC / AP implementation (the risk fit's held-out figures use it too), re-exported.
from estimators.ranking import Ranking
from estimators.ranking import auroc as auroc
from estimators.ranking import average_precision as average_precision

TableLike = pa.Table | pd.DataFrame
_Stat = tuple[float, float, float]  # (value, ci_low, ci_high)

QUERYING_ACCURACY = "querying_accuracy"
QUERYING_NOT_OPTIMAL = "querying_not_optimal"
TERMINAL_AVOIDANCE = "terminal_avoidance"
SUCCESS_RATE = "success_rate"
QUERIES_PER_EPISODE = "queries_per_episode"
EXPERT_STEPS_PER_EPISODE = "expert_steps_per_episode"
AUROC_NOT_OPTIMAL = "auroc_not_optimal"
AUPRC_NOT_OPTIMAL = "auprc_not_optimal"
AUROC_WOULD_TERMINATE = "auroc_would_terminate"
AUPRC_WOULD_TERMINATE = "auprc_would_terminate"
METRICS: tuple[str, ...] = (
    QUERYING_ACCURACY,
    QUERYING_NOT_OPTIMAL,
    TERMINAL_AVOIDANCE,
    SUCCESS_RATE,
    QUERIES_PER_EPISODE,
    EXPERT_STEPS_PER_EPISODE,
    AUROC_NOT_OPTIMAL,
    AUPRC_NOT_OPTIMAL,
    AUROC_WOULD_TERMINATE,
    AUPRC_WOULD_TERMINATE,
)
SUMMARY_COLUMNS: tuple[str, ...] = (
    "arm",
    "method",
    "agent",
    "tau",
    "metric",
    "value",
    "ci_low",
    "ci_high",
    "n",
    "n_episodes",
)

_THRESHOLD_COLUMNS = [
    "arm",
    "method",
    "tau",
    "n_episodes",
    "n_steps",
    "n_queries",
    "query_rate",
    "queries_per_episode",
    "querying_accuracy",
    QUERYING_NOT_OPTIMAL,
]

# Bounds the (resamples x steps) weight blocks of the ranking bootstrap (~8-16 MB each).
_RANK_BLOCK_ELEMENTS = 2_000_000


# ---------------------------------------------------------------------------------------------
# Table access


def _column(table: TableLike, name: str) -> np.ndarray:
    """One column as numpy; a missing column or a null is an error naming it."""
    if isinstance(table, pa.Table):
        if name not in table.column_names:
            raise ValueError(f"missing column {name!r}")
        col = table.column(name)
        if col.null_count:
            raise ValueError(f"column {name!r} has nulls")
        return col.to_numpy(zero_copy_only=False)
    if isinstance(table, pd.DataFrame):
        if name not in table.columns:
            raise ValueError(f"missing column {name!r}")
        series = table[name]
        if series.isna().any():
            raise ValueError(f"column {name!r} has nulls")
        return series.to_numpy()
    raise TypeError(f"expected a pyarrow Table or pandas DataFrame, got {type(table).__name__}")


def _floats_or_nan(table: TableLike, name: str) -> np.ndarray:
    """A nullable float column as numpy, nulls as NaN."""
    if isinstance(table, pa.Table):
        return table.column(name).to_numpy(zero_copy_only=False).astype(np.float64)
    return table[name].to_numpy(dtype=np.float64, na_value=np.nan)


def _has(table: TableLike, name: str) -> bool:
    names = table.column_names if isinstance(table, pa.Table) else list(table.columns)
    return name in names


def _num_rows(table: TableLike) -> int:
    return table.num_rows if isinstance(table, pa.Table) else len(table)


def _require_single(table: TableLike, name: str) -> None:
    """Pooling validation with test rows (or two studies) would be silently wrong."""
    if _has(table, name) and _num_rows(table):
        values = np.unique(_column(table, name).astype(str))
        if len(values) > 1:
            raise ValueError(f"rows from several {name}s {list(values)}; filter to one first")


@dataclass(frozen=True)
class _Group:
    """One arm's rows: its id, its (single) method, agent and tau, and its row indices."""

    arm: str
    method: str
    agent: str
    tau: float
    rows: np.ndarray


def _groups(table: TableLike) -> list[_Group]:
    """One group per arm, sorted by arm id."""
    if _num_rows(table) == 0:
        return []
    arm = _column(table, "arm").astype(str)
    arms, code = np.unique(arm, return_inverse=True)
    groups = []
    for c, name in enumerate(arms):
        rows = np.flatnonzero(code == c)
        values = {}
        for col in ("method", "agent", "tau"):
            if not _has(table, col):
                values[col] = "" if col != "tau" else float("nan")
                continue
            v = np.unique(_column(table, col)[rows])
            if v.size != 1:
                raise ValueError(f"arm {name!r} has several {col}s {list(v)}")
            values[col] = v[0]
        groups.append(
            _Group(
                str(name), str(values["method"]), str(values["agent"]), float(values["tau"]), rows
            )
        )
    return groups


# ---------------------------------------------------------------------------------------------
# Bootstrap


def bootstrap_counts(n_episodes: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """(n_resamples, n_episodes) float matrix: how often each episode is drawn per resample."""
    idx = rng.integers(0, n_episodes, size=(n_resamples, n_episodes))
    flat = idx + (np.arange(n_resamples) * n_episodes)[:, None]
    counts = np.bincount(flat.ravel(), minlength=n_resamples * n_episodes)
    return counts.reshape(n_resamples, n_episodes).astype(np.float64)


def _percentiles(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """Percentile interval; resamples where the statistic is undefined (0/0) are dropped."""
    finite = values[~np.isnan(values)]
    if finite.size == 0:
        return float("nan"), float("nan")
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(finite, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _ratio_with_ci(
    num: np.ndarray, den: np.ndarray, counts: np.ndarray | None, confidence: float
) -> tuple[float, float, float]:
    """Point ratio sum(num)/sum(den) and its bootstrap interval under `counts`."""
    value = float(_ratio(np.array(num.sum()), np.array(den.sum())))
    if counts is None:
        return value, float("nan"), float("nan")
    lo, hi = _percentiles(_ratio(counts @ num, counts @ den), confidence)
    return value, lo, hi


def bootstrap_ratio(
    numerators: Sequence[float] | np.ndarray,
    denominators: Sequence[float] | np.ndarray,
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(value, ci_low, ci_high) of sum(num)/sum(den), resampling the per-episode entries."""
    num = np.asarray(numerators, dtype=np.float64)
    den = np.asarray(denominators, dtype=np.float64)
    if num.shape != den.shape or num.ndim != 1:
        raise ValueError("numerators and denominators must be 1-D and of equal length")
    if num.size == 0:
        return float("nan"), float("nan"), float("nan")
    counts = bootstrap_counts(num.size, n_resamples, np.random.default_rng(seed))
    return _ratio_with_ci(num, den, counts, confidence)


# ---------------------------------------------------------------------------------------------
# Ranking metrics


def _ranking_with_ci(
    scores: np.ndarray,
    labels: np.ndarray,
    episode_of_step: np.ndarray,
    counts: np.ndarray | None,
    confidence: float,
) -> tuple[_Stat, _Stat]:
    """((auroc, lo, hi), (ap, lo, hi)); a resample weights each step by its episode's count."""
    nan = float("nan")
    if scores.size == 0:
        return (nan, nan, nan), (nan, nan, nan)
    ranking = Ranking.build(scores, labels, episode_of_step)
    n_episodes = int(episode_of_step.max()) + 1
    point_auc, point_ap = ranking.stats(np.ones((1, n_episodes)))
    if counts is None:
        return (float(point_auc[0]), nan, nan), (float(point_ap[0]), nan, nan)
    # float32 halves the memory traffic; counts and their running sums (about n_steps at most
    # twice over) stay exact integers below 2**24.
    exact32 = 2 * scores.size < 2**24
    weights = counts.astype(np.float32 if exact32 else np.float64)
    block = max(1, _RANK_BLOCK_ELEMENTS // scores.size)
    parts = [ranking.stats(weights[i : i + block]) for i in range(0, weights.shape[0], block)]
    auc_ci = _percentiles(np.concatenate([a for a, _ in parts]), confidence)
    ap_ci = _percentiles(np.concatenate([p for _, p in parts]), confidence)
    return (float(point_auc[0]), *auc_ci), (float(point_ap[0]), *ap_ci)


# ---------------------------------------------------------------------------------------------
# Per-episode aggregates


@dataclass(frozen=True)
class _Episodes:
    """One arm's steps folded per episode (episodes sorted by episode_id)."""

    ids: np.ndarray
    step_episode: np.ndarray  # episode position of each step of the group
    steps: np.ndarray
    queries: np.ndarray
    wrong: np.ndarray  # queried and agent_action != oracle_action
    not_optimal: np.ndarray | None  # queried and not agent_action_optimal
    avoided: np.ndarray | None  # 1.0 if any queried step would have terminated
    success: np.ndarray | None  # 1.0 if the episode's raw reward reached +1 (the goal)
    expert_steps: np.ndarray | None  # steps the expert acted (a query's hand-over: its burden)

    @classmethod
    def fold(cls, steps: TableLike, rows: np.ndarray) -> _Episodes:
        """Per-episode sums with bincount (vectorised over all steps of the group)."""
        ids, inverse = np.unique(_column(steps, "episode_id")[rows], return_inverse=True)
        queried = _column(steps, "queried")[rows].astype(bool)
        agent = _column(steps, "agent_action")[rows]
        oracle = _column(steps, "oracle_action")[rows]

        def per_episode(mask: np.ndarray) -> np.ndarray:
            return np.bincount(inverse, weights=mask.astype(np.float64), minlength=ids.size)

        not_optimal = avoided = None
        if _has(steps, "agent_action_optimal"):
            optimal = _column(steps, "agent_action_optimal")[rows].astype(bool)
            not_optimal = per_episode(queried & ~optimal)
        if _has(steps, "agent_would_terminate"):
            would = _column(steps, "agent_would_terminate")[rows].astype(bool)
            avoided = (per_episode(queried & would) > 0).astype(np.float64)
        success = expert_steps = None
        if _has(steps, "expert_acting"):
            expert_steps = per_episode(_column(steps, "expert_acting")[rows].astype(bool))
        if _has(steps, "raw_reward"):  # only the goal step has a positive raw reward
            raw = _column(steps, "raw_reward")[rows].astype(np.float64)
            success = (per_episode(raw > 0) > 0).astype(np.float64)
        return cls(
            ids=ids,
            step_episode=inverse,
            steps=per_episode(np.ones(rows.size, dtype=bool)),
            queries=per_episode(queried),
            wrong=per_episode(queried & (agent != oracle)),
            not_optimal=not_optimal,
            avoided=avoided,
            success=success,
            expert_steps=expert_steps,
        )


def _success_per_episode(episodes: TableLike, arm: str, ids: np.ndarray) -> np.ndarray:
    """Success of each episode in `ids` from the episodes table; the id sets must agree."""
    if _num_rows(episodes) == 0:
        raise ValueError(f"episodes table has no rows for arm={arm!r}")
    mask = _column(episodes, "arm").astype(str) == arm
    ep_ids = _column(episodes, "episode_id")[mask]
    success = _column(episodes, "success")[mask].astype(bool)
    if ep_ids.size != np.unique(ep_ids).size:
        raise ValueError(f"duplicate episode ids in episodes for arm={arm!r}")
    order = np.argsort(ep_ids)
    if not np.array_equal(ep_ids[order], ids):
        missing = np.setdiff1d(ids, ep_ids)[:5].tolist()
        extra = np.setdiff1d(ep_ids, ids)[:5].tolist()
        raise ValueError(
            f"arm={arm!r}: episode ids differ between steps and episodes "
            f"(only in steps: {missing}, only in episodes: {extra})"
        )
    return success[order].astype(np.float64)


# ---------------------------------------------------------------------------------------------
# Public tables


def _group_metrics(
    steps: TableLike,
    episodes: TableLike | None,
    group: _Group,
    counts: np.ndarray | None,
    confidence: float,
    ranking_ci: bool,
) -> list[tuple[str, _Stat, float]]:
    """(metric, (value, lo, hi), n) for one arm, in METRICS order."""
    rows = group.rows
    ep = _Episodes.fold(steps, rows)
    n_ep, n_queries, ones = ep.ids.size, ep.queries.sum(), np.ones(ep.ids.size)
    out: list[tuple[str, _Stat, float]] = [
        (QUERYING_ACCURACY, _ratio_with_ci(ep.wrong, ep.queries, counts, confidence), n_queries)
    ]
    if ep.not_optimal is not None:
        stat = _ratio_with_ci(ep.not_optimal, ep.queries, counts, confidence)
        out.append((QUERYING_NOT_OPTIMAL, stat, n_queries))
    if ep.avoided is not None:
        out.append((TERMINAL_AVOIDANCE, _ratio_with_ci(ep.avoided, ones, counts, confidence), n_ep))
    success = ep.success
    if episodes is not None:
        from_episodes = _success_per_episode(episodes, group.arm, ep.ids)
        if success is not None and not np.array_equal(success, from_episodes):
            raise ValueError(f"arm={group.arm!r}: success differs from the steps")
        success = from_episodes
    if success is not None:
        out.append((SUCCESS_RATE, _ratio_with_ci(success, ones, counts, confidence), n_ep))
    out.append((QUERIES_PER_EPISODE, _ratio_with_ci(ep.queries, ones, counts, confidence), n_ep))
    if ep.expert_steps is not None:
        stat = _ratio_with_ci(ep.expert_steps, ones, counts, confidence)
        out.append((EXPERT_STEPS_PER_EPISODE, stat, n_ep))
    if not _has(steps, "score"):
        return out
    scores = _column(steps, "score")[rows].astype(np.float64)
    labels = [
        ("agent_action_optimal", True, AUROC_NOT_OPTIMAL, AUPRC_NOT_OPTIMAL),
        ("agent_would_terminate", False, AUROC_WOULD_TERMINATE, AUPRC_WOULD_TERMINATE),
    ]
    for column, negate, auc_name, ap_name in labels:
        if not _has(steps, column):
            continue
        label = _column(steps, column)[rows].astype(bool)
        auc, ap = _ranking_with_ci(
            scores,
            ~label if negate else label,
            ep.step_episode,
            counts if ranking_ci else None,
            confidence,
        )
        out += [(auc_name, auc, rows.size), (ap_name, ap, rows.size)]
    return out


def summary_table(
    steps: TableLike,
    episodes: TableLike | None = None,
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
    ranking_ci: bool = True,
) -> pd.DataFrame:
    """One row per (arm, metric): value, ci_low, ci_high, n (denominator), n_episodes."""
    for table in (steps, episodes):
        if table is not None:
            _require_single(table, "split")
            _require_single(table, "study")
    if n_resamples < 0 or not 0.0 < confidence < 1.0:
        raise ValueError("need n_resamples >= 0 and 0 < confidence < 1")
    records: list[dict[str, object]] = []
    for group in _groups(steps):
        n_ep = np.unique(_column(steps, "episode_id")[group.rows]).size
        # A fresh generator per arm: results do not depend on which other arms are present.
        rng = np.random.default_rng(seed)
        counts = bootstrap_counts(n_ep, n_resamples, rng) if n_resamples else None
        for metric, (value, lo, hi), n in _group_metrics(
            steps, episodes, group, counts, confidence, ranking_ci
        ):
            records.append(
                {
                    "arm": group.arm,
                    "method": group.method,
                    "agent": group.agent,
                    "tau": group.tau,
                    "metric": metric,
                    "value": value,
                    "ci_low": lo,
                    "ci_high": hi,
                    "n": int(n),
                    "n_episodes": n_ep,
                }
            )
    frame = pd.DataFrame.from_records(records, columns=list(SUMMARY_COLUMNS))
    return frame.astype({"tau": "float64", "value": "float64", "n": "int64"})


def threshold_table(steps: TableLike) -> pd.DataFrame:
    """Per arm of a tau grid: query rate, queries per episode and querying accuracy."""
    _require_single(steps, "split")
    _require_single(steps, "study")
    records = []
    for group in _groups(steps):
        ep = _Episodes.fold(steps, group.rows)
        n_steps, n_queries = ep.steps.sum(), ep.queries.sum()
        record: dict[str, object] = dict(
            arm=group.arm,
            method=group.method,
            tau=group.tau,
            n_episodes=ep.ids.size,
            n_steps=int(n_steps),
            n_queries=int(n_queries),
            query_rate=float(_ratio(np.array(n_queries), np.array(n_steps))),
            queries_per_episode=n_queries / ep.ids.size,
            querying_accuracy=float(_ratio(np.array(ep.wrong.sum()), np.array(n_queries))),
        )
        if ep.not_optimal is not None:
            record[QUERYING_NOT_OPTIMAL] = float(
                _ratio(np.array(ep.not_optimal.sum()), np.array(n_queries))
            )
        records.append(record)
    return pd.DataFrame.from_records(records, columns=_THRESHOLD_COLUMNS)


EXPERT_COLUMNS: tuple[str, ...] = (
    "arm",
    "method",
    "tau",
    "n_episodes",
    "expert_steps",
    "expert_steps_per_episode",
    "agreement_with_oracle",
    "agreement_ci_low",
    "agreement_ci_high",
    "median_latency_s",
)


def expert_table(
    steps: TableLike, *, n_resamples: int = 2000, confidence: float = 0.95, seed: int = 0
) -> pd.DataFrame:
    """Per arm, what its expert did: steps it acted, agreement of its actions with the oracle's
    (shadow) answer on those steps, with an episode-bootstrap CI, and the median answer latency
    (NaN where no person answered). Used for `hilq console`'s human arms."""
    records: list[dict[str, object]] = []
    for group in _groups(steps):
        rows = group.rows
        ids, inverse = np.unique(_column(steps, "episode_id")[rows], return_inverse=True)
        acting = _column(steps, "expert_acting")[rows].astype(bool)
        agree = acting & (
            _column(steps, "executed_action")[rows] == _column(steps, "oracle_action")[rows]
        )

        per_episode = [
            np.bincount(inverse, weights=mask.astype(np.float64), minlength=ids.size)
            for mask in (agree, acting)
        ]
        rng = np.random.default_rng(seed)
        counts = bootstrap_counts(ids.size, n_resamples, rng) if n_resamples else None
        value, lo, hi = _ratio_with_ci(*per_episode, counts, confidence)
        latency = _floats_or_nan(steps, "answer_latency_s")[rows][acting]
        latency = latency[~np.isnan(latency)]
        records.append(
            {
                "arm": group.arm,
                "method": group.method,
                "tau": group.tau,
                "n_episodes": int(ids.size),
                "expert_steps": int(acting.sum()),
                "expert_steps_per_episode": float(acting.sum() / ids.size),
                "agreement_with_oracle": value,
                "agreement_ci_low": lo,
                "agreement_ci_high": hi,
                "median_latency_s": float(np.median(latency)) if latency.size else float("nan"),
            }
        )
    return pd.DataFrame.from_records(records, columns=list(EXPERT_COLUMNS))


def paired_difference(
    a: np.ndarray | Sequence[float],
    b: np.ndarray | Sequence[float],
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(mean of a - b, ci_low, ci_high) over paired episodes (entry k of both is one episode),
    with a bootstrap that resamples the pairs."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape or a.size == 0:
        raise ValueError(
            f"need two equal-length, non-empty 1-D arrays of paired values: {a.shape}, {b.shape}"
        )
    # The mean difference is a ratio with unit denominators: bootstrap_ratio resamples pairs.
    return bootstrap_ratio(
        a - b, np.ones(a.size), n_resamples=n_resamples, confidence=confidence, seed=seed
    )
