"""The two methods that need no artefacts: `random` (paper 4.3) and `entropy` (a baseline)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents import StepOut
from estimators.base import BaseEstimator, EstimatorConfig, EstimatorError, StageOutputs


@dataclass(frozen=True)
class RandomConfig(EstimatorConfig):
    """Seed of the uniform scores' generator (restarted by every `reset`)."""

    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise EstimatorError(f"RandomConfig.seed must be an int >= 0, got {self.seed!r}")


class RandomEstimator(BaseEstimator):
    """Uniform [0, 1) scores from a seeded generator; its threshold matches another's query rate.

    Paper 4.3: the same threshold search applied to random values, so that it queries as often
    as the method it is compared with but without regard to uncertainty.
    """

    name = "random"

    def __init__(self, config: RandomConfig | None = None):
        super().__init__()
        self.config = config or RandomConfig()
        self._rng = np.random.default_rng(self.config.seed)

    @classmethod
    def from_stage_outputs(
        cls, config: RandomConfig | None = None, outputs: StageOutputs | None = None
    ) -> RandomEstimator:
        """Needs no artefacts."""
        del outputs
        return cls(config)

    def _reset(self, batch_size: int) -> None:
        """Restart the generator from the seed."""
        self._rng = np.random.default_rng(self.config.seed)

    def _score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """One uniform draw per environment."""
        return self._rng.random(obs.shape[0], dtype=np.float64)


@dataclass(frozen=True)
class EntropyConfig(EstimatorConfig):
    """The entropy baseline has no settings."""


class EntropyEstimator(BaseEstimator):
    """The base policy's action entropy H(pi) in nats: the quantity the epinet regresses.

    Beyond the paper: the obvious baseline that it leaves out. It measures the policy's own
    (aleatoric plus epistemic) indecision rather than epistemic uncertainty alone.
    """

    name = "entropy"

    def __init__(self, config: EntropyConfig | None = None):
        super().__init__()
        self.config = config or EntropyConfig()

    @classmethod
    def from_stage_outputs(
        cls, config: EntropyConfig | None = None, outputs: StageOutputs | None = None
    ) -> EntropyEstimator:
        """Needs no artefacts."""
        del outputs
        return cls(config)

    def _reset(self, batch_size: int) -> None:
        """Stateless."""

    def _score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """H(pi) per environment, float64."""
        return step_out.entropy
