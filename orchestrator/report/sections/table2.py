"""The paper's Table 2 on replicate 0: regularisation and oracle queries."""

from __future__ import annotations

import pandas as pd

from core import metrics
from core.arms import AGENT_ALONE, UNREG_ALONE, UNREG_EPINET
from orchestrator.report.common import PAPER_TABLE2, by_arm, cell, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def table2(summary: pd.DataFrame) -> str:
    """The paper's Table 2: base and base + epinet + oracle, regularised and unregularised."""
    by = by_arm(summary)
    rows = []
    for arm, label in (
        (UNREG_ALONE, "Base model with no regularization"),
        (UNREG_EPINET, "Base model with no regularization + Epinet + Oracle"),
        (AGENT_ALONE, "Base model"),
        ("epinet", "Base model + Epinet + Oracle"),
    ):
        if (arm, "success_rate") in by:
            paper = metrics.format_value(metrics.SUCCESS_RATE, PAPER_TABLE2[arm])
            rows.append([label, cell(by[(arm, "success_rate")]), paper])
    return table(["Configuration", "Success rate (95% CI)", "Paper"], rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """Table 2's section."""
    return ["## Table 2: regularisation and oracle queries", "", table2(data.summary), ""]
