"""Stage 2 of a study in one call: roll out the frozen base policy, fit the epinet, save it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from agents import Policy
from estimators.base import EstimatorError
from estimators.epinet.config import EpinetNetworkConfig, EpinetTrainConfig, RolloutConfig
from estimators.epinet.data import collect_rollout
from estimators.epinet.params_io import save_params
from estimators.epinet.train import FitResult, fit


def train_epinet(
    policy: Policy,
    out_path: str | Path,
    rollout_config: RolloutConfig | None = None,
    network_config: EpinetNetworkConfig | None = None,
    train_config: EpinetTrainConfig | None = None,
    *,
    exclude_seeds: Sequence[range] = (),
) -> FitResult:
    """Collect the rollout (seeds disjoint from `exclude_seeds`), fit, and save to `out_path`."""
    rollout_config = rollout_config or RolloutConfig()
    hidden = policy.config.gru_hidden
    network_config = network_config or EpinetNetworkConfig(feature_dim=hidden)
    if network_config.feature_dim != hidden:
        raise EstimatorError(
            f"epinet feature_dim {network_config.feature_dim} != the policy's GRU size {hidden}"
        )
    data = collect_rollout(policy, rollout_config, exclude_seeds=exclude_seeds)
    result = fit(data.features, data.entropy, network_config, train_config)
    meta = {
        **result.params.meta,
        "rollout_config": rollout_config.to_dict(),
        "episode_seeds": [data.episode_seeds.start, data.episode_seeds.stop],
        "fit_wall_s": result.wall_s,
    }
    params = replace(result.params, meta=meta)
    save_params(out_path, params)
    return replace(result, params=params)
