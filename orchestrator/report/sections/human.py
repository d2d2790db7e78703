"""A person as the expert (`hilq console`) and `console_metrics.parquet`; nothing without play."""

from __future__ import annotations

from orchestrator.report.common import METHOD_LABELS, cell
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """Each console arm beside its method's test arm with the A* oracle."""
    if data.console is None:
        return []
    from orchestrator.console import report_section as rs

    c_steps, c_episodes = data.console
    summary, steps = data.summary, data.steps
    n, seed = data.cfg.report.bootstrap, data.cfg.report.seed
    human = rs.console_metrics(c_steps, c_episodes, n, seed)
    out.table("console_metrics.parquet", human)
    # The same methods' test arms: their summary rows as computed, plus what their expert did.
    methods = set(c_steps.method)
    oracle = rs.with_expert_rows(
        summary[summary.arm.isin(methods)], steps[steps.arm.isin(methods)], n, seed
    )
    return [
        "## A person as the expert (`hilq console`)",
        "",
        rs.human_section(data.root, human, oracle, cell, METHOD_LABELS),
        "",
    ]
