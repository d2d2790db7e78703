"""What several sections share: labels, the paper's own figures, and the markdown cells."""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from core import metrics
from core.arms import AGENT_ALONE, ENSEMBLE_WITH_ACTOR, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET
from estimators import methods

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
METHOD_LABELS = {  # each method's label is its declaration's (`MethodSpec.label`)
    **{name: spec.title for name, spec in sorted(methods().items())},
    AGENT_ALONE: "Agent alone",
    ORACLE_ALONE: "A* oracle alone",
    UNREG_ALONE: "Unregularised agent alone",
    UNREG_EPINET: "Unregularised agent + epinet + oracle",
}
REPLICATE_LABELS = {**METHOD_LABELS, ENSEMBLE_WITH_ACTOR: "Ensemble incl. acting agent"}


def cell(row: pd.Series) -> str:
    """Value with its 95% CI (the value alone without one)."""
    if math.isnan(row.ci_low):
        return metrics.format_value(row.metric, row.value)
    return metrics.format_interval(row.metric, row.value, row.ci_low, row.ci_high)


def table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def by_arm(summary: pd.DataFrame) -> dict[tuple[str, str], Any]:
    """Summary rows by (arm id, metric)."""
    return {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
