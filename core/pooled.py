"""Statistics pooled over replicates, as the report reads them: arms by replicate, the pooled
rates and paired differences (`core.replicated.hierarchical`), the threshold carry-over, the
pay-off's names, pairs, wins and losses and its net return.

Replicate r's arms are `core.arms.replicate_arm(name, r)`, so every statistic here is keyed by
(name, replicate) read back from the rows' arm ids: the mean over replicates of each
replicate's ratio, with a replicate-then-episode bootstrap CI; differences are taken within a
replicate on the same test episodes (paired), then pooled.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import cost, metrics, replicated
from core.arms import (
    AGENT_ALONE,
    ENSEMBLE_WITH_ACTOR,
    HANDOVER_SEP,
    ORACLE_ALONE,
    UNREG_ALONE,
    UNREG_EPINET,
    split_replicate,
)

Arms = Mapping[int, Mapping[str, str]]  # replicate -> {name: arm id}
METRICS = (
    metrics.QUERYING_ACCURACY,
    metrics.QUERYING_NOT_OPTIMAL,
    metrics.TERMINAL_AVOIDANCE,
    metrics.SUCCESS_RATE,
    metrics.QUERIES_PER_EPISODE,
)
PAYOFF_METRICS = (*METRICS, metrics.EXPERT_STEPS_PER_EPISODE)


def arm_map(arm_ids: list[str]) -> dict[int, dict[str, str]]:
    """replicate -> {name: arm id} for the arms present."""
    out: dict[int, dict[str, str]] = {}
    for arm in sorted(arm_ids):
        name, r = split_replicate(arm)
        out.setdefault(r, {})[name] = arm
    return dict(sorted(out.items()))


def with_replicate_columns(summary: pd.DataFrame) -> pd.DataFrame:
    """`summary` with each row's arm `name` and `replicate` (metrics.parquet keeps both)."""
    split = [split_replicate(a) for a in summary["arm"]]
    out = summary.copy()
    out.insert(1, "name", [s[0] for s in split])
    out.insert(2, "replicate", np.array([s[1] for s in split], dtype=np.int64))
    return out


def where_present(arms: Arms, names: list[str]) -> dict:
    """The replicates that have every one of `names`."""
    return {r: m for r, m in arms.items() if all(n in m for n in names)}


def diff_key(a: str, b: str, metric: str) -> str:
    """The stat key of the paired difference a - b in `metric`."""
    return f"{a}-{b}:{metric}"


@dataclass(frozen=True)
class Pooled:
    """The hierarchical statistics of one study: per-stat rows, and how many replicates."""

    rows: pd.DataFrame  # core.replicated.HIERARCHICAL_COLUMNS, one row per stat key

    def get(self, key: str) -> pd.Series | None:
        """The row of one stat key, or None."""
        hit = self.rows[self.rows["stat"] == key]
        return None if hit.empty else hit.iloc[0]


def _pooled(frames: list[pd.DataFrame]) -> Pooled:
    """The statistics' rows as one `Pooled` (empty, with the columns, without any)."""
    if not frames:
        return Pooled(pd.DataFrame(columns=replicated.HIERARCHICAL_COLUMNS))
    return Pooled(pd.concat(frames, ignore_index=True))


def _stats_present(
    arms: Arms, names: list[str], pairs: list[tuple[str, str, str]], metric_names: Sequence[str]
) -> Iterator[tuple[replicated.Stats, dict]]:
    """Each name's rates and each pair's difference, with the replicates that have all of its
    arms (the unregularised agent may be in replicate 0 only); none that no replicate has."""
    for name in names:
        present = where_present(arms, [name])
        if present:
            yield replicated.pooled_stats([name], metric_names), present
    for a, b, metric in pairs:
        present = where_present(arms, [a, b])
        if present:
            yield replicated.difference_stats([(a, b, metric)]), present


def pooled_statistics(
    per_ep: pd.DataFrame,
    arms: Arms,
    names: list[str],
    pairs: list[tuple[str, str, str]],
    n_resamples: int,
    seed: int,
    metric_names: Sequence[str] = METRICS,
    looks: Sequence[int] | None = None,
) -> list[Pooled]:
    """Pooled rates (`metric_names`) of `names` and differences `pairs`, each over the
    replicates that have all of its arms: one `Pooled` of every replicate (`looks` None), or
    one per look, of the first looks[k] replicates, one bootstrap per statistic for all looks
    (`core.replicated.hierarchical_looks`): the numbers each look's report gave."""
    frames: list[list[pd.DataFrame]] = [[] for _ in range(1 if looks is None else len(looks))]
    for stats, present in _stats_present(arms, names, pairs, metric_names):
        if looks is None:
            frames[0].append(replicated.hierarchical(
                per_ep, present, stats, n_resamples=n_resamples, seed=seed
            ))  # fmt: skip
            continue
        counts = [sum(1 for r in present if r < n) for n in looks]
        wanted = sorted({c for c in counts if c > 0})
        if not wanted:
            continue
        rows = replicated.hierarchical_looks(
            per_ep, present, stats, wanted, n_resamples=n_resamples, seed=seed
        )
        by_count = dict(zip(wanted, rows, strict=True))
        frames = [[*f, by_count[c]] if c else f for f, c in zip(frames, counts, strict=True)]
    return [_pooled(f) for f in frames]


def difference_pairs(methods: list[str], names: list[str]) -> list[tuple[str, str, str]]:
    """The paired differences the report and the claims read."""
    pairs = []
    scored = [m for m in methods if m != "random"]
    if ENSEMBLE_WITH_ACTOR in names:
        scored.append(ENSEMBLE_WITH_ACTOR)
    for metric in (metrics.QUERYING_ACCURACY, metrics.TERMINAL_AVOIDANCE, metrics.SUCCESS_RATE):
        if "random" in methods:
            pairs += [(m, "random", metric) for m in scored]
        if "epinet" in methods and "ensemble" in methods:
            pairs.append(("epinet", "ensemble", metric))
        if "ensemble" in methods and ENSEMBLE_WITH_ACTOR in names:
            pairs.append((ENSEMBLE_WITH_ACTOR, "ensemble", metric))
    ranked = [*methods, *([ENSEMBLE_WITH_ACTOR] if ENSEMBLE_WITH_ACTOR in names else [])]
    pairs += [(m, AGENT_ALONE, metrics.SUCCESS_RATE) for m in ranked]
    if "epinet" in methods:
        pairs += [("epinet", m, metrics.SUCCESS_RATE) for m in ranked if m != "epinet"]
        pairs.append((UNREG_EPINET, UNREG_ALONE, metrics.SUCCESS_RATE))
    return list(dict.fromkeys(pairs))


def names_in(arms: Arms, methods: list[str]) -> list[str]:
    """Methods (and the ensemble with its actor) present in the rows, in config order."""
    seen = {n for m in arms.values() for n in m}
    out = [m for m in methods if m in seen]
    if ENSEMBLE_WITH_ACTOR in seen:
        out.append(ENSEMBLE_WITH_ACTOR)
    return out


def reference_names(arms: Arms) -> list[str]:
    """The reference arms present (agent alone, oracle alone, unregularised)."""
    seen = {n for m in arms.values() for n in m}
    return [n for n in (AGENT_ALONE, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET) if n in seen]


# The metric each threshold rule chose tau by (the carry-over is measured in it).
RULE_METRIC = {
    "paper": metrics.QUERYING_ACCURACY,
    "lcb": metrics.QUERYING_ACCURACY,
    "success": metrics.SUCCESS_RATE,
    "budget": metrics.QUERIES_PER_EPISODE,
}
VALIDATION_PREFIX = "validation:"  # the name of a chosen arm's validation rows in a carry-over


def carry_over_arms(
    grid: pd.DataFrame | None, arms: Arms
) -> tuple[list[str], dict[int, dict[str, str]]]:
    """The tuned names chosen in every replicate (random's check arms aside) and, per
    replicate, the arm map with each name's chosen validation arm as `validation:<name>`."""
    if grid is None or "selected" not in grid:
        return [], {}
    chosen = grid[grid["selected"]]
    by_rep: dict[int, dict[str, str]] = {}
    for name_id, arm in zip(chosen["name"].astype(str), chosen["arm"].astype(str), strict=True):
        name, r = split_replicate(name_id)
        if name != "random" and r in arms and name in arms[r]:
            by_rep.setdefault(r, {})[name] = arm
    if not by_rep:
        return [], {}
    common = sorted(set.intersection(*(set(m) for m in by_rep.values())))
    out = {
        r: {**arms[r], **{f"{VALIDATION_PREFIX}{n}": by_rep[r][n] for n in common}}
        for r in sorted(by_rep)
    }
    return common, out


def chosen_validation_arms(carry_arms: Mapping[int, Mapping[str, str]]) -> list[str]:
    """The validation arms a carry-over compares with the test (`carry_over_arms`' map)."""
    return sorted({a for m in carry_arms.values() for k, a in m.items()
                   if k.startswith(VALIDATION_PREFIX)})  # fmt: skip


def carry_over_stat(names: list[str], metric: str) -> dict[str, tuple[replicated.Term, ...]]:
    """The mean over the tuned names of (validation - test) `metric` at the chosen taus."""
    w = 1.0 / len(names)
    terms = [replicated.Term(w, f"{VALIDATION_PREFIX}{n}", metric) for n in names]
    terms += [replicated.Term(-w, n, metric) for n in names]
    return {f"carry_over:{metric}": tuple(terms)}


def payoff_names(arms: Arms, methods: list[str]) -> list[str]:
    """Every scored name present: the methods (random aside) and the ensemble with its actor,
    each followed by its hand-over variants, in config order."""
    base = [n for n in names_in(arms, methods) if n != "random"]
    seen = {n for m in arms.values() for n in m}
    out = []
    for name in base:
        out.append(name)
        out += sorted(n for n in seen if n.partition(HANDOVER_SEP)[0] == name and n != name)
    return out


def payoff_pairs(names: list[str]) -> list[tuple[str, str, str]]:
    """The paired success differences the pay-off reads: each name minus the agent alone."""
    return [(n, AGENT_ALONE, metrics.SUCCESS_RATE) for n in names]


HELP_VALUE = "help_value"
HELP_RIVALS = ("risk_hazard", "entropy")  # what help_value is compared with, paired


def help_value_pairs(names: list[str]) -> list[tuple[str, str, str]]:
    """help_value's success minus each rival's, under the same hand-over rule (both present)."""
    pairs = []
    for n in names:
        base, sep, rule = n.partition(HANDOVER_SEP)
        if base != HELP_VALUE:
            continue
        for rival in HELP_RIVALS:
            other = f"{rival}{sep}{rule}"
            if other in names:
                pairs.append((n, other, metrics.SUCCESS_RATE))
    return pairs


def won_lost(per_ep: pd.DataFrame, arms: Arms, a: str, b: str) -> tuple[int, int] | None:
    """(episodes a won and b lost, episodes b won and a lost), each replicate's arms paired by
    episode id, summed over the replicates that have both (None if none has): a description,
    not a test (replicates share episodes and sampling seeds, so their pairs are dependent)."""
    wins = losses = 0
    found = False
    for m in arms.values():
        if a not in m or b not in m:
            continue
        found = True
        sa = per_ep[per_ep["arm"] == m[a]].set_index("episode_id")["success"]
        sb = per_ep[per_ep["arm"] == m[b]].set_index("episode_id")["success"]
        both = sa.index.intersection(sb.index)
        x, y = sa[both].to_numpy() > 0, sb[both].to_numpy() > 0
        wins += int((x & ~y).sum())
        losses += int((~x & y).sum())
    return (wins, losses) if found else None


def net_return_pooled(
    per_ep: pd.DataFrame, arms: Arms, names: list[str], n_resamples: int, seed: int
) -> tuple[float, Pooled | None]:
    """The expert's reward per step `c` (the oracle alone's test rows) and each name's net
    return area over alpha in [0, 1] (`core.cost`), pooled over replicates; (nan, None)
    without the oracle-alone arm or raw rewards."""
    c = cost.expert_reward_per_step(per_ep, ORACLE_ALONE)
    if not np.isfinite(c):
        return c, None
    frames = []
    for name in names:
        present = where_present(arms, [name])
        if present:
            stats = cost.net_return_stats([name], c)
            frames.append(replicated.hierarchical(per_ep, present, stats, n_resamples=n_resamples,
                                                  seed=seed))  # fmt: skip
    return c, Pooled(pd.concat(frames, ignore_index=True)) if frames else None


def acting_agent(summary: pd.DataFrame, arms: Mapping[str, str]) -> str:
    """The acting agent of one replicate's arms (its agent-alone arm's `agent`), or "?"."""
    hit = summary[summary["arm"] == arms.get(AGENT_ALONE, "")]
    return str(hit["agent"].iloc[0]) if len(hit) else "?"
