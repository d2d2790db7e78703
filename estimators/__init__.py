"""Uncertainty estimators: one score per environment per step, higher means more uncertain.

Build one by name: `build_estimator("ensemble", {"batched": True}, StageOutputs(...))`; score
with `estimator.score(obs, step_out, StepContext(...))` (the rollout loop in `core` does).
"""

from estimators.base import (
    ArtifactError,
    BaseEstimator,
    Estimator,
    EstimatorConfig,
    EstimatorError,
    FitJob,
    FitSpec,
    PluginError,
    StageOutputs,
    StepContext,
    UnknownMethodError,
    per_step_uniforms,
)
from estimators.ensemble import (
    EnsembleConfig,
    EnsembleEstimator,
    ensemble_score,
    log_softmax,
    logit_variance,
)
from estimators.epinet import EpinetConfig, EpinetEstimator
from estimators.registry import (
    REGISTRY,
    MethodSpec,
    build_estimator,
    known_methods,
    load_plugins,
    make_config,
    method_spec,
    methods,
    plugin_fits,
    register,
)
from estimators.risk import RiskConfig, RiskEpinetEstimator, RiskEstimator
from estimators.simple import EntropyConfig, EntropyEstimator, RandomConfig, RandomEstimator

__all__ = [
    "REGISTRY",
    "ArtifactError",
    "BaseEstimator",
    "EnsembleConfig",
    "EnsembleEstimator",
    "EntropyConfig",
    "EntropyEstimator",
    "EpinetConfig",
    "EpinetEstimator",
    "Estimator",
    "EstimatorConfig",
    "EstimatorError",
    "FitJob",
    "FitSpec",
    "MethodSpec",
    "PluginError",
    "RandomConfig",
    "RandomEstimator",
    "RiskConfig",
    "RiskEpinetEstimator",
    "RiskEstimator",
    "StageOutputs",
    "StepContext",
    "UnknownMethodError",
    "build_estimator",
    "ensemble_score",
    "known_methods",
    "load_plugins",
    "log_softmax",
    "logit_variance",
    "make_config",
    "method_spec",
    "methods",
    "per_step_uniforms",
    "plugin_fits",
    "register",
]
