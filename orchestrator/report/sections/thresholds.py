"""The chosen thresholds (validation split)."""

from __future__ import annotations

import pandas as pd

from core import metrics
from orchestrator.report.common import labels, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def thresholds_table(grid: pd.DataFrame | None, names_of: dict[str, str]) -> str:
    """The chosen tau of each method with its validation query rate and accuracy."""
    if grid is None:
        return "(no thresholds stage output)"
    chosen = grid[grid["selected"]]
    rows = [
        [
            names_of.get(r.name, r.name),
            f"{r.tau:.4g}",
            r.arm,
            metrics.format_value(metrics.QUERIES_PER_EPISODE, r.queries_per_episode),
            metrics.format_value(metrics.QUERYING_ACCURACY, r.querying_accuracy),
            r.phase,
        ]
        for r in chosen.sort_values("name").itertuples(index=False)
    ]
    header = ["Method", "tau", "Validation arm", "Queries/episode (val.)", "Accuracy (val.)"]
    return table([*header, "from"], rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The thresholds section, under the study's rule."""
    return [
        "## Chosen thresholds (validation split)",
        "",
        f"Rule: `{data.cfg.thresholds.rule}`.",
        "",
        thresholds_table(data.grid, labels(data.env, with_actor=False)),
        "",
    ]
