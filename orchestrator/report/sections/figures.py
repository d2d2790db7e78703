"""The figures: uncertainty histograms, the tau sweep, learning curves, then earlier sections'."""

from __future__ import annotations

import numpy as np
import pandas as pd

from orchestrator.report.common import labels
from orchestrator.report.data import StudyData
from orchestrator.report.plots import arm_styles, first_replicate, legend_beside
from orchestrator.report.writer import ReportWriter


def write_figures(
    out: ReportWriter,
    steps: pd.DataFrame,
    grid: pd.DataFrame | None,
    curves: pd.DataFrame | None,
    methods: list[str],
    names_of: dict[str, str],
) -> list[str]:
    """Uncertainty histograms, success/avoidance vs query rate, learning curves (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    if methods:  # a study whose test rows hold no method arm (only references) has no scores
        fig, axes = plt.subplots(1, len(methods), figsize=(4 * len(methods), 3.2), squeeze=False)
        for ax, m in zip(axes[0], methods, strict=True):
            s = steps.loc[steps["arm"] == m, "score"].to_numpy()
            s = s[np.isfinite(s)]
            ax.hist(s, bins=10, color="tab:blue")
            ax.set_title(f"{names_of.get(m, m)} (n={len(s)})")
            ax.set_xlabel("uncertainty score")
        axes[0][0].set_ylabel("steps")
        fig.tight_layout()
        made.append(out.figure("uncertainty_histograms.png", fig))

    if grid is not None:
        rows = first_replicate(grid[grid["phase"].isin(["grid", "refine"])])
        styles = arm_styles(rows["name"], names_of)
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
        for m, g in rows.groupby("name"):
            g, st = g.sort_values("queries_per_episode"), styles[str(m)]
            style = {"marker": "o", "ms": 3, "ls": st.ls, "color": st.color}
            axes[0].plot(g["queries_per_episode"], g["success_rate"], label=st.label, **style)
            axes[1].plot(g["queries_per_episode"], g["terminal_avoidance"], **style)
        for ax, name in zip(axes, ("success rate", "terminal-state avoidance"), strict=True):
            ax.set_xlabel("queries per episode (validation, replicate 0)")
            ax.set_ylabel(name)
            ax.set_xscale("symlog", linthresh=0.1)
        legend_beside(fig, right=0.78)
        made.append(out.figure("tau_sweep.png", fig))

    if curves is not None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for trial, c in curves.groupby("trial"):
            axes[0].plot(c["env_steps"], c["success_rate"], label=str(trial))
            axes[1].plot(c["env_steps"], c["return_mean"], label=str(trial))
        axes[0].set_ylabel("training success rate (sampled, regularised env)")
        axes[1].set_ylabel("episode return (shaped)")
        for ax in axes:
            ax.set_xlabel("env steps")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        made.append(out.figure("learning_curves.png", fig))
    return made


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """This section's figures, then those earlier sections wrote (the pay-off figure), linked."""
    names_of = labels(data.env, with_actor=False)
    made = write_figures(out, data.steps, data.grid, data.curves, data.methods, names_of)
    earlier = [name for name in out.figures if name not in made]
    return ["## Figures", "", *[f"![{name}]({name})" for name in [*made, *earlier]], ""]
