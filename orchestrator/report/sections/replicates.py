"""Table 1 and Table 2 pooled over replicates, per-replicate rows, the paired differences and
the threshold carry-over (`core.pooled`); `pooled.parquet` holds their numbers."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from core import metrics, replicated
from core import pooled as core_pooled
from core.arms import AGENT_ALONE, HANDOVER_SEP, UNREG_ALONE, UNREG_EPINET, split_replicate
from core.pooled import METRICS, Arms, Pooled, diff_key
from orchestrator.report.common import (
    DEGENERATE_NOTE,
    PAPER_TABLE2,
    TABLE2_ROWS,
    ci_text,
    labels,
    p_clause,
    p_text,
    table,
)
from orchestrator.report.data import StudyData
from orchestrator.report.sections.claims import PAPER, claims_of
from orchestrator.report.writer import ReportWriter


def pooled_table1(
    pooled: Pooled,
    names: list[str],
    labels: Mapping[str, str],
    paper: Mapping[str, float],
) -> str:
    """Table 1 pooled over replicates: mean [hierarchical 95% CI] per metric and name."""
    header = ["Metric", *[labels.get(n, n) for n in names]]
    rows = []
    for metric in METRICS:
        row = [metric.replace("_", " ")]
        for n in names:
            hit = pooled.get(f"{n}:{metric}")
            text = ci_text(metric, hit) if hit is not None else "n/a"
            if f"{n}:{metric}" in paper:
                text += f" (paper {metrics.format_value(metric, paper[f'{n}:{metric}'])})"
            row.append(text)
        rows.append(row)
    return table(header, rows)


def per_replicate_table(
    summary: pd.DataFrame,
    arms: Arms,
    names: list[str],
    metric: str,
    labels: Mapping[str, str],
) -> str:
    """One row per replicate (its acting agent), one column per name: the metric's value."""
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    rows = []
    for r, m in arms.items():
        agent = by.get((m.get(AGENT_ALONE, ""), metrics.SUCCESS_RATE))
        cells = [str(r), agent.agent if agent is not None else "?"]
        for n in names:
            hit = by.get((m.get(n, ""), metric))
            cells.append(metrics.format_value(metric, hit.value) if hit is not None else "n/a")
        rows.append(cells)
    return table(["Replicate", "Acting agent", *[labels.get(n, n) for n in names]], rows)


def differences_table(
    pooled: Pooled, pairs: list[tuple[str, str, str]], labels: Mapping[str, str]
) -> str:
    """Every paired difference (points, 95% CI, p against 0), pooled over the replicates that
    have both; p < 0.05 exactly where the interval excludes 0 (not corrected: a reference
    list, not a family of claims)."""
    rows = []
    for a, b, metric in pairs:
        hit = pooled.get(diff_key(a, b, metric))
        if hit is None:
            continue
        rows.append(
            [
                f"{labels.get(a, a)} - {labels.get(b, b)}",
                metric.replace("_", " "),
                ci_text(metric, hit, signed=True),
                p_text(hit.p_value),
                str(int(hit.n_replicates)),
                " / ".join(
                    metrics.format_value(metric, v, points=True, signed=True)
                    for v in hit.per_replicate
                ),
            ]
        )
    header = ["Difference", "Metric", "Points (95% CI)", "p", "Replicates", "Per replicate"]
    return table(header, rows)


def table2_pooled(pooled: Pooled, paper: Mapping[str, float] | None) -> str:
    """The paper's Table 2 over replicates: success of each configuration [95% CI], how many
    replicates (agents) it rests on, and the two paired effects of the oracle's queries; the
    paper's figures beside them (`paper`; None: no such column, another env than the paper's)."""
    success = metrics.SUCCESS_RATE
    rows = []
    for name, label in TABLE2_ROWS:
        hit = pooled.get(f"{name}:{success}")
        if hit is not None:
            figure = [] if paper is None else [metrics.format_value(success, paper.get(name))]
            rows.append([label, ci_text(success, hit), str(int(hit.n_replicates)), *figure])
    for a, b, label in (
        (UNREG_EPINET, UNREG_ALONE, "Queries' effect, unregularised (paired)"),
        ("epinet", AGENT_ALONE, "Queries' effect, regularised (paired)"),
    ):
        hit = pooled.get(diff_key(a, b, success))
        if hit is None:
            continue
        figure = []
        if paper is not None:
            gap = paper.get(a, np.nan) - paper.get(b, np.nan)
            figure = [f"{metrics.format_value(success, gap, points=True, signed=True)} pts"]
        shown = f"{ci_text(success, hit, signed=True)} pts, {p_clause(hit.p_value)}"
        rows.append([label, shown, str(int(hit.n_replicates)), *figure])
    header = ["Configuration (Table 2)", "Success rate (95% CI)", "Replicates"]
    return table([*header, *([] if paper is None else ["Paper"])], rows)


def carry_over_table(
    grid: pd.DataFrame | None,
    summary: pd.DataFrame,
    labels: Mapping[str, str],
    metric: str = metrics.QUERYING_ACCURACY,
) -> str:
    """At each chosen tau: validation against test in the rule's metric, with the query counts
    and query rates behind them."""
    if grid is None or "selected" not in grid:
        return "(no thresholds stage output)"
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    qpe = metrics.QUERIES_PER_EPISODE
    rows = []
    for r in grid[grid["selected"]].sort_values("name").itertuples(index=False):
        name, rep = split_replicate(str(r.name))
        if name == "random":
            continue
        base, _, rule = name.partition(HANDOVER_SEP)
        label = labels.get(base, base) + (f" + {rule}" if rule else "")
        test = by.get((str(r.name), metric))
        test_acc = by.get((str(r.name), metrics.QUERYING_ACCURACY))
        test_q = by.get((str(r.name), metrics.QUERIES_PER_EPISODE))
        n_val = int(getattr(r, "n_queries", -1))  # -1: a grid written without query counts
        val = float(getattr(r, metric))
        rows.append(
            [
                label,
                str(rep),
                f"{r.tau:.4g}",
                metrics.format_value(metric, val),
                metrics.format_value(metric, test.value) if test is not None else "n/a",
                f"{n_val} / {test_acc.n}" if test_acc is not None else "n/a",
                f"{metrics.format_value(qpe, r.queries_per_episode)} / "
                f"{metrics.format_value(qpe, test_q.value)}"
                if test_q is not None
                else "n/a",
            ]
        )
    header = [
        "Method",
        "Replicate",
        "tau",
        f"{metric.replace('_', ' ')}: validation",
        "test",
        "Queries val. / test",
        "Queries/episode val. / test",
    ]
    return table(header, rows)


def carry_over(data: StudyData, metric: str) -> tuple[list[str], pd.Series | None, list[str]]:
    """The tuned names carried over, the carry-over statistic (None without it) and the chosen
    validation arms that lack rows."""
    carried, carry_arms = core_pooled.carry_over_arms(data.grid, data.arms)
    if not carried or data.validation is None:  # load read them for exactly these arms
        return carried, None, []
    chosen = core_pooled.chosen_validation_arms(carry_arms)
    lacking = sorted(set(chosen) - set(data.validation["arm"]))
    if lacking:
        return carried, None, lacking
    both = pd.concat([data.per_ep, data.validation], ignore_index=True)
    stat = core_pooled.carry_over_stat(carried, metric)
    n, seed = data.cfg.report.bootstrap, data.cfg.report.seed
    rows = replicated.hierarchical(both, carry_arms, stat, n_resamples=n, seed=seed)
    return carried, rows.iloc[0], []  # the one statistic


def carry_over_text(data: StudyData, metric: str, carried: list[str], carry, lacking) -> str:
    """The carry-over's sentence: its interval, or why there is none."""
    if lacking:
        return f"No carry-over: the chosen arms {lacking} have no validation rows."
    if carry is None:
        return "(no thresholds stage output)"
    percent = metrics.metric_def(metric).unit == metrics.PERCENT  # a difference in points
    return (
        f"Mean (validation - test) {metric.replace('_', ' ')} over the "
        f"{len(carried)} tuned arms of each replicate ({', '.join(carried)}), the metric "
        f"rule `{data.cfg.thresholds.rule}` chose tau by: "
        f"{ci_text(metric, carry, signed=percent)}"
        f"{' points' if percent else ''} (95% CI, "
        f"{p_clause(carry.p_value)}; the validation and test episodes resampled apart). "
        "Positive: validation promised more than the test gave (the winner's curse of "
        "picking the best tau on the validation episodes)."
    )


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The pooled tables after the claims; writes `pooled.parquet`."""
    cfg, summary, arms = data.cfg, data.summary, data.arms
    found = claims_of(data)
    names, at = found.names, found.pooled
    metric = core_pooled.RULE_METRIC[cfg.thresholds.rule]
    carried, carry, lacking = carry_over(data, metric)
    out.table(
        "pooled.parquet", at.rows if carry is None else pd.concat([at.rows, carry.to_frame().T])
    )
    names_of = labels(data.env)
    paper, paper_table2 = (PAPER, PAPER_TABLE2) if data.paper_env else ({}, None)
    pooled_names = [*names, *core_pooled.reference_names(arms)]
    with_alone = [*names, AGENT_ALONE]
    return [
        "## Table 1 over replicates (test split)",
        "",
        "Mean over replicates of each replicate's figure [95% CI, as above].",
        "",
        pooled_table1(at, pooled_names, names_of, paper),
        "",
        DEGENERATE_NOTE,
        "",
        "Querying accuracy per replicate:",
        "",
        per_replicate_table(summary, arms, with_alone, metrics.QUERYING_ACCURACY, names_of),
        "",
        "Success rate per replicate:",
        "",
        per_replicate_table(summary, arms, with_alone, metrics.SUCCESS_RATE, names_of),
        "",
        "## Table 2 over replicates (test split)",
        "",
        "Each replicate's unregularised agent is its own training run (`train.unregularized`).",
        "",
        table2_pooled(at, paper_table2),
        "",
        "## Paired differences (test split, points)",
        "",
        differences_table(at, found.pairs, names_of),
        "",
        "## Do the chosen thresholds carry over?",
        "",
        f"Rule `{cfg.thresholds.rule}`, {cfg.thresholds.episodes} validation episodes per tau. "
        + carry_over_text(data, metric, carried, carry, lacking),
        "",
        carry_over_table(data.grid, summary, names_of, metric),
        "",
    ]
