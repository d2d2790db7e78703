"""Typed, frozen configs of the risk estimator: its network, its fit (with its data), scoring."""

from __future__ import annotations

from pydantic import Field, field_validator, model_validator

from estimators.base import EstimatorConfig
from estimators.host_init import LayerSizes
from estimators.risk.data import TARGETS, Target


class RiskNetworkConfig(EstimatorConfig):
    """Layer sizes of the risk network; saved inside the parameter file.

    logit(x, z) = head(u) + train_epinet(e, z) + prior_scale * stop_gradient(prior_epinet(e, z)),
    with x = [features, log_softmax(logits), one_hot(intended)], u = torso(x) a ReLU MLP, and
    e = stop_gradient([x, u]); each epinet is an MLP on concat(e, z) whose `index_dim` outputs
    per target are dotted with z. One logit per target (`targets`: the risk fit's `TARGETS`,
    or another fit's, e.g. `help_value`'s).
    """

    feature_dim: int = Field(512, ge=1, description="the agent's GRU output size")
    n_actions: int = Field(3, ge=2, le=1 << 10, description="the agent's action count")
    hiddens: LayerSizes = Field((256, 256), min_length=1, description="the classifier's MLP")
    epinet_hiddens: LayerSizes = Field((32,), description="each epinet's hidden layers")
    index_dim: int = Field(8, ge=1, description="z ~ N(0, I_index_dim)")
    prior_scale: float = Field(1.0, ge=0, allow_inf_nan=False)
    targets: tuple[str, ...] = Field(
        TARGETS, min_length=1, description="what the outputs predict, one logit each"
    )

    @field_validator("targets")
    @classmethod
    def _distinct_targets(cls, targets: tuple[str, ...]) -> tuple[str, ...]:
        if len(set(targets)) != len(targets):
            raise ValueError(f"targets repeat a name: {targets}")
        return targets


class RiskTrainConfig(EstimatorConfig):
    """The fit: weighted BCE with AdamW, the classifier first, then the epinet on top of it."""

    learning_rate: float = Field(1e-3, gt=0, allow_inf_nan=False, description="AdamW step")
    weight_decay: float = Field(1e-4, ge=0, allow_inf_nan=False, description="AdamW decay")
    batch_size: int = Field(256, ge=1, le=1 << 20, description="minibatch size")
    epochs: int = Field(30, ge=1, le=100_000, description="classifier epochs")
    epinet_epochs: int = Field(
        20, ge=0, le=100_000, description="epinet epochs (0: it stays at its initialisation)"
    )
    index_samples: int = Field(
        8, ge=1, le=1024, description="index draws per batch, shared by it (the loss averages)"
    )
    holdout: float = Field(
        0.2, ge=0, lt=1, description="share of episodes held out for the offline AUROC/AUPRC"
    )
    seed: int = Field(0, ge=0, lt=2**31, description="seed of the split, init and batches")


class RiskFitStage(RiskTrainConfig):
    """A study's fit of the risk network (`risk`, or `help_value`'s `help`): its data's size,
    and the fit's settings alone (`fit_config`)."""

    data_steps: int = Field(20_000, ge=256, description="env steps of labelled rollout data")

    @model_validator(mode="after")
    def _batch_fits(self) -> RiskFitStage:
        if self.batch_size > self.data_steps:
            raise ValueError(f"batch_size {self.batch_size} exceeds data_steps {self.data_steps}")
        return self

    def fit_config(self) -> RiskTrainConfig:
        """The fit's settings alone."""
        return RiskTrainConfig.from_dict(
            {k: getattr(self, k) for k in RiskTrainConfig.model_fields}
        )


class RiskStageConfig(RiskFitStage):
    """The risk stage of a study: the frozen agent's labelled rollout data, network and fit."""

    query_prob: float = Field(
        0.03,
        ge=0,
        lt=1,
        description="per-step chance that the expert takes over while the data is collected, "
        "so that post-hand-over states are in the data",
    )
    hazard_k: int = Field(5, ge=1, le=1000, description="horizon of the `hazard` target")
    network: RiskNetworkConfig = Field(default_factory=RiskNetworkConfig, description="layer sizes")

    @field_validator("network", mode="before")
    @classmethod
    def _network_from_mapping(cls, value: object) -> object:
        """A YAML mapping goes through the network config's own checks."""
        return RiskNetworkConfig.from_dict(value) if isinstance(value, dict) else value


class RiskConfig(EstimatorConfig):
    """Scoring: the predicted probability of `target` (`risk_epinet`: mean over M indices).

    The M indices of a step are one set of a bank drawn once from `seed`; which set a step uses
    is a hash of (seed, episode seed, t), so scores do not depend on batching or sharding.
    """

    target: Target = Field("not_optimal", description="which mistake the score predicts")
    n_index_samples: int = Field(32, ge=2, le=4096, description="M (risk_epinet only)")
    index_bank_size: int = Field(
        1024, ge=1, le=1 << 20, description="index sets drawn once; 1: fixed M"
    )
    seed: int = Field(0, ge=0, lt=2**31)


class RiskHazardConfig(RiskConfig):
    """`risk_hazard`: the probability that the episode ends in a hazard within k steps."""

    target: Target = Field("hazard", description="which mistake the score predicts")
