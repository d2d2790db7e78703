"""Uncertainty estimators: one score per environment per step, higher means more uncertain.

Build one by name: `build_estimator("ensemble", {"batched": True}, StageOutputs(...))`.
"""

from estimators.base import (
    ArtifactError,
    BaseEstimator,
    Estimator,
    EstimatorConfig,
    EstimatorError,
    StageOutputs,
    UnknownMethodError,
)
from estimators.ensemble import (
    EnsembleConfig,
    EnsembleEstimator,
    StackedMembers,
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
    make_config,
    method_spec,
    register,
)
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
    "MethodSpec",
    "RandomConfig",
    "RandomEstimator",
    "StackedMembers",
    "StageOutputs",
    "UnknownMethodError",
    "build_estimator",
    "ensemble_score",
    "known_methods",
    "log_softmax",
    "logit_variance",
    "make_config",
    "method_spec",
    "register",
]
