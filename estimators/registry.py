"""Methods by name, so that a study config can list them: `methods: [random, ensemble, ...]`.

`build_estimator(name, config, outputs)` validates the config (a mapping from YAML, an instance
of the method's config class, or `None` for the defaults) and builds the estimator from the
study's artefacts. An unknown name raises `UnknownMethodError` listing the known ones.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from estimators.base import (
    ArtifactError,
    Estimator,
    EstimatorConfig,
    EstimatorError,
    StageOutputs,
    UnknownMethodError,
)
from estimators.ensemble import EnsembleConfig, EnsembleEstimator
from estimators.epinet import EpinetConfig, EpinetEstimator, EpinetMeanConfig, EpinetRefConfig
from estimators.risk import RiskConfig, RiskEpinetEstimator, RiskEstimator, RiskHazardConfig
from estimators.simple import EntropyConfig, EntropyEstimator, RandomConfig, RandomEstimator

Builder = Callable[[Any, StageOutputs], Estimator]


@dataclass(frozen=True)
class MethodSpec:
    """A registered method: its config class, its builder and the artefacts it reads."""

    name: str
    config_type: type[EstimatorConfig]
    build: Builder
    needs: tuple[str, ...] = ()  # the StageOutputs fields it reads
    summary: str = ""


REGISTRY: dict[str, MethodSpec] = {}


def register(spec: MethodSpec) -> MethodSpec:
    """Add a method; a name already taken raises."""
    if spec.name in REGISTRY:
        raise EstimatorError(f"estimator method {spec.name!r} is already registered")
    REGISTRY[spec.name] = spec
    return spec


def known_methods() -> tuple[str, ...]:
    """The registered names, sorted."""
    return tuple(sorted(REGISTRY))


def method_spec(name: str) -> MethodSpec:
    """The spec of `name`, or `UnknownMethodError` listing the known names."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        known = ", ".join(known_methods())
        raise UnknownMethodError(f"unknown estimator method {name!r}; known: {known}") from None


def make_config(name: str, config: EstimatorConfig | Mapping[str, Any] | None = None) -> Any:
    """The validated config of method `name` (from an instance, a mapping or the defaults)."""
    spec = method_spec(name)
    if config is None:
        return spec.config_type()
    if isinstance(config, spec.config_type):
        return config
    if isinstance(config, Mapping):
        return spec.config_type.from_dict(config)
    raise EstimatorError(
        f"config of {name!r} must be a {spec.config_type.__name__} or a mapping, "
        f"got {type(config).__name__}"
    )


def build_estimator(
    name: str,
    config: EstimatorConfig | Mapping[str, Any] | None = None,
    outputs: StageOutputs | None = None,
) -> Estimator:
    """Build method `name` from its config and the study's artefacts."""
    spec = method_spec(name)
    cfg = make_config(name, config)
    outputs = outputs or StageOutputs()
    for field in spec.needs:
        value = getattr(outputs, field)
        if value is None or value == ():
            raise ArtifactError(f"method {name!r} needs StageOutputs.{field}, which is not set")
    return spec.build(cfg, outputs)


register(
    MethodSpec(
        "random",
        RandomConfig,
        RandomEstimator.from_stage_outputs,
        summary="uniform [0, 1) scores (paper 4.3)",
    )
)
register(
    MethodSpec(
        "entropy",
        EntropyConfig,
        EntropyEstimator.from_stage_outputs,
        summary="the base policy's action entropy",
    )
)
register(
    MethodSpec(
        "ensemble",
        EnsembleConfig,
        lambda cfg, out: EnsembleEstimator.from_stage_outputs(cfg, out, space="logits"),
        needs=("member_checkpoints",),
        summary="variance of K members' logits (paper eq. 3)",
    )
)
register(
    MethodSpec(
        "ensemble_logprob",
        EnsembleConfig,
        lambda cfg, out: EnsembleEstimator.from_stage_outputs(cfg, out, space="logprob"),
        needs=("member_checkpoints",),
        summary="variance of K members' log-softmax outputs",
    )
)
register(
    MethodSpec(
        "epinet",
        EpinetConfig,
        EpinetEstimator.from_stage_outputs,
        needs=("epinet_params",),
        summary="std of the epinet's output over M indices (paper 3.5)",
    )
)
register(
    MethodSpec(
        "epinet_ref",
        EpinetRefConfig,
        lambda cfg, out: EpinetEstimator.from_reference_outputs(cfg, out, "epinet_ref"),
        needs=("epinet_ref_params",),
        summary="std over M = 32 indices of an epinet trained as ENN trains it",
    )
)
register(
    MethodSpec(
        "epinet_mean",
        EpinetMeanConfig,
        lambda cfg, out: EpinetEstimator.from_reference_outputs(cfg, out, "epinet_mean"),
        needs=("epinet_ref_params",),
        summary="the mean output (predicted entropy) of that reference epinet",
    )
)
register(
    MethodSpec(
        "risk",
        RiskConfig,
        RiskEstimator.from_stage_outputs,
        needs=("risk_params",),
        summary="a classifier's probability that the intended action is a mistake",
    )
)
register(
    MethodSpec(
        "risk_epinet",
        RiskConfig,
        RiskEpinetEstimator.from_stage_outputs,
        needs=("risk_params",),
        summary="that probability averaged over M indices of an epinet on the classifier",
    )
)
register(
    MethodSpec(
        "risk_hazard",
        RiskHazardConfig,
        RiskEstimator.from_stage_outputs,
        needs=("risk_params",),
        summary="the classifier's probability that the episode ends in a hazard within k steps",
    )
)
