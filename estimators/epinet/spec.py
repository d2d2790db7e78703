"""The epinet methods and their fits, declared once (as a plugin declares its own)."""

from __future__ import annotations

from estimators.epinet.config import (
    EpinetConfig,
    EpinetMeanConfig,
    EpinetRefConfig,
    EpinetRefStageConfig,
    EpinetStageConfig,
)
from estimators.epinet.estimator import EpinetEstimator
from estimators.epinet.stage import run_epinet
from estimators.spec import FitSpec, MethodSpec

EPINET_FIT = FitSpec(
    "epinet",
    EpinetStageConfig,
    run_epinet,
    seeds="epinet_data",
    first_seed=100_000,
    suffix=".npz",
    summary="the epinet stage",
)
EPINET_REF_FIT = FitSpec(
    "epinet_ref",
    EpinetRefStageConfig,
    run_epinet,
    seeds="epinet_data",
    first_seed=100_000,
    suffix=".reference.npz",
    summary="the epinet of `epinet_ref` / `epinet_mean`, trained as ENN trains it",
)
METHODS = (
    MethodSpec(
        "epinet",
        EpinetConfig,
        EpinetEstimator.from_stage_outputs,
        label="Epinet",
        fit=EPINET_FIT,
        summary="std of the epinet's output over M indices (paper 3.5)",
    ),
    MethodSpec(
        "epinet_ref",
        EpinetRefConfig,
        lambda cfg, out: EpinetEstimator.from_reference_outputs(cfg, out, "epinet_ref"),
        label="Epinet (ENN reference, std)",
        fit=EPINET_REF_FIT,
        summary="std over M = 32 indices of an epinet trained as ENN trains it",
    ),
    MethodSpec(
        "epinet_mean",
        EpinetMeanConfig,
        lambda cfg, out: EpinetEstimator.from_reference_outputs(cfg, out, "epinet_mean"),
        label="Epinet (ENN reference, mean)",
        fit=EPINET_REF_FIT,
        summary="the mean output (predicted entropy) of that reference epinet",
    ),
)
