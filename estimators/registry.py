"""Methods by name, so that a study config can list them: `methods: [random, ensemble, ...]`.

Each method is declared once, as a `MethodSpec`: its config class, its builder, its label, what
it reads (the ensemble members, a stage-2 fit, the agent's intended action). The built-in ones
are declared below; other installed packages add theirs through the `hilq.methods` entry point
group (an entry point names a `MethodSpec` or a sequence of them), loaded on the first lookup in
every process, Ray workers included, so that nothing depends on a `register()` having run. The
loading is `envs.plugins`'s, as for the envs: a broken entry point is left out and raises
`PluginError` naming it, once; a plugin module that looks a method up while it is imported
(e.g. `method_spec("entropy")`, to reuse a built-in's config) does not wait for the loading it
is part of: it sees the built-ins and the methods registered before it.

`build_estimator(name, config, outputs)` validates the config (a mapping from YAML, an instance
of the method's config class, or `None` for the defaults) and builds the estimator from the
study's artefacts. An unknown name raises `UnknownMethodError` listing the known ones.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

from envs.plugins import EntryPointGroup
from estimators.base import (
    LEGACY_PARAMS,
    ArtifactError,
    Estimator,
    EstimatorConfig,
    EstimatorError,
    PluginError,
    StageOutputs,
    UnknownMethodError,
)
from estimators.ensemble import EnsembleConfig, EnsembleEstimator
from estimators.epinet.spec import METHODS as EPINET_METHODS
from estimators.help_value.spec import METHODS as HELP_VALUE_METHODS
from estimators.risk.spec import METHODS as RISK_METHODS
from estimators.simple import EntropyConfig, EntropyEstimator, RandomConfig, RandomEstimator
from estimators.spec import FitSpec, MethodSpec

ENTRY_POINT_GROUP = "hilq.methods"


REGISTRY: dict[str, MethodSpec] = {}
ORIGINS: dict[str, str] = {}  # a plugin method's name -> "<distribution> (<entry point>)"
_PLUGINS = EntryPointGroup(ENTRY_POINT_GROUP, MethodSpec, PluginError)


def register(spec: MethodSpec) -> MethodSpec:
    """Add a method; a name already taken raises."""
    with _PLUGINS.lock:
        if spec.name in REGISTRY:
            raise EstimatorError(f"estimator method {spec.name!r} is already registered")
        REGISTRY[spec.name] = spec
    return spec


def _add_plugin(spec: MethodSpec, origin: str) -> None:
    """Register one method of a `hilq.methods` entry point."""
    if spec.name in REGISTRY:
        raise PluginError(f"declares {spec.name!r}, a name already taken")
    register(spec)
    ORIGINS[spec.name] = origin


def load_plugins() -> None:
    """Register the methods of the `hilq.methods` entry points (once per process; see
    `envs.plugins` for what a failure or a re-entrant lookup does)."""
    _PLUGINS.load(_add_plugin)


def methods() -> dict[str, MethodSpec]:
    """Every method (built-in and from plugins) by name."""
    load_plugins()
    return REGISTRY


def known_methods() -> tuple[str, ...]:
    """The registered names, sorted."""
    return tuple(sorted(methods()))


def method_spec(name: str) -> MethodSpec:
    """The spec of `name`, or `UnknownMethodError` listing the known names."""
    try:
        return methods()[name]
    except (KeyError, TypeError):
        known = ", ".join(known_methods())
        loading = " (the hilq.methods plugins are still loading)" if _PLUGINS.loading else ""
        raise UnknownMethodError(
            f"unknown estimator method {name!r}{loading}; known: {known}"
        ) from None


def declared_fits() -> dict[str, FitSpec]:
    """Every fit that a method declares with a `FitSpec` (built-ins first, then plugins'), by
    name, in declaration order; two different specs of one name raise."""
    fits: dict[str, FitSpec] = {}
    for spec in methods().values():
        if isinstance(spec.fit, FitSpec):
            if fits.setdefault(spec.fit.name, spec.fit) is not spec.fit:
                raise EstimatorError(f"two different fits are named {spec.fit.name!r}")
    return fits


def plugin_fits() -> dict[str, FitSpec]:
    """The fits that plugin methods declare, by name."""
    return {
        spec.fit.name: spec.fit
        for name, spec in methods().items()
        if name in ORIGINS and isinstance(spec.fit, FitSpec)
    }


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
    if spec.uses_members and not outputs.member_checkpoints:
        raise ArtifactError(f"method {name!r} needs StageOutputs.member_checkpoints, not set")
    fit = spec.fit_name
    if fit is not None and outputs.param_file(fit) is None:
        legacy = {v: k for k, v in LEGACY_PARAMS.items()}.get(fit, f"params[{fit!r}]")
        raise ArtifactError(f"method {name!r} needs StageOutputs.{legacy}, which is not set")
    return spec.build(cfg, outputs)


register(
    MethodSpec(
        "random",
        RandomConfig,
        RandomEstimator.from_stage_outputs,
        label="Random",
        summary="uniform [0, 1) scores (paper 4.3)",
    )
)
register(
    MethodSpec(
        "entropy",
        EntropyConfig,
        EntropyEstimator.from_stage_outputs,
        label="Policy entropy",
        summary="the base policy's action entropy",
    )
)


def _ensemble(name: str, space: str, label: str, summary: str) -> MethodSpec:
    """An ensemble method: the variance of the members' outputs in `space`."""
    build = functools.partial(EnsembleEstimator.from_stage_outputs, space=space)
    return MethodSpec(name, EnsembleConfig, build, label, uses_members=True, summary=summary)


register(
    _ensemble("ensemble", "logits", "Deep ensemble", "variance of K members' logits (paper eq. 3)")
)
register(
    _ensemble(
        "ensemble_logprob",
        "logprob",
        "Ensemble (log-softmax)",
        "variance of K members' log-softmax outputs",
    )
)

# A method with a fit is one package, shaped as a plugin is: its `spec` declares its methods.
for package_methods in (EPINET_METHODS, RISK_METHODS, HELP_VALUE_METHODS):
    for spec in package_methods:
        register(spec)
