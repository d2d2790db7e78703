"""The report stage: the paper's tables and figures, and more, recomputed from the Parquet rows.

Every number in `report.md` comes from `core.metrics` applied to the study's datasets
(`evaluate/` for the test split, `thresholds/` for the validation grid), and is also saved in
`metrics.parquet`; `hilq report STUDY_DIR` regenerates the same files from the same rows. Rows
and metrics are keyed by arm id (`core.arms`): a method's test arm has the method's name.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core import metrics, results
from core.arms import AGENT_ALONE, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET
from core.atomic import atomic_write
from orchestrator.config import StudyConfig
from orchestrator.paths import StudyPaths

# The paper's own figures (Table 1 and Table 2), printed beside ours for reference.
PAPER_TABLE1 = {
    "random": {
        "querying_accuracy": 0.6913,
        "terminal_avoidance": 0.0085,
        "success_rate": 0.725,
        "queries_per_episode": 0.27,
    },
    "ensemble": {
        "querying_accuracy": 0.8576,
        "terminal_avoidance": 0.0315,
        "success_rate": 0.7240,
        "queries_per_episode": 0.29,
    },
    "epinet": {
        "querying_accuracy": 0.9567,
        "terminal_avoidance": 0.0412,
        "success_rate": 0.7570,
        "queries_per_episode": 0.32,
    },
}
PAPER_TABLE2 = {
    AGENT_ALONE: 0.744,
    "epinet": 0.757,
    UNREG_ALONE: 0.811,
    UNREG_EPINET: 0.639,
}
METRIC_LABELS = {
    "querying_accuracy": "Querying accuracy (intended != oracle)",
    "querying_not_optimal": "Queried steps with a non-optimal intended action",
    "terminal_avoidance": "Terminal-state avoidance",
    "success_rate": "Success rate",
    "queries_per_episode": "Queries per episode",
}
METHOD_LABELS = {
    "random": "Random",
    "ensemble": "Deep ensemble",
    "ensemble_logprob": "Ensemble (log-softmax)",
    "epinet": "Epinet",
    "entropy": "Policy entropy",
    AGENT_ALONE: "Agent alone",
    ORACLE_ALONE: "A* oracle alone",
    UNREG_ALONE: "Unregularised agent alone",
    UNREG_EPINET: "Unregularised agent + epinet + oracle",
}
RATE_METRICS = {"queries_per_episode"}  # printed as numbers, not percentages


def fmt(metric: str, value: float) -> str:
    """One value as the report prints it."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    if metric in RATE_METRICS or metric.startswith(("auroc", "auprc")):
        return f"{value:.3f}"
    return f"{100 * value:.1f}%"


def cell(row: pd.Series) -> str:
    """Value with its 95% CI."""
    text = fmt(row.metric, row.value)
    if not math.isnan(row.ci_low):
        text += f" [{fmt(row.metric, row.ci_low)}, {fmt(row.metric, row.ci_high)}]"
    return text


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def compute_metrics(root: Path, cfg: StudyConfig) -> pd.DataFrame:
    """The test-split summary of every arm (one row per arm and metric), from the rows."""
    data = StudyPaths(root).test_data
    steps = results.read_dataset(data, "steps", split="test").to_pandas()
    episodes = results.read_dataset(data, "episodes", split="test").to_pandas()
    results.check_episodes_match_steps(
        results.validate_table("steps", steps), results.validate_table("episodes", episodes)
    )
    return metrics.summary_table(
        steps, episodes, n_resamples=cfg.report.bootstrap, seed=cfg.report.seed
    )


def _by_arm(summary: pd.DataFrame) -> dict[tuple[str, str], Any]:
    """Summary rows by (arm id, metric)."""
    return {(r.arm, r.metric): r for r in summary.itertuples(index=False)}


def table1(summary: pd.DataFrame, methods: list[str]) -> str:
    """The paper's Table 1: four metrics per method, with 95% CIs and the paper's figures."""
    by = _by_arm(summary)
    header = ["Metric", *[METHOD_LABELS.get(m, m) for m in methods]]
    rows = []
    for metric in (
        "querying_accuracy",
        "querying_not_optimal",
        "terminal_avoidance",
        "success_rate",
        "queries_per_episode",
    ):
        row = [METRIC_LABELS[metric]]
        for m in methods:
            text = cell(by[(m, metric)]) if (m, metric) in by else "n/a"
            paper = PAPER_TABLE1.get(m, {}).get(metric)
            if paper is not None:
                text += f" (paper {fmt(metric, paper)})"
            row.append(text)
        rows.append(row)
    return _table(header, rows)


def reference_rows(summary: pd.DataFrame, ceiling: float) -> str:
    """Success of the agent alone, the oracle alone and the exact ceiling."""
    by = _by_arm(summary)
    rows = []
    for arm in (AGENT_ALONE, ORACLE_ALONE):
        if (arm, "success_rate") in by:
            rows.append([METHOD_LABELS[arm], cell(by[(arm, "success_rate")])])
    rows.append(["Exact ceiling (value iteration, expected over all starts)", fmt("s", ceiling)])
    return _table(["Reference", "Success rate"], rows)


def table2(summary: pd.DataFrame) -> str:
    """The paper's Table 2: base and base + epinet + oracle, regularised and unregularised."""
    by = _by_arm(summary)
    rows = []
    for arm, label in (
        (UNREG_ALONE, "Base model with no regularization"),
        (UNREG_EPINET, "Base model with no regularization + Epinet + Oracle"),
        (AGENT_ALONE, "Base model"),
        ("epinet", "Base model + Epinet + Oracle"),
    ):
        if (arm, "success_rate") in by:
            rows.append([label, cell(by[(arm, "success_rate")]), fmt("s", PAPER_TABLE2[arm])])
    return _table(["Configuration", "Success rate (95% CI)", "Paper"], rows)


def ranking_table(summary: pd.DataFrame, methods: list[str]) -> str:
    """Threshold-free quality of each score: AUROC / AUPRC for two labels."""
    by = _by_arm(summary)
    names = (
        "auroc_not_optimal",
        "auprc_not_optimal",
        "auroc_would_terminate",
        "auprc_would_terminate",
    )
    rows = [
        [METHOD_LABELS.get(m, m), *[cell(by[(m, n)]) if (m, n) in by else "n/a" for n in names]]
        for m in methods
    ]
    header = [
        "Method",
        "AUROC not optimal",
        "AUPRC not optimal",
        "AUROC would terminate",
        "AUPRC would terminate",
    ]
    return _table(header, rows)


def thresholds_table(root: Path) -> str:
    """The chosen tau of each method with its validation query rate and accuracy."""
    path = StudyPaths(root).threshold_grid
    if not path.exists():
        return "(no thresholds stage output)"
    grid = pd.read_parquet(path)
    chosen = grid[grid["selected"]]
    rows = [
        [
            METHOD_LABELS.get(r.name, r.name),
            f"{r.tau:.4g}",
            r.arm,
            f"{r.queries_per_episode:.3f}",
            fmt("querying_accuracy", r.querying_accuracy),
            r.phase,
        ]
        for r in chosen.sort_values("name").itertuples(index=False)
    ]
    header = ["Method", "tau", "Validation arm", "Queries/episode (val.)", "Accuracy (val.)"]
    return _table([*header, "from"], rows)


def rescue_table(root: Path, methods: list[str]) -> str:
    """Beyond the paper: of the episodes where a query avoided a terminal action, how many won?"""
    data = StudyPaths(root).test_data
    episodes = results.read_dataset(data, "episodes", split="test").to_pandas()
    rows = []
    for m in methods:
        e = episodes[episodes["arm"] == m]
        saved = e[e["terminal_avoided"]]
        share = fmt("s", saved["success"].mean()) if len(saved) else "n/a"
        causes = saved["termination"].value_counts().to_dict()
        rows.append([METHOD_LABELS.get(m, m), str(len(saved)), share, str(causes or "-")])
    return _table(
        ["Method", "Episodes with an avoided terminal action", "...then won", "Ends"], rows
    )


def write_figures(root: Path, out: Path, methods: list[str]) -> list[str]:
    """Uncertainty histograms, success/avoidance vs query rate, learning curves (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made, paths = [], StudyPaths(root)
    steps = results.read_dataset(paths.test_data, "steps", split="test").to_pandas()
    fig, axes = plt.subplots(1, len(methods), figsize=(4 * len(methods), 3.2), squeeze=False)
    for ax, m in zip(axes[0], methods, strict=True):
        s = steps.loc[steps["arm"] == m, "score"].to_numpy()
        s = s[np.isfinite(s)]
        ax.hist(s, bins=10, color="tab:blue")
        ax.set_title(f"{METHOD_LABELS.get(m, m)} (n={len(s)})")
        ax.set_xlabel("uncertainty score")
    axes[0][0].set_ylabel("steps")
    fig.tight_layout()
    fig.savefig(out / "uncertainty_histograms.png", dpi=110)
    plt.close(fig)
    made.append("uncertainty_histograms.png")

    if paths.threshold_grid.exists():
        grid = pd.read_parquet(paths.threshold_grid)
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for m, g in grid[grid["phase"].isin(["grid", "refine"])].groupby("name"):
            g = g.sort_values("queries_per_episode")
            label = METHOD_LABELS.get(str(m), str(m))
            axes[0].plot(g["queries_per_episode"], g["success_rate"], "o-", label=label)
            axes[1].plot(g["queries_per_episode"], g["terminal_avoidance"], "o-", label=label)
        for ax, name in zip(axes, ("success rate", "terminal-state avoidance"), strict=True):
            ax.set_xlabel("queries per episode (validation)")
            ax.set_ylabel(name)
            ax.set_xscale("symlog", linthresh=0.1)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "tau_sweep.png", dpi=110)
        plt.close(fig)
        made.append("tau_sweep.png")

    if paths.learning_curves.exists():
        curves = pd.read_parquet(paths.learning_curves)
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
        fig.savefig(out / "learning_curves.png", dpi=110)
        plt.close(fig)
        made.append("learning_curves.png")
    return made


def write_report(root: Path, cfg: StudyConfig) -> Path:
    """Write `report/report.md`, `report/metrics.parquet` and the figures; returns report.md."""
    from envs.oracle import exact_success_rate

    paths = StudyPaths(root)
    out = paths.report_md.parent
    out.mkdir(parents=True, exist_ok=True)
    summary = compute_metrics(root, cfg)
    atomic_write(paths.metrics, lambda f: summary.to_parquet(f, index=False))
    present = set(summary["arm"])
    methods = [m for m in cfg.methods if m in present]
    figures = write_figures(root, out, methods)
    ceiling = exact_success_rate(**cfg.train.env_kwargs)
    n_test = int(summary.loc[summary.metric == "success_rate", "n_episodes"].max())
    parts: list[str] = [
        f"# HILQ study `{cfg.study}`",
        "",
        f"{n_test} test episodes per method (seeds from {cfg.seeds.test}), expert: "
        f"`{cfg.evaluation.oracle}`, handover: {cfg.evaluation.handover_steps} step(s), GRU "
        f"reset on handover: {cfg.evaluation.handover_reset}. Brackets: bootstrap 95% CIs over "
        f"episodes ({cfg.report.bootstrap} resamples). Every number is recomputed from the "
        "`evaluate/` Parquet rows by `core.metrics` (also in `metrics.parquet`).",
        "",
        "## Table 1: uncertainty-aware querying (test split)",
        "",
        table1(summary, methods),
        "",
        reference_rows(summary, ceiling),
        "",
        "## Table 2: regularisation and oracle queries",
        "",
        table2(summary),
        "",
        "## Threshold-free ranking quality of the scores",
        "",
        "Over all test steps, queried or not (shadow labels: the oracle's optimal set and "
        "`would_terminate` of the intended action).",
        "",
        ranking_table(summary, methods),
        "",
        "## Chosen thresholds (validation split)",
        "",
        f"Rule: `{cfg.thresholds.rule}`.",
        "",
        thresholds_table(root),
        "",
        "## Beyond the paper: do one-step rescues save the episode?",
        "",
        rescue_table(root, methods),
        "",
        "## Figures",
        "",
        *[f"![{name}]({name})" for name in figures],
        "",
    ]
    return atomic_write(paths.report_md, "\n".join(parts))
