"""Stage-2 fits: those the methods declare (`MethodSpec.fit`, built-in and plugin alike), and the
`FitJob` a fit runs with, its data (`core.estimator_data.StudyFitData`) included.

A `FitSpec` (`estimators.spec`) names the parameter file a fit writes per acting agent, its config
section, its seed field and the other study sections its data depends on; the study derives its
config sections, seed ranges, file names, invalidation and artefact mapping from these specs.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from agents.policy import Policy
from core.estimator_data import StudyFitData
from core.rollout import LoopConfig
from envs.spec import EnvSpec
from estimators import FitJob, FitSpec, method_spec
from estimators.registry import declared_fits


def fit_specs() -> dict[str, FitSpec]:
    """Every fit (the built-ins', then plugins'), by name."""
    return declared_fits()


def fits_of(methods: list[str] | tuple[str, ...]) -> list[str]:
    """The fits the given methods read, in declaration order."""
    wanted = {method_spec(m).fit_name for m in methods} - {None}
    return [name for name in fit_specs() if name in wanted]


def fit_job(
    agent: str,
    policy: Policy,
    out_path: Path,
    config: Any,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> FitJob:
    """One fit of `agent`, its data on its own seeds; the help rows go to `<fit folder>/help/`."""
    rows = out_path.parent / "help"
    data = StudyFitData(policy, loop, env_spec, first_seed, out_path, agent, rows)
    return FitJob(agent, policy, out_path, config, first_seed, loop, env_spec, data)
