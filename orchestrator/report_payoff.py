"""The report's "does asking pay off?" part: every method under every hand-over rule.

One row per arm name (a method, the ensemble with its actor, each as `<name>+<rule>` under the
study's extra hand-over rules), pooled over replicates like Table 1: the paper's querying
accuracy beside the tie-aware one (the intended action is not among the optimal ones: a score
that sees the intended action can learn A*'s tie-breaking, which only the strict one rewards),
terminal-state avoidance, success, switches (queries) and expert steps per episode, the paired
success difference against the agent alone on the same test episodes (the report's interval)
with its p-value on that interval, Holm-adjusted over the table's rows, and the episodes won and
lost (a description). The figure plots success against
switches and against expert steps per episode, a point per validation tau.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core import cost, metrics, replicated
from core.arms import AGENT_ALONE, HANDOVER_SEP, ORACLE_ALONE, split_replicate
from estimators import methods
from orchestrator.config import ThresholdStage
from orchestrator.report_replicates import Pooled, Table, names_in, p_text, where_present

PAYOFF_METRICS = (
    metrics.QUERYING_ACCURACY,
    metrics.QUERYING_NOT_OPTIMAL,
    metrics.TERMINAL_AVOIDANCE,
    metrics.SUCCESS_RATE,
    metrics.QUERIES_PER_EPISODE,
    metrics.EXPERT_STEPS_PER_EPISODE,
)
PAPER_BEST_AVOIDANCE = 0.0412  # the paper's epinet, its best terminal-state avoidance
PAPER_BAND: tuple[float, float] = ThresholdStage.model_fields["query_band"].default  # paper 3.3


def payoff_names(arms: Mapping[int, Mapping[str, str]], methods: list[str]) -> list[str]:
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
    """The paired success differences the table reads: each name minus the agent alone."""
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


def help_value_lines(pooled: Pooled, pairs: list[tuple[str, str, str]], table: Table) -> list[str]:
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


def won_lost(
    per_ep: pd.DataFrame, arms: Mapping[int, Mapping[str, str]], a: str, b: str
) -> tuple[int, int] | None:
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


def _cell(pooled: Pooled, key: str, metric: str, signed: bool = False) -> str:
    """`value [lo, hi]` of one pooled statistic (shares in points, without "%")."""
    hit = pooled.get(key)
    if hit is None:
        return "n/a"
    return metrics.format_interval(
        metric, hit.value, hit.ci_low, hit.ci_high, points=True, signed=signed
    )


def net_return_pooled(
    per_ep: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    n_resamples: int,
    seed: int,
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


def payoff_table(
    pooled: Pooled,
    per_ep: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    labels: Mapping[str, str],
    table: Table,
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
        for metric in PAYOFF_METRICS:
            cells.append(_cell(pooled, f"{n}:{metric}", metric))
        success = metrics.SUCCESS_RATE
        cells.append(_cell(pooled, f"{n}-{AGENT_ALONE}:{success}", success, signed=True))
        counts = won_lost(per_ep, arms, n, AGENT_ALONE)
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


def net_return_lines(c: float, net: Pooled | None) -> list[str]:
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
        f"alpha x c per expert step, with c = {c:.4f}, the A* oracle alone's return per step "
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


@dataclass(frozen=True)
class ArmStyle:
    """How a figure draws one name `<method>[+<rule>]`: a colour per method (none used twice),
    a line style and a marker per hand-over rule, and its legend label."""

    label: str
    color: Any
    ls: str
    marker: str


def arm_styles(names: Iterable[str], labels: Mapping[str, str]) -> dict[str, ArmStyle]:
    """The style of each of `names` (call after `matplotlib.use`)."""
    import matplotlib.pyplot as plt

    names = sorted({str(n) for n in names})
    bases = sorted({n.partition(HANDOVER_SEP)[0] for n in names})
    rules = sorted({n.partition(HANDOVER_SEP)[2] for n in names})  # "" (the default) first
    cmap = plt.get_cmap("tab10" if len(bases) <= 10 else "tab20")
    colours = {b: cmap(k % cmap.N) for k, b in enumerate(bases)}
    styles = {}
    for n in names:
        base, _, rule = n.partition(HANDOVER_SEP)
        k = rules.index(rule)
        label = labels.get(base, base) + (f" + {rule}" if rule else "")
        styles[n] = ArmStyle(label, colours[base], ("-", "--", ":", "-.")[k % 4], "os^DvP"[k % 6])
    return styles


def legend_beside(fig: Any, right: float = 0.76) -> None:
    """Lay `fig`'s panels out left of `right` (a share of its width), the legend beside them:
    a study's ~20 names would cover the points."""
    fig.tight_layout(rect=(0, 0, right, 1))
    fig.legend(loc="center left", bbox_to_anchor=(right + 0.005, 0.5), fontsize=7, frameon=False)


def first_replicate(rows: pd.DataFrame) -> pd.DataFrame:
    """The rows of `rows` whose `name` is replicate 0's (no `.r<k>` suffix)."""
    return rows[[split_replicate(str(n))[1] == 0 for n in rows["name"]]]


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
