"""Threshold-free ranking quality of the scores (AUROC / AUPRC)."""

from __future__ import annotations

import pandas as pd

from core import metrics
from orchestrator.report.common import by_arm, cell, labels, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def ranking_table(summary: pd.DataFrame, methods: list[str], names_of: dict[str, str]) -> str:
    """Threshold-free quality of each score: AUROC / AUPRC for two labels."""
    by = by_arm(summary)
    names = (
        metrics.AUROC_NOT_OPTIMAL,
        metrics.AUPRC_NOT_OPTIMAL,
        metrics.AUROC_WOULD_TERMINATE,
        metrics.AUPRC_WOULD_TERMINATE,
    )
    rows = [
        [names_of.get(m, m), *[cell(by[(m, n)]) if (m, n) in by else "n/a" for n in names]]
        for m in methods
    ]
    return table(["Method", *[metrics.metric_def(n).label for n in names]], rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The ranking section: every test step, queried or not."""
    return [
        "## Threshold-free ranking quality of the scores",
        "",
        "Over all test steps, queried or not (shadow labels: the oracle's optimal set and "
        "`would_terminate` of the intended action).",
        "",
        ranking_table(data.summary, data.methods, labels(data.env, with_actor=False)),
        "",
    ]
