"""Does asking pay off? Every method under every hand-over rule (`report_payoff`), its figure,
and `payoff.parquet`; nothing without such arms."""

from __future__ import annotations

import pandas as pd

from core.arms import AGENT_ALONE
from orchestrator import report_payoff as rp
from orchestrator import report_replicates as rr
from orchestrator.report.common import REPLICATE_LABELS, table
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The pay-off table and the goals it is read against; writes `payoff.png` when it can."""
    cfg, arms, per_ep = data.cfg, data.arms, data.per_ep
    names = rp.payoff_names(arms, cfg.methods)
    if not names:
        return []
    n, seed = cfg.report.bootstrap, cfg.report.seed
    rivals = rp.help_value_pairs(names)
    pooled = rr.pooled_statistics(
        per_ep, arms, names, rp.payoff_pairs(names) + rivals, n, seed, rp.PAYOFF_METRICS
    )
    names_alone = [*names, AGENT_ALONE]
    c, net = rp.net_return_pooled(per_ep, arms, names_alone, n, seed)
    rows = pooled.rows if net is None else pd.concat([pooled.rows, net.rows], ignore_index=True)
    out.table("payoff.parquet", rows)
    labels = REPLICATE_LABELS
    band = cfg.thresholds.query_band
    # The figures section lists it (ReportWriter.figures), after its own.
    rp.payoff_figure(out.folder, data.grid, labels, lambda fig, p: out.figure(p.name, fig), band)
    rules = "; ".join(f"`{k}`: {v.label()}" for k, v in cfg.evaluation.handovers.items()) or "none"
    return [
        "## Does asking pay off? Every method under every hand-over rule",
        "",
        f"Default hand-over: {cfg.evaluation.loop().handover_rule().label()}; more rules: "
        f"{rules}. Pooled over replicates [95% CI, as for the claims]. A switch is a query "
        "(the expert takes control); expert steps are the steps it acts (the burden). The "
        "success difference is paired on the same test episodes; p is its two-sided p on the "
        "same interval (below 0.05 exactly when the CI excludes 0), Holm-adjusted over the "
        "rows in brackets; episodes won / lost count the episodes one of the two won and the "
        "other lost, summed over replicates (a description: replicates share episodes and "
        "sampling seeds, so those pairs are not independent). "
        "*: the score reads the agent's intended action, so it can learn the oracle's "
        "tie-breaking: read the tie-aware column for it. Numbers in `payoff.parquet`.",
        "",
        rp.payoff_table(pooled, per_ep, arms, names, labels, table, net),
        "",
        *rp.net_return_lines(c, net),
        *rp.help_value_lines(pooled, rivals, table),
        f"Against the goals ({rp.band_text(band)} switches per episode, tie-aware accuracy "
        ">= 90%, terminal-state avoidance above the paper's 4.12%, success +5 points over the "
        "agent alone):",
        "",
        *rp.goal_lines(pooled, names, band),
        "",
    ]
