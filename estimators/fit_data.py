"""What a stage-2 fit may ask the study for: the `FitData` Protocol, handed in as `FitJob.data`.

A fit (`FitSpec.run(job)`) reads its data through `job.data` and publishes its parameter file
with `job.data.publish(body)`; `core` implements the Protocol over the one rollout loop, so
neither a built-in method nor a plugin imports `core`. Every collection starts at the fit's
first episode seed (`FitJob.first_seed`) and samples the agent's actions from `sample_seed`
(the fit's own seed), so a fit is deterministic per config.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from estimators.base import EstimatorError


@dataclass(frozen=True, eq=False)
class AgentSteps:
    """Per recorded step: what the frozen policy computed (lock-step order)."""

    features: np.ndarray  # float32 [N, H]: the GRU output h_t
    entropy: np.ndarray  # float32 [N]: H(pi_t) in nats
    obs: np.ndarray  # uint8 [N, *obs_shape]: what the policy read
    episode_seed: np.ndarray  # int64 [N]
    t: np.ndarray  # int64 [N]: the step within its episode (0: a fresh GRU state)
    logits: np.ndarray  # float32 [N, A]: the policy's action logits
    intended: np.ndarray  # int64 [N]: the action the agent sampled (intended)

    def __len__(self) -> int:
        return int(self.entropy.shape[0])


@dataclass(frozen=True, eq=False)
class LoopSteps:
    """Whole episodes of the agent in the evaluation's loop, with random queries: the recorded
    inputs and the loop's own rows of the same steps, in the same order."""

    inputs: AgentSteps  # per step, what the policy computed
    steps: Mapping[str, np.ndarray]  # the loop's step rows (`core.results`' step columns)
    episodes: Mapping[str, np.ndarray]  # its episode rows (length, termination, ...)

    @property
    def n_episodes(self) -> int:
        """The episodes the steps belong to."""
        return len(self.episodes["episode_id"])


@dataclass(frozen=True, eq=False)
class HindsightSteps:
    """Whole agent-alone episodes, every step replayed with the expert in control: the
    recorded inputs and the help table's rows of the same steps, sorted by (seed, t)."""

    inputs: AgentSteps  # per step, what the policy computed (entropy and obs included)
    table: Mapping[str, np.ndarray]  # `alone_success`, `help_success`, `seed`, `t`, ...
    replay_env_steps: int  # env steps the replays ran


@runtime_checkable
class FitData(Protocol):
    """The study's side of one fit of one acting agent (implemented by `core`)."""

    @property
    def feature_dim(self) -> int:
        """The size of the policy's GRU output (the features every fit reads)."""
        ...

    @property
    def hazards(self) -> frozenset[str]:
        """The env's terminations that count as a terminal failure."""
        ...

    @property
    def env(self) -> dict[str, Any]:
        """The env's description, for the params file's metadata."""
        ...

    def agent_alone(self, n_steps: int, sample_seed: int) -> AgentSteps:
        """The first `n_steps` steps of the agent alone (no expert, no estimator)."""
        ...

    def in_loop(
        self, n_steps: int, query_prob: float, query_seed: int, sample_seed: int
    ) -> LoopSteps:
        """At least `n_steps` steps (whole episodes) in the evaluation's loop (expert, hand-over,
        GRU reset), querying at random with probability `query_prob` per step."""
        ...

    def hindsight(self, n_steps: int, sample_seed: int) -> HindsightSteps:
        """At least `n_steps` agent-alone states (whole episodes), each replayed under the
        evaluation's hand-over rule; the study keeps the replays' rows beside the file."""
        ...

    def publish(self, body: bytes) -> Path:
        """Write the fit's parameter file atomically (`FitJob.out_path`); returns its path."""
        ...


def check_feature_dim(data: FitData, feature_dim: int, fit: str) -> None:
    """A fit's network reads the policy's GRU output: their sizes must agree."""
    if feature_dim != data.feature_dim:
        raise EstimatorError(
            f"{fit} feature_dim {feature_dim} != the policy's GRU size {data.feature_dim}"
        )


def seed_range(episode_seed: np.ndarray) -> list[int]:
    """[first, last] episode seed of a fit's data (its params file's `episode_seeds`)."""
    return [int(episode_seed.min()), int(episode_seed.max())]
