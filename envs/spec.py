"""The one description every HazardGrid env is built from: the env's constructor kwargs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from envs.hazard_grid import HazardGridEnv


@dataclass(frozen=True)
class EnvSpec:
    """HazardGridEnv kwargs, hashable and JSON-able: training, evaluation and data share it."""

    kwargs: tuple[tuple[str, Any], ...] = ()

    @classmethod
    def of(cls, kwargs: Mapping[str, Any] | None = None, **overrides: Any) -> EnvSpec:
        """A spec from a kwargs mapping (e.g. a study's `train.env_kwargs`) plus overrides."""
        merged = {**dict(kwargs or {}), **overrides}
        return cls(tuple(sorted((k, _frozen(v)) for k, v in merged.items())))

    def to_dict(self) -> dict[str, Any]:
        """The kwargs as a plain dict."""
        return dict(self.kwargs)

    def make(self) -> HazardGridEnv:
        """A new env (unwrapped: the loop and the oracles read its full state)."""
        return HazardGridEnv(**self.to_dict())


def _frozen(value: Any) -> Any:
    """Lists (from YAML) as tuples, so that the spec stays hashable."""
    return tuple(_frozen(v) for v in value) if isinstance(value, list | tuple) else value
