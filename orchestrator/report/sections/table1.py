"""The paper's Table 1 on replicate 0, and the reference success rates beside it."""

from __future__ import annotations

import math

import pandas as pd

from core import metrics
from core.arms import AGENT_ALONE, ORACLE_ALONE
from core.pooled import METRICS
from orchestrator.report.common import PAPER_TABLE1, by_arm, cell, labels, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def table1(summary: pd.DataFrame, methods: list[str], names_of: dict[str, str], paper: dict) -> str:
    """The paper's Table 1: four metrics per method, with 95% CIs and `paper`'s figures."""
    by = by_arm(summary)
    header = ["Metric", *[names_of.get(m, m) for m in methods]]
    rows = []
    for metric in METRICS:
        row = [metrics.metric_def(metric).label]
        for m in methods:
            text = cell(by[(m, metric)]) if (m, metric) in by else "n/a"
            figure = paper.get(m, {}).get(metric)
            if figure is not None:
                text += f" (paper {metrics.format_value(metric, figure)})"
            row.append(text)
        rows.append(row)
    return table(header, rows)


def reference_rows(summary: pd.DataFrame, ceiling: float, names_of: dict[str, str]) -> str:
    """Success of the agent alone, the oracle alone and the exact ceiling."""
    by = by_arm(summary)
    rows = []
    for arm in (AGENT_ALONE, ORACLE_ALONE):
        if (arm, "success_rate") in by:
            rows.append([names_of[arm], cell(by[(arm, "success_rate")])])
    ceiling_text = metrics.format_value(metrics.SUCCESS_RATE, ceiling)
    rows.append(["Exact ceiling (value iteration, expected over all starts)", ceiling_text])
    return table(["Reference", "Success rate"], rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """Table 1 and the references, with the exact ceiling of the study's environment."""
    cfg = data.cfg
    # The env's solver, looked up at call time (tests replace it); None: the env has none.
    kwargs = cfg.train.env_kwargs if data.condition is None else data.env.to_dict()
    ceiling = data.env.entry.exact_success_rate(**kwargs)
    ceiling = math.nan if ceiling is None else ceiling
    names_of = labels(data.env, with_actor=False)
    first = "; replicate 0, the base agent" if cfg.replicates.count > 1 else ""
    return [
        f"## Table 1: uncertainty-aware querying (test split{first})",
        "",
        table1(data.summary, data.methods, names_of, PAPER_TABLE1 if data.paper_env else {}),
        "",
        reference_rows(data.summary, ceiling, names_of),
        "",
    ]
