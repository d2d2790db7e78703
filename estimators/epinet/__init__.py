"""The epinet (paper 3.5): Haiku network, MSE fit on the base policy's entropy, scoring."""

from estimators.epinet.config import (
    EpinetConfig,
    EpinetNetworkConfig,
    EpinetTrainConfig,
    RolloutConfig,
)
from estimators.epinet.data import RolloutData, collect_rollout
from estimators.epinet.estimator import EpinetEstimator, draw_index_bank
from estimators.epinet.network import (
    EpinetParams,
    init_params,
    initial_params,
    make_epinet,
    predict,
)
from estimators.epinet.params_io import (
    FORMAT_VERSION,
    ParamsFileError,
    load_params,
    save_params,
)
from estimators.epinet.stage import train_epinet
from estimators.epinet.train import FitResult, evaluate_loss, fit

__all__ = [
    "FORMAT_VERSION",
    "EpinetConfig",
    "EpinetEstimator",
    "EpinetNetworkConfig",
    "EpinetParams",
    "EpinetTrainConfig",
    "FitResult",
    "ParamsFileError",
    "RolloutConfig",
    "RolloutData",
    "collect_rollout",
    "draw_index_bank",
    "evaluate_loss",
    "fit",
    "init_params",
    "initial_params",
    "load_params",
    "make_epinet",
    "predict",
    "save_params",
    "train_epinet",
]
