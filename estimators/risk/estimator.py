"""The `risk` and `risk_epinet` estimators: the predicted probability that the intended action
is a mistake (`RiskConfig.target`), from the agent's features, logits and intended action."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, Self

import jax
import jax.numpy as jnp
import numpy as np

from agents import StepOut
from estimators.base import (
    LEGACY_PARAMS,
    ArtifactError,
    BaseEstimator,
    EstimatorError,
    StageOutputs,
    StepContext,
)
from estimators.index_bank import IndexBank
from estimators.risk.config import RiskConfig, RiskHazardConfig, RiskNetworkConfig
from estimators.risk.network import RISK_NPZ, RiskParams, classify, make_risk_network, predict


@functools.lru_cache(maxsize=16)
def _compiled(config: RiskNetworkConfig) -> tuple[Callable, Callable]:
    """Jitted (classifier probabilities [B, T], index logits [M, B, T]) for one config."""
    net = make_risk_network(config)

    def probabilities(classifier, features, logits, intended):
        """sigmoid of the classifier's logits."""
        return jax.nn.sigmoid(classify(net, classifier, features, logits, intended).logits)

    return jax.jit(probabilities), jax.jit(functools.partial(predict, net))


class _RiskBase(BaseEstimator):
    """Shared by both methods: the parameters, input checks and the artefact to load."""

    def __init__(self, params: RiskParams, config: Any = None):
        super().__init__()
        self.params = params
        self.config = config or self.default_config()
        self.feature_dim = params.config.feature_dim
        target = getattr(self.config, "target", None)  # help_value scores every target
        if target is not None and target not in params.config.targets:
            raise ArtifactError(
                f"{self.name}: the parameter file predicts {params.config.targets}, not {target!r}"
            )
        self.target_index = -1 if target is None else params.config.targets.index(target)
        self._parts = jax.tree.map(jnp.asarray, (params.classifier, params.epinet, params.prior))
        self._probabilities, self._predict = _compiled(params.config)

    fit = "risk"  # the fit whose parameter file it loads

    @staticmethod
    def default_config() -> Any:
        """The method's config when none is given."""
        return RiskConfig()

    @classmethod
    def from_stage_outputs(cls, config: Any = None, outputs: StageOutputs | None = None) -> Self:
        """Load the fit's parameter file (`outputs.param_file(cls.fit)`)."""
        path = None if outputs is None else outputs.param_file(cls.fit)
        if path is None:
            legacy = {v: k for k, v in LEGACY_PARAMS.items()}.get(cls.fit, f"params[{cls.fit!r}]")
            raise ArtifactError(
                f"method {cls.name!r} needs StageOutputs.{legacy} (the {cls.fit!r} fit's .npz file)"
            )
        return cls(RISK_NPZ.load_params(path), config)

    def _check_inputs(
        self, features: np.ndarray, logits: np.ndarray, intended: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(features, logits, int32 intended) of one batch, or a clear error."""
        cfg = self.params.config
        for name, arr, width in (
            ("features", features, cfg.feature_dim),
            ("logits", logits, cfg.n_actions),
        ):
            if not isinstance(arr, np.ndarray) or arr.dtype != np.float32:
                got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
                raise EstimatorError(f"{name} must be a float32 numpy array, got {got}")
            if arr.ndim != 2 or arr.shape[1] != width:
                raise EstimatorError(f"{name} must have shape (B, {width}), got {arr.shape}")
        batch = features.shape[0]
        if logits.shape[0] != batch:
            raise EstimatorError(
                f"logits must have shape ({batch}, {cfg.n_actions}), got {logits.shape}"
            )
        intended = np.asarray(intended)
        if intended.shape != (batch,) or not np.issubdtype(intended.dtype, np.integer):
            raise EstimatorError(
                f"intended must be ints [{batch}], got {intended.dtype} {intended.shape}"
            )
        if batch and (intended.min() < 0 or intended.max() >= cfg.n_actions):
            raise EstimatorError(f"intended actions must lie in [0, {cfg.n_actions})")
        return features, logits, intended.astype(np.int32)

    def _reset(self, batch_size: int) -> None:
        """Stateless: a score follows from its step's inputs (and context)."""


class RiskEstimator(_RiskBase):
    """The classifier's probability of the target mistake; needs no index."""

    name = "risk"

    def __init__(self, params: RiskParams, config: RiskConfig | None = None):
        super().__init__(params, config)
        if isinstance(self.config, RiskHazardConfig):  # registered as its own method
            self.name = "risk_hazard"

    def probabilities(
        self, features: np.ndarray, logits: np.ndarray, intended: np.ndarray
    ) -> np.ndarray:
        """float64 [B, T]: the classifier's probability of each target (columns: the
        network's `targets`)."""
        inputs = self._check_inputs(features, logits, intended)
        return np.asarray(self._probabilities(self._parts[0], *inputs), dtype=np.float64)

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """The target's column for the step's features, logits and intended actions."""
        probs = self.probabilities(step_out.features, step_out.logits, context.intended)
        return np.ascontiguousarray(probs[:, self.target_index])


class RiskEpinetEstimator(_RiskBase):
    """The mean over M indices of the epinet variant's probability of the target mistake.

    Each env's step uses the index set `hash(seed, episode seed, t) % index_bank_size` of a
    bank drawn once from the seed, so a score depends only on its episode and step.
    """

    name = "risk_epinet"

    def __init__(self, params: RiskParams, config: RiskConfig | None = None):
        super().__init__(params, config)
        self._bank = IndexBank(self.config, params.config.index_dim)

    def index_logits(
        self,
        features: np.ndarray,
        logits: np.ndarray,
        intended: np.ndarray,
        index_sets: np.ndarray | None = None,
    ) -> np.ndarray:
        """float32 [M, B, T]: logit(x, z) of row b with the bank's set `index_sets[b]` (0)."""
        inputs = self._check_inputs(features, logits, intended)
        z = self._bank.indices(features.shape[0], index_sets)
        return np.asarray(self._predict(self._parts, *inputs, z))

    def index_sets(self, context: StepContext) -> np.ndarray:
        """int64 [B]: the bank set each env's step uses."""
        return self._bank.index_sets(context)

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """The mean target probability over each step's index set."""
        out = self.index_logits(
            step_out.features, step_out.logits, context.intended, self.index_sets(context)
        )
        probs = 1.0 / (1.0 + np.exp(-out[..., self.target_index].astype(np.float64)))
        return probs.mean(axis=0)
