"""The `epinet` estimator: the std of the epinet's output over M pre-drawn indices (paper 3.5)."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agents import StepOut
from estimators.base import ArtifactError, BaseEstimator, EstimatorError, StageOutputs
from estimators.epinet.config import EpinetConfig, EpinetNetworkConfig
from estimators.epinet.network import EpinetParams, index_std, make_epinet, predict
from estimators.epinet.params_io import load_params


@functools.lru_cache(maxsize=16)
def _compiled(config: EpinetNetworkConfig) -> tuple[Callable, Callable]:
    """Jitted (scores, predict) for one network config, shared by all estimators that use it."""
    net = make_epinet(config)

    def scores(train, prior, h, bank, step):
        """Std over the M indices of set `step % bank` of the outputs for h [B, F] -> [B]."""
        z = jax.lax.dynamic_index_in_dim(bank, step % bank.shape[0], keepdims=False)
        return index_std(predict(net, train, prior, h, z[:, None, :]))

    return jax.jit(scores), jax.jit(functools.partial(predict, net))


def draw_index_bank(config: EpinetConfig, index_dim: int) -> np.ndarray:
    """float32 [bank, M, index_dim] standard normal indices from numpy's `default_rng(seed)`."""
    shape = (config.index_bank_size, config.n_index_samples, index_dim)
    return np.random.default_rng(config.seed).standard_normal(shape, dtype=np.float32)


class EpinetEstimator(BaseEstimator):
    """Reads the base policy's `step_out.features`; no extra torch forward.

    Step t of a run (counted from `reset`) uses index set `t % index_bank_size` of a bank drawn
    once from the seed, so each call is one jitted function of (features, step).
    """

    name = "epinet"

    def __init__(self, params: EpinetParams, config: EpinetConfig | None = None):
        super().__init__()
        self.params = params
        self.config = config or EpinetConfig()
        self.feature_dim = params.config.feature_dim
        self._bank = jnp.asarray(draw_index_bank(self.config, params.config.index_dim))
        self._train = jax.tree.map(jnp.asarray, params.train)
        self._prior = jax.tree.map(jnp.asarray, params.prior)
        self._scores, self._predict = _compiled(params.config)
        self._step = 0

    @classmethod
    def from_stage_outputs(
        cls, config: EpinetConfig | None = None, outputs: StageOutputs | None = None
    ) -> EpinetEstimator:
        """Load the parameter file of stage 2 (`outputs.epinet_params`)."""
        if outputs is None or outputs.epinet_params is None:
            raise ArtifactError("method 'epinet' needs StageOutputs.epinet_params (a .npz file)")
        return cls(load_params(outputs.epinet_params), config)

    def predict(self, features: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Epinet outputs float32 [M, B] for features [B, F] and indices z [M, index_dim]."""
        h = self._check_features(features)
        z = np.asarray(z, np.float32)
        if z.ndim != 2 or z.shape[1] != self.params.config.index_dim:
            raise EstimatorError(f"z must be [M, {self.params.config.index_dim}], got {z.shape}")
        return np.asarray(self._predict(self._train, self._prior, h, z[:, None, :]))

    def score_features(self, features: np.ndarray, step: int = 0) -> np.ndarray:
        """float64 [B] scores of features [B, F] with index set `step` (no state touched)."""
        h = self._check_features(features)
        out = self._scores(self._train, self._prior, h, self._bank, np.int32(step))
        return np.asarray(out, dtype=np.float64)

    def _check_features(self, features: np.ndarray) -> np.ndarray:
        """float32 [B, F] features, or a clear error."""
        if not isinstance(features, np.ndarray) or features.dtype != np.float32:
            raise EstimatorError(f"features must be a float32 numpy array, got {type(features)}")
        if features.ndim != 2 or features.shape[1] != self.feature_dim:
            raise EstimatorError(
                f"features must have shape (B, {self.feature_dim}), got {features.shape}"
            )
        return features

    def _reset(self, batch_size: int) -> None:
        """Back to the first index set of the bank."""
        self._step = 0

    def _score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """Scores of the base policy's features with this step's index set."""
        scores = self.score_features(step_out.features, self._step)
        self._step = (self._step + 1) % self.config.index_bank_size
        return scores
