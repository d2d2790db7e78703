"""The `Estimator` interface, the study artefacts estimators are built from, and input checks.

An estimator scores, once per step and per environment, how uncertain the base policy is about
its next action: higher means more uncertain. The rollout loop (`core.rollout`) calls
`reset(B)` once, then at every step `score(obs, step_out, context)` with the observations the
base policy just read, the `StepOut` it returned and a `StepContext` (each env's episode seed,
step t and the agent's intended action); `reset_envs(mask)` restarts the per-environment state
(an ensemble's GRU states) of the environments the loop refills or hands back after the expert.

Determinism contract: the scores are a pure function of the method's config, its artefacts and
the inputs passed since `reset`; any random draw derives from (config seed, episode seed, t)
(`per_step_uniforms`), so an episode's scores do not depend on the batch or on the shard.
"""

from __future__ import annotations

import abc
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator

from agents import StepOut
from agents.network import NetworkConfig


class EstimatorError(ValueError):
    """An estimator was misconfigured, misused, or given inputs of the wrong shape or dtype."""


class UnknownMethodError(EstimatorError):
    """A method name is not in the registry."""


class PluginError(EstimatorError):
    """An installed `hilq.methods` entry point that does not load or declares no method."""


class ArtifactError(EstimatorError):
    """A study artefact that a method needs is missing or unreadable."""


# The built-in fits' names and the keyword each one had before fits were declared (tests and
# old callers still pass `StageOutputs(epinet_params=...)`).
LEGACY_PARAMS = {
    "epinet_params": "epinet",
    "epinet_ref_params": "epinet_ref",
    "risk_params": "risk",
}


class StageOutputs:
    """Paths to the study artefacts that estimators are built from: the ensemble members'
    checkpoints (stage 1) and, per fit name, the acting agent's fitted parameter file (stage 2)."""

    __slots__ = ("member_checkpoints", "params")
    member_checkpoints: tuple[Path, ...]
    params: Mapping[str, Path]

    def __init__(
        self,
        member_checkpoints: Sequence[str | Path] = (),
        params: Mapping[str, str | Path] | None = None,
        **legacy: str | Path | None,
    ) -> None:
        unknown = sorted(set(legacy) - set(LEGACY_PARAMS))
        if unknown:
            raise TypeError(f"StageOutputs got unexpected keyword arguments {unknown}")
        files = {k: Path(v) for k, v in (params or {}).items()}
        files |= {LEGACY_PARAMS[k]: Path(v) for k, v in legacy.items() if v is not None}
        object.__setattr__(self, "member_checkpoints", tuple(Path(p) for p in member_checkpoints))
        object.__setattr__(self, "params", types.MappingProxyType(files))

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(f"StageOutputs is frozen (tried to set {name})")

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, StageOutputs):
            return NotImplemented
        return (self.member_checkpoints, dict(self.params)) == (
            other.member_checkpoints,
            dict(other.params),
        )

    def __hash__(self) -> int:
        return hash((self.member_checkpoints, tuple(sorted(self.params.items()))))

    def __repr__(self) -> str:
        return f"StageOutputs({self.member_checkpoints}, {dict(self.params)})"

    def __reduce__(self) -> tuple[Any, ...]:
        return (StageOutputs, (self.member_checkpoints, dict(self.params)))

    def param_file(self, fit: str) -> Path | None:
        """The parameter file of fit `fit`, or None."""
        return self.params.get(fit)

    @property
    def epinet_params(self) -> Path | None:
        """The epinet's `.npz` parameter file."""
        return self.params.get("epinet")

    @property
    def epinet_ref_params(self) -> Path | None:
        """The reference epinet's `.npz` parameter file."""
        return self.params.get("epinet_ref")

    @property
    def risk_params(self) -> Path | None:
        """The risk network's `.npz` parameter file."""
        return self.params.get("risk")


@dataclass(frozen=True)
class StepContext:
    """Per environment of the batch: where in which episode the step is, and what the agent
    intends to do."""

    episode_seed: np.ndarray  # int64 [B]
    t: np.ndarray  # int64 [B]: the step within the episode
    intended: np.ndarray  # int64 [B]: the agent's intended action

    @classmethod
    def first_steps(cls, seeds: np.ndarray, intended: np.ndarray | None = None) -> StepContext:
        """Step 0 of episodes `seeds` (intended actions default to 0)."""
        seeds = np.asarray(seeds, dtype=np.int64)
        actions = np.zeros_like(seeds) if intended is None else np.asarray(intended, np.int64)
        return cls(seeds, np.zeros_like(seeds), actions)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _splitmix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finaliser: a bijective, well-mixed hash of uint64 values."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def per_step_hash(seed: int, context: StepContext) -> np.ndarray:
    """uint64 [B]: a hash of (config seed, episode seed, t), the root of per-step randomness."""
    with np.errstate(over="ignore"):
        x = _splitmix64(np.full(context.t.shape, seed, np.uint64) + _GOLDEN)
        x = _splitmix64(x ^ context.episode_seed.astype(np.uint64))
        return _splitmix64(x ^ context.t.astype(np.uint64))


def per_step_uniforms(seed: int, context: StepContext) -> np.ndarray:
    """float64 [B] uniforms in [0, 1), one per (config seed, episode seed, t)."""
    return (per_step_hash(seed, context) >> np.uint64(11)).astype(np.float64) * 2.0**-53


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

    def score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """float64 [B] scores for uint8 obs [B, view, view, 3], the base policy's `StepOut` and the
        step's context."""
        ...


class Resumable(Protocol):
    """An estimator whose per-env state can be read and put back, so that an episode can be
    continued from any step (`core.replay`'s shared prefixes). `BaseEstimator` implements it;
    a method with per-env state (one that overrides `_reset_envs`) must override all three."""

    def env_states(self) -> Any:
        """Every env's per-episode state now, as a value later steps do not change (or None)."""
        ...

    def env_state(self, states: Any, b: int) -> Any:
        """Env `b`'s part of `states` (from `env_states`)."""
        ...

    def set_env_state(self, b: int, state: Any) -> None:
        """Put env `b` back in `state` (from `env_state`)."""
        ...


def resumable(estimator: object) -> bool:
    """Whether an episode scored by `estimator` can be continued from a mid-episode state:
    its per-env state round-trips (`Resumable`), or it keeps none."""
    if not isinstance(estimator, BaseEstimator):
        return False
    kind = type(estimator)
    keeps_state = kind._reset_envs is not BaseEstimator._reset_envs
    names = ("env_states", "env_state", "set_env_state")
    overrides = all(getattr(kind, n) is not getattr(BaseEstimator, n) for n in names)
    return overrides or not keeps_state


class EstimatorConfig(BaseModel):
    """Base of the per-method configs: frozen pydantic models with strict keys and types."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    @field_validator("*", mode="before")
    @classmethod
    def _lists_as_tuples(cls, value: Any) -> Any:
        """YAML gives lists where the configs hold (hashable) tuples."""
        return tuple(value) if isinstance(value, list) else value

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | None) -> Self:
        """Build from a plain (YAML/JSON) mapping; unknown keys or wrong types raise."""
        try:
            return cls.model_validate(dict(data or {}))
        except ValidationError as err:
            problems = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or '(top)'}: {e['msg']}" for e in err.errors()
            )
            raise EstimatorError(f"{cls.__name__}: {problems}") from None

    def to_dict(self) -> dict[str, Any]:
        """A JSON/YAML-friendly copy."""
        return self.model_dump(mode="json")

    def replace(self, **changes: Any) -> Self:
        """A validated copy with some fields changed."""
        return type(self).from_dict({**self.model_dump(), **changes})


def check_mask(mask: Any, batch_size: int) -> np.ndarray:
    """A bool [B] array, or a clear error."""
    if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
        got = mask.dtype if isinstance(mask, np.ndarray) else type(mask).__name__
        raise EstimatorError(f"mask must be a numpy bool array [{batch_size}], got {got}")
    if mask.shape != (batch_size,):
        raise EstimatorError(f"mask must have shape ({batch_size},), got {mask.shape}")
    return mask


def check_context(context: Any, batch_size: int) -> None:
    """Raise a clear `EstimatorError` unless `context` is a StepContext of `batch_size` ints."""
    if not isinstance(context, StepContext):
        raise EstimatorError(f"context must be a StepContext, got {type(context).__name__}")
    for name in ("episode_seed", "t", "intended"):
        arr = getattr(context, name)
        if not isinstance(arr, np.ndarray) or arr.shape != (batch_size,) or arr.dtype != np.int64:
            got = (arr.shape, arr.dtype) if isinstance(arr, np.ndarray) else type(arr).__name__
            raise EstimatorError(f"context.{name} must be int64 [{batch_size}], got {got}")


def check_step_inputs(
    obs: Any,
    step_out: Any,
    batch_size: int,
    obs_shape: tuple[int, ...] | None = None,
    feature_dim: int | None = None,
) -> None:
    """Raise a clear `EstimatorError` unless obs and step_out fit a batch of `batch_size`
    (`obs_shape` None: any (view, view, channels) view with MiniGrid's three channels)."""
    if not isinstance(obs, np.ndarray):
        raise EstimatorError(f"obs must be a numpy array, got {type(obs).__name__}")
    if obs.dtype != np.uint8:
        raise EstimatorError(f"obs must be uint8 (the env's encoding), got {obs.dtype}")
    if obs_shape is None:
        channels = len(NetworkConfig().obs_scale)
        if obs.ndim != 4 or obs.shape[0] != batch_size or obs.shape[-1] != channels:
            raise EstimatorError(
                f"obs must have shape ({batch_size}, view, view, {channels}) (batch from "
                f"reset), got {obs.shape}"
            )
    elif obs.shape != (batch_size, *obs_shape):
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
    obs_shape: tuple[int, ...] | None = None  # None: any view (`check_step_inputs`)
    feature_dim: int | None = None

    def __init__(self) -> None:
        self._batch_size: int | None = None

    @property
    def batch_size(self) -> int | None:
        """The batch size of the current run (`None` before `reset`)."""
        return self._batch_size

    def reset(self, batch_size: int) -> None:
        """Start a run over `batch_size` environments: all per-env state back to its start."""
        if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
            raise EstimatorError(f"{type(self).__name__}.reset(batch_size) needs an int >= 1")
        self._batch_size = batch_size
        self._reset(batch_size)

    def reset_envs(self, mask: np.ndarray) -> None:
        """Restart the per-env state of the environments where the bool `mask` [B] is true."""
        self._reset_envs(check_mask(mask, self._require_batch()))

    def score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """float64 [B] scores for uint8 obs [B, view, view, 3], the base policy's `StepOut` and the
        step's context."""
        batch = self._require_batch()
        check_step_inputs(obs, step_out, batch, self.obs_shape, self.feature_dim)
        check_context(context, batch)
        scores = self._score(obs, step_out, context)
        assert scores.shape == (batch,) and scores.dtype == np.float64, scores
        return scores

    def env_states(self) -> Any:
        """Every env's per-episode state (`Resumable`); stateless methods keep none."""
        return None

    def env_state(self, states: Any, b: int) -> Any:
        """Env `b`'s part of `states` (`Resumable`)."""
        del b
        return states

    def set_env_state(self, b: int, state: Any) -> None:
        """Put env `b` back in `state` (`Resumable`); stateless methods have nothing to do."""
        del b, state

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
    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """Method-specific scores, inputs already checked."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, batch_size={self._batch_size})"
