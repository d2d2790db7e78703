"""Uncertainty estimators: one score per environment per step, higher means more uncertain.

A method is declared once, as a `MethodSpec`; one with a stage-2 fit declares a `FitSpec` whose
run reads its data through `FitJob.data` (`estimators.fit_data.FitData`). Build one by name:
`build_estimator("ensemble", {"batched": True}, StageOutputs(...))`; score with
`estimator.score(obs, step_out, StepContext(...))` (the rollout loop in `core` does).
"""

from estimators.base import (
    ArtifactError,
    BaseEstimator,
    Estimator,
    EstimatorConfig,
    EstimatorError,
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
from estimators.fit_data import AgentSteps, FitData, HindsightSteps, LoopSteps
from estimators.registry import (
    REGISTRY,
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
from estimators.spec import FitJob, FitSpec, MethodSpec

__all__ = [
    "REGISTRY",
    "AgentSteps",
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
    "FitData",
    "FitJob",
    "FitSpec",
    "HindsightSteps",
    "LoopSteps",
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
