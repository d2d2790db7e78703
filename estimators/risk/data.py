"""The risk estimator's dataset: the frozen agent's per-step inputs and its mistakes' labels."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from estimators.base import EstimatorError

Target = Literal["not_optimal", "terminate", "hazard"]
# not_optimal: the intended action is not among the oracle's optimal ones; terminate: it would
# end the episode now (lava or ball); hazard: the episode ends in a hazard within k steps.
TARGETS: tuple[Target, ...] = get_args(Target)


@dataclass(frozen=True, eq=False)
class RiskData:
    """N steps of the frozen agent: its inputs to the estimator and one label per target."""

    features: np.ndarray  # float32 [N, F]: the agent's GRU output
    logits: np.ndarray  # float32 [N, A]: its action logits
    intended: np.ndarray  # int64 [N]: the action it sampled and is about to take
    labels: np.ndarray  # bool [N, len(targets)], columns in `targets` order
    episode_seed: np.ndarray  # int64 [N]: the episode each step belongs to
    targets: tuple[str, ...] = TARGETS  # the label columns (the network's `targets`)

    def __post_init__(self) -> None:
        n = _check_array("features", self.features, np.float32, 2).shape[0]
        _check_array("logits", self.logits, np.float32, 2)
        _check_array("intended", self.intended, np.int64, 1)
        _check_array("labels", self.labels, np.bool_, 2)
        _check_array("episode_seed", self.episode_seed, np.int64, 1)
        for name in ("logits", "intended", "labels", "episode_seed"):
            if getattr(self, name).shape[0] != n:
                got = getattr(self, name).shape
                raise EstimatorError(f"{name} must have {n} rows (as features), got {got}")
        if self.labels.shape[1] != len(self.targets):
            raise EstimatorError(
                f"labels must have shape ({n}, {len(self.targets)}) (columns {self.targets}), "
                f"got {self.labels.shape}"
            )
        if not (np.isfinite(self.features).all() and np.isfinite(self.logits).all()):
            raise EstimatorError("features and logits must be finite")
        n_actions = self.logits.shape[1]
        if n and (self.intended.min() < 0 or self.intended.max() >= n_actions):
            raise EstimatorError(f"intended actions must lie in [0, {n_actions})")

    def __len__(self) -> int:
        return self.features.shape[0]

    @property
    def n_episodes(self) -> int:
        """The number of distinct episodes."""
        return int(np.unique(self.episode_seed).size)

    def subset(self, rows: np.ndarray) -> RiskData:
        """The steps selected by a bool mask [N] or an index array, in that order."""
        return RiskData(
            self.features[rows],
            self.logits[rows],
            self.intended[rows],
            self.labels[rows],
            self.episode_seed[rows],
            self.targets,
        )

    def split_by_episode(self, holdout: float, seed: int = 0) -> tuple[RiskData, RiskData]:
        """(train, held): a `holdout` share of the episodes, drawn from `seed`, held out whole.

        At least one episode is held out when `holdout > 0` and at least one kept for training;
        rows keep their order on each side.
        """
        if not 0 <= holdout < 1:
            raise EstimatorError(f"holdout must lie in [0, 1), got {holdout}")
        episodes = np.unique(self.episode_seed)  # sorted: the split does not depend on row order
        n_held = round(holdout * episodes.size)
        n_held = min(max(n_held, int(holdout > 0)), max(episodes.size - 1, 0))
        held = np.random.default_rng(seed).permutation(episodes)[:n_held]
        is_held = np.isin(self.episode_seed, held)
        return self.subset(~is_held), self.subset(is_held)


def _check_array(name: str, arr: object, dtype: type, ndim: int) -> np.ndarray:
    """`arr` if it is a numpy array of `dtype` and rank `ndim`, else a clear error."""
    if not isinstance(arr, np.ndarray) or arr.dtype != dtype:
        got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
        raise EstimatorError(f"{name} must be a {np.dtype(dtype).name} numpy array, got {got}")
    if arr.ndim != ndim:
        raise EstimatorError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    return arr
