"""The epinet (paper 3.5): Haiku network, MSE fit on the base policy's entropy, scoring."""

from estimators.epinet.config import (
    EpinetConfig,
    EpinetNetworkConfig,
    EpinetStageConfig,
    EpinetTrainConfig,
)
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
    encode_params,
    load_params,
)
from estimators.epinet.train import FitResult, evaluate_loss, fit

__all__ = [
    "FORMAT_VERSION",
    "EpinetConfig",
    "EpinetEstimator",
    "EpinetNetworkConfig",
    "EpinetParams",
    "EpinetStageConfig",
    "EpinetTrainConfig",
    "FitResult",
    "ParamsFileError",
    "draw_index_bank",
    "encode_params",
    "evaluate_loss",
    "fit",
    "init_params",
    "initial_params",
    "load_params",
    "make_epinet",
    "predict",
]
