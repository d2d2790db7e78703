"""The risk estimator: a classifier of the frozen agent's mistakes, with an epinet on top."""

from estimators.index_bank import draw_index_bank
from estimators.ranking import auroc, average_precision
from estimators.risk.config import (
    RiskConfig,
    RiskHazardConfig,
    RiskNetworkConfig,
    RiskStageConfig,
    RiskTrainConfig,
)
from estimators.risk.data import TARGETS, RiskData, Target
from estimators.risk.estimator import RiskEpinetEstimator, RiskEstimator
from estimators.risk.network import (
    RISK_NPZ,
    RiskParams,
    RiskParamsFileError,
    init_params,
    initial_params,
    make_risk_network,
    predict,
)
from estimators.risk.train import RiskFitResult, fit_risk

encode_risk_params, load_risk_params = RISK_NPZ.encode_params, RISK_NPZ.load_params  # as epinet's

__all__ = [
    "RISK_NPZ",
    "TARGETS",
    "RiskConfig",
    "RiskData",
    "RiskEpinetEstimator",
    "RiskEstimator",
    "RiskFitResult",
    "RiskHazardConfig",
    "RiskNetworkConfig",
    "RiskParams",
    "RiskParamsFileError",
    "RiskStageConfig",
    "RiskTrainConfig",
    "Target",
    "auroc",
    "average_precision",
    "draw_index_bank",
    "encode_risk_params",
    "fit_risk",
    "init_params",
    "initial_params",
    "load_risk_params",
    "make_risk_network",
    "predict",
]
