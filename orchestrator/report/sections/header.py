"""The title and what every number rests on; writes `metrics.parquet` (the report's first file)."""

from __future__ import annotations

from orchestrator import report_replicates as rr
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter

TEST_ROLES = {
    "confirmatory": "a confirmatory range, on which no method, rule or config was chosen",
    "development": "a development range: methods, rules or configs may have been chosen after "
    "seeing its results, so its verdicts are exploratory",
}


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The title, the test episodes and expert, and the bootstrap behind the brackets."""
    cfg, summary = data.cfg, data.summary
    out.table(data.paths.metrics.name, rr.with_replicate_columns(summary))
    n_test = int(summary.loc[summary.metric == "success_rate", "n_episodes"].max())
    handover = cfg.evaluation.loop().handover_rule().label()
    return [
        f"# HILQ study `{cfg.study}`",
        "",
        f"{n_test} test episodes per method (seeds [{cfg.seeds.test}, "
        f"{cfg.seeds.test + cfg.evaluation.episodes}): {TEST_ROLES[cfg.seeds.test_role]}), expert: "
        f"`{cfg.evaluation.oracle}`, handover: {handover}, GRU "
        f"reset on handover: {cfg.evaluation.handover_reset}. Brackets: bootstrap 95% CIs over "
        f"episodes ({cfg.report.bootstrap} resamples). Every number is recomputed from the "
        "`evaluate/` Parquet rows by `core.metrics` (also in `metrics.parquet`).",
        "",
    ]
