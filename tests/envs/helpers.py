"""Helpers shared by the env tests (Minigrid's own test style): seeded rollouts compared step by
step, a pickle round trip mid-episode, and gymnasium's `check_env` without a warning."""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np
from gymnasium.utils.env_checker import check_env


def rollout(env: Any, seed: int, actions: Iterable[int], with_state: bool = False) -> list:
    """The episode of `seed` under `actions` (until it ends): its first observation and info,
    then per step (obs, reward, terminated, truncated, info[, env.state()])."""
    obs, info = env.reset(seed=seed)
    trace: list = [(obs.copy(), info)]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        state = (env.state(),) if with_state else ()
        trace.append((obs.copy(), r, term, trunc, info, *state))
        if term or trunc:
            break
    return trace


def assert_traces_equal(a: list, b: list) -> None:
    """Two `rollout`s are the same episode: the same observations and everything else."""
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x[0], y[0])
        assert x[1:] == y[1:]


def assert_pickle_round_trip(env: Any, p: list[float], steps: int = 60) -> None:
    """A pickled copy of `env` (mid-episode) steps exactly as `env` does, under random actions
    drawn with probabilities `p` (state, observation, reward, flags and info alike)."""
    clone = pickle.loads(pickle.dumps(env))
    assert clone.state() == env.state()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        a = int(rng.choice(len(p), p=p))
        o1, *rest1 = env.step(a)
        o2, *rest2 = clone.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert rest1 == rest2
        assert clone.state() == env.state()
        if rest1[1] or rest1[2]:
            break


def check_env_quietly(env: Any) -> None:
    """gymnasium's `check_env` (render aside) passes without a single warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    assert [str(w.message) for w in caught] == []


def mid_episode(env: Any, seed: int, actions: Iterable[int]) -> Any:
    """`env` reset with `seed` and stepped through `actions` (every one, whatever they return)."""
    env.reset(seed=seed)
    for a in actions:
        env.step(a)
    return env


def play_prefix(env: Any, actions: Iterable[int]) -> bool:
    """Step `env` through `actions`; whether the episode is still running after them."""
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            return False
    return True


Moves = Callable[[int, int, int, int], Iterator[tuple[int, Any]]]


def layered_search(
    moves: Moves, start: tuple[int, int, int], last_t: int
) -> tuple[dict[int, float], dict[int, tuple[set, int]]]:
    """Exhaustive space-time search from pose `start`, `moves(x, y, d, t)` yielding (action, next
    pose or "goal") at step t: per first action, the step count to the goal (layers t < last_t),
    and for those that do not reach it, their last frontier and its t."""
    arrival: dict[int, float] = {}
    unreached: dict[int, tuple[set, int]] = {}
    for first, nxt in moves(*start, 0):
        if nxt == "goal":
            arrival[first] = 1.0
            continue
        frontier, t = {nxt}, 1
        while frontier and t < last_t and first not in arrival:
            new = set()
            for pose in frontier:
                for _, out in moves(*pose, t):
                    if out == "goal":
                        arrival[first] = t + 1.0
                    else:
                        new.add(out)
            frontier, t = new, t + 1
        if first not in arrival:
            unreached[first] = (frontier, t)
    return arrival, unreached


def mixed_policy_states(
    env: Any, seeds: Iterable[int], expert: Callable[[Any], int], share: float, rng_seed: int
) -> Iterator[Any]:
    """`env` at every step of the episodes of `seeds`, played by `expert(env)` with probability
    `share` and by uniformly random actions otherwise (drawn from `default_rng(rng_seed)`)."""
    rng = np.random.default_rng(rng_seed)
    for seed in seeds:
        env.reset(seed=seed)
        while True:
            yield env
            a = expert(env) if rng.random() < share else int(rng.integers(3))
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
