"""Estimators' training data, collected through the one rollout loop, and the epinet's fit.

The frozen agent plays alone (tau = +inf, no estimator) on its own episode seeds, exactly as in
a test episode; a `FeatureRecorder` keeps the GRU features and action entropies of the first
`n_steps` steps (in lock-step order), then ends the run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.policy import Policy
from core.atomic import atomic_write
from core.rollout import LoopConfig, StepBatch, run_episodes
from envs.spec import EnvSpec
from estimators.base import EstimatorError
from estimators.epinet import EpinetStageConfig, FitResult, encode_params, fit


@dataclass(frozen=True, eq=False)
class FeatureData:
    """Per recorded step: what the policy computed (the epinet's input and target)."""

    features: np.ndarray  # float32 [N, H]: the GRU output h_t
    entropy: np.ndarray  # float32 [N]: H(pi_t) in nats
    obs: np.ndarray  # uint8 [N, 5, 5, 3]
    episode_seed: np.ndarray  # int64 [N]
    t: np.ndarray  # int64 [N]: the step within its episode (0: a fresh GRU state)

    def __len__(self) -> int:
        return int(self.entropy.shape[0])


@dataclass
class FeatureRecorder:
    """A `Recorder` keeping the active envs' features and entropies until it holds `n_steps`."""

    n_steps: int
    _parts: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    _count: int = 0

    def on_step(self, batch: StepBatch) -> bool:
        """Keep this lock step's active rows (as many as still fit); stop when full."""
        rows = np.flatnonzero(batch.active)[: self.n_steps - self._count]
        out, ctx = batch.out, batch.context
        self._parts.append(
            (
                out.features[rows],
                out.entropy[rows].astype(np.float32),
                batch.obs[rows],
                ctx.episode_seed[rows],
                ctx.t[rows],
            )
        )
        self._count += rows.size
        return self._count >= self.n_steps

    def data(self) -> FeatureData:
        """Everything recorded, in lock-step order."""
        if self._count < self.n_steps:
            raise EstimatorError(
                f"the rollout ended after {self._count} of {self.n_steps} steps: give it more "
                "episode seeds"
            )
        columns = [np.concatenate(c) for c in zip(*self._parts, strict=True)]
        return FeatureData(*columns)


def collect_features(
    policy: Policy, n_steps: int, seeds: range, loop: LoopConfig, env_spec: EnvSpec
) -> FeatureData:
    """The frozen `policy` alone on episodes `seeds` until `n_steps` steps are recorded.

    Every episode lasts at least one step, so `len(seeds) >= n_steps` always suffices.
    """
    recorder = FeatureRecorder(n_steps)
    run_episodes(policy, None, list(seeds), np.inf, loop, env_spec, recorders=[recorder])
    return recorder.data()


def fit_epinet(
    policy: Policy,
    out_path: str | Path,
    stage: EpinetStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> FitResult:
    """Collect `stage.data_steps` steps from episode seed `first_seed` on, fit, and publish."""
    hidden = policy.config.gru_hidden
    if stage.network.feature_dim != hidden:
        raise EstimatorError(
            f"epinet feature_dim {stage.network.feature_dim} != the policy's GRU size {hidden}"
        )
    seeds = range(first_seed, first_seed + stage.data_steps)
    t0 = time.perf_counter()
    data = collect_features(policy, stage.data_steps, seeds, loop, env_spec)
    collect_s = time.perf_counter() - t0
    result = fit(data.features, data.entropy, stage.network, stage.fit_config())
    params = result.params.with_meta(
        data_steps=stage.data_steps,
        episode_seeds=[int(data.episode_seed.min()), int(data.episode_seed.max())],
        env=env_spec.to_dict(),
        collect_wall_s=collect_s,
        fit_wall_s=result.wall_s,
    )
    atomic_write(out_path, encode_params(params))
    return FitResult(params=params, loss_history=result.loss_history, wall_s=result.wall_s)
