"""The report over replicates: the claims table, pooled Table 1, paired differences, carry-over.

Replicate r's arms are `core.arms.replicate_arm(name, r)`, so every table here is keyed by
(name, replicate) read back from the rows' arm ids. Statistics are `core.replicated`'s: the
mean over replicates of each replicate's ratio, with a replicate-then-episode bootstrap CI;
differences are taken within a replicate on the same test episodes (paired), then pooled.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import metrics, replicated
from core.arms import (
    AGENT_ALONE,
    ENSEMBLE_WITH_ACTOR,
    ORACLE_ALONE,
    UNREG_ALONE,
    UNREG_EPINET,
    split_replicate,
)

METRICS = (
    metrics.QUERYING_ACCURACY,
    metrics.QUERYING_NOT_OPTIMAL,
    metrics.TERMINAL_AVOIDANCE,
    metrics.SUCCESS_RATE,
    metrics.QUERIES_PER_EPISODE,
)
# "Queries do not hurt the regularised agent": refuted only if success falls by more than this.
NON_INFERIORITY_MARGIN = 0.01
CLAIM_COLUMNS = ("claim", "stat", "paper", "value", "ci_low", "ci_high", "n_replicates", "verdict")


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


def where_present(arms: Mapping[int, Mapping[str, str]], names: list[str]) -> dict:
    """The replicates that have every one of `names`."""
    return {r: m for r, m in arms.items() if all(n in m for n in names)}


@dataclass(frozen=True)
class Pooled:
    """The hierarchical statistics of one study: per-stat rows, and how many replicates."""

    rows: pd.DataFrame  # core.replicated.HIERARCHICAL_COLUMNS, one row per stat key

    def get(self, key: str) -> pd.Series | None:
        """The row of one stat key, or None."""
        hit = self.rows[self.rows["stat"] == key]
        return None if hit.empty else hit.iloc[0]


def pooled_statistics(
    per_ep: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    pairs: list[tuple[str, str, str]],
    n_resamples: int,
    seed: int,
    metric_names: Sequence[str] = METRICS,
) -> Pooled:
    """Pooled rates (`metric_names`) of `names` and differences `pairs`, each over the
    replicates that have all of its arms (the unregularised agent may be in replicate 0 only)."""
    frames = []
    for name in names:
        present = where_present(arms, [name])
        if present:
            stats = replicated.pooled_stats([name], metric_names)
            frames.append(
                replicated.hierarchical(per_ep, present, stats, n_resamples=n_resamples, seed=seed)
            )
    for a, b, metric in pairs:
        present = where_present(arms, [a, b])
        if present:
            stats = replicated.difference_stats([(a, b, metric)])
            frames.append(
                replicated.hierarchical(per_ep, present, stats, n_resamples=n_resamples, seed=seed)
            )
    rows = (
        pd.concat(frames, ignore_index=True)
        if frames
        else pd.DataFrame(columns=replicated.HIERARCHICAL_COLUMNS)
    )
    return Pooled(rows)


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
    ranked = [
        m for m in [*methods, *([ENSEMBLE_WITH_ACTOR] if ENSEMBLE_WITH_ACTOR in names else [])]
    ]
    pairs += [(m, AGENT_ALONE, metrics.SUCCESS_RATE) for m in ranked]
    if "epinet" in methods:
        pairs += [("epinet", m, metrics.SUCCESS_RATE) for m in ranked if m != "epinet"]
        pairs.append((UNREG_EPINET, UNREG_ALONE, metrics.SUCCESS_RATE))
    return list(dict.fromkeys(pairs))


def _diff_key(a: str, b: str, metric: str) -> str:
    return f"{a}-{b}:{metric}"


def claims(pooled: Pooled, methods: list[str], paper: Mapping[str, float]) -> pd.DataFrame:
    """The paper's claims, our paired differences and a verdict at 95% for each."""
    records = []

    def add(claim: str, key: str, kind: str, paper_text: str, margin: float = 0.0) -> None:
        row = pooled.get(key)
        if row is None:
            return
        verdict = replicated.verdict(row.ci_low, row.ci_high, kind, margin=margin)
        records.append(
            {
                "claim": claim,
                "stat": key,
                "paper": paper_text,
                "value": row.value,
                "ci_low": row.ci_low,
                "ci_high": row.ci_high,
                "n_replicates": int(row.n_replicates),
                "verdict": verdict,
            }
        )

    def pct(x: float) -> str:
        return f"{100 * x:+.2f} pts"

    for metric, label in (
        (metrics.QUERYING_ACCURACY, "Querying accuracy"),
        (metrics.TERMINAL_AVOIDANCE, "Terminal-state avoidance"),
    ):
        for a, b, la, lb in (
            ("epinet", "ensemble", "Epinet", "Deep ensemble"),
            ("ensemble", "random", "Deep ensemble", "Random"),
            ("epinet", "random", "Epinet", "Random"),
        ):
            if a in methods and b in methods:
                gap = paper.get(f"{a}:{metric}", np.nan) - paper.get(f"{b}:{metric}", np.nan)
                add(f"{label}: {la} > {lb}", _diff_key(a, b, metric), "greater", pct(gap))
    if "epinet" in methods:
        others = [m for m in methods if m != "epinet"]
        rows = [pooled.get(_diff_key("epinet", m, metrics.SUCCESS_RATE)) for m in others]
        rows = [r for r in rows if r is not None]
        if rows:
            closest = min(rows, key=lambda r: r.value)
            verdicts = [replicated.verdict(r.ci_low, r.ci_high, "greater") for r in rows]
            overall = (
                replicated.REFUTED
                if replicated.REFUTED in verdicts
                else replicated.SUPPORTED
                if all(v == replicated.SUPPORTED for v in verdicts)
                else replicated.INCONCLUSIVE
            )
            records.append(
                {
                    "claim": "Success: Epinet's is the highest of the methods (closest shown)",
                    "stat": closest.stat,
                    "paper": "+3.20 pts over the next (random)",
                    "value": closest.value,
                    "ci_low": closest.ci_low,
                    "ci_high": closest.ci_high,
                    "n_replicates": int(closest.n_replicates),
                    "verdict": overall,
                }
            )
        key = _diff_key("epinet", AGENT_ALONE, metrics.SUCCESS_RATE)
        add("Success: Epinet + oracle > agent alone", key, "greater", "+1.30 pts")
        add(
            "Table 2: oracle queries hurt the unregularised agent",
            _diff_key(UNREG_EPINET, UNREG_ALONE, metrics.SUCCESS_RATE),
            "less",
            "-17.20 pts",
        )
        add(
            f"Table 2: ... not the regularised one ({100 * NON_INFERIORITY_MARGIN:.0f}-pt margin)",
            key,
            "not_less",
            "+1.30 pts",
            NON_INFERIORITY_MARGIN,
        )
    return pd.DataFrame.from_records(records, columns=list(CLAIM_COLUMNS))


def _pct(value: float) -> str:
    return "n/a" if not np.isfinite(value) else f"{100 * value:.1f}%"


def _num(value: float) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:.3f}"


def _fmt(metric: str, value: float) -> str:
    return _num(value) if metric == metrics.QUERIES_PER_EPISODE else _pct(value)


def _ci(metric: str, row: pd.Series, signed: bool = False) -> str:
    """value [low, high]; "n/a" where the value is undefined (no queries in some replicate)."""
    if not np.isfinite(row.value):
        return "n/a"
    if signed:

        def f(x: float) -> str:
            return "n/a" if not np.isfinite(x) else f"{100 * x:+.1f}"

        return f"{f(row.value)} [{f(row.ci_low)}, {f(row.ci_high)}]"
    return f"{_fmt(metric, row.value)} [{_fmt(metric, row.ci_low)}, {_fmt(metric, row.ci_high)}]"


Table = Callable[[list[str], list[list[str]]], str]


def claims_table(frame: pd.DataFrame, table: Table) -> str:
    """The claims as markdown."""
    rows = [
        [
            r.claim,
            r.paper,
            f"{100 * r.value:+.2f} pts [{100 * r.ci_low:+.2f}, {100 * r.ci_high:+.2f}]",
            str(r.n_replicates),
            f"**{r.verdict}**",
        ]
        for r in frame.itertuples(index=False)
    ]
    header = [
        "Claim of the paper",
        "Paper",
        "Ours: paired difference (95% CI)",
        "Replicates",
        "Verdict",
    ]
    return table(header, rows)


def pooled_table1(
    pooled: Pooled,
    names: list[str],
    labels: Mapping[str, str],
    paper: Mapping[str, float],
    table: Table,
) -> str:
    """Table 1 pooled over replicates: mean [hierarchical 95% CI] per metric and name."""
    header = ["Metric", *[labels.get(n, n) for n in names]]
    rows = []
    for metric in METRICS:
        row = [metric.replace("_", " ")]
        for n in names:
            hit = pooled.get(f"{n}:{metric}")
            text = _ci(metric, hit) if hit is not None else "n/a"
            if f"{n}:{metric}" in paper:
                text += f" (paper {_fmt(metric, paper[f'{n}:{metric}'])})"
            row.append(text)
        rows.append(row)
    return table(header, rows)


def per_replicate_table(
    summary: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    metric: str,
    labels: Mapping[str, str],
    table: Table,
) -> str:
    """One row per replicate (its acting agent), one column per name: the metric's value."""
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    rows = []
    for r, m in arms.items():
        agent = by.get((m.get(AGENT_ALONE, ""), metrics.SUCCESS_RATE))
        cells = [str(r), agent.agent if agent is not None else "?"]
        for n in names:
            hit = by.get((m.get(n, ""), metric))
            cells.append(_fmt(metric, hit.value) if hit is not None else "n/a")
        rows.append(cells)
    return table(["Replicate", "Acting agent", *[labels.get(n, n) for n in names]], rows)


def differences_table(
    pooled: Pooled, pairs: list[tuple[str, str, str]], labels: Mapping[str, str], table: Table
) -> str:
    """Every paired difference (points, 95% CI), pooled over the replicates that have both."""
    rows = []
    for a, b, metric in pairs:
        hit = pooled.get(_diff_key(a, b, metric))
        if hit is None:
            continue
        rows.append(
            [
                f"{labels.get(a, a)} - {labels.get(b, b)}",
                metric.replace("_", " "),
                _ci(metric, hit, signed=True),
                str(int(hit.n_replicates)),
                " / ".join(f"{100 * v:+.1f}" for v in hit.per_replicate),
            ]
        )
    header = ["Difference", "Metric", "Points (95% CI)", "Replicates", "Per replicate"]
    return table(header, rows)


def carry_over_table(
    grid: pd.DataFrame | None, summary: pd.DataFrame, labels: Mapping[str, str], table: Table
) -> str:
    """At each chosen tau: validation against test querying accuracy, with the query counts."""
    if grid is None or "selected" not in grid:
        return "(no thresholds stage output)"
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    rows = []
    for r in grid[grid["selected"]].sort_values("name").itertuples(index=False):
        name, rep = split_replicate(str(r.name))
        test = by.get((str(r.name), metrics.QUERYING_ACCURACY))
        test_q = by.get((str(r.name), metrics.QUERIES_PER_EPISODE))
        n_val = int(getattr(r, "n_queries", -1))  # -1: a grid written without query counts
        rows.append(
            [
                labels.get(name, name),
                str(rep),
                f"{r.tau:.4g}",
                f"{_pct(r.querying_accuracy)} ({n_val} queries)",
                f"{_pct(test.value)} ({test.n} queries)" if test is not None else "n/a",
                f"{r.queries_per_episode:.3f} / {test_q.value:.3f}"
                if test_q is not None
                else "n/a",
            ]
        )
    header = [
        "Method",
        "Replicate",
        "tau",
        "Accuracy: validation",
        "Accuracy: test",
        "Queries/episode val. / test",
    ]
    return table(header, rows)


def carry_over_gap(grid: pd.DataFrame | None, summary: pd.DataFrame) -> float:
    """The mean absolute validation-test gap of querying accuracy at the chosen taus."""
    if grid is None or "selected" not in grid:
        return float("nan")
    test = summary[summary.metric == metrics.QUERYING_ACCURACY].set_index("arm")["value"]
    chosen = grid[grid["selected"] & grid["name"].isin(test.index)]
    gaps = chosen["querying_accuracy"].to_numpy(float) - test[chosen["name"]].to_numpy(float)
    gaps = gaps[np.isfinite(gaps)]
    return float(np.mean(np.abs(gaps))) if gaps.size else float("nan")


def names_in(arms: Mapping[int, Mapping[str, str]], methods: list[str]) -> list[str]:
    """Methods (and the ensemble with its actor) present in the rows, in config order."""
    seen = {n for m in arms.values() for n in m}
    out = [m for m in methods if m in seen]
    if ENSEMBLE_WITH_ACTOR in seen:
        out.append(ENSEMBLE_WITH_ACTOR)
    return out


def reference_names(arms: Mapping[int, Mapping[str, str]]) -> list[str]:
    """The reference arms present (agent alone, oracle alone, unregularised)."""
    seen = {n for m in arms.values() for n in m}
    return [n for n in (AGENT_ALONE, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET) if n in seen]
