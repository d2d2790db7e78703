"""Typed, frozen configs of the epinet: its network, its fit (with its data) and its scoring.

Two configurations share this code. The defaults are the paper's (3.5): the trainable epinet
reads the torso's output, the prior reads the raw features h, `prior_scale` = 1, one fresh index
per example per step, and the score is the std over M = 10 indices. The `*Ref*` classes follow
DeepMind's ENN reference library instead: both epinets read the same input (h), so the
trainable part can learn to cancel the fixed random prior where the data is, leaving spread only
away from it; indices are shared by a whole batch (ENN's `average_single_index_loss`); and the
prior is scaled to the targets' std (the paper's fixed scale lets the prior dominate). On real
agents the paper's spread tracks the prior (largest on confident states), hence the options.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator, model_validator

from estimators.base import EstimatorConfig
from estimators.host_init import LayerSizes

IndexSharing = Literal["per_example", "per_batch"]
PriorScaleMode = Literal["fixed", "match_target"]
Statistic = Literal["std", "mean"]


class EpinetNetworkConfig(EstimatorConfig):
    """Layer sizes of the epinet (defaults: paper 3.5); saved inside the parameter file.

    output(h, z) = mean_head(torso(h)) + train_epinet(x, z)
                   + prior_scale * stop_gradient(prior_epinet(h, z)),
    with torso a ReLU MLP, and each epinet an MLP on concat(input, z) whose `index_dim` outputs
    are dotted with z (ENN's `ProjectedMLP`). The trainable epinet's input x is torso(h) (paper)
    or h itself (`shared_input`, ENN: both epinets read the same input). The prior always reads
    the raw features, so it is a fixed random function of (h, z); its parameters never update.
    """

    feature_dim: int = Field(512, ge=1, description="the base policy's GRU output h_t")
    torso_hiddens: LayerSizes = Field((64, 64), min_length=1, description="the shared MLP")
    index_dim: int = Field(16, ge=1, description="z ~ N(0, I_index_dim)")
    train_hiddens: LayerSizes = Field((64,), description="the trainable epinet's hidden layers")
    prior_hiddens: LayerSizes = Field((64,), description="the frozen prior's hidden layers")
    prior_scale: float = Field(1.0, ge=0, allow_inf_nan=False)
    shared_input: bool = Field(
        False, description="the trainable epinet reads h like the prior (ENN), not torso(h)"
    )


class EpinetTrainConfig(EstimatorConfig):
    """The fit (defaults: paper 3.5): MSE on the action entropy, Adam, no weight decay."""

    learning_rate: float = Field(1e-3, gt=0, allow_inf_nan=False, description="Adam step size")
    batch_size: int = Field(256, ge=1, le=1 << 20, description="minibatch size (paper: 256)")
    epochs: int = Field(100, ge=1, le=100_000, description="training epochs (paper: 100)")
    index_samples: int = Field(
        1, ge=1, le=1024, description="index draws per SGD step (the loss averages over them)"
    )
    index_sharing: IndexSharing = Field(
        "per_example",
        description="per_example: own indices per example; per_batch: shared by the batch (ENN)",
    )
    prior_scale_mode: PriorScaleMode = Field(
        "fixed",
        description="fixed: the network's prior_scale; match_target: scaled prior std = target std",
    )
    seed: int = Field(
        0, ge=0, lt=2**31, description="seed of the fit and of the data's action sampling"
    )


class EpinetStageConfig(EpinetTrainConfig):
    """The epinet stage of a study: the frozen agent's rollout data, the network and the fit."""

    # Defaults a YAML `network:` mapping is laid over (subclasses change them).
    network_defaults: ClassVar[dict[str, Any]] = {}

    data_steps: int = Field(50_000, ge=256, description="env steps of rollout data (paper: 50k)")
    network: EpinetNetworkConfig = Field(
        default_factory=EpinetNetworkConfig, description="layer sizes (default: the paper's)"
    )

    @model_validator(mode="after")
    def _batch_fits(self) -> EpinetStageConfig:
        if self.batch_size > self.data_steps:
            raise ValueError(f"batch_size {self.batch_size} exceeds data_steps {self.data_steps}")
        return self

    @field_validator("network", mode="before")
    @classmethod
    def _network_from_mapping(cls, value: object) -> object:
        """A YAML mapping, over the class's network defaults, goes through the network checks."""
        if isinstance(value, dict):
            return EpinetNetworkConfig.from_dict({**cls.network_defaults, **value})
        return value

    def fit_config(self) -> EpinetTrainConfig:
        """The fit's settings alone (every `EpinetTrainConfig` field, the new ones included)."""
        return EpinetTrainConfig.from_dict(
            {k: getattr(self, k) for k in EpinetTrainConfig.model_fields}
        )


def _ref_network() -> EpinetNetworkConfig:
    """The paper's layer sizes with both epinets on h (ENN)."""
    return EpinetNetworkConfig(**EpinetRefStageConfig.network_defaults)


class EpinetRefStageConfig(EpinetStageConfig):
    """The epinet stage as ENN's reference library trains it; data, epochs, batch: the paper's."""

    network_defaults: ClassVar[dict[str, Any]] = {"shared_input": True}

    network: EpinetNetworkConfig = Field(
        default_factory=_ref_network, description="layer sizes, both epinets on h (ENN)"
    )
    index_samples: int = Field(
        8, ge=1, le=1024, description="indices per SGD batch (the loss averages over them)"
    )
    index_sharing: IndexSharing = Field("per_batch", description="indices shared by the batch")
    prior_scale_mode: PriorScaleMode = Field(
        "match_target", description="scaled prior std = target std, chosen at init"
    )


class EpinetConfig(EstimatorConfig):
    """Scoring: a statistic of the output over `n_index_samples` indices (paper: std, M = 10).

    The M indices of a step are one set of a bank drawn once from `seed`; which set a step uses
    is a hash of (seed, episode seed, t), so scores do not depend on batching or sharding.
    `statistic` "std" is the paper's spread; "mean" is the epinet's mean prediction.
    """

    n_index_samples: int = Field(10, ge=2, le=4096, description="M (>= 2 for a std)")
    index_bank_size: int = Field(
        1024, ge=1, le=1 << 20, description="index sets drawn once; 1: fixed M"
    )
    statistic: Statistic = Field("std", description="std (spread) or mean over the M outputs")
    seed: int = Field(0, ge=0, lt=2**31)


class EpinetRefConfig(EpinetConfig):
    """Scoring of the reference epinet: the std over M = 32 indices (a steadier estimate)."""

    n_index_samples: int = Field(32, ge=2, le=4096, description="M")


class EpinetMeanConfig(EpinetConfig):
    """Scoring by the epinet's mean prediction over M = 32 indices, not its spread."""

    n_index_samples: int = Field(32, ge=2, le=4096, description="M")
    statistic: Statistic = Field("mean", description="std (spread) or mean over the M outputs")
