"""The env registry (`envs.registry`): ids, their kwargs and oracles, refusals."""

from __future__ import annotations

import gymnasium as gym
import pytest

from envs import REGISTERED
from envs.protocol import OracleAnswer
from envs.registry import (
    DEFAULT_ENV_ID,
    EnvEntry,
    UnknownEnvError,
    all_terminations,
    env_entry,
    known_envs,
    register,
)
from envs.spec import EnvSpec


def test_every_built_in_id_builds_through_the_registry_and_gymnasium_alike():
    assert set(REGISTERED) <= set(known_envs()) and DEFAULT_ENV_ID in REGISTERED
    for env_id, kwargs in REGISTERED.items():
        entry = env_entry(env_id)
        made = gym.make(env_id)
        ours, theirs = entry.make(), made.unwrapped
        assert type(ours) is type(theirs) and made.spec.kwargs == kwargs == dict(entry.kwargs)
        for seed in range(3):  # the same env: the same first views
            assert (ours.reset(seed=seed)[0] == theirs.reset(seed=seed)[0]).all()
        ours.reset(seed=3)
        answer = entry.expert()(ours, "astar")
        assert isinstance(answer, OracleAnswer) and answer.action in range(ours.action_space.n)


def test_a_spec_carries_its_id_and_overrides_the_id_s_kwargs():
    spec = EnvSpec.of({"agent_view_size": 7}, env_id="HILQ/MiniGrid-LavaGapS7-v0")
    env = spec.make()
    assert env.width == 7 and env.observation_space.shape == (7, 7, 3)
    assert spec.describe() == {"env_id": "HILQ/MiniGrid-LavaGapS7-v0", "agent_view_size": 7}
    # the default id is not written down: fit files of HazardGrid studies stay as they were
    assert EnvSpec.of({"n_balls": 0}).describe() == {"n_balls": 0}
    assert EnvSpec.of() == EnvSpec() and hash(EnvSpec.of({"a": [1, 2]}))


def test_unknown_ids_and_taken_ids_are_refused():
    with pytest.raises(UnknownEnvError, match=r"'HILQ/Nowhere-v0'; known: HILQ/HazardGrid"):
        env_entry("HILQ/Nowhere-v0")
    with pytest.raises(ValueError, match="already registered"):
        register(EnvEntry(DEFAULT_ENV_ID, "envs.hazard_grid:HazardGridEnv", "envs.oracle:query"))


def test_every_termination_of_every_env_is_known_to_the_results_schema():
    known = set(all_terminations())
    for env_id in known_envs():
        env = env_entry(env_id).make()
        assert set(env.terminations) <= known and set(env.hazards) < set(env.terminations)
    assert {"ball", "lava", "obstacle", "wall", "goal", "timeout"} <= known


def test_the_exact_ceiling_and_the_optimal_oracle_s_reach_are_per_env():
    lava = env_entry("HILQ/MiniGrid-LavaGapS5-v0")
    assert lava.feasible() and lava.exact_success_rate() == pytest.approx(1.0)
    assert not env_entry("HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0").feasible()
    assert env_entry("HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0").exact_success_rate() is None
    assert not env_entry(DEFAULT_ENV_ID).feasible(size=15)


def test_specs_that_build_the_same_env_are_the_same_however_spelt():
    paper = EnvSpec()
    # training's defaults spelt out, or another id of the same constructor and kwargs
    assert EnvSpec.of({"n_lava": 2}).same_env(paper)
    assert EnvSpec.of({"n_balls": 0}).same_env(
        EnvSpec.of({}, env_id="HILQ/HazardGrid-7x7-NoBall-v0")
    )
    five = "HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0"
    # max_steps None is stock's 4 * size**2: 100 in a 5x5 room
    assert EnvSpec.of({"max_steps": 100}, env_id=five).same_env(EnvSpec.of({}, env_id=five))
    assert not EnvSpec.of({"n_lava": 3}).same_env(paper)
    assert not EnvSpec.of({"max_steps": 99}, env_id=five).same_env(EnvSpec.of({}, env_id=five))
    lavagap = "HILQ/MiniGrid-LavaGapS7-v0"
    assert not EnvSpec.of({}, env_id=lavagap).same_env(paper)  # another constructor
    assert EnvSpec.of({"size": 7}, env_id="HILQ/MiniGrid-LavaGapS5-v0").same_env(
        EnvSpec.of({}, env_id=lavagap)
    )


def test_a_checked_build_refuses_kwargs_the_env_does_not_keep():
    # The id's registered kwargs are asked too: the 8x8 room's four obstacles do not fit 5x5.
    eight = EnvSpec.of({"size": 5}, env_id="HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0")
    with pytest.raises(ValueError, match=r"n_obstacles must be in 0\.\.3 .*got 4"):
        eight.make_checked()
    env = EnvSpec.of({"size": 5, "n_obstacles": 3}, env_id=eight.env_id).make_checked()
    assert env.n_obstacles == 3 and env.width == 5


def test_the_protocol_verdict_is_kept_per_spec():
    """`EnvSpec.check_protocol` checks a spec's env once per process: validating a config again
    (or naming its env twice) does not play the check's episode again."""
    from envs.protocol import ProtocolError

    class NotAnEnv:
        """Nothing of the protocol."""

    spec = EnvSpec.of({"n_balls": 0, "max_steps": 37})
    spec.check_protocol(spec.make())
    spec.check_protocol(NotAnEnv())  # the verdict on this spec is kept: not checked again
    other = EnvSpec.of({"n_balls": 0, "max_steps": 38})
    with pytest.raises(ProtocolError, match=r"HILQ/HazardGrid-7x7-v0 breaks the env protocol: "):
        other.check_protocol(NotAnEnv())
    with pytest.raises(ProtocolError, match="NotAnEnv lacks"):
        other.check_protocol(other.make())  # its verdict, kept: the first env's
    unhashable = EnvSpec.of({"n_balls": 0, "options": {"a": 1}})  # a mapping: not kept
    with pytest.raises(ProtocolError, match="NotAnEnv lacks"):
        unhashable.check_protocol(NotAnEnv())
