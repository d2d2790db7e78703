"""The paper's claims, tested on the pooled statistics (`core.claims`), and a sequential study's
looks; `claims.parquet` (and `looks.parquet`) hold their numbers. The pooled tables after it
are the `replicates` section's."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import claims as core_claims
from core import metrics, pooled, replicated
from orchestrator import rounds
from orchestrator.report.common import PAPER_TABLE1, labels, p_text, table, verdict_text
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter

PAPER = {f"{m}:{k}": v for m, row in PAPER_TABLE1.items() for k, v in row.items()}
# What a study needs for any claim of the paper (`core.claims.paper_claims`).
NO_CLAIMS = (
    "No claim of the paper can be tested with this study's methods: they need `epinet`, or "
    "two of `random`, `ensemble` and `epinet` (querying accuracy and terminal-state avoidance "
    "compare those pairs; the success claims are epinet's)."
)


@dataclass(frozen=True)
class Claims:
    """The pooled statistics of one test condition's rows and the claims read off them."""

    names: list[str]  # the replicated names with test rows (methods, then ensemble_with_actor)
    pairs: list[tuple[str, str, str]]  # the paired differences
    pooled: pooled.Pooled
    claims: pd.DataFrame  # core.claims.claims: one row per claim of the paper
    looks: core_claims.Looks | None = None  # a sequential study's looks (the numbers at each)


def claims_of(data: StudyData) -> Claims:
    """The claims of `data`'s test rows (`core.claims` computes them; once per report)."""
    if "claims" in data.memo:
        return data.memo["claims"]
    cfg, arms = data.cfg, data.arms
    names = pooled.names_in(arms, cfg.methods)
    pairs = pooled.difference_pairs([m for m in cfg.methods if m in names], names)
    n, seed, margins = cfg.report.bootstrap, cfg.report.seed, cfg.report.equivalence
    wanted = [*names, *pooled.reference_names(arms)]
    looks = study_looks(data)
    if looks is None:
        (at,) = pooled.pooled_statistics(data.per_ep, arms, wanted, pairs, n, seed)
        found = core_claims.claims(at, names, PAPER, n, margins)
    else:  # a sequential study: every look's numbers from the rows, the error spent over them
        each = pooled.pooled_statistics(
            data.per_ep, arms, wanted, pairs, n, seed, looks=looks.replicates
        )
        looks = dataclasses.replace(looks, pooled=tuple(each))
        at = each[-1]
        found = core_claims.claims(at, names, PAPER, n, margins, looks)
    data.memo["claims"] = Claims(names, pairs, at, found, looks)
    return data.memo["claims"]


def study_looks(data: StudyData) -> core_claims.Looks | None:
    """A sequential study's looks up to its current replicates (None for a fixed design):
    the latest is final at `max` or once training passed the agent-hour budget."""
    rep = data.cfg.replicates
    until = rep.until_decided
    if until is None:
        return None
    n = len(data.arms)
    looks = (*(r for r in rounds.schedule(rep) if r < n), n)
    budget = until.max_agent_hours
    final = n >= until.max or (budget is not None and rounds.agent_hours(data.root) >= budget)
    return core_claims.Looks((), looks, until.max, until.spending, final)


def rules_out(r: object) -> tuple[str, str, str]:
    """A claim's (paper's size, largest effect allowed, equivalence) cells."""
    _, _, metric = str(r.stat).partition(":")

    def pts(x: float, signed: bool = True) -> str:
        return metrics.format_value(metric, x, points=True, signed=signed, decimals=2)

    if r.reason or not np.isfinite(r.paper_effect) or not np.isfinite(r.ci_low):
        size = "n/a"
    else:
        size = "**refuted**" if r.paper_size_refuted else "within our CI"
    allowed = f"{pts(r.largest_allowed)} pts" if np.isfinite(r.largest_allowed) else "n/a"
    margin = f"±{pts(r.equivalence_margin, signed=False)} pts"
    if r.reason or not np.isfinite(r.ci90_low):
        equivalence = f"{margin}: n/a"
    else:
        interval = f"[{pts(r.ci90_low)}, {pts(r.ci90_high)}]"
        p = f"{p_text(r.p_equivalence)} ({p_text(r.p_equivalence_holm)})"
        equivalence = f"{margin}: 90% CI {interval}, p {p}"
    return size, allowed, equivalence


# What the paper's columns read for a study on another env: its figures are HazardGrid's.
NOT_THE_PAPERS_ENV = "n/a (another env)"


def claims_table(frame: pd.DataFrame, labels: dict[str, str], paper_env: bool = True) -> str:
    """The claims as markdown; a claim over several comparisons names the one that decided.
    The paper's effect sizes stand only beside the paper's env (`paper_env`)."""
    rows = []
    for r in frame.itertuples(index=False):
        pair, _, metric = r.stat.partition(":")
        a, _, b = pair.partition("-")
        shown = metrics.format_interval(
            metric,
            r.value,
            r.ci_low,
            r.ci_high,
            points=True,
            signed=True,
            decimals=2,
            suffix=" pts",
        )
        if r.n_comparisons > 1:
            shown += f" (decided by {labels.get(a, a)} - {labels.get(b, b)})"
        sequential_row = np.isfinite(r.nominal_level) or np.isfinite(r.decided_at)
        if sequential_row:  # the threshold its look's spent error sets, where it was decided
            p_cell = f"{p_text(r.p_value)} (< {p_text(r.nominal_level)})"
            at = f" (decided at {r.decided_at:.0f})" if np.isfinite(r.decided_at) else ""
        else:
            p_cell, at = f"{p_text(r.p_value)} ({p_text(r.p_holm)})", ""
        size, allowed, equivalence = rules_out(r)
        rows.append(
            [
                r.claim,
                r.paper if paper_env else NOT_THE_PAPERS_ENV,
                shown,
                p_cell,
                f"{r.n_replicates}{at}",
                verdict_text(r.verdict, bool(r.provisional), r.reason),
                size if paper_env else NOT_THE_PAPERS_ENV,
                allowed,
                equivalence,
            ]
        )
    sequential_table = bool(
        len(frame) and (frame["nominal_level"].notna() | frame["decided_at"].notna()).any()
    )
    header = [
        "Claim of the paper",
        "Paper",
        "Ours: paired difference (95% CI)",
        "p (its look's threshold)" if sequential_table else "p (Holm over the claims)",
        "Replicates",
        "Verdict",
        "The paper's size",
        "Largest effect allowed",
        "Equivalence margin: TOST (Holm)",
    ]
    return table(header, rows)


def looks_table(rows: pd.DataFrame, claims_frame: pd.DataFrame) -> str:
    """The claims' 95% intervals at each look (points), and where each was decided."""
    reps = sorted(set(rows["replicates"]))
    header = ["Claim", *[f"R = {r}" for r in reps], "Verdict"]
    body = []
    for c in claims_frame.itertuples(index=False):
        cells = []
        metric = c.stat.partition(":")[2]
        for r in reps:
            hit = rows[(rows["key"] == c.key) & (rows["replicates"] == r)]
            if hit.empty:
                cells.append("n/a")
                continue
            h = hit.iloc[0]
            cells.append(
                metrics.format_interval(
                    metric, h.value, h.ci_low, h.ci_high, points=True, signed=True, decimals=2
                )
            )
        at = f" at R = {c.decided_at:.0f}" if np.isfinite(c.decided_at) else ""
        body.append([c.claim, *cells, f"{c.verdict}{at}"])
    return table(header, body)


def looks_section(data: StudyData, found: Claims, out: ReportWriter) -> list[str]:
    """A sequential study's looks: each claim's interval at each, and how the error was
    spent (`looks.parquet`); nothing for a fixed design."""
    looks = found.looks
    if looks is None:
        return []
    cfg = data.cfg
    until = cfg.replicates.until_decided
    rows = core_claims.look_rows(
        looks, found.names, PAPER, cfg.report.bootstrap, cfg.report.equivalence
    )
    out.table("looks.parquet", rows)
    state = rounds.read(data.root, cfg.replicates)
    stopped = state.stopped or ("this is the last look" if looks.final else "the study goes on")
    spending = until.spending.replace("_", "-") if until else ""
    return [
        "## The looks: replicates added until the claims are decided",
        "",
        f"Looks at {', '.join(str(r) for r in looks.replicates)} replicates (planned: "
        f"{', '.join(str(r) for r in rounds.schedule(cfg.replicates))}; {stopped}). Each look "
        "spends part of the family's 5%: the claims form one Holm family at every look, and "
        f"the step with j claims left tests at the {spending}-type alpha-spending boundary of "
        "level 0.05 / j (Lan-DeMets, exact for the looks' joint normal; Maurer & Bretz 2013), "
        "so the chance that any claim reads supported or refuted wrongly, over all looks, is "
        "at most 5% (`core.sequential`, checked by simulation). Equivalence is a second "
        "family, spent the same way. A claim decided at a look keeps its verdict; the claims "
        "table shows the latest interval. Each look's numbers are recomputed from the rows "
        "of its first R replicates (`looks.parquet`).",
        "",
        looks_table(rows, found.claims),
        "",
    ]


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The claims section (one sentence where no claim is testable), then the looks."""
    found = claims_of(data)
    out.table("claims.parquet", found.claims)
    if found.claims.empty:
        return ["## The paper's claims", "", NO_CLAIMS, "", *looks_section(data, found, out)]
    n = data.cfg.report.bootstrap
    reps = ", ".join(f"{r}: `{pooled.acting_agent(data.summary, m)}`" for r, m in data.arms.items())
    return [
        "## The paper's claims",
        "",
        f"{len(data.arms)} replicate(s) (acting agent {reps}; `{data.cfg.replicates.mode}`). "
        "Each claim is a paired difference on the same test episodes within a replicate, "
        "averaged over the replicates. Its 95% CI adds two parts in quadrature: the spread of "
        "the replicate values (Student's t, R - 1 degrees of freedom) and the part of the "
        "episode error all replicates share (they ran the same test seeds: the covariance of "
        "two replicates' values under a bootstrap that resamples the episodes once for all "
        f"of them; {n} "
        "resamples; normal quantile). p is the claim's two-sided p on that interval (p < 0.05 "
        'exactly when the CI excludes the null); a claim over several comparisons ("the '
        'highest") is supported only if each comparison is, and refuted if one is refuted '
        "after Holm's correction over them. The table is one family: a verdict is supported / "
        "refuted when its Holm-adjusted p (in brackets) is below 0.05 on / against the claim's "
        "side, else inconclusive; a claim resting on one replicate, or undefined in some "
        "replicate, is inconclusive, and one on fewer than "
        f"{replicated.MIN_FIRM_REPLICATES} replicates is provisional. What a claim rules "
        "out: the paper's size is **refuted** when our 95% CI excludes the paper's effect; the "
        "largest effect allowed is the CI's edge in the claim's direction; a claim left "
        "inconclusive reads **equivalent** when two one-sided tests put its effect inside "
        "(-margin, +margin) (`report.equivalence`): its 90% CI inside the margins, its TOST p "
        "Holm-adjusted (in brackets) over the claims below 0.05, a family of its own. Numbers "
        "in `claims.parquet`, `pooled.parquet`; `hilq plan` reads the first to say how many "
        "replicates each claim needs.",
        "",
        claims_table(found.claims, labels(data.env), data.paper_env),
        "",
        *looks_section(data, found, out),
    ]
