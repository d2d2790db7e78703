"""`help_value`'s configs: the help fit's stage section and the score's weight."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from estimators.base import EstimatorConfig
from estimators.risk.config import RiskFitStage, RiskNetworkConfig

HELP_TARGETS: tuple[str, ...] = ("rescue", "harm")


def _help_network() -> RiskNetworkConfig:
    """The network's defaults, with the help targets."""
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
