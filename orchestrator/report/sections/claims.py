"""The paper's claims, Table 1 and Table 2 pooled over replicates, per-replicate rows, paired
differences and threshold carry-over; `pooled.parquet` and `claims.parquet` hold their numbers."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pandas as pd

from core import metrics, replicated
from core.arms import AGENT_ALONE
from orchestrator import report_replicates as rr
from orchestrator import rounds
from orchestrator.report.common import PAPER_TABLE1, PAPER_TABLE2, REPLICATE_LABELS, table
from orchestrator.report.data import StudyData, chosen_validation_arms
from orchestrator.report.writer import ReportWriter


def summary_agent(summary: pd.DataFrame, arms: dict[str, str]) -> str:
    """The acting agent of one replicate's arms (its agent-alone arm's `agent`)."""
    hit = summary[summary["arm"] == arms.get(AGENT_ALONE, "")]
    return str(hit["agent"].iloc[0]) if len(hit) else "?"


PAPER = {f"{m}:{k}": v for m, row in PAPER_TABLE1.items() for k, v in row.items()}


@dataclass(frozen=True)
class Claims:
    """The pooled statistics of one test condition's rows and the claims read off them."""

    names: list[str]  # the replicated names with test rows (methods, then ensemble_with_actor)
    pairs: list[tuple[str, str]]  # the paired differences
    pooled: rr.Pooled
    claims: pd.DataFrame  # rr.claims: one row per claim of the paper
    looks: rr.Looks | None = None  # a sequential study's looks (the pooled numbers at each)


def claims_of(data: StudyData) -> Claims:
    """The claims of `data`'s test rows (`rr` computes them; once per report)."""
    if "claims" in data.memo:
        return data.memo["claims"]
    cfg, arms = data.cfg, data.arms
    names = rr.names_in(arms, cfg.methods)
    pairs = rr.difference_pairs([m for m in cfg.methods if m in names], names)
    n, seed = cfg.report.bootstrap, cfg.report.seed
    wanted = [*names, *rr.reference_names(arms)]
    looks = study_looks(data)
    if looks is None:
        pooled = rr.pooled_statistics(data.per_ep, arms, wanted, pairs, n, seed)
        found = rr.claims(pooled, names, PAPER, n, cfg.report.equivalence)
    else:  # a sequential study: every look's numbers from the rows, the error spent over them
        at = rr.pooled_looks(data.per_ep, arms, wanted, pairs, n, seed, looks.replicates)
        looks = dataclasses.replace(looks, pooled=tuple(at))
        pooled = at[-1]
        found = rr.claims(pooled, names, PAPER, n, cfg.report.equivalence, looks)
    data.memo["claims"] = Claims(names, pairs, pooled, found, looks)
    return data.memo["claims"]


def study_looks(data: StudyData) -> rr.Looks | None:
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
    return rr.Looks((), looks, until.max, until.spending, final)


def looks_section(data: StudyData, found: Claims, out: ReportWriter) -> list[str]:
    """A sequential study's looks: each claim's interval at each, and how the error was
    spent (`looks.parquet`); nothing for a fixed design."""
    looks = found.looks
    if looks is None:
        return []
    cfg = data.cfg
    until = cfg.replicates.until_decided
    rows = rr.look_rows(looks, found.names, PAPER, cfg.report.bootstrap)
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
        rr.looks_table(rows, found.claims, table),
        "",
    ]


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The claims section and the pooled tables after it."""
    cfg, summary, grid, arms, per_ep = data.cfg, data.summary, data.grid, data.arms, data.per_ep
    found = claims_of(data)
    names, pairs, pooled, claims = found.names, found.pairs, found.pooled, found.claims
    n, seed, paper = cfg.report.bootstrap, cfg.report.seed, PAPER
    metric = rr.RULE_METRIC[cfg.thresholds.rule]
    carried, carry_arms = rr.carry_over_arms(grid, arms)
    carry, lacking = None, []
    if carried and data.validation is not None:  # load read them for exactly these arms
        validation = data.validation
        lacking = sorted(set(chosen_validation_arms(carry_arms)) - set(validation["arm"]))
        if not lacking:
            both = pd.concat([per_ep, validation], ignore_index=True)
            stat = rr.carry_over_stat(carried, metric)
            rows = replicated.hierarchical(both, carry_arms, stat, n_resamples=n, seed=seed)
            carry = rows.iloc[0]  # the one statistic
    saved = pooled.rows if carry is None else pd.concat([pooled.rows, carry.to_frame().T])
    out.table("pooled.parquet", saved)
    out.table("claims.parquet", claims)
    labels = REPLICATE_LABELS
    reps = ", ".join(f"{r}: `{summary_agent(summary, m)}`" for r, m in arms.items())
    if lacking:
        carry_text = f"No carry-over: the chosen arms {lacking} have no validation rows."
    elif carry is None:
        carry_text = "(no thresholds stage output)"
    else:
        percent = metrics.metric_def(metric).unit == metrics.PERCENT  # a difference in points
        carry_text = (
            f"Mean (validation - test) {metric.replace('_', ' ')} over the "
            f"{len(carried)} tuned arms of each replicate ({', '.join(carried)}), the metric "
            f"rule `{cfg.thresholds.rule}` chose tau by: "
            f"{rr.ci_text(metric, carry, signed=percent)}"
            f"{' points' if percent else ''} (95% CI, "
            f"{rr.p_clause(carry.p_value)}; the validation and test episodes resampled apart). "
            "Positive: validation promised more than the test gave (the winner's curse of "
            "picking the best tau on the validation episodes)."
        )
    return [
        "## The paper's claims",
        "",
        f"{len(arms)} replicate(s) (acting agent {reps}; `{cfg.replicates.mode}`). Each claim "
        "is a paired difference on the same test episodes within a replicate, averaged over "
        "the replicates. Its 95% CI adds two parts in quadrature: the spread of the replicate "
        "values (Student's t, R - 1 degrees of freedom) and the part of the episode error all "
        "replicates share (they ran the same test seeds: the covariance of two replicates' "
        f"values under a bootstrap that resamples the episodes once for all of them; {n} "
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
        rr.claims_table(claims, table, labels),
        "",
        *looks_section(data, found, out),
        "## Table 1 over replicates (test split)",
        "",
        "Mean over replicates of each replicate's figure [95% CI, as above].",
        "",
        rr.pooled_table1(pooled, [*names, *rr.reference_names(arms)], labels, paper, table),
        "",
        rr.DEGENERATE_NOTE,
        "",
        "Querying accuracy per replicate:",
        "",
        rr.per_replicate_table(
            summary, arms, [*names, AGENT_ALONE], metrics.QUERYING_ACCURACY, labels, table
        ),
        "",
        "Success rate per replicate:",
        "",
        rr.per_replicate_table(
            summary, arms, [*names, AGENT_ALONE], metrics.SUCCESS_RATE, labels, table
        ),
        "",
        "## Table 2 over replicates (test split)",
        "",
        "Each replicate's unregularised agent is its own training run (`train.unregularized`).",
        "",
        rr.table2_pooled(pooled, PAPER_TABLE2, table),
        "",
        "## Paired differences (test split, points)",
        "",
        rr.differences_table(pooled, pairs, labels, table),
        "",
        "## Do the chosen thresholds carry over?",
        "",
        f"Rule `{cfg.thresholds.rule}`, {cfg.thresholds.episodes} validation episodes per tau. "
        + carry_text,
        "",
        rr.carry_over_table(grid, summary, labels, table, metric),
        "",
    ]
