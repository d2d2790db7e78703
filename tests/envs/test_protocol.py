"""The environment protocol (`envs.protocol`): every registered env offers it, and the check
catches an env that breaks each part of it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from envs import REGISTERED, HazardGridEnv
from envs.protocol import HilqEnv, ProtocolError, check_env_protocol


@pytest.mark.parametrize("env_id", sorted(REGISTERED))
def test_every_registered_env_offers_the_protocol(env_id):
    env = gym.make(env_id).unwrapped
    assert isinstance(env, HilqEnv)
    for seed in range(5):
        check_env_protocol(env, seed=seed)


class _Lacking:
    """An object with some of the protocol only."""

    action_names = ("a",)

    def reset(self, *, seed=None, options=None):
        return np.zeros((1, 1, 1), np.uint8), {}


def test_a_missing_member_is_named():
    with pytest.raises(ProtocolError, match="would_terminate"):
        check_env_protocol(_Lacking())


class _NoRawReward(HazardGridEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, terminated, truncated, {"termination": info["termination"]}


class _Blind(HazardGridEnv):
    def would_terminate(self, action):
        return False


class _BadRestore(HazardGridEnv):
    def restore(self, snap):
        obs, _ = self.reset(seed=10_000)  # a fresh episode, not the snapshot's
        return obs


class _ExtraAction(HazardGridEnv):
    action_names = ("left", "right")


class _StrayTermination(HazardGridEnv):
    hazards = frozenset({"lava", "ball", "cliff"})


@pytest.mark.parametrize(
    ("cls", "message"),
    [
        (_NoRawReward, "raw_reward"),
        (_Blind, "would_terminate said False"),
        (_BadRestore, "restore"),
        (_ExtraAction, "2 action names for 3 actions"),
        (_StrayTermination, "hazards"),
    ],
)
def test_each_broken_part_is_caught(cls, message):
    # Seeds where the cycling actions die in a hazard and the ball bounces after the
    # snapshot are searched for, so each breakage shows.
    failures = []
    for seed in range(40):
        try:
            check_env_protocol(cls(), seed=seed)
        except ProtocolError as err:
            failures.append(str(err))
    assert failures and all(message in f for f in failures), failures[:3]


def test_the_check_leaves_the_env_as_a_fresh_one_for_the_next_episode():
    env, fresh = HazardGridEnv(), HazardGridEnv()
    check_env_protocol(env, seed=1)
    runs = []
    for e in (env, fresh):
        obs, _ = e.reset(seed=3)
        trace = [obs.copy()]
        for t in range(12):
            obs, reward, terminated, truncated, _ = e.step(t % 3)
            trace.append((obs.copy(), reward))
            if terminated or truncated:
                break
        runs.append(trace)
    assert len(runs[0]) == len(runs[1])
    steps = zip(runs[0][1:], runs[1][1:], strict=True)
    assert all(np.array_equal(a[0], b[0]) and a[1] == b[1] for a, b in steps)
    assert np.array_equal(runs[0][0], runs[1][0])
