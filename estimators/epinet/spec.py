"""The epinet methods and their fits, declared once (as a plugin declares its own)."""

from __future__ import annotations

import functools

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


def _reference(name: str, config: type[EpinetConfig], label: str, summary: str) -> MethodSpec:
    """A method on the reference epinet's file (`epinet_ref`'s fit), scored by `name`."""
    build = functools.partial(EpinetEstimator.from_reference_outputs, name=name)
    return MethodSpec(name, config, build, label, fit=EPINET_REF_FIT, summary=summary)


METHODS = (
    MethodSpec(
        "epinet",
        EpinetConfig,
        EpinetEstimator.from_stage_outputs,
        label="Epinet",
        fit=EPINET_FIT,
        summary="std of the epinet's output over M indices (paper 3.5)",
    ),
    _reference("epinet_ref", EpinetRefConfig, "Epinet (ENN reference, std)",
               "std over M = 32 indices of an epinet trained as ENN trains it"),
    _reference("epinet_mean", EpinetMeanConfig, "Epinet (ENN reference, mean)",
               "the mean output (predicted entropy) of that reference epinet"),
)  # fmt: skip
