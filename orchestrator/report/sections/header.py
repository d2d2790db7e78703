"""The title and what every number rests on; writes `metrics.parquet` (the report's first file)."""

from __future__ import annotations

from core.pooled import with_replicate_columns
from envs.registry import DEFAULT_ENV_ID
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


def brackets(n_resamples: int) -> str:
    """What the report's brackets are: the two intervals `core.replicated` and `core.metrics`
    make, and where each one is used."""
    return (
        "Brackets: 95% CIs. Over replicates (the claims, the tables over replicates, the paired "
        "differences, the payoff): the spread of the replicate values (Student's t) and the "
        "episode error the replicates share (they ran the same test seeds), added in "
        "quadrature, the shared part from a bootstrap that resamples the test episodes once "
        f"for every replicate and arm ({n_resamples} resamples); within one replicate (Table 1, "
        "Table 2, the ranking): a bootstrap over its test episodes "
        f"({n_resamples} resamples)."
    )


def render(data: StudyData, out: ReportWriter) -> list[str]:
    """The title, the test episodes and expert, and the bootstrap behind the brackets."""
    cfg, summary = data.cfg, data.summary
    out.table(data.paths.metrics.name, with_replicate_columns(summary))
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
        f"reset on handover: {cfg.evaluation.handover_reset}. {brackets(cfg.report.bootstrap)} "
        "Every number is recomputed from the `evaluate/` Parquet rows by `core.metrics` (also "
        "in `metrics.parquet`).",
        "",
    ]
