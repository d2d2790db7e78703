"""The paper's claims by test condition (training's env, then each `evaluation.conditions` shift)
and each condition's own report, `conditions/<name>/report.md`; nothing without conditions."""

from __future__ import annotations

import pandas as pd

from core import claims as core_claims
from core import metrics, replicated, results
from orchestrator.report.common import table
from orchestrator.report.data import StudyData
from orchestrator.report.sections import claims, header, replicates, table1, table2
from orchestrator.report.writer import ReportWriter

TRAINING = results.TRAINING_CONDITION  # the column of training's own env (no condition is it)
# A condition's report: what its test rows alone decide (the thresholds, the learning curves,
# hindsight and the console are training's env's, in the main report).
SUB_SECTIONS = (header, claims, replicates, table1, table2)
FILE = "claims_by_condition.parquet"
NO_CLAIMS = claims.NO_CLAIMS  # and which methods they need


def by_condition(found: dict[str, claims.Claims]) -> pd.DataFrame:
    """One row per (condition, claim): `core.claims.claims`' columns and the condition's name."""
    frames = [c.claims.assign(condition=name) for name, c in found.items()]
    frame = pd.concat(frames, ignore_index=True)
    return frame[["condition", *core_claims.CLAIM_COLUMNS]]


def cell(row: pd.Series) -> str:
    """A claim in one condition: the paired difference [95% CI] and the verdict."""
    _, _, metric = str(row.stat).partition(":")
    shown = metrics.format_interval(
        metric, row.value, row.ci_low, row.ci_high, points=True, signed=True, decimals=2
    )
    mark = "" if not row.provisional or row.reason else "*"
    return f"{shown}: **{row.verdict}**{mark}"


def claims_table(frame: pd.DataFrame, conditions: list[str]) -> str:
    """Claims as rows, conditions as columns (a claim some condition cannot test: n/a)."""
    rows = []
    for claim, group in frame.groupby("claim", sort=False):
        by = {r.condition: r for r in group.itertuples(index=False)}
        paper = str(group["paper"].iloc[0])
        rows.append([str(claim), paper, *[cell(by[c]) if c in by else "n/a" for c in conditions]])
    return table(["Claim of the paper", "Paper", *[f"`{c}`" for c in conditions]], rows)


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The claims-by-condition table, and each condition's report in its own folder."""
    if not data.conditions:
        return []
    found = {TRAINING: claims.claims_of(data)}
    found |= {name: claims.claims_of(d) for name, d in data.conditions.items()}
    frame = by_condition(found)
    out.table(FILE, frame)
    for name, sub_data in data.conditions.items():
        sub = out.sub(f"conditions/{name}")
        lines = [line for section in SUB_SECTIONS for line in section.render(sub_data, sub)]
        sub.text("report.md", "\n".join(lines))
    cfg = data.cfg
    shifts = "; ".join(
        f"`{name}`: {header.env_text(d.env.env_id, d.env.to_dict())}"
        for name, d in data.conditions.items()
    )
    return [
        "## The paper's claims by test condition",
        "",
        f"Every arm ran on the same {cfg.evaluation.episodes} test seeds in training's env "
        f"(`{TRAINING}`: {header.env_text(cfg.train.env, cfg.train.env_kwargs)}) and in each "
        f"test condition ({shifts}), with the taus chosen on training's validation episodes. "
        "Each cell: the paired difference in points [95% CI] and the verdict, with the "
        "statistics of the claims section below (Holm over the claims within each condition; "
        f"* provisional: fewer than {replicated.MIN_FIRM_REPLICATES} replicates). Each "
        "condition's own tables: `conditions/<name>/report.md`; the numbers: "
        f"`{FILE}`.",
        "",
        claims_table(frame, list(found)) if len(frame) else NO_CLAIMS,
        "",
    ]
