"""The title and what every number rests on; writes `metrics.parquet` (the report's first file)."""

from __future__ import annotations

from envs.registry import DEFAULT_ENV_ID
from orchestrator import report_replicates as rr
from orchestrator.report.data import StudyData
from orchestrator.report.writer import ReportWriter

TEST_ROLES = {
    "confirmatory": "a confirmatory range, on which no method, rule or config was chosen",
    "development": "a development range: methods, rules or configs may have been chosen after "
    "seeing its results, so its verdicts are exploratory",
}


def env_text(env_id: str, kwargs: dict) -> str:
    """An env as the report names it: its id and kwargs."""
    shown = ", ".join(f"{k}={v!r}" for k, v in sorted(kwargs.items()))
    return f"`{env_id}`" + (f" ({shown})" if shown else "")


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The title, the test episodes and expert, and the bootstrap behind the brackets."""
    cfg, summary = data.cfg, data.summary
    out.table(data.paths.metrics.name, rr.with_replicate_columns(summary))
    n_test = int(summary.loc[summary.metric == "success_rate", "n_episodes"].max())
    handover = cfg.evaluation.loop().handover_rule().label()
    env = []  # the paper's HazardGrid goes unnamed (the reports of studies before env ids)
    if cfg.train.env != DEFAULT_ENV_ID:
        env = [f"Environment: {env_text(cfg.train.env, cfg.train.env_kwargs)}.", ""]
    title = f"# HILQ study `{cfg.study}`"
    if data.condition is not None:
        title += f", test condition `{data.condition}`"
        env = [
            f"Trained in {env_text(cfg.train.env, cfg.train.env_kwargs)}; tested in "
            f"{env_text(data.env.env_id, data.env.to_dict())} (split `test@{data.condition}`). "
            "Every tau was chosen on training's validation episodes: this is the shift the "
            "agents and their thresholds never saw.",
            "",
        ]
    return [
        title,
        "",
        *env,
        f"{n_test} test episodes per method (seeds [{cfg.seeds.test}, "
        f"{cfg.seeds.test + cfg.evaluation.episodes}): {TEST_ROLES[cfg.seeds.test_role]}), expert: "
        f"`{cfg.evaluation.oracle}`, handover: {handover}, GRU "
        f"reset on handover: {cfg.evaluation.handover_reset}. Brackets: bootstrap 95% CIs over "
        f"episodes ({cfg.report.bootstrap} resamples). Every number is recomputed from the "
        "`evaluate/` Parquet rows by `core.metrics` (also in `metrics.parquet`).",
        "",
    ]
