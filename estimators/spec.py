"""How a method is declared: its `MethodSpec`, its optional stage-2 `FitSpec`, and the `FitJob`
the fit's run gets (its data through `FitJob.data`, `estimators.fit_data.FitData`).

A built-in method with a fit is one package `estimators/<name>/` whose `spec` module declares
these, exactly as a plugin's module does (`docs/plugins/methods.md`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from agents import Policy
from estimators.base import Estimator, EstimatorConfig, EstimatorError, StageOutputs
from estimators.fit_data import FitData


@dataclass(frozen=True)
class FitJob:
    """One fit of one acting agent: what a `FitSpec.run` gets."""

    agent: str  # the acting agent's name
    policy: Policy  # its frozen policy
    out_path: Path  # where to publish the parameter file (atomically)
    config: Any  # the fit's validated config section
    first_seed: int  # the first episode seed of its data
    loop: Any  # the study's evaluation loop (`core.rollout.LoopConfig`): expert, hand-over
    env_spec: Any  # the study's env (`envs.spec.EnvSpec`)
    data: FitData  # what the fit may ask for, and where it publishes (`estimators.fit_data`)


@dataclass(frozen=True)
class FitSpec:
    """A stage-2 fit, declared once: per acting agent it writes one parameter file from its own
    config section and episode seeds; methods that read it name it (`MethodSpec.fit`)."""

    name: str  # the artefact's name: a `StageOutputs.params` key and the config section
    config_type: type[BaseModel]  # the section's model; it has `data_steps` (and its own seed)
    run: Callable[[FitJob], dict[str, Any]]  # fit, publish `job.out_path`, return a summary
    seeds: str = ""  # the `seeds.<field>` of its first episode seed (default `<name>_data`)
    first_seed: int = 0  # that field's default (fits may share a field: the longest one counts)
    suffix: str = ""  # file name `<agent><suffix>` (default `.<name>.npz`)
    reads: tuple[str, ...] = ()  # other study sections its data depends on ("evaluation")
    summary: str = ""  # one line for the config's description

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", self.name):
            raise EstimatorError(f"fit name {self.name!r}: lower-case letters, digits and _")
        object.__setattr__(self, "seeds", self.seeds or f"{self.name}_data")
        object.__setattr__(self, "suffix", self.suffix or f".{self.name}.npz")
        if "data_steps" not in self.config_type.model_fields:
            raise EstimatorError(f"fit {self.name!r}: its config needs a `data_steps` field")


Builder = Callable[[Any, StageOutputs], Estimator]


@dataclass(frozen=True)
class MethodSpec:
    """A method, declared once: what the registry, the stages and the report derive from it."""

    name: str
    config_type: type[EstimatorConfig]
    build: Builder
    label: str = ""  # how the report names it (default: the name)
    fit: str | FitSpec | None = None  # the stage-2 fit it reads (a spec, or another's fit name)
    uses_members: bool = False  # it reads the ensemble members' checkpoints
    reads_intended: bool = False  # its score reads the agent's intended action (report marks it)
    summary: str = ""

    @property
    def fit_name(self) -> str | None:
        """The name of the fit it reads, if any."""
        return self.fit.name if isinstance(self.fit, FitSpec) else self.fit

    @property
    def title(self) -> str:
        """Its label, or its name."""
        return self.label or self.name
