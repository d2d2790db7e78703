"""The epinet's stage-2 fit: the agent alone on its own seeds, MSE on its action entropy."""

from __future__ import annotations

import time
from typing import Any

from estimators.epinet.config import EpinetStageConfig
from estimators.epinet.network import EPINET_NPZ
from estimators.epinet.train import FitResult, fit
from estimators.fit_data import FitData, check_feature_dim, seed_range
from estimators.spec import FitJob


def fit_stage(data: FitData, stage: EpinetStageConfig) -> FitResult:
    """Collect `stage.data_steps` agent-alone steps, fit, and publish."""
    check_feature_dim(data, stage.network.feature_dim, "epinet")
    t0 = time.perf_counter()
    steps = data.agent_alone(stage.data_steps, stage.seed)
    collect_s = time.perf_counter() - t0
    result = fit(steps.features, steps.entropy, stage.network, stage.fit_config())
    params = result.params.with_meta(
        data_steps=stage.data_steps,
        episode_seeds=seed_range(steps.episode_seed),
        env=data.env,
        collect_wall_s=collect_s,
        fit_wall_s=result.wall_s,
    )
    data.publish(EPINET_NPZ.encode_params(params))
    return FitResult(params=params, loss_history=result.loss_history, wall_s=result.wall_s)


def run_epinet(job: FitJob) -> dict[str, Any]:
    """An epinet on the agent alone, sampling its actions as in training (the evaluation's
    expert and hand-over play no part; the batch size changes no row)."""
    t0, cfg = time.perf_counter(), job.config
    result = fit_stage(job.data, cfg)
    losses = [float(x) for x in result.loss_history]
    return {
        "final_loss": losses[-1],
        "first_loss": losses[0],
        "wall_s": result.wall_s,
        "message": f"{cfg.data_steps} steps, {cfg.epochs} epochs, loss {losses[0]:.4f} -> "
        f"{losses[-1]:.4f} ({time.perf_counter() - t0:.0f} s)",
    }
