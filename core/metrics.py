"""Headline metrics from result rows alone: ratios with episode-bootstrap CIs, AUROC and AUPRC.

Maths only, no I/O: every function takes tables (pyarrow or pandas) with the columns of
`core.results` and returns numbers or a tidy pandas DataFrame. The bootstrap resamples
EPISODES (steps of one episode are not independent): per-episode numerators and denominators are
summed under a matrix of resample counts, so all metrics of one arm share the same resamples,
and a fresh generator per arm means arms with the same episode count draw the same episode
positions (a paired bootstrap when they ran the same episode ids).

Each metric is declared once (`METRIC_DEFS`: the per-episode sums it divides, its unit, label
and decimals); the summary and threshold tables, `core.replicated`'s ratios and every report's
numbers (`format_value`, `format_interval`) are derived from the declarations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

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
RAW_RETURN_PER_EPISODE = "raw_return_per_episode"
AUROC_NOT_OPTIMAL = "auroc_not_optimal"
AUPRC_NOT_OPTIMAL = "auprc_not_optimal"
AUROC_WOULD_TERMINATE = "auroc_would_terminate"
AUPRC_WOULD_TERMINATE = "auprc_would_terminate"
AGREEMENT_WITH_ORACLE = "agreement_with_oracle"
MEDIAN_LATENCY_S = "median_latency_s"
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

# Then every ratio metric's point value (`ratio_metrics`).
_THRESHOLD_COLUMNS = (
    "arm",
    "method",
    "tau",
    "n_episodes",
    "n_steps",
    "n_queries",
    "query_rate",
    "mean_length",
)

# Bounds the (resamples x steps) weight blocks of the ranking bootstrap (~8-16 MB each).
_RANK_BLOCK_ELEMENTS = 2_000_000


# ---------------------------------------------------------------------------------------------
# Table access


def column(table: TableLike, name: str) -> np.ndarray:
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


def require_single(table: TableLike, name: str) -> None:
    """Refuse rows from several values of `name` (pooling validation with test rows, or two
    studies, would be silently wrong)."""
    if _has(table, name) and _num_rows(table):
        values = np.unique(column(table, name).astype(str))
        if len(values) > 1:
            raise ValueError(f"rows from several {name}s {list(values)}; filter to one first")


@dataclass(frozen=True)
class ArmGroup:
    """One arm's rows: its id, its (single) method, agent and tau, and its row indices."""

    arm: str
    method: str
    agent: str
    tau: float
    rows: np.ndarray


def arm_groups(table: TableLike) -> list[ArmGroup]:
    """One group per arm, sorted by arm id."""
    if _num_rows(table) == 0:
        return []
    arm = column(table, "arm").astype(str)
    arms, code = np.unique(arm, return_inverse=True)
    groups = []
    for c, name in enumerate(arms):
        rows = np.flatnonzero(code == c)
        values = {}
        for col in ("method", "agent", "tau"):
            if not _has(table, col):
                values[col] = "" if col != "tau" else float("nan")
                continue
            v = np.unique(column(table, col)[rows])
            if v.size != 1:
                raise ValueError(f"arm {name!r} has several {col}s {list(v)}")
            values[col] = v[0]
        groups.append(
            ArmGroup(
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


def ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den elementwise, NaN where den is 0 (undefined, not 0)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _ratio_with_ci(
    num: np.ndarray, den: np.ndarray, counts: np.ndarray | None, confidence: float
) -> tuple[float, float, float]:
    """Point ratio sum(num)/sum(den) and its bootstrap interval under `counts`."""
    value = float(ratio(np.array(num.sum()), np.array(den.sum())))
    if counts is None:
        return value, float("nan"), float("nan")
    lo, hi = _percentiles(ratio(counts @ num, counts @ den), confidence)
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
class Episodes:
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
    raw_return: np.ndarray | None = None  # the env's own reward, summed (unshaped)

    @classmethod
    def fold(cls, steps: TableLike, rows: np.ndarray) -> Episodes:
        """Per-episode sums with bincount (vectorised over all steps of the group)."""
        ids, inverse = np.unique(column(steps, "episode_id")[rows], return_inverse=True)
        queried = column(steps, "queried")[rows].astype(bool)
        agent = column(steps, "agent_action")[rows]
        oracle = column(steps, "oracle_action")[rows]

        def per_episode(mask: np.ndarray) -> np.ndarray:
            return np.bincount(inverse, weights=mask.astype(np.float64), minlength=ids.size)

        not_optimal = avoided = None
        if _has(steps, "agent_action_optimal"):
            optimal = column(steps, "agent_action_optimal")[rows].astype(bool)
            not_optimal = per_episode(queried & ~optimal)
        if _has(steps, "agent_would_terminate"):
            would = column(steps, "agent_would_terminate")[rows].astype(bool)
            avoided = (per_episode(queried & would) > 0).astype(np.float64)
        success = expert_steps = raw_return = None
        if _has(steps, "expert_acting"):
            expert_steps = per_episode(column(steps, "expert_acting")[rows].astype(bool))
        if _has(steps, "raw_reward"):  # only the goal step has a positive raw reward
            raw = column(steps, "raw_reward")[rows].astype(np.float64)
            success = (per_episode(raw > 0) > 0).astype(np.float64)
            raw_return = np.bincount(inverse, weights=raw, minlength=ids.size)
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
            raw_return=raw_return,
        )


def fold_arm(steps: TableLike, episodes: TableLike | None, group: ArmGroup) -> Episodes:
    """One arm's per-episode sums; success comes from `episodes` when given (checked against
    the steps' raw reward where they have it)."""
    ep = Episodes.fold(steps, group.rows)
    if episodes is None:
        return ep
    success = _success_per_episode(episodes, group.arm, ep.ids)
    if ep.success is not None and not np.array_equal(ep.success, success):
        raise ValueError(f"arm={group.arm!r}: success differs from the steps")
    return replace(ep, success=success)


def _success_per_episode(episodes: TableLike, arm: str, ids: np.ndarray) -> np.ndarray:
    """Success of each episode in `ids` from the episodes table; the id sets must agree."""
    if _num_rows(episodes) == 0:
        raise ValueError(f"episodes table has no rows for arm={arm!r}")
    mask = column(episodes, "arm").astype(str) == arm
    ep_ids = column(episodes, "episode_id")[mask]
    success = column(episodes, "success")[mask].astype(bool)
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
# Metric declarations: the summary and threshold tables, `core.replicated`'s ratios and every
# report's formatting are derived from these, so a new ratio metric is one `Metric` line.

PERCENT = "percent"  # a share in [0, 1]: printed as 100 x value with "%", or as points
FRACTION = "fraction"  # a value in [0, 1] printed as is (AUROC, AUPRC)
RATE = "rate"  # a count per episode (or per any other count), printed as is
SECONDS = "seconds"  # a duration, printed with " s"
REWARD = "reward"  # a sum of rewards per episode (of either sign), printed as is
UNITS = (PERCENT, FRACTION, RATE, SECONDS, REWARD)
EPISODE_SUMS = tuple(f.name for f in fields(Episodes) if f.name not in ("ids", "step_episode"))


@dataclass(frozen=True)
class Metric:
    """One metric: the per-episode sums it divides, its unit, and how the report prints it."""

    name: str
    numerator: str | None  # an EPISODE_SUMS field; None: not a ratio of them (computed apart)
    denominator: str | None  # an EPISODE_SUMS field; None: one per episode
    unit: str  # one of UNITS
    label: str
    decimals: int  # as the report prints it (of 100 x value for PERCENT)

    def __post_init__(self) -> None:
        """A misspelt sum or unit fails at import, not in the report."""
        if self.unit not in UNITS:
            raise ValueError(f"metric {self.name!r}: unit {self.unit!r} not in {UNITS}")
        for sum_ in (self.numerator, self.denominator):
            if sum_ is not None and sum_ not in EPISODE_SUMS:
                raise ValueError(f"metric {self.name!r}: {sum_!r} not in {EPISODE_SUMS}")
        if self.numerator is None and self.denominator is not None:
            raise ValueError(f"metric {self.name!r}: a denominator needs a numerator")

    @property
    def bounds(self) -> tuple[float, float]:
        """The values it can take (an interval is clipped to them)."""
        if self.unit == REWARD:
            return (-math.inf, math.inf)
        return (0.0, 1.0) if self.unit in (PERCENT, FRACTION) else (0.0, math.inf)


# The summary table's metrics, in its order: the ratios, then the scores' ranking quality
# (`_ranking_with_ci`).
METRIC_DEFS: tuple[Metric, ...] = (
    Metric(QUERYING_ACCURACY, "wrong", "queries", PERCENT,
           "Querying accuracy (intended != oracle)", 1),
    Metric(QUERYING_NOT_OPTIMAL, "not_optimal", "queries", PERCENT,
           "Queried steps with a non-optimal intended action", 1),
    Metric(TERMINAL_AVOIDANCE, "avoided", None, PERCENT, "Terminal-state avoidance", 1),
    Metric(SUCCESS_RATE, "success", None, PERCENT, "Success rate", 1),
    Metric(QUERIES_PER_EPISODE, "queries", None, RATE, "Queries per episode", 3),
    Metric(EXPERT_STEPS_PER_EPISODE, "expert_steps", None, RATE, "Expert steps per episode", 3),
    Metric(RAW_RETURN_PER_EPISODE, "raw_return", None, REWARD, "Return per episode (unshaped)", 3),
    Metric(AUROC_NOT_OPTIMAL, None, None, FRACTION, "AUROC not optimal", 3),
    Metric(AUPRC_NOT_OPTIMAL, None, None, FRACTION, "AUPRC not optimal", 3),
    Metric(AUROC_WOULD_TERMINATE, None, None, FRACTION, "AUROC would terminate", 3),
    Metric(AUPRC_WOULD_TERMINATE, None, None, FRACTION, "AUPRC would terminate", 3),
)  # fmt: skip
# What `expert_table` adds for `hilq console`'s arms (printed like the others).
EXPERT_DEFS: tuple[Metric, ...] = (
    Metric(AGREEMENT_WITH_ORACLE, None, None, PERCENT, "Agreement with A*", 1),
    Metric(MEDIAN_LATENCY_S, None, None, SECONDS, "Median answer latency", 2),
)
METRICS: tuple[str, ...] = tuple(m.name for m in METRIC_DEFS)


def ratio_metrics() -> tuple[Metric, ...]:
    """The declared ratios of per-episode sums, in declaration order."""
    return tuple(m for m in METRIC_DEFS if m.numerator is not None)


def metric_def(name: str) -> Metric:
    """The declaration of metric `name`; an undeclared name is an error."""
    for m in (*METRIC_DEFS, *EXPERT_DEFS):
        if m.name == name:
            return m
    raise ValueError(f"undeclared metric {name!r}")


def _ratio_sums(ep: Episodes, metric: Metric) -> tuple[np.ndarray, np.ndarray] | None:
    """A ratio metric's per-episode numerator and denominator; None if the steps lacked a
    column that one needs."""
    if metric.numerator is None:
        raise ValueError(f"metric {metric.name!r} is not a ratio of per-episode sums")
    num = getattr(ep, metric.numerator)
    den = np.ones(ep.ids.size) if metric.denominator is None else getattr(ep, metric.denominator)
    return None if num is None or den is None else (num, den)


def format_value(
    metric: str | Metric,
    value: float | None,
    *,
    points: bool = False,
    signed: bool = False,
    decimals: int | None = None,
) -> str:
    """One value as the reports print it, in the metric's unit with its decimals: a PERCENT
    metric as "12.3%", or with `points` as "12.3" (a difference: `signed`, "+1.2"); "n/a" if
    undefined."""
    m = metric if isinstance(metric, Metric) else metric_def(metric)
    if value is None or not math.isfinite(value):
        return "n/a"
    spec = f"{'+' if signed else ''}.{m.decimals if decimals is None else decimals}f"
    if m.unit == PERCENT:
        text = format(100 * value, spec)
        return text if points else f"{text}%"
    text = format(value, spec)
    return f"{text} s" if m.unit == SECONDS else text


def format_interval(
    metric: str | Metric,
    value: float | None,
    low: float | None,
    high: float | None,
    *,
    points: bool = False,
    signed: bool = False,
    decimals: int | None = None,
    suffix: str = "",
) -> str:
    """ "value`suffix` [low, high]", each as `format_value` prints it; "n/a" alone if the value
    is undefined."""
    if value is None or not math.isfinite(value):
        return "n/a"

    def one(x: float | None) -> str:
        return format_value(metric, x, points=points, signed=signed, decimals=decimals)

    return f"{one(value)}{suffix} [{one(low)}, {one(high)}]"


# ---------------------------------------------------------------------------------------------
# Public tables


def _group_metrics(
    steps: TableLike,
    episodes: TableLike | None,
    group: ArmGroup,
    counts: np.ndarray | None,
    confidence: float,
    ranking_ci: bool,
) -> list[tuple[str, _Stat, float]]:
    """(metric, (value, lo, hi), n) for one arm: the ratio metrics in declaration order (n:
    their denominator), then the ranking metrics (n: steps); those whose columns the steps
    lack are left out."""
    rows = group.rows
    ep = fold_arm(steps, episodes, group)
    out: list[tuple[str, _Stat, float]] = []
    for metric in ratio_metrics():
        sums = _ratio_sums(ep, metric)
        if sums is not None:
            out.append((metric.name, _ratio_with_ci(*sums, counts, confidence), sums[1].sum()))
    if not _has(steps, "score"):
        return out
    scores = column(steps, "score")[rows].astype(np.float64)
    labels = [
        ("agent_action_optimal", True, AUROC_NOT_OPTIMAL, AUPRC_NOT_OPTIMAL),
        ("agent_would_terminate", False, AUROC_WOULD_TERMINATE, AUPRC_WOULD_TERMINATE),
    ]
    for label_column, negate, auc_name, ap_name in labels:
        if not _has(steps, label_column):
            continue
        label = column(steps, label_column)[rows].astype(bool)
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
            require_single(table, "split")
            require_single(table, "study")
    if n_resamples < 0 or not 0.0 < confidence < 1.0:
        raise ValueError("need n_resamples >= 0 and 0 < confidence < 1")
    records: list[dict[str, object]] = []
    for group in arm_groups(steps):
        n_ep = np.unique(column(steps, "episode_id")[group.rows]).size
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


def threshold_table(steps: TableLike, episodes: TableLike | None = None) -> pd.DataFrame:
    """Per arm of a tau grid: step and query counts, query rate (per step), mean length and
    the point value of every ratio metric (NaN where the steps lack its column; success from
    `episodes` when given, as in `summary_table`)."""
    for table in (steps, episodes):
        if table is not None:
            require_single(table, "split")
            require_single(table, "study")
    ratios = ratio_metrics()
    records = []
    for group in arm_groups(steps):
        ep = fold_arm(steps, episodes, group)
        n_steps, n_queries = ep.steps.sum(), ep.queries.sum()
        record: dict[str, object] = dict(
            arm=group.arm,
            method=group.method,
            tau=group.tau,
            n_episodes=ep.ids.size,
            n_steps=int(n_steps),
            n_queries=int(n_queries),
            query_rate=float(ratio(np.array(n_queries), np.array(n_steps))),
            mean_length=float(n_steps / ep.ids.size),
        )
        for metric in ratios:
            sums = _ratio_sums(ep, metric)
            if sums is not None:
                num, den = sums
                record[metric.name] = float(ratio(np.array(num.sum()), np.array(den.sum())))
        records.append(record)
    columns = [*_THRESHOLD_COLUMNS, *(m.name for m in ratios)]
    return pd.DataFrame.from_records(records, columns=columns)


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
    for group in arm_groups(steps):
        rows = group.rows
        ids, inverse = np.unique(column(steps, "episode_id")[rows], return_inverse=True)
        acting = column(steps, "expert_acting")[rows].astype(bool)
        agree = acting & (
            column(steps, "executed_action")[rows] == column(steps, "oracle_action")[rows]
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
