"""The risk methods and their fit, declared once (as a plugin declares its own)."""

from __future__ import annotations

from estimators.risk.config import RiskConfig, RiskHazardConfig, RiskStageConfig
from estimators.risk.estimator import RiskEpinetEstimator, RiskEstimator
from estimators.risk.stage import run_risk
from estimators.spec import FitSpec, MethodSpec

RISK_FIT = FitSpec(
    "risk",
    RiskStageConfig,
    run_risk,
    first_seed=200_000,
    reads=("evaluation",),
    summary="the learned risk estimator (`risk*`)",
)
METHODS = (
    MethodSpec(
        "risk",
        RiskConfig,
        RiskEstimator.from_stage_outputs,
        label="Learned risk",
        fit=RISK_FIT,
        reads_intended=True,
        summary="a classifier's probability that the intended action is a mistake",
    ),
    MethodSpec(
        "risk_epinet",
        RiskConfig,
        RiskEpinetEstimator.from_stage_outputs,
        label="Learned risk + epinet",
        fit=RISK_FIT,
        reads_intended=True,
        summary="that probability averaged over M indices of an epinet on the classifier",
    ),
    MethodSpec(
        "risk_hazard",
        RiskHazardConfig,
        RiskEstimator.from_stage_outputs,
        label="Learned risk (hazard within k)",
        fit=RISK_FIT,
        reads_intended=True,
        summary="the classifier's probability that the episode ends in a hazard within k steps",
    ),
)
