"""The `Estimator` interface, the study artefacts estimators are built from, and input checks.

An estimator scores, once per step and per environment, how uncertain the base policy is about
its next action: higher means more uncertain. The evaluation loop calls `reset(B)` once, then at
every step `score(obs, step_out)` with the observations the base policy just read and the
`StepOut` it returned; `reset_envs(mask)` restarts the per-environment state (an ensemble's GRU
states) of the environments that the loop refills with a new episode.

Determinism contract: after `reset(B)`, the scores are a pure function of the method's config,
its artefacts and the inputs passed since (random draws restart from the config's seed).
"""

from __future__ import annotations

import abc
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from agents import StepOut
from agents.network import NetworkConfig

DEFAULT_OBS_SHAPE: tuple[int, int, int] = NetworkConfig().obs_shape


class EstimatorError(ValueError):
    """An estimator was misconfigured, misused, or given inputs of the wrong shape or dtype."""


class UnknownMethodError(EstimatorError):
    """A method name is not in the registry."""


class ArtifactError(EstimatorError):
    """A study artefact that a method needs is missing or unreadable."""


@dataclass(frozen=True)
class StageOutputs:
    """Paths to the study artefacts that estimators are built from (stages 1 and 2)."""

    member_checkpoints: tuple[Path, ...] = ()  # the ensemble members' RLlib checkpoints
    epinet_params: Path | None = None  # the epinet's `.npz` parameter file

    def __post_init__(self) -> None:
        members = tuple(Path(p) for p in self.member_checkpoints)
        object.__setattr__(self, "member_checkpoints", members)
        if self.epinet_params is not None:
            object.__setattr__(self, "epinet_params", Path(self.epinet_params))


@runtime_checkable
class Estimator(Protocol):
    """Scores one step per environment; higher means more uncertain."""

    @property
    def name(self) -> str:
        """The registry name of the method (e.g. `"ensemble"`)."""
        ...

    def reset(self, batch_size: int) -> None:
        """Start a run over `batch_size` environments: all per-env state back to its start."""
        ...

    def reset_envs(self, mask: np.ndarray) -> None:
        """Restart the per-env state of the environments where the bool `mask` [B] is true."""
        ...

    def score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """float64 [B] scores for uint8 obs [B, 5, 5, 3] and the base policy's `StepOut`."""
        ...


@dataclass(frozen=True)
class EstimatorConfig:
    """Base of the per-method configs: frozen, and built from plain dicts with strict keys."""

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> Self:
        """Build from a plain (YAML/JSON) mapping; unknown keys or wrong types raise."""
        data = dict(data or {})
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise EstimatorError(
                f"{cls.__name__}: unknown keys {unknown}; known: {sorted(known) or 'none'}"
            )
        kwargs = {}
        for key, value in data.items():
            kwargs[key] = _coerce(cls.__name__, key, known[key].type, value)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/YAML-friendly copy."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.asdict().items()}

    def asdict(self) -> dict[str, Any]:
        """The fields as a dict (tuples kept)."""
        return dataclasses.asdict(self)


def _coerce(owner: str, key: str, annotation: Any, value: Any) -> Any:
    """Check a config value against its field's annotation (a string under postponed hints)."""
    ann = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", "")
    if ann == "bool":
        if not isinstance(value, bool):
            raise EstimatorError(f"{owner}.{key} must be a bool, got {value!r}")
    elif ann == "int":
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise EstimatorError(f"{owner}.{key} must be an int, got {value!r}")
        value = int(value)
    elif ann == "float":
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise EstimatorError(f"{owner}.{key} must be a number, got {value!r}")
        value = float(value)
    elif ann.startswith("tuple"):
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise EstimatorError(f"{owner}.{key} must be a list, got {value!r}")
        value = tuple(value)
    elif ann == "str" and not isinstance(value, str):
        raise EstimatorError(f"{owner}.{key} must be a string, got {value!r}")
    return value


def check_positive_int(owner: str, key: str, value: Any) -> None:
    """Raise unless `value` is an int >= 1 (bools rejected)."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise EstimatorError(f"{owner}.{key} must be a positive int, got {value!r}")


def check_finite_positive(owner: str, key: str, value: Any) -> None:
    """Raise unless `value` is a finite number > 0."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
        raise EstimatorError(f"{owner}.{key} must be a positive number, got {value!r}")
    if not math.isfinite(value):
        raise EstimatorError(f"{owner}.{key} must be finite, got {value!r}")


def check_mask(mask: Any, batch_size: int) -> np.ndarray:
    """A bool [B] array, or a clear error."""
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
        got = mask.dtype if isinstance(mask, np.ndarray) else type(mask).__name__
        raise EstimatorError(f"mask must be a numpy bool array [{batch_size}], got {got}")
    if mask.shape != (batch_size,):
        raise EstimatorError(f"mask must have shape ({batch_size},), got {mask.shape}")
    return mask


def check_step_inputs(
    obs: Any,
    step_out: Any,
    batch_size: int,
    obs_shape: tuple[int, ...] = DEFAULT_OBS_SHAPE,
    feature_dim: int | None = None,
) -> None:
    """Raise a clear `EstimatorError` unless obs and step_out fit a batch of `batch_size`."""
    if not isinstance(obs, np.ndarray):
        raise EstimatorError(f"obs must be a numpy array, got {type(obs).__name__}")
    if obs.dtype != np.uint8:
        raise EstimatorError(f"obs must be uint8 (the env's encoding), got {obs.dtype}")
    if obs.shape != (batch_size, *obs_shape):
        raise EstimatorError(
            f"obs must have shape {(batch_size, *obs_shape)} (batch from reset), got {obs.shape}"
        )
    if not isinstance(step_out, StepOut):
        raise EstimatorError(f"step_out must be an agents.StepOut, got {type(step_out).__name__}")
    for field, arr, rank in (("logits", step_out.logits, 2), ("features", step_out.features, 2)):
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float32:
            got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
            raise EstimatorError(f"step_out.{field} must be a float32 numpy array, got {got}")
        if arr.ndim != rank or arr.shape[0] != batch_size:
            raise EstimatorError(
                f"step_out.{field} must have shape ({batch_size}, ...), got {arr.shape}"
            )
    if feature_dim is not None and step_out.features.shape[1] != feature_dim:
        raise EstimatorError(
            f"step_out.features must have shape ({batch_size}, {feature_dim}), "
            f"got {step_out.features.shape}"
        )


class BaseEstimator(abc.ABC):
    """Shared bookkeeping: the batch size fixed by `reset`, and input checks before scoring."""

    name: str = ""
    obs_shape: tuple[int, ...] = DEFAULT_OBS_SHAPE
    feature_dim: int | None = None

    def __init__(self) -> None:
        self._batch_size: int | None = None

    @property
    def batch_size(self) -> int | None:
        """The batch size of the current run (`None` before `reset`)."""
        return self._batch_size

    def reset(self, batch_size: int) -> None:
        """Start a run over `batch_size` environments: all per-env state back to its start."""
        check_positive_int(type(self).__name__, "reset(batch_size)", batch_size)
        self._batch_size = batch_size
        self._reset(batch_size)

    def reset_envs(self, mask: np.ndarray) -> None:
        """Restart the per-env state of the environments where the bool `mask` [B] is true."""
        self._reset_envs(check_mask(mask, self._require_batch()))

    def score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """float64 [B] scores for uint8 obs [B, 5, 5, 3] and the base policy's `StepOut`."""
        batch = self._require_batch()
        check_step_inputs(obs, step_out, batch, self.obs_shape, self.feature_dim)
        scores = self._score(obs, step_out)
        assert scores.shape == (batch,) and scores.dtype == np.float64, scores
        return scores

    def _require_batch(self) -> int:
        """The run's batch size, or a clear error when `reset` was not called."""
        if self._batch_size is None:
            raise EstimatorError(f"{self.name}: call reset(batch_size) before scoring")
        return self._batch_size

    @abc.abstractmethod
    def _reset(self, batch_size: int) -> None:
        """Method-specific part of `reset`."""

    def _reset_envs(self, mask: np.ndarray) -> None:
        """Method-specific part of `reset_envs` (stateless methods have none)."""
        del mask

    @abc.abstractmethod
    def _score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """Method-specific scores, inputs already checked."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, batch_size={self._batch_size})"
