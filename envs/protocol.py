"""The environment protocol: what HILQ's loop, schema, training, oracles and console read of an env.

Declared once, here, so that an environment other than HazardGrid knows what it must offer
(issue 24 wires the rest of the pipeline to it). `check_env_protocol` checks a live env
against it, beyond the static shape of the `HilqEnv` Protocol:

- `reset(seed=...)` is seeded: the same seed gives the same first observation;
- `step(a)` returns gymnasium's 5-tuple, and its `info` holds `raw_reward` (the unshaped
  reward, for the net return) on every step and `termination` (one of `terminations`) on
  the last one;
- `would_terminate(a)` says, without changing the env, whether `a` ends the episode in one of
  `hazards` this step (the terminal-avoidance metric and the risk labels read it);
- `snapshot()` / `restore(snap)` resume an episode exactly (shared prefixes, hindsight);
- `action_names` names every action of the `Discrete` action space (the console's buttons);
- `terminations` lists every cause an episode can end by, `"goal"` (success) and `"timeout"`
  (truncation) among them; `hazards` is the subset that counts as a terminal failure;
- the observation space is a `uint8` `Box` of shape (view, view, channels), the network's
  input.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

SUCCESS = "goal"  # the termination that counts as success
TIMEOUT = "timeout"  # the termination of a truncated episode


@dataclass(frozen=True, slots=True)
class OracleAnswer:
    """The expert's choice for one state."""

    action: int
    optimal_actions: frozenset[int]
    safe: bool  # astar: a path free of every possible ball cell exists; optimal: value > 0
    value: float  # astar: planned steps to the goal (inf when unsafe); optimal: P(reach the goal)
    kind: str


class Oracle(Protocol):
    """An expert with full observability: its answer for the current state of a live env."""

    def __call__(self, env: Any, kind: str = "astar", *, horizon: int = ...) -> OracleAnswer:
        """The expert's action (and the set of optimal first actions) for `env` now."""
        ...


class ProtocolError(TypeError):
    """An env that does not offer what HILQ reads of it (the message says what is missing)."""


@runtime_checkable
class HilqEnv(Protocol):
    """A gymnasium env with what HILQ reads beyond gymnasium's API."""

    observation_space: spaces.Space
    action_space: spaces.Space
    action_names: tuple[str, ...]
    terminations: tuple[str, ...]
    hazards: frozenset[str]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; every random choice of it derives from `seed`."""
        ...

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One step; `info` holds `raw_reward`, and `termination` on the last step."""
        ...

    def would_terminate(self, action: Any) -> bool:
        """Whether `action` ends the episode in a hazard this step (the env left untouched)."""
        ...

    def snapshot(self) -> Any:
        """The episode's state, random state included, for `restore`."""
        ...

    def restore(self, snap: Any) -> np.ndarray:
        """Continue the episode of `snap` exactly; returns its observation."""
        ...


def check_env_protocol(env: Any, seed: int = 0, max_steps: int = 200) -> None:
    """Raise `ProtocolError` unless `env` offers what HILQ reads of it (see the module doc).

    Plays one seeded episode (actions cycling through the action space) to check the step
    contract and `would_terminate`, then replays it from a snapshot taken after its first step.
    """
    if not isinstance(env, HilqEnv):
        missing = [
            name
            for name in (
                *HilqEnv.__annotations__,
                "reset",
                "step",
                "would_terminate",
                "snapshot",
                "restore",
            )
            if not hasattr(env, name)
        ]
        raise ProtocolError(f"{type(env).__name__} lacks {missing}")
    obs_space, act_space = env.observation_space, env.action_space
    if not (
        isinstance(obs_space, spaces.Box)
        and obs_space.dtype == np.uint8
        and len(obs_space.shape) == 3
    ):
        raise ProtocolError(f"observations must be a uint8 Box (view, view, channels): {obs_space}")
    if not isinstance(act_space, spaces.Discrete):
        raise ProtocolError(f"actions must be Discrete: {act_space}")
    if len(env.action_names) != act_space.n:
        raise ProtocolError(f"{len(env.action_names)} action names for {act_space.n} actions")
    terminations = tuple(env.terminations)
    if SUCCESS not in terminations or TIMEOUT not in terminations:
        raise ProtocolError(f"terminations {terminations} lack {SUCCESS!r} or {TIMEOUT!r}")
    if not set(env.hazards) <= set(terminations) - {SUCCESS, TIMEOUT}:
        raise ProtocolError(f"hazards {sorted(env.hazards)} are not failures of {terminations}")

    first, _ = env.reset(seed=seed)
    again, _ = env.reset(seed=seed)
    if first.shape != obs_space.shape or not np.array_equal(first, again):
        raise ProtocolError("reset(seed) must give the same observation of the declared shape")
    snap, snap_t, trace = None, 1, []  # the snapshot before the second step
    for t in range(max_steps):
        if t == snap_t:
            snap = env.snapshot()
        action = t % act_space.n
        dies = env.would_terminate(action)
        if not isinstance(dies, bool | np.bool_):
            raise ProtocolError(f"would_terminate must return a bool, got {type(dies).__name__}")
        obs, reward, terminated, truncated, info = env.step(action)
        if "raw_reward" not in info:
            raise ProtocolError("step's info must hold raw_reward on every step")
        trace.append((obs.copy(), float(reward)))
        if terminated or truncated:
            cause = info.get("termination")
            if cause not in terminations:
                raise ProtocolError(f"the last step's termination {cause!r} not in {terminations}")
            if dies != (cause in env.hazards):
                raise ProtocolError(f"would_terminate said {dies}, the step ended by {cause!r}")
            break
        if dies:
            raise ProtocolError("would_terminate said True, the step did not end the episode")
    if snap is not None:
        obs = env.restore(snap)
        for k in range(snap_t, len(trace)):
            obs, reward, terminated, truncated, _ = env.step(k % act_space.n)
            if not (np.array_equal(obs, trace[k][0]) and float(reward) == trace[k][1]):
                raise ProtocolError(f"restore(snapshot) did not continue the episode at t={k}")
            if terminated or truncated:
                break
