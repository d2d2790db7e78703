"""Helpers shared by the env tests (Minigrid's own test style): seeded rollouts compared step by
step, a pickle round trip mid-episode, and gymnasium's `check_env` without a warning."""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Iterable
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


def play_prefix(env: Any, actions: Iterable[int]) -> bool:
    """Step `env` through `actions`; whether the episode is still running after them."""
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            return False
    return True
