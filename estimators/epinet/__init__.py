"""The epinet: Haiku network, MSE fit on the base policy's entropy, and scoring.

Defaults are the paper's (3.5); the `*Ref*` configs (`EpinetRefStageConfig`, `EpinetRefConfig`,
`EpinetMeanConfig`) follow DeepMind's ENN reference library: both epinets on h, indices shared
per batch, the prior scaled to the targets, and a 32-index std or mean.
"""

from estimators.epinet.config import (
    EpinetConfig,
    EpinetMeanConfig,
    EpinetNetworkConfig,
    EpinetRefConfig,
    EpinetRefStageConfig,
    EpinetStageConfig,
    EpinetTrainConfig,
)
from estimators.epinet.estimator import EpinetEstimator, default_name
from estimators.epinet.network import (
    EPINET_NPZ,
    EpinetParams,
    ParamsFileError,
    index_mean,
    index_std,
    init_params,
    initial_params,
    make_epinet,
    predict,
)
from estimators.epinet.train import (
    FitResult,
    draw_train_indices,
    evaluate_loss,
    fit,
    match_prior_scale,
)
from estimators.index_bank import draw_index_bank

# The file's bytes (publish them with `FitData.publish`), and the checked reading of a file.
encode_params, load_params = EPINET_NPZ.encode_params, EPINET_NPZ.load_params

__all__ = [
    "EPINET_NPZ",
    "EpinetConfig",
    "EpinetEstimator",
    "EpinetMeanConfig",
    "EpinetNetworkConfig",
    "EpinetParams",
    "EpinetRefConfig",
    "EpinetRefStageConfig",
    "EpinetStageConfig",
    "EpinetTrainConfig",
    "FitResult",
    "ParamsFileError",
    "default_name",
    "draw_index_bank",
    "draw_train_indices",
    "encode_params",
    "evaluate_loss",
    "fit",
    "index_mean",
    "index_std",
    "init_params",
    "initial_params",
    "load_params",
    "make_epinet",
    "match_prior_scale",
    "predict",
]
