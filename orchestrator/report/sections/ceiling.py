"""Beyond the paper: the ceiling of asking (`core.ceiling`), from the hindsight stage's rows.

Per replicate, its acting agent's help table gives the best success a one-switch coordinator
could reach at each budget; each method's test arm is placed at its operating point (switches
and expert steps per episode, on the same episodes) and its gain over the agent alone read as
a share of the ceiling's gain there. Nothing without hindsight rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import ceiling, metrics, pooled
from core.arms import AGENT_ALONE, HANDOVER_SEP
from orchestrator.report.common import labels, table
from orchestrator.report.data import StudyData, StudyDataError
from orchestrator.report.plots import arm_styles, legend_beside
from orchestrator.report.writer import ReportWriter

CEILING_COLUMNS = (
    "replicate", "name", "agent", "episodes", "success", "alone_success", "switches",
    "ceiling_at_switches", "share_at_switches", "expert_steps", "ceiling_at_expert_steps",
    "share_at_expert_steps",
)  # fmt: skip


@dataclass(frozen=True)
class ReplicateCeiling:
    """One replicate's rescues and the operating points of its arms."""

    replicate: int
    agent: str
    rescues: ceiling.Rescues
    rows: pd.DataFrame  # CEILING_COLUMNS, one per name


def _acting_agent(data: StudyData, arm: str) -> str:
    """The agent of an arm's test rows."""
    agents = data.episodes.loc[data.episodes["arm"] == arm, "agent"].unique()
    if len(agents) != 1:
        raise StudyDataError(f"test arm {arm!r} has agents {sorted(agents)}, not one")
    return str(agents[0])


def replicate_ceilings(data: StudyData, names: list[str]) -> list[ReplicateCeiling]:
    """Per replicate with an agent-alone arm and help rows: the rescues and operating points
    (checked: the help rows' outcome alone is the agent-alone arm's, episode by episode)."""
    assert data.help is not None
    out = []
    per_ep = data.per_ep
    for r, arms in data.arms.items():
        alone_arm = arms.get(AGENT_ALONE)
        if alone_arm is None:
            continue
        agent = _acting_agent(data, alone_arm)
        rows = data.help[(data.help["agent"] == agent) & (data.help["split"] == "test")]
        if rows.empty:
            continue
        res = ceiling.rescues({k: rows[k].to_numpy() for k in rows.columns})
        alone = per_ep[per_ep["arm"] == alone_arm].set_index("episode_id")
        missing = np.setdiff1d(res.episode_id, alone.index.to_numpy())
        if missing.size:
            raise StudyDataError(f"help rows of {agent!r} hold episodes {missing[:5].tolist()} "
                                 f"that {alone_arm!r} did not play")  # fmt: skip
        played = alone.loc[res.episode_id, "success"].to_numpy() > 0
        if not np.array_equal(played, res.alone_success):
            bad = res.episode_id[played != res.alone_success][:5].tolist()
            raise StudyDataError(
                f"help rows of {agent!r} disagree with arm {alone_arm!r} on the success alone of "
                f"episodes {bad}: were they played with another loop or checkpoint?"
            )
        records = []
        for name in names:
            arm = arms.get(name)
            if arm is None:
                continue
            ep = per_ep[per_ep["arm"] == arm].set_index("episode_id").reindex(res.episode_id)
            if ep["success"].isna().any():
                continue  # the arm did not play every replayed episode
            s, q, x = (float(ep[c].mean()) for c in ("success", "queries", "expert_steps"))
            at_q = float(ceiling.ceiling_by_switches(res, q))
            at_x = float(ceiling.ceiling_by_expert_steps(res, x))
            records.append({
                "replicate": r, "name": name, "agent": agent, "episodes": res.n, "success": s,
                "alone_success": res.base, "switches": q, "ceiling_at_switches": at_q,
                "share_at_switches": ceiling.share_of_ceiling(s, res.base, at_q),
                "expert_steps": x, "ceiling_at_expert_steps": at_x,
                "share_at_expert_steps": ceiling.share_of_ceiling(s, res.base, at_x),
            })  # fmt: skip
        out.append(ReplicateCeiling(r, agent, res, pd.DataFrame(records, columns=CEILING_COLUMNS)))
    return out


def _points(value: float) -> str:
    return metrics.format_value(metrics.SUCCESS_RATE, value)


def _share(value: float) -> str:
    """A share of the ceiling's gain; above 100% (marked): more than one switch in some
    episodes did better than any single switch could."""
    return f"{100 * value:.0f}%" + ("^" if value > 1 else "")


def _spread(values: pd.Series, fmt) -> str:
    """Mean (min-max over replicates) of finite values, or n/a."""
    v = values.to_numpy(float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return "n/a"
    if v.size == 1:
        return fmt(v[0])
    return f"{fmt(v.mean())} ({fmt(v.min())} to {fmt(v.max())})"


def ceiling_table(reps: list[ReplicateCeiling], names_of: dict[str, str]) -> str:
    """One row per name: its operating point and its share of the ceiling, over replicates."""
    frame = pd.concat([r.rows for r in reps], ignore_index=True)
    rows = []
    for name, g in frame.groupby("name", sort=False):
        base, _, rule = str(name).partition(HANDOVER_SEP)
        rows.append([
            names_of.get(base, base), rule or "default", _spread(g["success"], _points),
            _spread(g["switches"], lambda v: f"{v:.3f}"),
            _spread(g["ceiling_at_switches"], _points),
            _spread(g["share_at_switches"], _share),
            _spread(g["expert_steps"], lambda v: f"{v:.3f}"),
            _spread(g["ceiling_at_expert_steps"], _points),
            _spread(g["share_at_expert_steps"], _share),
        ])  # fmt: skip
    header = [
        "Method", "Hand-over", "Success", "Switches / episode", "Ceiling at those switches",
        "Share of its gain", "Expert steps / episode", "Ceiling at those expert steps",
        "Share of its gain",
    ]  # fmt: skip
    return table(header, rows)


def ceiling_figure(reps: list[ReplicateCeiling], names_of: dict[str, str], save) -> None:
    """`ceiling.png`: success against switches and against expert steps per episode, each
    replicate's ceiling as a line and each method's test arm as a point."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6), sharey=True)
    frame = pd.concat([r.rows for r in reps], ignore_index=True)
    x_max = max(1.0, float(frame["expert_steps"].max()) if len(frame) else 1.0)
    budgets = {"switches": np.linspace(0, 1, 201), "expert_steps": np.linspace(0, 1.5 * x_max, 201)}
    curves = {"switches": ceiling.ceiling_by_switches,
              "expert_steps": ceiling.ceiling_by_expert_steps}  # fmt: skip
    for rep in reps:
        for ax, key in zip(axes, budgets, strict=True):
            label = "ceiling (one switch per episode)" if rep is reps[0] and ax is axes[0] else None
            ax.plot(budgets[key], curves[key](rep.rescues, budgets[key]), color="0.3", lw=1,
                    label=label)  # fmt: skip
    styles = arm_styles(frame["name"], names_of)
    for name, g in frame.groupby("name", sort=False):
        st = styles[str(name)]
        for ax, key in zip(axes, budgets, strict=True):
            ax.scatter(g[key], g["success"], s=18, color=st.color, marker=st.marker,
                       label=st.label if ax is axes[0] else None)  # fmt: skip
    axes[0].set_xlabel("switches (queries) per episode")
    axes[1].set_xlabel("expert steps per episode")
    axes[0].set_ylabel("success rate (test; a point per replicate)")
    legend_beside(fig)
    save(fig)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The ceiling table and figure, and `ceiling.parquet`; nothing without hindsight rows."""
    if data.help is None:
        return []
    names = pooled.payoff_names(data.arms, data.cfg.methods)
    names += ["random"] if "random" in data.cfg.methods else []
    reps = replicate_ceilings(data, names)
    if not reps:
        return []
    out.table("ceiling.parquet", pd.concat([r.rows for r in reps], ignore_index=True))
    names_of = labels(data.env)
    ceiling_figure(reps, names_of, lambda fig: out.figure("ceiling.png", fig))
    n = sorted({r.rescues.n for r in reps})
    rescuable = ", ".join(f"{100 * r.rescues.rescuable / r.rescues.n:.1f}%" for r in reps)
    alone = ", ".join(_points(r.rescues.base) for r in reps)
    return [
        "## Beyond the paper: the ceiling of asking",
        "",
        f"Every step of each acting agent's first {'/'.join(map(str, n))} test episodes was "
        f"replayed with the expert in control ({data.cfg.evaluation.loop().handover_rule().label()}"
        ", then the agent alone; the same seeds as the agent-alone arm, whose outcomes the "
        "replays reproduce). The ceiling is the best success a coordinator that asks at most "
        "once per episode could reach at a budget: it rescues the episodes the agent loses "
        "and some single switch wins, the cheapest first (`core.ceiling`; exact, checked "
        "against exhaustive search). A coordinator that switches more than once in an episode "
        "can pass it. Share of its gain: (method's success - agent alone) / (ceiling at the "
        "method's budget - agent alone); ^: above 100%, a method that switched more than once "
        "in some episodes. Per replicate, agent alone: "
        f"{alone}; episodes one switch can rescue: {rescuable}. Mean over replicates (min to "
        "max); no interval: the share divides two differences measured on the same episodes. "
        "Numbers in `ceiling.parquet`.",
        "",
        ceiling_table(reps, names_of),
        "",
    ]
