"""Typed, frozen configs of the epinet: its network, its fit, its training data and its scoring."""

from __future__ import annotations

from dataclasses import dataclass

from estimators.base import (
    EstimatorConfig,
    EstimatorError,
    check_finite_positive,
    check_positive_int,
)


def _check_sizes(owner: str, key: str, sizes: tuple[int, ...], allow_empty: bool) -> None:
    """Raise unless `sizes` is a tuple of positive ints (non-empty unless allowed)."""
    if not isinstance(sizes, tuple) or (not sizes and not allow_empty):
        raise EstimatorError(f"{owner}.{key} must be a non-empty tuple of ints, got {sizes!r}")
    for s in sizes:
        check_positive_int(owner, key, s)


@dataclass(frozen=True)
class EpinetNetworkConfig(EstimatorConfig):
    """Layer sizes of the epinet (defaults: paper 3.5); saved inside the parameter file.

    output(h, z) = mean_head(torso(h)) + train_epinet(torso(h), z)
                   + prior_scale * stop_gradient(prior_epinet(h, z)),
    with torso a ReLU MLP, and each epinet an MLP on concat(input, z) whose `index_dim` outputs
    are dotted with z (ENN's `ProjectedMLP`). The prior reads the raw features, so it is a
    fixed random function of (h, z); its parameters are never updated.
    """

    feature_dim: int = 512  # the base policy's GRU output h_t
    torso_hiddens: tuple[int, ...] = (64, 64)  # the shared MLP
    index_dim: int = 16  # z ~ N(0, I_index_dim)
    train_hiddens: tuple[int, ...] = (64,)  # the trainable epinet's hidden layers
    prior_hiddens: tuple[int, ...] = (64,)  # the frozen prior's hidden layers
    prior_scale: float = 1.0

    def __post_init__(self) -> None:
        owner = type(self).__name__
        check_positive_int(owner, "feature_dim", self.feature_dim)
        check_positive_int(owner, "index_dim", self.index_dim)
        _check_sizes(owner, "torso_hiddens", self.torso_hiddens, allow_empty=False)
        _check_sizes(owner, "train_hiddens", self.train_hiddens, allow_empty=True)
        _check_sizes(owner, "prior_hiddens", self.prior_hiddens, allow_empty=True)
        if isinstance(self.prior_scale, bool) or not isinstance(self.prior_scale, int | float):
            raise EstimatorError(f"{owner}.prior_scale must be a number, got {self.prior_scale!r}")
        if self.prior_scale < 0:
            raise EstimatorError(f"{owner}.prior_scale must be >= 0, got {self.prior_scale}")


@dataclass(frozen=True)
class EpinetTrainConfig(EstimatorConfig):
    """The fit (defaults: paper 3.5): MSE on the action entropy, Adam, no weight decay."""

    learning_rate: float = 1e-3
    batch_size: int = 256
    epochs: int = 100
    # Independent index samples z per example per step; the loss averages over them.
    index_samples: int = 1
    seed: int = 0

    def __post_init__(self) -> None:
        owner = type(self).__name__
        check_finite_positive(owner, "learning_rate", self.learning_rate)
        check_positive_int(owner, "batch_size", self.batch_size)
        check_positive_int(owner, "epochs", self.epochs)
        check_positive_int(owner, "index_samples", self.index_samples)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise EstimatorError(f"{owner}.seed must be an int >= 0, got {self.seed!r}")


@dataclass(frozen=True)
class RolloutConfig(EstimatorConfig):
    """The epinet's training data: the frozen base policy run for `n_steps` env steps."""

    n_steps: int = 50_000
    n_envs: int = 32  # environments stepped in lock step, one batched policy step each
    env_id: str = "HILQ/HazardGrid-7x7-v0"
    # Episode seeds are first_episode_seed, +1, ...; keep them disjoint from validation/test.
    first_episode_seed: int = 10_000_000
    action_seed: int = 0  # the numpy Generator that samples the policy's actions

    def __post_init__(self) -> None:
        owner = type(self).__name__
        check_positive_int(owner, "n_steps", self.n_steps)
        check_positive_int(owner, "n_envs", self.n_envs)
        for key in ("first_episode_seed", "action_seed"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise EstimatorError(f"{owner}.{key} must be an int >= 0, got {value!r}")

    def max_episode_seeds(self) -> range:
        """A range sure to contain every episode seed the rollout can use."""
        return range(self.first_episode_seed, self.first_episode_seed + self.n_steps + self.n_envs)


@dataclass(frozen=True)
class EpinetConfig(EstimatorConfig):
    """Scoring: the std of the output over `n_index_samples` pre-drawn indices (paper: M = 10)."""

    n_index_samples: int = 10
    # Pre-drawn index sets [bank, M, index_dim], cycled one per step (a fresh set each step
    # without per-step key splitting); 1 = the same M indices at every step.
    index_bank_size: int = 1024
    seed: int = 0

    def __post_init__(self) -> None:
        owner = type(self).__name__
        check_positive_int(owner, "index_bank_size", self.index_bank_size)
        check_positive_int(owner, "n_index_samples", self.n_index_samples)
        if self.n_index_samples < 2:
            raise EstimatorError(f"{owner}.n_index_samples must be >= 2 for a standard deviation")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise EstimatorError(f"{owner}.seed must be an int >= 0, got {self.seed!r}")
