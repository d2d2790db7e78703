"""A person as the expert (`hilq console`) and `console_metrics.parquet`; nothing without play.

The human rows are read by `data.load` (`report.human_data`); their metrics are `core.human`'s,
recomputed like every other table, each console arm beside its oracle twin (the same episodes
with the oracle as the expert) and its method's test arm.
"""

from __future__ import annotations

import pandas as pd

from core import human, metrics
from core.human import PAIRED_SUCCESS, TWIN_SUFFIX
from orchestrator.report.common import METHOD_LABELS, cell, oracle_name, table
from orchestrator.report.data import StudyData
from orchestrator.report.human_data import stale_arms
from orchestrator.report.writer import ReportWriter

SHOWN = (
    metrics.QUERYING_ACCURACY,
    metrics.TERMINAL_AVOIDANCE,
    metrics.SUCCESS_RATE,
    metrics.QUERIES_PER_EPISODE,
    metrics.EXPERT_STEPS_PER_EPISODE,
    metrics.AGREEMENT_WITH_ORACLE,
)
HEADER = (
    "Arm",
    "Expert",
    "Episodes",
    "Querying accuracy",
    "Terminal-state avoidance",
    "Success rate",
    "Queries/episode",
    "Expert steps/episode",
    "Agreement with A*",
    "Median answer latency",
)


def _row(by: dict, arm: str, name: str, expert: str, last: str) -> list[str]:
    """One arm's row: its name, expert and episodes, the SHOWN metrics and a last cell."""
    n_ep = str(int(by[(arm, metrics.SUCCESS_RATE)].n_episodes))
    return [name, expert, n_ep, *[cell(by[(arm, m)]) if (arm, m) in by else "n/a" for m in SHOWN],
            last]  # fmt: skip


def human_arms(console: pd.DataFrame) -> list[str]:
    """The arms a person played (their oracle twins aside)."""
    return sorted(a for a in console.arm.unique() if not a.endswith(TWIN_SUFFIX))


def human_rows(
    console: pd.DataFrame, test: pd.DataFrame, oracle: str
) -> tuple[list[list[str]], list[str]]:
    """The table's rows (each person's arm, its oracle twin, its method's test arm once) and
    the paired success differences, one line per arm."""
    by = {(r.arm, r.metric): r for r in console.itertuples(index=False)}
    by_test = {(r.arm, r.metric): r for r in test.itertuples(index=False)}
    rows, compared, paired = [], set(), []
    for arm in human_arms(console):
        method = str(console.loc[console.arm == arm, "method"].iloc[0])
        latency = by[(arm, metrics.MEDIAN_LATENCY_S)].value
        latency = metrics.format_value(metrics.MEDIAN_LATENCY_S, latency)
        rows.append(_row(by, arm, f"`{arm}`", "person", latency))
        if (arm + TWIN_SUFFIX, metrics.SUCCESS_RATE) in by:
            rows.append(_row(by, arm + TWIN_SUFFIX, "the same episodes", oracle, "-"))
        if (arm, PAIRED_SUCCESS) in by:
            r = by[(arm, PAIRED_SUCCESS)]
            diff = metrics.format_interval(metrics.SUCCESS_RATE, r.value, r.ci_low, r.ci_high,
                                           points=True, signed=True, suffix=" points")  # fmt: skip
            paired.append(f"- `{arm}`: {diff} over {r.n} episodes")
        if (method, metrics.SUCCESS_RATE) in by_test and method not in compared:
            compared.add(method)
            name = f"{METHOD_LABELS.get(method, method)} (test split)"
            rows.append(_row(by_test, method, name, oracle, "-"))
    return rows, paired


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """Each console arm beside its oracle twin and its method's test arm with the oracle."""
    if data.console is None:
        return []
    c_steps, c_episodes = data.console
    summary, steps = data.summary, data.steps
    n, seed = data.cfg.report.bootstrap, data.cfg.report.seed
    console = human.console_metrics(c_steps, c_episodes, n, seed)
    out.table("console_metrics.parquet", console)
    # The same methods' test arms: their summary rows as computed, plus what their expert did.
    methods = set(c_steps.method)
    test = human.with_expert_rows(
        summary[summary.arm.isin(methods)], steps[steps.arm.isin(methods)], n, seed
    )
    rows, paired = human_rows(console, test, oracle_name(data.env))
    lines = [
        "## A person as the expert (`hilq console`)",
        "",
        "Episodes a person played with `hilq console` (split `console`, seeds of their own): "
        "the person acted on the queried steps, the A* oracle's answer was recorded as a shadow "
        "label and never shown. Querying accuracy and terminal-state avoidance judge the agent's "
        "intended action, so they compare directly with the oracle rows (other episodes); "
        "success depends on the person's answers. Agreement: the person's action equals A*'s "
        "single pick (A* may have several optimal actions). Under each person's arm: the same "
        "episodes with A* as the expert.",
        "",
        table(list(HEADER), rows),
    ]
    if paired:
        lines += [
            "",
            "Success with the person minus success with the A* oracle on the same episodes "
            "(each console episode is replayed with A* as the expert: same seed, agent and tau; "
            "paired bootstrap 95% CI):",
            "",
            *paired,
        ]
    stale = stale_arms(data.root, human_arms(console))
    if stale:
        lines += [
            "",
            f"Note: {', '.join(f'`{a}`' for a in stale)}: not played against the study's "
            "current trained artefacts (a stage was rerun since, or the arm's manifest in "
            "`console/` is missing).",
        ]
    return [*lines, ""]
