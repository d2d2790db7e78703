"""Beyond the paper: do rescues save the episode?"""

from __future__ import annotations

import pandas as pd

from core import metrics
from core.pooled import payoff_names
from orchestrator.report.common import labels, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def rescue_table(episodes: pd.DataFrame, methods: list[str], names_of: dict[str, str]) -> str:
    """Beyond the paper: of the episodes where a query avoided a terminal action, how many won?"""
    rows = []
    for m in methods:
        e = episodes[episodes["arm"] == m]
        saved = e[e["terminal_avoided"]]
        won = saved["success"].mean() if len(saved) else None  # "n/a": none avoided
        share = metrics.format_value(metrics.SUCCESS_RATE, won)
        causes = saved["termination"].value_counts().to_dict()
        rows.append([names_of.get(m, m), str(len(saved)), share, str(causes or "-")])
    return table(
        ["Method", "Episodes with an avoided terminal action", "...then won", "Ends"], rows
    )


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The rescue table of each method under each hand-over rule (the methods alone without)."""
    rescued = [n for n in payoff_names(data.arms, data.cfg.methods) if n in data.present]
    return [
        "## Beyond the paper: do rescues save the episode?",
        "",
        "Replicate 0, each method under each hand-over rule.",
        "",
        rescue_table(data.episodes, rescued or data.methods, labels(data.env, with_actor=False)),
        "",
    ]
