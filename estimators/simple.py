"""The two methods that need no artefacts: `random` (paper 4.3) and `entropy` (a baseline)."""

from __future__ import annotations

from typing import ClassVar, Self

import numpy as np
from pydantic import Field

from agents import StepOut
from estimators.base import (
    BaseEstimator,
    EstimatorConfig,
    StageOutputs,
    StepContext,
    per_step_uniforms,
)


class ArtefactFreeEstimator(BaseEstimator):
    """A method that reads no artefacts and keeps no per-env state: its config is all it needs."""

    config_type: ClassVar[type[EstimatorConfig]]

    def __init__(self, config: EstimatorConfig | None = None):
        super().__init__()
        self.config = config or self.config_type()

    @classmethod
    def from_stage_outputs(
        cls, config: EstimatorConfig | None = None, outputs: StageOutputs | None = None
    ) -> Self:
        """Needs no artefacts."""
        del outputs
        return cls(config)

    def _reset(self, batch_size: int) -> None:
        """Stateless."""


class RandomConfig(EstimatorConfig):
    """Seed of the uniform scores (each score is a hash of seed, episode seed and t)."""

    seed: int = Field(0, ge=0, lt=2**31)


class RandomEstimator(ArtefactFreeEstimator):
    """Uniform [0, 1) scores, one per (seed, episode seed, t); its threshold matches another's
    query rate.

    Paper 4.3: the same threshold search applied to random values, so that it queries as often
    as the method it is compared with but without regard to uncertainty. Each score depends only
    on its episode and step, so the random arm's rows do not depend on batching or sharding.
    """

    name = "random"
    config_type = RandomConfig
    config: RandomConfig

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """One uniform per environment, from its (episode seed, t)."""
        return per_step_uniforms(self.config.seed, context)


class EntropyConfig(EstimatorConfig):
    """The entropy baseline has no settings."""


class EntropyEstimator(ArtefactFreeEstimator):
    """The base policy's action entropy H(pi) in nats: the quantity the epinet regresses.

    Beyond the paper: the obvious baseline that it leaves out. It measures the policy's own
    (aleatoric plus epistemic) indecision rather than epistemic uncertainty alone.
    """

    name = "entropy"
    config_type = EntropyConfig
    config: EntropyConfig

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """H(pi) per environment, float64."""
        return step_out.entropy
