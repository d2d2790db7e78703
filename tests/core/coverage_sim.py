"""Simulated studies with a known truth, for the coverage of `core.replicated`'s intervals.

A study has R agents (replicates) that all run the same n episodes, like HILQ's test split: an
episode's difficulty is shared by every agent and arm, each agent has its own level, and a
method's effect varies from agent to agent. Everything is built so that the estimand (the
population mean over agents and episodes) is known exactly:

- an episode is hard (a share h of them, the same for every agent: its layout) or easy; d_i is
  -s on hard episodes and +s h / (1 - h) on easy ones (mean 0), and the method's effect is
  larger on hard ones (f_i: +g there, -g h / (1 - h) elsewhere, mean 0);
- success: p = p0 + a_r + d_i (+ delta + b_r + f_i in arm A), outcome `U < p` with the same
  uniform U for both arms of an episode most of the time (same seed, same agent: mostly the
  same outcome);
- querying accuracy (a ratio): queries ~ Poisson(lam) per episode, each wrong with probability
  w = w0 + a_r + d_i (+ delta + b_r + f_i in arm A); the queries do not depend on w, so the
  per-agent ratio's expectation is w0 + a_r (+ delta + b_r);
- a bimodal agent population (`failing_share` > 0, as on LavaGap, where one agent in three
  fails): each agent fails with that probability, and a failing agent's level and effect are
  `failing_level` and `failing_delta`; the estimand is the mixture's mean.

`BOUNDARY_SCENARIOS` are the cases at a metric's bound: single-arm success near 99% (R = 3 and
6), every replicate perfect (one arm and a difference), and the bimodal population at R = 3.

`python -m tests.core.coverage_sim` prints the coverage of the report's intervals, of the
replicate-then-independent-episodes percentile bootstrap that HILQ used before (`old_interval`)
and of the plain shared-episode two-level percentile bootstrap (`naive_interval`);
`python -m tests.core.coverage_sim N floors` the report's interval under each floor of
`FLOORS`; `python -m tests.core.coverage_sim N boundary` the boundary scenarios, with the
symmetric interval the report printed before issue 38 (`symmetric_interval`).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from core import metrics
from core.replicated import difference_stats, half_width, hierarchical, pooled_stats


@dataclass(frozen=True)
class Scenario:
    """One simulated design: metric, replicates, what is estimated and the variance parts."""

    name: str
    metric: str  # metrics.SUCCESS_RATE or metrics.QUERYING_ACCURACY
    replicates: int
    difference: bool  # A - B (paired) or A alone
    n_episodes: int = 300
    level: float = 0.7  # p0 or w0
    delta: float = 0.02  # true A - B
    agent_spread: float = 0.05  # half-width of a_r (uniform)
    effect_spread: float = 0.03  # half-width of b_r: the method's effect varies by agent
    hard_share: float = 0.25  # h: share of hard episodes (shared by every agent and arm)
    hard_shift: float = 0.45  # s: how much harder a hard episode is
    hard_effect: float = 0.06  # g: how much more the method changes a hard episode
    coupling: float = 0.85  # share of episodes where both arms see the same uniform
    queries: float = 0.4  # lam: queries per episode (ratio metric)
    failing_share: float = 0.0  # share of failing agents (a bimodal population)
    failing_level: float = 0.2  # a failing agent's p0 or w0
    failing_delta: float = 0.0  # the true A - B of a failing agent

    @property
    def truth(self) -> float:
        """The estimand: the population mean over agents and episodes."""
        q = self.failing_share
        delta = (1 - q) * self.delta + q * self.failing_delta
        return delta if self.difference else (1 - q) * self.level + q * self.failing_level + delta


def simulate(sc: Scenario, rng: np.random.Generator) -> tuple[pd.DataFrame, dict]:
    """One study's per-episode rows (`core.replicated.per_episode` columns) and arm map."""
    n, r = sc.n_episodes, sc.replicates
    hard = rng.random(n) < sc.hard_share  # shared by every replicate and arm
    easy = sc.hard_share / (1 - sc.hard_share)
    d = np.where(hard, -sc.hard_shift, sc.hard_shift * easy)
    f = np.where(hard, sc.hard_effect, -sc.hard_effect * easy)
    cols: dict[str, list[np.ndarray]] = {}
    arm_of = {}
    for k in range(r):
        a = rng.uniform(-sc.agent_spread, sc.agent_spread)
        b = rng.uniform(-sc.effect_spread, sc.effect_spread)
        failing = sc.failing_share > 0 and rng.random() < sc.failing_share
        p_b = (sc.failing_level if failing else sc.level) + a + d
        p_a = p_b + (sc.failing_delta if failing else sc.delta) + b + f
        u = rng.random(n)
        u_a = np.where(rng.random(n) < sc.coupling, u, rng.random(n))
        for arm, p, uu in (("A", p_a, u_a), ("B", p_b, u)):
            if sc.metric == metrics.SUCCESS_RATE:
                success, queries, wrong = (uu < p).astype(float), np.ones(n), np.zeros(n)
            else:
                success = np.zeros(n)
                queries = rng.poisson(sc.queries, n).astype(float)
                wrong = rng.binomial(queries.astype(int), np.clip(p, 0, 1)).astype(float)
            for name, v in (
                ("arm", np.full(n, f"{arm}{k}")),
                ("episode_id", np.arange(n, dtype=np.int64)),
                ("steps", queries + 1),
                ("queries", queries),
                ("wrong", wrong),
                ("not_optimal", wrong),
                ("avoided", np.zeros(n)),
                ("success", success),
                ("expert_steps", queries),
            ):
                cols.setdefault(name, []).append(v)
        arm_of[k] = {"A": f"A{k}", "B": f"B{k}"}
    return pd.DataFrame({name: np.concatenate(v) for name, v in cols.items()}), arm_of


def stats_of(sc: Scenario) -> dict:
    """The statistic the scenario estimates."""
    if sc.difference:
        return difference_stats([("A", "B", sc.metric)])
    return pooled_stats(["A"], [sc.metric])


def report_interval(
    per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int
) -> tuple[float, float]:
    """The interval the report prints (`core.replicated.hierarchical`)."""
    row = hierarchical(per_ep, arm_of, stats_of(sc), n_resamples=n_resamples, seed=seed).iloc[0]
    return float(row.ci_low), float(row.ci_high)


def symmetric_interval(
    per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int
) -> tuple[float, float]:
    """The report's interval before issue 38: value +- `half_width` of the same variance parts
    (no score interval for a rate, no pseudo-count floor), clipped to the range."""
    row = hierarchical(per_ep, arm_of, stats_of(sc), n_resamples=n_resamples, seed=seed).iloc[0]
    parts = (row.var_replicates, row.var_shared, row.var_episodes, sc.replicates)
    half = half_width(*parts)
    low, high = (-1.0, 1.0) if sc.difference else (0.0, 1.0)
    return max(row.value - half, low), min(row.value + half, high)


def old_interval(
    per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int
) -> tuple[float, float]:
    """HILQ's interval before it knew that replicates share episodes: R replicates drawn with
    replacement, each drawn replicate's episodes resampled afresh, percentile bounds."""
    return _percentile_interval(per_ep, arm_of, sc, n_resamples, seed, shared=False)


def naive_interval(
    per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int
) -> tuple[float, float]:
    """The plain two-level bootstrap that respects shared episodes: one episode resample per
    draw for every replicate, R replicates drawn with replacement, percentile bounds (what
    `tests.orchestrator.recompute_intervals` recomputes from a study's rows)."""
    return _percentile_interval(per_ep, arm_of, sc, n_resamples, seed, shared=True)


def _percentile_interval(
    per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int, shared: bool
) -> tuple[float, float]:
    """Replicates drawn with replacement; episodes resampled once per draw (`shared`) or
    afresh for each drawn replicate; percentile bounds."""
    rng = np.random.default_rng(seed)
    num, den = {metrics.SUCCESS_RATE: ("success", None)}.get(sc.metric, ("wrong", "queries"))
    per_rep = []
    for k in sorted(arm_of):
        cols = []
        for arm in ("A", "B") if sc.difference else ("A",):
            rows = per_ep[per_ep["arm"] == arm_of[k][arm]].sort_values("episode_id")
            d = rows[den].to_numpy() if den else np.ones(len(rows))
            cols += [rows[num].to_numpy(), d]
        per_rep.append(np.column_stack(cols))
    r, n = len(per_rep), per_rep[0].shape[0]
    total = np.zeros(n_resamples)
    common = metrics.bootstrap_counts(n, n_resamples, rng) if shared else None
    for _ in range(r):
        pick = rng.integers(0, r, n_resamples)
        for i in range(r):
            rows = np.flatnonzero(pick == i)
            if rows.size:
                counts = common[rows] if common is not None else None
                if counts is None:
                    counts = metrics.bootstrap_counts(n, rows.size, rng)
                sums = counts @ per_rep[i]
                with np.errstate(invalid="ignore", divide="ignore"):
                    v = sums[:, 0] / sums[:, 1]
                    if sc.difference:
                        v = v - sums[:, 2] / sums[:, 3]
                total[rows] += v
    lo, hi = np.nanquantile(total / r, [0.025, 0.975])
    return float(lo), float(hi)


Interval = Callable[[pd.DataFrame, dict, Scenario, int, int], tuple[float, float]]

# The floors measured against the report's (the episodes' own noise, V_e): none, and the
# plain two-level bootstrap's normal variance V_e + (R-1)/R (s^2/R + V_e - c), which would keep
# the report wider than a reader's recomputation of that bootstrap on every row.
FLOORS: dict[str, Callable[[float, float, float, int], float]] = {
    "episodes": lambda spread, shared, episodes, r: episodes,
    "none": lambda spread, shared, episodes, r: 0.0,
    "two-level": lambda spread, shared, episodes, r: (
        episodes + (r - 1) / r * (spread + max(episodes - shared, 0.0))
    ),
}


def floored_interval(floor: str) -> Interval:
    """The report's interval with another floor: from the same variance parts, clipped to
    the statistic's range."""

    def interval(
        per_ep: pd.DataFrame, arm_of: dict, sc: Scenario, n_resamples: int, seed: int
    ) -> tuple[float, float]:
        row = hierarchical(per_ep, arm_of, stats_of(sc), n_resamples=n_resamples, seed=seed)
        row = row.iloc[0]
        z, t = stats.norm.ppf(0.975), stats.t.ppf(0.975, sc.replicates - 1)
        parts = (row.var_replicates, row.var_shared, row.var_episodes, sc.replicates)
        half = max(
            math.sqrt(t * t * row.var_replicates + z * z * row.var_shared),
            z * math.sqrt(FLOORS[floor](*parts)),
        )
        low, high = (-1.0, 1.0) if sc.difference else (0.0, 1.0)
        return max(row.value - half, low), min(row.value + half, high)

    return interval


def coverage(
    sc: Scenario, interval: Interval, n_studies: int, n_resamples: int = 400, seed: int = 0
) -> float:
    """Share of `n_studies` simulated studies whose interval holds the truth."""
    rng = np.random.default_rng(seed)
    hits = 0
    for k in range(n_studies):
        per_ep, arm_of = simulate(sc, rng)
        lo, hi = interval(per_ep, arm_of, sc, n_resamples, seed * 100_003 + k)
        hits += int(lo <= sc.truth <= hi)
    return hits / n_studies


SCENARIOS: tuple[Scenario, ...] = tuple(
    Scenario(f"{short} {'A - B' if diff else 'A'}, R = {r}", metric, r, diff)
    for metric, short in (
        (metrics.SUCCESS_RATE, "success"),
        (metrics.QUERYING_ACCURACY, "accuracy"),
    )
    for r in (3, 6)
    for diff in (False, True)
)


def _near_bound(r: int, shared: bool = False) -> Scenario:
    """Single-arm success near 99%: about one failure per replicate in 100 episodes, or
    (`shared`) five in 500 with the failures concentrated on hard episodes all agents share."""
    kind = "hard episodes shared" if shared else "100 episodes"
    return Scenario(
        f"success A near 99% ({kind}), R = {r}", metrics.SUCCESS_RATE, r, False,
        n_episodes=500 if shared else 100, level=0.985, delta=0.005,
        agent_spread=0.006 if shared else 0.004, effect_spread=0.001, hard_share=0.05,
        hard_shift=0.2 if shared else 0.1, hard_effect=0.0,
    )  # fmt: skip


def _perfect(difference: bool) -> Scenario:
    """Every episode of every replicate succeeds, in both arms."""
    return Scenario(
        f"success {'A - B' if difference else 'A'} all perfect, R = 3", metrics.SUCCESS_RATE, 3,
        difference, level=1.0, delta=0.0, agent_spread=0.0, effect_spread=0.0, hard_shift=0.0,
        hard_effect=0.0,
    )  # fmt: skip


def _bimodal(metric: str, short: str, difference: bool) -> Scenario:
    """One agent in three fails (its level far lower, asking helps it more): R = 3."""
    return Scenario(
        f"{short} {'A - B' if difference else 'A'} bimodal agents, R = 3", metric, 3,
        difference, level=0.85, delta=0.02, agent_spread=0.03, effect_spread=0.02,
        hard_shift=0.1, hard_effect=0.02, failing_share=1 / 3, failing_level=0.15,
        failing_delta=0.1,
    )  # fmt: skip


BOUNDARY_SCENARIOS: tuple[Scenario, ...] = (
    _near_bound(3),
    _near_bound(6),
    _near_bound(3, shared=True),
    _near_bound(6, shared=True),
    _perfect(False),
    _perfect(True),
    _bimodal(metrics.SUCCESS_RATE, "success", False),
    _bimodal(metrics.SUCCESS_RATE, "success", True),
    _bimodal(metrics.QUERYING_ACCURACY, "accuracy", False),
    _bimodal(metrics.QUERYING_ACCURACY, "accuracy", True),
)


def main(n_studies: int = 400) -> None:
    """Print the coverage of both intervals in every scenario (and agent-free variants)."""
    extra = tuple(
        Scenario(
            f"{s.name}, no agent variance",
            s.metric,
            s.replicates,
            s.difference,
            agent_spread=0.0,
            effect_spread=0.0,
        )
        for s in SCENARIOS
    )
    print(f"coverage of nominal 95% intervals over {n_studies} simulated studies each")
    print(f"{'scenario':<45} {'report':>8} {'old':>8} {'naive':>8}")
    for sc in SCENARIOS + extra:
        got = [coverage(sc, f, n_studies) for f in (report_interval, old_interval, naive_interval)]
        print(f"{sc.name:<45} " + " ".join(f"{c:8.3f}" for c in got), flush=True)


def compare_floors(n_studies: int = 400) -> None:
    """Print the coverage of the report's interval under each of `FLOORS`."""
    print(f"coverage of nominal 95% intervals over {n_studies} simulated studies each, by floor")
    print(f"{'scenario':<45} " + " ".join(f"{k:>10}" for k in FLOORS))
    got = {k: [] for k in FLOORS}
    for sc in SCENARIOS:
        row = {k: coverage(sc, floored_interval(k), n_studies) for k in FLOORS}
        for k, v in row.items():
            got[k].append(v)
        print(f"{sc.name:<45} " + " ".join(f"{v:10.3f}" for v in row.values()), flush=True)
    print(f"{'mean':<45} " + " ".join(f"{np.mean(v):10.3f}" for v in got.values()))


def boundary(n_studies: int = 400) -> None:
    """Print the boundary scenarios' coverage (report and symmetric), the share of their
    misses below the truth, and the widths (the all-perfect cases' intervals)."""
    print(f"coverage of nominal 95% intervals over {n_studies} simulated studies each")
    print(f"{'scenario':<45} {'report':>8} {'low miss':>8} {'symm.':>8} {'low miss':>8}")
    for sc in BOUNDARY_SCENARIOS:
        line = f"{sc.name:<45}"
        for f in (report_interval, symmetric_interval):
            rng = np.random.default_rng(0)
            hits = below = 0
            for k in range(n_studies):
                per_ep, arm_of = simulate(sc, rng)
                lo, hi = f(per_ep, arm_of, sc, 400, k)
                hits += int(lo <= sc.truth <= hi)
                below += int(hi < sc.truth)
            line += f" {hits / n_studies:8.3f} {below / max(n_studies - hits, 1):8.2f}"
        print(line, flush=True)
    for sc in BOUNDARY_SCENARIOS[4:6]:
        per_ep, arm_of = simulate(sc, np.random.default_rng(0))
        row = hierarchical(per_ep, arm_of, stats_of(sc), n_resamples=400).iloc[0]
        print(f"{sc.name}: {row.value:.4f} [{row.ci_low:.4f}, {row.ci_high:.4f}] "
              f"p {row.p_value:.3g}, degenerate: {row.degenerate!r}")  # fmt: skip


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    if sys.argv[2:] == ["floors"]:
        compare_floors(n)
    elif sys.argv[2:] == ["boundary"]:
        boundary(n)
    else:
        main(n)
