"""`help_value`: a learned score of what asking is worth now, from hindsight labels (issue 25).

On the agent's own episodes (its `help_data` seeds), every step is replayed with the expert in
control (`core.hindsight`) and labelled: help turns the agent's failure into a success
(`rescue`), or its success into a failure (`harm`). The risk network (`estimators.risk`),
with these two targets and fitted the same way (weighted BCE, AdamW; no epinet by default),
predicts both from the agent's GRU features, logits and intended action. The score is
`P(rescue) - harm_weight * P(harm)`: the expected change in success from asking now, where the
risk scores predict where the agent errs, whether or not help would change the outcome.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import Field, field_validator, model_validator

from agents import StepOut
from estimators.base import ArtifactError, EstimatorConfig, StepContext
from estimators.risk.config import RiskFitStage, RiskNetworkConfig
from estimators.risk.estimator import _RiskBase

HELP_TARGETS: tuple[str, ...] = ("rescue", "harm")


def _help_network() -> RiskNetworkConfig:
    return RiskNetworkConfig(targets=HELP_TARGETS)


class HelpStageConfig(RiskFitStage):
    """The help fit of a study: the frozen agent's states, each replayed with help, and the
    network that learns from them."""

    data_steps: int = Field(
        20_000, ge=256, description="labelled states: agent-alone steps, each replayed with help"
    )
    epinet_epochs: int = Field(
        0, ge=0, le=100_000, description="epinet epochs (0: the classifier alone scores)"
    )
    network: RiskNetworkConfig = Field(default_factory=_help_network, description="layer sizes")

    @field_validator("network", mode="before")
    @classmethod
    def _network_from_mapping(cls, value: object) -> object:
        """A YAML mapping goes through the network config's checks, with the help targets."""
        if isinstance(value, dict):
            return RiskNetworkConfig.from_dict({"targets": HELP_TARGETS, **value})
        return value

    @model_validator(mode="after")
    def _help_targets(self) -> HelpStageConfig:
        if self.network.targets != HELP_TARGETS:
            targets = self.network.targets
            raise ValueError(f"the help network predicts {HELP_TARGETS}, not {targets}")
        return self


class HelpValueConfig(EstimatorConfig):
    """Scoring: P(rescue) - harm_weight x P(harm)."""

    harm_weight: float = Field(1.0, ge=0, allow_inf_nan=False, description="weight of P(harm)")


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
