"""Does asking pay off? Every method under every hand-over rule, its figure, and
`payoff.parquet`; nothing without such arms.

One row per arm name (a method, the ensemble with its actor, each as `<name>+<rule>` under the
study's extra hand-over rules), pooled over replicates like Table 1 (`core.pooled`): the paper's
querying accuracy beside the tie-aware one (the intended action is not among the optimal ones: a
score that sees the intended action can learn A*'s tie-breaking, which only the strict one
rewards), terminal-state avoidance, success, switches (queries) and expert steps per episode,
the paired success difference against the agent alone on the same test episodes (the report's
interval) with its p-value on that interval, Holm-adjusted over the table's rows, and the
episodes won and lost (a description). The figure plots success against switches and against
expert steps per episode, a point per validation tau.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core import cost, metrics, replicated
from core import pooled as core_pooled
from core.arms import AGENT_ALONE, HANDOVER_SEP
from core.pooled import Arms, Pooled
from estimators import methods
from orchestrator.config import ThresholdStage
from orchestrator.report.common import labels, oracle_name, p_text, table
from orchestrator.report.data import StudyData
from orchestrator.report.plots import arm_styles, first_replicate, legend_beside
from orchestrator.report.writer import ReportWriter

PAPER_BEST_AVOIDANCE = 0.0412  # the paper's epinet, its best terminal-state avoidance
PAPER_BAND: tuple[float, float] = ThresholdStage.model_fields["query_band"].default  # paper 3.3


def help_value_lines(pooled: Pooled, pairs: list[tuple[str, str, str]]) -> list[str]:
    """The paired comparison of help_value with the rivals (nothing without a pair)."""
    rows = []
    for a, b, metric in pairs:
        hit = pooled.get(f"{a}-{b}:{metric}")
        if hit is None:
            continue
        cell = _cell(pooled, f"{a}-{b}:{metric}", metric, signed=True)
        rows.append([a, b, cell, p_text(hit.p_value), str(int(hit.n_replicates))])
    if not rows:
        return []
    header = ["Arm", "Against", "Success difference (points)", "p", "Replicates"]
    return [
        "`help_value` against the risk score and entropy, paired on the same test episodes "
        "[95% CI, as for the claims]:",
        "",
        table(header, rows),
        "",
    ]


def _cell(pooled: Pooled, key: str, metric: str, signed: bool = False) -> str:
    """`value [lo, hi]` of one pooled statistic (shares in points, without "%")."""
    hit = pooled.get(key)
    if hit is None:
        return "n/a"
    return metrics.format_interval(
        metric, hit.value, hit.ci_low, hit.ci_high, points=True, signed=signed
    )


def payoff_table(
    pooled: Pooled,
    per_ep: pd.DataFrame,
    arms: Arms,
    names: list[str],
    labels: Mapping[str, str],
    net: Pooled | None = None,
) -> str:
    """One row per name: the pooled metrics and the paired success difference vs the agent
    (and, with `net`, its net return area)."""
    diffs = [pooled.get(f"{n}-{AGENT_ALONE}:{metrics.SUCCESS_RATE}") for n in names]
    p = [d.p_value if d is not None else np.nan for d in diffs]
    p_holm = replicated.holm(p)
    rows = []
    for k, n in enumerate(names):
        base, _, rule = n.partition(HANDOVER_SEP)
        method = "ensemble" if base == "ensemble_with_actor" else base
        # * : its score reads the agent's intended action (it may learn the oracle's ties)
        spec = methods().get(method)  # None: a plugin's method that is no longer installed
        label = labels.get(base, base) + ("*" if spec and spec.reads_intended else "")
        cells = [label, rule or "default"]
        for metric in core_pooled.PAYOFF_METRICS:
            cells.append(_cell(pooled, f"{n}:{metric}", metric))
        success = metrics.SUCCESS_RATE
        cells.append(_cell(pooled, f"{n}-{AGENT_ALONE}:{success}", success, signed=True))
        counts = core_pooled.won_lost(per_ep, arms, n, AGENT_ALONE)
        cells.append(f"{counts[0]} / {counts[1]}" if counts else "n/a")
        cells.append(f"{p_text(p[k])} ({p_text(p_holm[k])})")
        cells.append(str(int(diffs[k].n_replicates)) if diffs[k] is not None else "0")
        if net is not None:
            hit = net.get(f"{n}:{cost.NET_RETURN_AREA}")
            cells.append(
                "n/a"
                if hit is None
                else metrics.format_interval(
                    metrics.RAW_RETURN_PER_EPISODE, hit.value, hit.ci_low, hit.ci_high
                )
            )
        rows.append(cells)
    header = [
        "Method",
        "Hand-over",
        "Querying accuracy (paper's: intended != A*'s pick)",
        "Tie-aware (intended not optimal)",
        "Terminal avoidance",
        "Success",
        "Switches / episode",
        "Expert steps / episode",
        "Success - agent alone (points)",
        "Episodes won / lost vs agent alone",
        "p (Holm over the rows)",
        "Replicates",
    ]
    if net is not None:
        header.append("Net return, area over alpha in [0, 1]")
    return table(header, rows)


def net_return_lines(c: float, net: Pooled | None, oracle: str) -> list[str]:
    """What the net return column means, and the agent alone's value (nothing without it)."""
    if net is None:
        return []
    alone = net.get(f"{AGENT_ALONE}:{cost.NET_RETURN_AREA}")
    value = "n/a"
    if alone is not None:
        value = metrics.format_interval(
            metrics.RAW_RETURN_PER_EPISODE, alone.value, alone.ci_low, alone.ci_high
        )
    return [
        "Net return (YRC-Bench's cost-aware metric): the unshaped return per episode minus "
        f"alpha x c per expert step, with c = {c:.4f}, the {oracle} alone's return per step "
        "on the test episodes, averaged over alpha in [0, 1] (the area under the curve: the "
        f"return minus c/2 per expert step; c is held fixed in the interval). Agent alone: "
        f"{value}.",
        "",
    ]


def band_text(band: tuple[float, float]) -> str:
    """A query band as the report writes it, e.g. "0.2-0.4"."""
    return f"{band[0]:g}-{band[1]:g}"


def goal_lines(pooled: Pooled, names: list[str], band: tuple[float, float]) -> list[str]:
    """Which names meet the issue's goals at once: switches per episode in the study's query
    `band`, tie-aware accuracy >= 90%, avoidance above the paper's 4.12%, success >= 5 points
    over the agent alone with a CI above 0."""
    lo, hi = band
    out = []
    for n in names:
        q = pooled.get(f"{n}:{metrics.QUERIES_PER_EPISODE}")
        acc = pooled.get(f"{n}:{metrics.QUERYING_NOT_OPTIMAL}")
        ta = pooled.get(f"{n}:{metrics.TERMINAL_AVOIDANCE}")
        diff = pooled.get(f"{n}-{AGENT_ALONE}:{metrics.SUCCESS_RATE}")
        if any(x is None for x in (q, acc, ta, diff)):
            continue
        checks = {
            f"{band_text(band)} switches/ep": lo <= q.value <= hi,
            "tie-aware accuracy >= 90%": acc.value >= 0.9,
            "avoidance > 4.12%": ta.value > PAPER_BEST_AVOIDANCE,
            "success +5 points, CI > 0": diff.value >= 0.05 and diff.ci_low > 0,
        }
        met = [k for k, v in checks.items() if v]
        out.append(f"- `{n}`: meets {len(met)} of 4 ({', '.join(met) or 'none'})")
    return out


def payoff_figure(
    out: Path,
    grid: pd.DataFrame | None,
    labels: Mapping[str, str],
    save: Callable[[Any, Path], None],
    band: tuple[float, float],
) -> str | None:
    """`payoff.png`: validation success vs switches and vs expert steps per episode, a point
    per tau of each name's grid (replicate 0), the query `band` shaded, or None without the
    columns."""
    need = {"queries_per_episode", "expert_steps_per_episode", "success_rate", "name", "phase"}
    if grid is None or not need <= set(grid.columns):
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = first_replicate(grid[grid["phase"].isin(["grid", "refine", "check"])])
    if rows.empty:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), sharey=True)
    styles = arm_styles(rows["name"], labels)
    for name, g in rows.groupby("name"):
        st = styles[str(name)]
        for ax, x in zip(axes, ("queries_per_episode", "expert_steps_per_episode"), strict=True):
            g2 = g.sort_values(x)
            ax.plot(
                g2[x], g2["success_rate"], marker="o", ms=3, ls=st.ls, color=st.color,
                label=st.label if ax is axes[0] else None,
            )  # fmt: skip
    whose = "the paper's" if tuple(band) == PAPER_BAND else "the study's"
    axes[0].set_xlabel(f"switches (queries) per episode; shaded: {whose} {band_text(band)} band")
    axes[1].set_xlabel("expert steps per episode (the burden)")
    axes[0].set_ylabel("success rate (validation, replicate 0)")
    for ax in axes:
        ax.set_xscale("symlog", linthresh=0.1)
    axes[0].axvspan(*band, color="0.92", zorder=0)
    legend_beside(fig)
    save(fig, out / "payoff.png")
    return "payoff.png"


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The pay-off table and the goals it is read against; writes `payoff.png` when it can."""
    cfg, arms, per_ep = data.cfg, data.arms, data.per_ep
    names = core_pooled.payoff_names(arms, cfg.methods)
    if not names:
        return []
    n, seed = cfg.report.bootstrap, cfg.report.seed
    rivals = core_pooled.help_value_pairs(names)
    pairs = core_pooled.payoff_pairs(names) + rivals
    (pooled,) = core_pooled.pooled_statistics(
        per_ep, arms, names, pairs, n, seed, core_pooled.PAYOFF_METRICS
    )
    c, net = core_pooled.net_return_pooled(per_ep, arms, [*names, AGENT_ALONE], n, seed)
    rows = pooled.rows if net is None else pd.concat([pooled.rows, net.rows], ignore_index=True)
    out.table("payoff.parquet", rows)
    names_of = labels(data.env)
    band = cfg.thresholds.query_band
    # The figures section lists it (ReportWriter.figures), after its own.
    payoff_figure(out.folder, data.grid, names_of, lambda fig, p: out.figure(p.name, fig), band)
    rules = "; ".join(f"`{k}`: {v.label()}" for k, v in cfg.evaluation.handovers.items()) or "none"
    return [
        "## Does asking pay off? Every method under every hand-over rule",
        "",
        f"Default hand-over: {cfg.evaluation.loop().handover_rule().label()}; more rules: "
        f"{rules}. Pooled over replicates [95% CI, as for the claims]. A switch is a query "
        "(the expert takes control); expert steps are the steps it acts (the burden). The "
        "success difference is paired on the same test episodes; p is its two-sided p on the "
        "same interval (below 0.05 exactly when the CI excludes 0), Holm-adjusted over the "
        "rows in brackets; episodes won / lost count the episodes one of the two won and the "
        "other lost, summed over replicates (a description: replicates share episodes and "
        "sampling seeds, so those pairs are not independent). "
        "*: the score reads the agent's intended action, so it can learn the oracle's "
        "tie-breaking: read the tie-aware column for it. Numbers in `payoff.parquet`.",
        "",
        payoff_table(pooled, per_ep, arms, names, names_of, net),
        "",
        *net_return_lines(c, net, oracle_name(data.env)),
        *help_value_lines(pooled, rivals),
        f"Against the goals ({band_text(band)} switches per episode, tie-aware accuracy "
        ">= 90%, terminal-state avoidance above the paper's 4.12%, success +5 points over the "
        "agent alone):",
        "",
        *goal_lines(pooled, names, band),
        "",
    ]
