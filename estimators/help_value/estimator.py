"""`help_value`'s estimator: P(rescue) - harm_weight x P(harm) of the fitted help network."""

from __future__ import annotations

from typing import Any

import numpy as np

from agents import StepOut
from estimators.base import ArtifactError, StepContext
from estimators.help_value.config import HELP_TARGETS, HelpValueConfig
from estimators.risk.estimator import _RiskBase


class HelpValueEstimator(_RiskBase):
    """The expected gain in success of asking at this step."""

    name = "help_value"
    fit = "help"

    def __init__(self, params: Any, config: Any = None):
        super().__init__(params, config)
        if params.config.targets != HELP_TARGETS:
            raise ArtifactError(
                f"help_value needs a help fit's file (targets {HELP_TARGETS}), got one that "
                f"predicts {params.config.targets}"
            )

    @staticmethod
    def default_config() -> Any:
        """No config given: harm weighs as much as a rescue."""
        return HelpValueConfig()

    def probabilities(
        self, features: np.ndarray, logits: np.ndarray, intended: np.ndarray
    ) -> np.ndarray:
        """float64 [B, 2]: P(rescue), P(harm)."""
        inputs = self._check_inputs(features, logits, intended)
        return np.asarray(self._probabilities(self._parts[0], *inputs), dtype=np.float64)

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        probs = self.probabilities(step_out.features, step_out.logits, context.intended)
        rescue, harm = (HELP_TARGETS.index(t) for t in ("rescue", "harm"))
        return np.ascontiguousarray(probs[:, rescue] - self.config.harm_weight * probs[:, harm])
