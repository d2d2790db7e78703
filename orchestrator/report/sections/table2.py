"""The paper's Table 2 on replicate 0: regularisation and oracle queries."""

from __future__ import annotations

import pandas as pd

from core import metrics
from orchestrator.report.common import PAPER_TABLE2, TABLE2_ROWS, by_arm, cell, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def table2(summary: pd.DataFrame, paper: dict[str, float] | None) -> str:
    """The paper's Table 2: base and base + epinet + oracle, regularised and unregularised,
    with `paper`'s figures (None: no such column, another env than the paper's)."""
    by = by_arm(summary)
    rows = []
    for arm, label in TABLE2_ROWS:
        if (arm, "success_rate") in by:
            figure = (
                [] if paper is None else [metrics.format_value(metrics.SUCCESS_RATE, paper[arm])]
            )
            rows.append([label, cell(by[(arm, "success_rate")]), *figure])
    header = ["Configuration", "Success rate (95% CI)", *([] if paper is None else ["Paper"])]
    return table(header, rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """Table 2's section."""
    paper = PAPER_TABLE2 if data.paper_env else None
    return ["## Table 2: regularisation and oracle queries", "", table2(data.summary, paper), ""]
