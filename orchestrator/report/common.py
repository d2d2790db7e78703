"""What several sections share: labels, the paper's own figures, and the markdown cells."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from core import metrics, replicated
from core.arms import AGENT_ALONE, ENSEMBLE_WITH_ACTOR, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET
from envs.spec import EnvSpec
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
    ORACLE_ALONE: "A* oracle alone",  # the paper's env's: `labels` names each env's own
    UNREG_ALONE: "Unregularised agent alone",
    UNREG_EPINET: "Unregularised agent + epinet + oracle",
}
REPLICATE_LABELS = {**METHOD_LABELS, ENSEMBLE_WITH_ACTOR: "Ensemble incl. acting agent"}
# Table 2 of the paper: (arm name, configuration) in the paper's order.
TABLE2_ROWS = (
    (UNREG_ALONE, "Base model with no regularization"),
    (UNREG_EPINET, "Base model with no regularization + Epinet + Oracle"),
    (AGENT_ALONE, "Base model"),
    ("epinet", "Base model + Epinet + Oracle"),
)


def oracle_name(env: EnvSpec) -> str:
    """The expert as the env's declaration names it (`EnvEntry.oracle_name`, e.g. "A* oracle")."""
    return env.entry.oracle_name


def labels(env: EnvSpec, with_actor: bool = True) -> dict[str, str]:
    """Each arm name's label in a study of `env` (its oracle's own name); `with_actor`: the
    ensemble with the acting agent among its members too (the tables over replicates)."""
    name = oracle_name(env)
    base = REPLICATE_LABELS if with_actor else METHOD_LABELS
    return {**base, ORACLE_ALONE: f"{name[:1].upper()}{name[1:]} alone"}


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


DEGENERATE_MARK = "†"  # beside an interval whose replicate values are degenerate
DEGENERATE_NOTE = (
    f"{DEGENERATE_MARK}: degenerate replicate values (all equal, or every replicate at the "
    "metric's bound): the interval rests on the episodes' floor alone, and no verdict on it."
)


def ci_text(metric: str, row: pd.Series, signed: bool = False) -> str:
    """value [low, high] (`signed`: a difference, in points); "n/a" where the value is
    undefined (no queries in some replicate); marked where its replicate values are
    degenerate (`core.replicated.degenerate`)."""
    text = metrics.format_interval(
        metric, row.value, row.ci_low, row.ci_high, points=signed, signed=signed
    )
    flag = getattr(row, "degenerate", "")
    return f"{text} {DEGENERATE_MARK}" if isinstance(flag, str) and flag else text


def p_text(p: float) -> str:
    """A p-value as the report prints it."""
    if not np.isfinite(p):
        return "n/a"
    return "< 1e-15" if p <= 1e-15 else f"{p:.2g}"


def p_clause(p: float) -> str:
    """ "p = 0.03" or "p < 1e-15" (in a sentence)."""
    text = p_text(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def verdict_text(verdict: str, provisional: bool, reason: str) -> str:
    """The verdict cell: bold verdict, then why it is inconclusive or provisional."""
    text = f"**{verdict}**"
    if reason:
        text += f" ({reason})"
    elif provisional:
        text += f" (provisional: fewer than {replicated.MIN_FIRM_REPLICATES} replicates)"
    return text
