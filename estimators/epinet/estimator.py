"""The epinet estimators: a statistic of the epinet's output over M pre-drawn indices.

`epinet` (paper 3.5) scores the std over M = 10 indices of the paper's fit. The reference fit
(ENN's wiring and training, `EpinetRefStageConfig`) is scored by `epinet_ref` (the std over
M = 32, a steadier estimate) and `epinet_mean` (the mean over M = 32: the epinet's prediction
of the base policy's entropy, a smoothed entropy rather than a spread).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from agents import StepOut
from estimators.base import ArtifactError, BaseEstimator, EstimatorError, StageOutputs, StepContext
from estimators.epinet.config import (
    EpinetConfig,
    EpinetMeanConfig,
    EpinetNetworkConfig,
    EpinetRefConfig,
    Statistic,
)
from estimators.epinet.network import (
    EPINET_NPZ,
    EpinetParams,
    index_mean,
    index_std,
    make_epinet,
    predict,
)
from estimators.index_bank import IndexBank

_STATISTICS = {"std": index_std, "mean": index_mean}


@functools.lru_cache(maxsize=16)
def _compiled(
    config: EpinetNetworkConfig, statistic: Statistic = "std"
) -> tuple[Callable, Callable]:
    """Jitted (scores, predict) for one network config and statistic, shared by estimators."""
    net = make_epinet(config)
    reduce = _STATISTICS[statistic]

    def scores(train, prior, h, z):
        """The statistic over the M indices z [M, B | 1, D] of the outputs for h [B, F] -> [B]."""
        return reduce(predict(net, train, prior, h, z))

    return jax.jit(scores), jax.jit(functools.partial(predict, net))


def default_name(config: EpinetConfig) -> str:
    """The method's registry name implied by the config's class."""
    if isinstance(config, EpinetMeanConfig):
        return "epinet_mean"
    if isinstance(config, EpinetRefConfig):
        return "epinet_ref"
    return "epinet"


class EpinetEstimator(BaseEstimator):
    """Reads the base policy's `step_out.features`; no extra torch forward.

    Each env's step uses the index set `hash(seed, episode seed, t) % index_bank_size` of a
    bank drawn once from the seed, so a score depends only on its episode and step.
    """

    name = "epinet"

    def __init__(
        self, params: EpinetParams, config: EpinetConfig | None = None, name: str | None = None
    ):
        super().__init__()
        self.params = params
        self.config = config or EpinetConfig()
        self.name = name or default_name(self.config)
        self.feature_dim = params.config.feature_dim
        self._bank = IndexBank(self.config, params.config.index_dim)
        self._train = jax.tree.map(jnp.asarray, params.train)
        self._prior = jax.tree.map(jnp.asarray, params.prior)
        self._scores, self._predict = _compiled(params.config, self.config.statistic)

    @classmethod
    def from_stage_outputs(
        cls,
        config: EpinetConfig | None = None,
        outputs: StageOutputs | None = None,
        name: str | None = None,
    ) -> EpinetEstimator:
        """Load the parameter file of the paper's fit (`outputs.epinet_params`)."""
        if outputs is None or outputs.epinet_params is None:
            method = name or default_name(config or EpinetConfig())
            raise ArtifactError(f"method {method!r} needs StageOutputs.epinet_params (a .npz file)")
        return cls(EPINET_NPZ.load_params(outputs.epinet_params), config, name)

    @classmethod
    def from_reference_outputs(
        cls, config: EpinetConfig | None = None, outputs: Any = None, name: str | None = None
    ) -> EpinetEstimator:
        """Load the parameter file of the reference fit (`outputs.epinet_ref_params`)."""
        config = config or EpinetRefConfig()
        name = name or default_name(config)
        path = getattr(outputs, "epinet_ref_params", None)
        if path is None:
            raise ArtifactError(
                f"method {name!r} needs StageOutputs.epinet_ref_params (the .npz file of the "
                "reference epinet fit), which is not set"
            )
        return cls(EPINET_NPZ.load_params(path), config, name)

    def predict(self, features: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Epinet outputs float32 [M, B] for features [B, F] and indices z [M, index_dim]."""
        h = self._check_features(features)
        z = np.asarray(z, np.float32)
        if z.ndim != 2 or z.shape[1] != self.params.config.index_dim:
            raise EstimatorError(f"z must be [M, {self.params.config.index_dim}], got {z.shape}")
        return np.asarray(self._predict(self._train, self._prior, h, z[:, None, :]))

    def score_features(
        self, features: np.ndarray, index_sets: np.ndarray | None = None
    ) -> np.ndarray:
        """float64 [B] scores of features [B, F], row b with bank set `index_sets[b]` (0)."""
        h = self._check_features(features)
        z = self._bank.indices(h.shape[0], index_sets)
        return np.asarray(self._scores(self._train, self._prior, h, z), dtype=np.float64)

    def index_sets(self, context: StepContext) -> np.ndarray:
        """int64 [B]: the bank set each env's step uses."""
        return self._bank.index_sets(context)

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
        """Stateless: the index sets follow from each step's context."""

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """Scores of the base policy's features with each step's index set."""
        return self.score_features(step_out.features, self.index_sets(context))
