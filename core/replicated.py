"""Statistics over study replicates: per-episode sums, intervals that respect shared
episodes, claim tests and verdicts.

Maths only, no I/O. A study has R replicates; replicate r has its own arms, and every replicate
ran the same test episode ids (the same seeds), so arms are paired by episode id within a
replicate and correlated across replicates. A statistic is a signed sum of per-replicate ratios
sum(num) / sum(den) (`RATIOS`), e.g. one arm's rate or a difference of two arms; its value is
the mean over replicates of the per-replicate values.

Its interval (`combine`) is the replicate-level one, widened by what replicates share: the
spread of the R values (s^2 / R, Student's t with R - 1 degrees of freedom) plus the variance
of the episode error common to all replicates (the off-diagonal covariance of the replicate
values under a bootstrap that draws one episode resample for every replicate and arm, normal
quantile), added in quadrature, and never narrower than the episode noise alone makes it.
Its coverage is a tested property (`tests/core/test_coverage.py`).
Claims are tested against the same interval (`check_claim`: p < 0.05 exactly when the 95%
interval excludes the null), combined (`all_of`) and decided as a Holm-corrected family
(`decide`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from core import metrics
from core.metrics import TableLike

PER_EPISODE_COLUMNS: tuple[str, ...] = ("arm", "episode_id", *metrics.EPISODE_SUMS)
HIERARCHICAL_COLUMNS: tuple[str, ...] = (
    "stat",
    "value",
    "ci_low",
    "ci_high",
    "p_value",
    "var_replicates",
    "var_shared",
    "var_episodes",
    "undefined_resamples",
    "n_replicates",
    "per_replicate",
    "n_episodes",
    "denominator",
    "degenerate",
)
# metric -> (numerator column, denominator column; None: one per episode), as declared.
RATIOS: dict[str, tuple[str, str | None]] = {
    m.name: (m.numerator, m.denominator) for m in metrics.METRIC_DEFS if m.numerator is not None
}
# The values each metric can take: an interval is clipped to its statistic's range (which
# keeps its coverage and every verdict: the nulls tested lie inside the range).
RANGES: dict[str, tuple[float, float]] = {m.name: m.bounds for m in metrics.ratio_metrics()}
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
    """One row per (arm, episode_id), sorted so, with the per-episode sums of
    `metrics.fold_arm` (success from `episodes` when given, as in `summary_table`); columns the
    steps table lacks are NaN."""
    for table in (steps, episodes):
        if table is not None:
            metrics.require_single(table, "split")
            metrics.require_single(table, "study")
    parts: list[pd.DataFrame] = []
    for group in metrics.arm_groups(steps):
        ep = metrics.fold_arm(steps, episodes, group)
        nan = np.full(ep.ids.size, np.nan)
        sums = {name: getattr(ep, name) for name in metrics.EPISODE_SUMS}
        frame = {name: nan if v is None else v for name, v in sums.items()}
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
# Intervals over replicates that share episodes


@dataclass(frozen=True)
class _EpisodeSet:
    """The episode ids one or more arms ran (a split's seeds): resampled once per draw, with
    one count vector shared by every replicate and arm that ran exactly these ids."""

    index: int
    ids: np.ndarray  # sorted episode ids
    arm: str  # the first arm seen with them (for error messages)

    @property
    def n_episodes(self) -> int:
        """How many episodes the set holds."""
        return int(self.ids.size)


class _Columns:
    """The per-episode table's arrays, read once for every replicate: row indices by arm,
    episode ids and float columns (on first use)."""

    def __init__(self, per_ep: pd.DataFrame):
        self.frame = per_ep
        arms = metrics.column(per_ep, "arm").astype(str)
        self.episode = metrics.column(per_ep, "episode_id").astype(np.int64)
        order = np.argsort(arms, kind="stable")
        names, starts = np.unique(arms[order], return_index=True)
        ends = [*starts[1:], arms.size]
        self.rows = {str(n): order[a:b] for n, a, b in zip(names, starts, ends, strict=True)}
        self._floats: dict[str, np.ndarray] = {}

    def floats(self, name: str) -> np.ndarray:
        """Column `name` as float64 (NaN for missing values)."""
        if name not in self._floats:
            if name not in self.frame.columns:
                raise ValueError(f"missing column {name!r}")
            self._floats[name] = self.frame[name].to_numpy(dtype=np.float64, na_value=np.nan)
        return self._floats[name]


@dataclass(frozen=True)
class _Replicate:
    """One replicate's needed per-episode columns, stacked per episode set, and how statistics
    combine them."""

    n_episodes: int
    matrices: dict[int, np.ndarray]  # episode set -> (episodes, columns) of that set's arms
    num: tuple[tuple[int, int], ...]  # per (arm, metric) pair: (episode set, numerator column)
    den: tuple[tuple[int, int], ...]  # per (arm, metric) pair: (episode set, denominator column)
    terms: tuple[tuple[np.ndarray, np.ndarray], ...]  # per statistic: (pair indices, signs)

    @classmethod
    def build(
        cls,
        table: _Columns,
        replicate: int,
        arms: Mapping[str, str],
        stats: list[tuple[str, tuple[Term, ...]]],
        sets: dict[bytes, _EpisodeSet],
    ) -> _Replicate:
        """Resolve names to this replicate's arms, group them by the episode ids they ran
        (registering new id sets in `sets`, shared across replicates), stack columns."""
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
        set_of: dict[str, int] = {}
        own: dict[bytes, str] = {}  # this replicate's episode sets -> the first arm on each
        for arm in dict.fromkeys(arm for arm, _ in pairs):
            rows = table.rows.get(arm, np.zeros(0, dtype=np.int64))
            if rows.size == 0:
                raise ValueError(f"replicate {replicate}: arm {arm!r} has no episodes")
            rows = rows[np.argsort(table.episode[rows], kind="stable")]
            ids = table.episode[rows]
            if np.any(ids[1:] == ids[:-1]):
                raise ValueError(f"replicate {replicate}: arm {arm!r} has duplicate episode ids")
            key = ids.tobytes()
            for other in {sets[k].index: sets[k] for k in own if k != key}.values():
                if np.intersect1d(other.ids, ids, assume_unique=True).size:
                    # One split's arms ran the same seeds: pairing needs exactly the same ones.
                    raise ValueError(
                        f"replicate {replicate}: arms {own[other.ids.tobytes()]!r} and {arm!r} "
                        "ran different episode ids that overlap (a paired comparison needs the "
                        "same ones)"
                    )
            if key not in sets:
                sets[key] = _EpisodeSet(len(sets), ids, arm)
            own.setdefault(key, arm)
            rows_of[arm], set_of[arm] = rows, sets[key].index
        columns: dict[tuple[str, str], tuple[int, int]] = {}
        stacked: dict[int, list[np.ndarray]] = {}
        num, den = [], []
        for arm, metric in pairs:
            g = set_of[arm]
            for name, out in zip(RATIOS[metric], (num, den), strict=True):
                key = (arm, name if name is not None else _ONES)
                if key not in columns:
                    cols = stacked.setdefault(g, [])
                    columns[key] = (g, len(cols))
                    if name is None:
                        cols.append(np.ones(rows_of[arm].size))
                    else:
                        cols.append(table.floats(name)[rows_of[arm]])
                out.append(columns[key])
        matrices = {g: np.column_stack(cols) for g, cols in stacked.items()}
        return cls(
            n_episodes=int(sum(m.shape[0] for m in matrices.values())),
            matrices=matrices,
            num=tuple(num),
            den=tuple(den),
            terms=tuple(terms),
        )

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per (arm, metric) pair: its ratio and its denominator's sum over all episodes."""
        sums = {g: m.sum(axis=0) for g, m in self.matrices.items()}
        num = np.array([sums[g][c] for g, c in self.num], dtype=np.float64)
        den = np.array([sums[g][c] for g, c in self.den], dtype=np.float64)
        return metrics.ratio(num, den), den

    def values(self, counts: Mapping[int, np.ndarray] | None, n_draws: int = 1) -> np.ndarray:
        """(draws, statistics) values under per-set episode `counts` (each (draws, episodes));
        None: the point estimate, one row."""
        sums = {
            g: m.sum(axis=0)[None, :] if counts is None else counts[g] @ m
            for g, m in self.matrices.items()
        }
        out = np.empty((1 if counts is None else n_draws, len(self.terms)))
        if not self.num:
            return out
        num = np.column_stack([sums[g][:, c] for g, c in self.num])
        den = np.column_stack([sums[g][:, c] for g, c in self.den])
        ratios = metrics.ratio(num, den)
        for s, (idx, signs) in enumerate(self.terms):
            out[:, s] = (ratios[:, idx] * signs).sum(axis=1)
        return out


def stat_range(terms: Sequence[Term]) -> tuple[float, float]:
    """The smallest and largest value a statistic can take (its terms' metric ranges)."""
    low = high = 0.0
    for term in terms:
        lo, hi = RANGES[term.metric]
        a, b = term.sign * lo, term.sign * hi
        low, high = low + min(a, b), high + max(a, b)
    return low, high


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


# Resamples x episodes counts held at once (8 bytes each): 32 MiB, whatever the study's size.
_COUNT_BLOCK = 4_000_000


def _components(sets: Sequence[_EpisodeSet]) -> list[tuple[np.ndarray, list[_EpisodeSet]]]:
    """Episode sets grouped where they overlap (replicates of one split; a replicate with
    fewer episodes than another), each group with the union of its ids; disjoint sets (other
    splits) stay apart, so they are resampled independently."""
    parent = list(range(len(sets)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, a in enumerate(sets):
        for j in range(i):
            if root(i) != root(j) and np.intersect1d(a.ids, sets[j].ids).size:
                parent[root(i)] = root(j)
    groups: dict[int, list[_EpisodeSet]] = {}
    for i, e in enumerate(sets):
        groups.setdefault(root(i), []).append(e)
    return [
        (np.unique(np.concatenate([e.ids for e in members])), members)
        for members in groups.values()
    ]


def shared_episode_draws(
    reps: Sequence[_Replicate],
    sets: Mapping[bytes, _EpisodeSet],
    n_stats: int,
    n_resamples: int,
    seed: int,
) -> np.ndarray:
    """(resamples, replicates, statistics) bootstrap values: each draw resamples the episode
    ids once, and those counts serve every replicate and arm that ran them (the replicates
    share test seeds, so their episode errors are correlated; resampling them apart would
    under-count that part of the variance by about a factor R). Ids that no other set shares
    (another split) are resampled on their own."""
    out = np.full((n_resamples, len(reps), n_stats), np.nan)
    groups = _components(sorted(sets.values(), key=lambda e: e.index))
    streams = np.random.SeedSequence(seed).spawn(len(groups))
    rngs = [np.random.default_rng(s) for s in streams]
    where = [{e.index: np.searchsorted(union, e.ids) for e in members} for union, members in groups]
    widest = max((union.size for union, _ in groups), default=1)
    block = max(1, _COUNT_BLOCK // max(widest, 1))
    for start in range(0, n_resamples, block):
        b = min(block, n_resamples - start)
        counts: dict[int, np.ndarray] = {}
        for (union, _), pos, rng in zip(groups, where, rngs, strict=True):
            drawn = metrics.bootstrap_counts(union.size, b, rng)
            counts |= {index: drawn[:, p] for index, p in pos.items()}
        for i, rep in enumerate(reps):
            out[start : start + b, i, :] = rep.values(counts, b)
    return out


@dataclass(frozen=True)
class Interval:
    """A pooled statistic's estimate: the mean of R replicate values, with the replicate-level t
    interval widened by the part of the episode error that every replicate shares."""

    value: float
    ci_low: float
    ci_high: float
    var_replicates: float  # s^2 / R: the replicate values' spread (agents and own episodes)
    var_shared: float  # mean off-diagonal bootstrap covariance: the shared episodes' part
    var_episodes: float  # 1' C 1 / R^2: the whole episode part (the mean's bootstrap variance)
    n_replicates: int
    undefined_resamples: int  # draws where some replicate's value was 0/0 (dropped)


def half_width(
    var_replicates: float,
    var_shared: float,
    var_episodes: float,
    n_replicates: int,
    confidence: float = 0.95,
) -> float:
    """The interval's half-width: each variance part with its own quantile, added in quadrature
    (Student's t with R - 1 degrees of freedom for the part estimated from R replicates, the
    normal for the part estimated from thousands of episodes), and never narrower than the
    episodes alone make it, z sqrt(var_episodes): a few replicates can agree by chance, but
    their spread cannot be below their own episode noise, which the bootstrap measures well
    (the modified Knapp-Hartung interval of meta-analysis floors its scale the same way). One
    replicate: the episode part alone. Simulated, this covers 95-99%, 97% on average
    (`tests/core/coverage_sim.py`); without the floor 96% on average but, now and then, an
    interval far narrower than one replicate's own noise; Satterthwaite's degrees of freedom
    for the sum instead of the quadrature covered 92-94% with R = 3."""
    from scipy.special import ndtri, stdtrit  # the quantile functions, without stats' overhead

    tail = 0.5 + confidence / 2
    z = float(ndtri(tail))
    floor = z * math.sqrt(var_episodes)
    if n_replicates < 2:
        return floor
    t = float(stdtrit(n_replicates - 1, tail))
    return max(math.sqrt(t * t * var_replicates + z * z * var_shared), floor)


def combine(
    per_rep: np.ndarray,
    draws: np.ndarray | None,
    confidence: float = 0.95,
    *,
    floor: float = 0.0,
) -> Interval:
    """The interval of mean(per_rep) from R replicate values and their (resamples, R) shared
    episode bootstrap values; the episode part is never below `floor` (`episode_floor`).

    Write replicate r's value as mu + a_r + e_r, e_r its episode error. The replicates ran the
    same episodes, so e_r = e + u_r: a part e that all of them share and their own parts u_r.
    The sample variance s^2 of the values estimates Var(a_r + u_r) without bias but cannot see
    e, so Var(mean) = s^2 / R + Var(e). Var(e) is the covariance of two replicates' values under
    a bootstrap that resamples the episodes once for all of them: the mean off-diagonal entry
    of their covariance matrix C (clipped at 0). `half_width` turns the two parts into an
    interval. With one replicate only the episode part is known: C itself, the normal quantile
    (the agent-to-agent variance is unknown, and verdicts say so).
    """
    nan = float("nan")
    r = per_rep.size
    value = float(np.mean(per_rep))
    undefined = 0
    cov = None
    if draws is not None and draws.shape[0] > 1:
        ok = np.isfinite(draws).all(axis=1)
        undefined = int((~ok).sum())
        if ok.sum() > 1:
            cov = np.atleast_2d(np.cov(draws[ok], rowvar=False))
    if not np.isfinite(value) or cov is None:
        return Interval(value, nan, nan, nan, nan, nan, r, undefined)
    episodes = max(float(cov.sum()) / r**2, 0.0, floor)
    if r > 1:
        shared = max(float((cov.sum() - np.trace(cov)) / (r * (r - 1))), 0.0)
        spread = float(np.var(per_rep, ddof=1)) / r
    else:
        spread, shared = nan, episodes
    half = half_width(spread, shared, episodes, r, confidence)
    return Interval(value, value - half, value + half, spread, shared, episodes, r, undefined)


def p_value(
    value: float,
    var_replicates: float,
    var_shared: float,
    var_episodes: float,
    n_replicates: int,
    null: float = 0.0,
    *,
    denominator: float = math.nan,
) -> float:
    """Two-sided p of `value` against `null`: the 1 - confidence at which the interval's edge
    reaches `null`, so p < 0.05 exactly when the 95% interval excludes it (NaN if undefined).
    A finite `denominator`: the value is a rate in [0, 1] whose interval, where the symmetric
    one reaches a bound, is its union with `score_interval` (`hierarchical`)."""
    if not (np.isfinite(value) and np.isfinite(var_shared) and np.isfinite(var_episodes)):
        return float("nan")
    if n_replicates >= 2 and not np.isfinite(var_replicates):
        return float("nan")
    gap = abs(value - null)
    if gap == 0:
        return 1.0
    parts = (var_replicates, var_shared, var_episodes, n_replicates)
    p = _p_of_gap(gap, parts)
    if not np.isfinite(denominator):
        return p
    # The score interval holds `null` when |value - null| <= sqrt(k null (1 - null)): with
    # k = half^2 / (value (1 - value)), when half >= the gap rescaled to the value's own
    # variance; at a bound (k = z^2 / denominator), when z >= a closed-form gap.
    # Below `switch` (the 1 - confidence at which the symmetric interval reaches the nearer
    # bound) the interval is the union: the null is excluded when both exclude it.
    at_null, at_value = null * (1.0 - null), value * (1.0 - value)
    switch = _p_of_gap(min(value, 1.0 - value), parts) if at_value > 0 else 1.0
    if p >= switch or at_null <= 0:
        return p  # the symmetric interval decides; no score interval reaches another bound
    if at_value <= 0:
        from scipy.special import ndtr

        score = max(float(2.0 * ndtr(-gap * math.sqrt(denominator / at_null))), _P_FLOOR)
    else:
        score = _p_of_gap(gap * math.sqrt(at_value / at_null), parts)
    return min(switch, max(p, score))


_P_FLOOR = 1e-15  # below what a double resolves: reported as "< 1e-15"


def _p_of_gap(gap: float, parts: tuple[float, float, float, int]) -> float:
    """The 1 - confidence at which `half_width` of `parts` equals `gap`."""
    from scipy.optimize import brentq

    def excess(alpha: float) -> float:
        return half_width(*parts, 1.0 - alpha) - gap

    if excess(_P_FLOOR) <= 0:
        return _P_FLOOR
    return float(brentq(excess, _P_FLOOR, 1.0, xtol=1e-18, rtol=1e-10))


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error); NaN entries stay NaN and are
    not counted in the family."""
    p = np.asarray(p_values, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    m = ok.size
    if m == 0:
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    running = 0.0
    for k, i in enumerate(order):
        running = max(running, min(1.0, (m - k) * p[i]))
        out[i] = running
    return out


def score_interval(
    value: float, half: float, denominator: float, confidence: float = 0.95
) -> tuple[float, float]:
    """Wilson's score interval of a rate in [0, 1], with the effective number of episodes that
    makes its width at the estimate `half` (the variance re-evaluated at each candidate rate
    instead of at the estimate: asymmetric near a bound, where the symmetric interval misses
    on one side); at a bound, where the episodes show no noise to measure, with
    `denominator` episodes (one replicate's: as if every replicate had met the same ones with
    the same outcomes), so never zero-width: [n / (n + z^2), 1] when every episode succeeded."""
    from scipy.special import ndtri

    at_value = value * (1.0 - value)
    if at_value > 0:
        k = half * half / at_value
    else:
        z = float(ndtri(0.5 + confidence / 2))
        k = z * z / denominator
    center = (value + k / 2) / (1 + k)
    radius = math.sqrt(k * at_value + k * k / 4) / (1 + k)
    # Rounding must not put the estimate outside (at a bound the edge is exactly the bound).
    return min(max(center - radius, 0.0), value), max(min(center + radius, 1.0), value)


def episode_floor(terms: Sequence[Term], denominators: np.ndarray) -> float:
    """The least episode variance of a statistic of several terms on bounded metrics: per term,
    half a pseudo-episode each way among its mean per-replicate `denominators` (the
    Agresti-Min interval of a paired difference with no discordant episode, +-z / n), so that a
    difference of two rates at their bound is never zero-width; 0 for unbounded metrics."""
    floor = 0.0
    for term, n in zip(terms, denominators, strict=True):
        low, high = RANGES[term.metric]
        if math.isfinite(high - low) and n > 0:
            floor += (term.sign * (high - low)) ** 2 / (2.0 * n * n)
    return floor


def _scored(terms: Sequence[Term]) -> bool:
    """Whether a statistic is one rate in [0, 1] (its interval: `score_interval`)."""
    return len(terms) == 1 and terms[0].sign == 1.0 and RANGES[terms[0].metric] == (0.0, 1.0)


def degenerate(terms: Sequence[Term], ratios: np.ndarray, per_rep: np.ndarray) -> str:
    """Why a statistic's replicate values cannot carry an interval of their own, or "": every
    term at its metric's bound in every replicate (`ratios`: replicates x terms; the episodes
    show no noise), or all replicates equal (no spread to estimate)."""
    if not np.isfinite(per_rep).all():
        return ""
    ranges = np.array([RANGES[t.metric] for t in terms])
    at_bound = (ratios == ranges[:, 0]) | (ratios == ranges[:, 1])
    if np.isfinite(ranges).all() and at_bound.all():
        return "every replicate at the metric's bound"
    if per_rep.size > 1 and (per_rep == per_rep[0]).all():
        return "all replicates equal"
    return ""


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
    per-replicate value and its interval (`combine`: the replicate-level t interval widened by
    the shared episodes' part of the variance, floored by `episode_floor`; a single rate's,
    where it reaches the bound, joined with its `score_interval`; clipped to the statistic's
    range), the p-value against 0, and a `degenerate` flag."""
    rows = hierarchical_looks(
        per_ep, arm_of, stats, [len(arm_of)], n_resamples=n_resamples, confidence=confidence,
        seed=seed,
    )  # fmt: skip
    return rows[0]


def hierarchical_looks(
    per_ep: pd.DataFrame,
    arm_of: Mapping[int, Mapping[str, str]],
    stats: Stats,
    looks: Sequence[int],
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> list[pd.DataFrame]:
    """`hierarchical` of the first looks[k] replicates (sorted key order of `arm_of`) for each
    k, from one set of bootstrap draws: the numbers `hierarchical` gives each subset when all
    replicates ran the same episodes (a sequential study's looks)."""
    if n_resamples < 0 or not 0.0 < confidence < 1.0:
        raise ValueError("need n_resamples >= 0 and 0 < confidence < 1")
    if not arm_of:
        raise ValueError("need at least one replicate")
    if not looks or any(not 1 <= r <= len(arm_of) for r in looks):
        raise ValueError(f"looks must lie in 1..{len(arm_of)}, got {list(looks)}")
    checked = _check_stats(stats)
    order = sorted(arm_of)
    sets: dict[bytes, _EpisodeSet] = {}
    table = _Columns(per_ep)
    reps = [_Replicate.build(table, r, arm_of[r], checked, sets) for r in order]
    n_stats = len(checked)
    per_rep = np.vstack([rep.values(None) for rep in reps])  # (replicates, statistics)
    pairs = [rep.pairs() for rep in reps]  # per replicate: (ratios, denominators) per pair
    draws = (
        shared_episode_draws(reps, sets, n_stats, n_resamples, seed)
        if n_resamples > 1 and n_stats
        else None
    )
    by_index = {e.index: e for e in sets.values()}
    out = []
    for n_reps in looks:
        used = sorted({g for rep in reps[:n_reps] for g in rep.matrices})
        n_total = int(sum(u.size for u, _ in _components([by_index[g] for g in used])))
        records = []
        for s, (key, terms) in enumerate(checked):
            idx = reps[0].terms[s][0]
            ratios = np.array([pairs[i][0][idx] for i in range(n_reps)])
            dens = np.array([pairs[i][1][idx] for i in range(n_reps)]).mean(axis=0)
            shared = None if draws is None else draws[:, :n_reps, s]
            record = _look_record(terms, per_rep[:n_reps, s], shared, ratios, dens, confidence)
            records.append({"stat": key, **record, "n_episodes": n_total})
        frame = pd.DataFrame.from_records(records, columns=list(HIERARCHICAL_COLUMNS))
        floats = ("value", "ci_low", "ci_high", "p_value", "var_replicates", "var_shared")
        floats += ("var_episodes", "denominator")
        out.append(frame.astype(dict.fromkeys(floats, "float64")))
    return out


def _look_record(
    terms: tuple[Term, ...],
    values: np.ndarray,
    draws: np.ndarray | None,
    ratios: np.ndarray,
    dens: np.ndarray,
    confidence: float,
) -> dict[str, Any]:
    """One statistic's row at one look (but its key and episode count): the interval of its
    per-replicate `values` from the shared `draws`, joined with the score interval where it
    reaches the statistic's bound, clipped to its range, and the p-value against 0."""
    scored = _scored(terms)
    iv = combine(values, draws, confidence, floor=0.0 if scored else episode_floor(terms, dens))
    low, high = stat_range(terms)
    denominator = float(dens[0]) if scored else math.nan
    ci_low, ci_high = iv.ci_low, iv.ci_high
    reaches = np.isfinite(ci_low) and (ci_low <= low or ci_high >= high)
    if scored and reaches and np.isfinite(denominator):
        # Where the symmetric interval reaches the bound, its union with the score interval
        # of the same width: the score edge holds where the estimate's variance is
        # understated near the bound (few failures by chance), the symmetric one where the
        # variance does not shrink like a binomial's towards the bound (agent spread, shared
        # hard episodes).
        lo, hi = score_interval(iv.value, iv.ci_high - iv.value, denominator, confidence)
        ci_low, ci_high = min(ci_low, lo), max(ci_high, hi)
    n_reps = len(values)
    parts = (iv.var_replicates, iv.var_shared, iv.var_episodes, n_reps)
    return {
        "value": iv.value,
        "ci_low": max(ci_low, low) if np.isfinite(ci_low) else ci_low,
        "ci_high": min(ci_high, high) if np.isfinite(ci_high) else ci_high,
        "p_value": p_value(iv.value, *parts, denominator=denominator),
        "var_replicates": iv.var_replicates,
        "var_shared": iv.var_shared,
        "var_episodes": iv.var_episodes,
        "undefined_resamples": iv.undefined_resamples,
        "n_replicates": n_reps,
        "per_replicate": [float(v) for v in values],
        "denominator": denominator,
        "degenerate": degenerate(terms, ratios, values),
    }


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


# Fewer replicates than this: a verdict is provisional (the replicate-level variance rests on
# fewer than 4 degrees of freedom, and its normality cannot be checked).
MIN_FIRM_REPLICATES = 5
# A statistic undefined (0/0) in more of its bootstrap draws than this gets no verdict.
MAX_UNDEFINED_SHARE = 0.01


@dataclass(frozen=True)
class ClaimTest:
    """One claim about a pooled statistic, tested: its two-sided p against the claim's null,
    which side of the null the estimate lies on, and why it cannot be decided (or "")."""

    p_value: float
    direction: int  # +1: the claim's side, -1: the other side, 0: undefined or on the null
    reason: str = ""
    n_replicates: int = 0


def check_claim(row: Any, claim: str, *, margin: float = 0.0, n_resamples: int = 0) -> ClaimTest:
    """Test a claim ("greater" than 0, "less" than 0, "not_less" than -margin) on a
    `hierarchical` row; a statistic with one replicate, undefined in some replicate, or in more
    than MAX_UNDEFINED_SHARE of `n_resamples` draws, or with degenerate replicate values (its
    `degenerate` flag), gets a reason and no direction."""
    verdict(0.0, 0.0, claim, margin=margin)  # validates claim and margin
    r = int(row.n_replicates)
    undefined = [k for k, v in enumerate(row.per_replicate) if not np.isfinite(v)]
    if undefined:
        return ClaimTest(math.nan, 0, f"undefined in replicate(s) {undefined} (no queries)", r)
    if r < 2:
        return ClaimTest(math.nan, 0, "one replicate: the agent-to-agent variance is unknown", r)
    share = int(row.undefined_resamples) / n_resamples if n_resamples else 0.0
    if share > MAX_UNDEFINED_SHARE:
        return ClaimTest(math.nan, 0, f"undefined in {100 * share:.1f}% of resamples", r)
    flag = getattr(row, "degenerate", "")
    if isinstance(flag, str) and flag:
        return ClaimTest(math.nan, 0, f"degenerate replicate values: {flag}", r)
    null = -margin if claim == "not_less" else 0.0
    parts = (float(row.var_replicates), float(row.var_shared), float(row.var_episodes))
    denominator = float(getattr(row, "denominator", math.nan))
    p = p_value(float(row.value), *parts, r, null, denominator=denominator)
    if not np.isfinite(p):
        return ClaimTest(math.nan, 0, "no interval (no resamples)", r)
    side = float(np.sign(row.value - null)) * (-1.0 if claim == "less" else 1.0)
    return ClaimTest(p, int(side), "", r)


def all_of(tests: Sequence[ClaimTest]) -> tuple[ClaimTest, int]:
    """A claim that holds only if each of several comparisons holds ("A beats B and C"), and
    the index of the comparison that decides it. Support: every comparison on the claim's
    side, p = the largest of their p-values (the intersection-union test: no correction is
    needed when all must hold). Refutation: some comparison on the other side, p = the
    smallest Holm-adjusted p among those (any one refutes: a union, corrected)."""
    if not tests:
        raise ValueError("all_of needs at least one comparison")
    if len(tests) == 1:
        return tests[0], 0
    reasons = [f"comparison {k}: {t.reason}" for k, t in enumerate(tests) if t.reason]
    r = min(t.n_replicates for t in tests)
    if reasons:
        worst = next(k for k, t in enumerate(tests) if t.reason)
        return ClaimTest(math.nan, 0, "; ".join(reasons), r), worst
    if all(t.direction > 0 for t in tests):
        k = int(np.argmax([t.p_value for t in tests]))
        return ClaimTest(tests[k].p_value, 1, "", r), k
    adjusted = holm([t.p_value for t in tests])
    against = [k for k, t in enumerate(tests) if t.direction < 0]
    if not against:  # one comparison exactly on the null, the others on the claim's side
        k = int(np.argmax([t.p_value for t in tests]))
        return ClaimTest(tests[k].p_value, 0, "", r), k
    k = min(against, key=lambda i: adjusted[i])
    return ClaimTest(float(adjusted[k]), -1, "", r), k


@dataclass(frozen=True)
class Decision:
    """A claim's verdict within its family: Holm-adjusted p, verdict, and what qualifies it."""

    verdict: str
    p_adjusted: float
    provisional: bool
    reason: str


def decide(tests: Sequence[ClaimTest], alpha: float = 0.05) -> list[Decision]:
    """Verdicts for a family of claims, Holm-corrected together (family-wise error <= alpha):
    supported / refuted where the adjusted p < alpha on / against the claim's side, otherwise
    inconclusive; a claim with a reason is inconclusive and not counted in the family, and one
    resting on fewer than MIN_FIRM_REPLICATES replicates is provisional."""
    adjusted = holm([t.p_value if not t.reason else math.nan for t in tests])
    out = []
    for t, p in zip(tests, adjusted, strict=True):
        if t.reason or not np.isfinite(p) or p >= alpha or t.direction == 0:
            v = INCONCLUSIVE
        else:
            v = SUPPORTED if t.direction > 0 else REFUTED
        provisional = not t.reason and t.n_replicates < MIN_FIRM_REPLICATES
        out.append(Decision(v, float(p), provisional, t.reason))
    return out


# ---------------------------------------------------------------------------------------------
# Equivalence: what an undecided claim rules out (two one-sided tests on the same interval)

EQUIVALENT = "equivalent"
VERDICTS: tuple[str, ...] = (SUPPORTED, REFUTED, EQUIVALENT, INCONCLUSIVE)
# The two-sided confidence whose interval a TOST at level alpha reads: 1 - 2 alpha.
EQUIVALENCE_CONFIDENCE = 0.90


def one_sided_p(
    value: float,
    var_replicates: float,
    var_shared: float,
    var_episodes: float,
    n_replicates: int,
    null: float,
    side: int,
) -> float:
    """One-sided p of "the statistic is above `null`" (`side` +1) or below it (-1), on the
    report's interval: half the two-sided `p_value` when the estimate lies on that side, one
    minus half of it otherwise (the level-a one-sided test rejects exactly when the two-sided
    1 - 2a interval's edge on that side is past `null`)."""
    p = p_value(value, var_replicates, var_shared, var_episodes, n_replicates, null)
    if not np.isfinite(p):
        return float("nan")
    beyond = (value - null) * side > 0
    return p / 2 if beyond else 1.0 - p / 2


def tost_p(
    value: float,
    var_replicates: float,
    var_shared: float,
    var_episodes: float,
    n_replicates: int,
    margin: float,
) -> float:
    """The equivalence p of two one-sided tests (Schuirmann's TOST) against (-margin, +margin):
    the larger of the one-sided p's of "above -margin" and "below +margin". p < alpha exactly
    when the report's two-sided (1 - 2 alpha) interval (90% for alpha = 0.05) lies inside
    (-margin, +margin): each one-sided test at alpha reads one edge of that interval, and both
    must reject (an intersection-union test, so no correction between the two)."""
    if not (np.isfinite(margin) and margin > 0):
        raise ValueError(f"an equivalence margin must be > 0, got {margin!r}")
    parts = (value, var_replicates, var_shared, var_episodes, n_replicates)
    return max(one_sided_p(*parts, -margin, +1), one_sided_p(*parts, margin, -1))


def check_equivalence(row: Any, margin: float, *, n_resamples: int = 0) -> ClaimTest:
    """The TOST of a `hierarchical` row against (-margin, +margin): its p, direction +1 when
    the estimate lies inside the margins (0 otherwise), and the reason `check_claim` gives
    when the row cannot be decided at all (one replicate, undefined values, ...)."""
    tested = check_claim(row, "greater", n_resamples=n_resamples)
    if tested.reason:
        return ClaimTest(math.nan, 0, tested.reason, tested.n_replicates)
    r = int(row.n_replicates)
    parts = (float(row.var_replicates), float(row.var_shared), float(row.var_episodes))
    p = tost_p(float(row.value), *parts, r, margin)
    if not np.isfinite(p):
        return ClaimTest(math.nan, 0, "no interval (no resamples)", r)
    return ClaimTest(p, int(abs(float(row.value)) < margin), "", r)


def all_equivalent(tests: Sequence[ClaimTest]) -> tuple[ClaimTest, int]:
    """A claim over several comparisons is equivalent when each comparison is (the TOST p is
    the largest of theirs: an intersection-union test, no correction), with the index of the
    comparison that decides it (the weakest one); a comparison with a reason gives the claim
    that reason."""
    if not tests:
        raise ValueError("all_equivalent needs at least one comparison")
    r = min(t.n_replicates for t in tests)
    if any(t.reason for t in tests):
        k = next(k for k, t in enumerate(tests) if t.reason)
        return ClaimTest(math.nan, 0, tests[k].reason, r), k
    k = int(np.argmax([t.p_value for t in tests]))
    return ClaimTest(tests[k].p_value, min(t.direction for t in tests), "", r), k


def with_equivalence(
    decisions: Sequence[Decision], equivalence: Sequence[ClaimTest], alpha: float = 0.05
) -> list[tuple[Decision, float]]:
    """The family's verdicts with the fourth one: a claim its own test leaves inconclusive
    (with no reason) reads **equivalent** when its TOST's Holm-adjusted p is below `alpha`.
    Each pair: the decision and that adjusted TOST p (NaN where not tested).

    The TOST p-values are their own Holm family over the same claims (every claim without a
    reason counts, decided or not), so the directional verdicts are exactly `decisions`' and
    the error of each kind is controlled on its own: P(some claim supported or refuted
    wrongly) <= alpha (as `decide` says) and P(some claim called equivalent while its true
    effect lies outside its margins) <= alpha; P(any wrong verdict of either kind) <=
    2 alpha. A claim supported or refuted whose effect also lies within its margins keeps its
    directional verdict (its adjusted TOST p shows that too)."""
    if len(decisions) != len(equivalence):
        raise ValueError("one equivalence test per decision")
    adjusted = holm([t.p_value if not t.reason else math.nan for t in equivalence])
    out = []
    for d, t, p in zip(decisions, equivalence, adjusted, strict=True):
        inside = not t.reason and t.direction > 0 and np.isfinite(p) and p < alpha
        if d.verdict == INCONCLUSIVE and not d.reason and inside:
            d = Decision(EQUIVALENT, d.p_adjusted, d.provisional, d.reason)
        out.append((d, float(p)))
    return out


def interval_at(
    row: Any, confidence: float, bounds: tuple[float, float] = (-math.inf, math.inf)
) -> tuple[float, float]:
    """A `hierarchical` row's interval at another confidence (the equivalence test's 90%),
    from its variance parts as `half_width` combines them, clipped to `bounds` (the
    statistic's range); NaN where the parts are undefined."""
    parts = (float(row.var_replicates), float(row.var_shared), float(row.var_episodes))
    r = int(row.n_replicates)
    value = float(row.value)
    if not np.isfinite(value) or not all(np.isfinite(parts[1:])):
        return math.nan, math.nan
    if r >= 2 and not np.isfinite(parts[0]):
        return math.nan, math.nan
    half = half_width(*parts, r, confidence)
    return max(value - half, bounds[0]), min(value + half, bounds[1])
