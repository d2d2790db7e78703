"""Typed, frozen configs of the epinet: its network, its fit (with its data) and its scoring."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from estimators.base import EstimatorConfig

Sizes = tuple[int, ...]


class EpinetNetworkConfig(EstimatorConfig):
    """Layer sizes of the epinet (defaults: paper 3.5); saved inside the parameter file.

    output(h, z) = mean_head(torso(h)) + train_epinet(torso(h), z)
                   + prior_scale * stop_gradient(prior_epinet(h, z)),
    with torso a ReLU MLP, and each epinet an MLP on concat(input, z) whose `index_dim` outputs
    are dotted with z (ENN's `ProjectedMLP`). The prior reads the raw features, so it is a
    fixed random function of (h, z); its parameters are never updated.
    """

    feature_dim: int = Field(512, ge=1, description="the base policy's GRU output h_t")
    torso_hiddens: Sizes = Field((64, 64), min_length=1, description="the shared MLP")
    index_dim: int = Field(16, ge=1, description="z ~ N(0, I_index_dim)")
    train_hiddens: Sizes = Field((64,), description="the trainable epinet's hidden layers")
    prior_hiddens: Sizes = Field((64,), description="the frozen prior's hidden layers")
    prior_scale: float = Field(1.0, ge=0, allow_inf_nan=False)

    @field_validator("torso_hiddens", "train_hiddens", "prior_hiddens")
    @classmethod
    def _positive_sizes(cls, sizes: Sizes) -> Sizes:
        if len(sizes) > 64 or any(not 1 <= s <= 1 << 16 for s in sizes):
            raise ValueError("layer sizes must be at most 64 ints in 1..65536")
        return sizes


class EpinetTrainConfig(EstimatorConfig):
    """The fit (defaults: paper 3.5): MSE on the action entropy, Adam, no weight decay."""

    learning_rate: float = Field(1e-3, gt=0, allow_inf_nan=False, description="Adam step size")
    batch_size: int = Field(256, ge=1, le=1 << 20, description="minibatch size (paper: 256)")
    epochs: int = Field(100, ge=1, le=100_000, description="training epochs (paper: 100)")
    index_samples: int = Field(
        1, ge=1, le=1024, description="index draws per example per SGD step (the loss averages)"
    )
    seed: int = Field(
        0, ge=0, lt=2**31, description="seed of the fit and of the data's action sampling"
    )


class EpinetStageConfig(EpinetTrainConfig):
    """The epinet stage of a study: the frozen agent's rollout data, the network and the fit."""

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
        """A YAML mapping goes through the network config's own checks."""
        return EpinetNetworkConfig.from_dict(value) if isinstance(value, dict) else value

    def fit_config(self) -> EpinetTrainConfig:
        """The fit's settings alone."""
        return EpinetTrainConfig.from_dict(
            {k: getattr(self, k) for k in EpinetTrainConfig.model_fields}
        )


class EpinetConfig(EstimatorConfig):
    """Scoring: the std of the output over `n_index_samples` indices (paper: M = 10).

    The M indices of a step are one set of a bank drawn once from `seed`; which set a step uses
    is a hash of (seed, episode seed, t), so scores do not depend on batching or sharding.
    """

    n_index_samples: int = Field(10, ge=2, le=4096, description="M (>= 2 for a std)")
    index_bank_size: int = Field(
        1024, ge=1, le=1 << 20, description="index sets drawn once; 1: fixed M"
    )
    seed: int = Field(0, ge=0, lt=2**31)
