"""`help_value`'s stage-2 fit: the risk network on hindsight labels (rescue, harm).

The agent plays alone on its own seeds and each of its steps is replayed with the expert in
control under the evaluation's hand-over rule (`FitData.hindsight`; the study keeps the
replays' rows beside the file, `<fit folder>/help/`); a step is a rescue when help turns the
agent's failure into a success, a harm when it does the reverse.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from estimators.fit_data import FitData, check_feature_dim
from estimators.help_value.config import HELP_TARGETS, HelpStageConfig
from estimators.risk.data import RiskData
from estimators.risk.stage import publish, summary
from estimators.risk.train import RiskFitResult, fit_risk
from estimators.spec import FitJob


def fit_stage(data: FitData, stage: HelpStageConfig) -> RiskFitResult:
    """Collect hindsight-labelled states, fit, and publish."""
    check_feature_dim(data, stage.network.feature_dim, "help")
    t0 = time.perf_counter()
    replayed = data.hindsight(stage.data_steps, stage.seed)
    collect_s = time.perf_counter() - t0
    alone, helped = replayed.table["alone_success"], replayed.table["help_success"]
    labels = np.stack([helped & ~alone, ~helped & alone], axis=1)  # HELP_TARGETS' order
    x = replayed.inputs
    labelled = RiskData(x.features, x.logits, x.intended, labels, x.episode_seed, HELP_TARGETS)
    fitted = fit_risk(labelled, stage.network, stage.fit_config())
    return publish(
        data, fitted, labelled, collect_s,
        episodes=int(np.unique(labelled.episode_seed).size),
        replay_env_steps=replayed.replay_env_steps,
    )  # fmt: skip


def run_help(job: FitJob) -> dict[str, Any]:
    """`help_value`'s network on hindsight labels, with the fit's own sampling."""
    t0 = time.perf_counter()
    result = fit_stage(job.data, job.config)
    meta = result.params.meta
    share = ", ".join(f"{k} {v:.3f}" for k, v in meta["positive_share"].items())
    return summary(result, t0, f"{meta['data_steps']} states ({meta['episodes']} episodes, "
                   f"{meta['replay_env_steps']} replay steps; {share})")  # fmt: skip
