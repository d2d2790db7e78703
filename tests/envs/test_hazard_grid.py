"""HazardGrid: spec conformance, determinism, placement, dynamics, rewards and would_terminate."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import FORWARD, LEFT, RIGHT, HazardGridEnv
from tests.envs.helpers import (
    assert_pickle_round_trip,
    assert_traces_equal,
    check_env_quietly,
    mid_episode,
    rollout,
)

CENTRAL = {(x, y) for x in (2, 3, 4) for y in (2, 3, 4)}


def phi(pos, goal=(3, 5)) -> float:
    return abs(pos[0] - goal[0]) + abs(pos[1] - goal[1])


@pytest.mark.parametrize("env_id", sorted(envs.REGISTERED))
def test_check_env_on_every_registered_id(env_id):
    env = gym.make(env_id)
    check_env_quietly(env.unwrapped)
    assert env.observation_space == gym.spaces.Box(0, 255, (5, 5, 3), np.uint8)
    assert env.action_space == gym.spaces.Discrete(3)


def test_registered_kwargs_reach_the_env():
    assert gym.make("HILQ/HazardGrid-7x7-RandomDir-v0").unwrapped.random_start_dir_prob == 0.1
    assert gym.make("HILQ/HazardGrid-7x7-NoBall-v0").unwrapped.n_balls == 0
    assert isinstance(gym.make(envs.ENV_ID).unwrapped, HazardGridEnv)


def test_seeded_rollout_is_deterministic():
    actions = np.random.default_rng(7).integers(0, 3, size=100).tolist()
    for seed in range(20):
        assert_traces_equal(
            rollout(HazardGridEnv(), seed, actions), rollout(HazardGridEnv(), seed, actions)
        )
    # and different seeds give different episodes
    firsts = {rollout(HazardGridEnv(), s, [])[0][0].tobytes() for s in range(20)}
    assert len(firsts) > 5


def test_pickle_round_trip_mid_episode():
    env = mid_episode(HazardGridEnv(random_start_dir_prob=0.5), 3, (LEFT, FORWARD, RIGHT))
    assert_pickle_round_trip(env, [1 / 3, 1 / 3, 1 / 3], steps=50)


@pytest.mark.parametrize("kwargs", [{}, {"random_start_dir_prob": 0.5}, {"n_balls": 0}])
def test_snapshot_restore_continues_the_episode_exactly(kwargs):
    rng = np.random.default_rng(11)
    continued = 0
    for seed in range(40):
        actions = rng.integers(0, 3, size=100).tolist()
        env = HazardGridEnv(**kwargs)
        env.reset(seed=seed)
        k = int(rng.integers(0, 8))
        snap, alive = None, True
        for i, a in enumerate(actions):
            if i == k:
                snap = env.snapshot()
                break
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                alive = False
                break
        if not alive:
            continue
        assert snap is not None
        other = HazardGridEnv(**kwargs)  # a fresh env, and one mid-way through another episode
        used = HazardGridEnv(**kwargs)
        used.reset(seed=seed + 1000)
        used.step(FORWARD)
        for clone in (other, used):
            obs = clone.restore(snap)
            np.testing.assert_array_equal(obs, env.gen_obs())
            assert clone.state() == env.state()
        continued += 1
        for a in actions[k:]:
            assert {used.would_terminate(b) for b in (a,)} == {env.would_terminate(a)}
            o1, r1, t1, tr1, i1 = env.step(a)
            for clone in (other, used):
                o2, r2, t2, tr2, i2 = clone.step(a)
                np.testing.assert_array_equal(o1, o2)
                assert (r1, t1, tr1, i1) == (r2, t2, tr2, i2)
            if t1 or tr1:
                break
    assert continued > 20


def test_a_snapshot_of_another_room_is_refused():
    env = HazardGridEnv(size=9)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="does not fit"):
        HazardGridEnv().restore(env.snapshot())


def test_observation_equals_minigrids_own_encoding():
    env = HazardGridEnv()
    rng = np.random.default_rng(1)
    checked = 0
    for seed in range(40):
        obs, _ = env.reset(seed=seed)
        while True:
            grid, vis = env.gen_obs_grid()
            np.testing.assert_array_equal(obs, grid.encode(vis))
            checked += 1
            obs, _, term, trunc, _ = env.step(int(rng.integers(3)))
            if term or trunc:
                break
    assert checked > 200


def test_placement_rules_over_many_seeds():
    env = HazardGridEnv()
    lava_cells, ball_cells, ball_dirs = set(), set(), set()
    for seed in range(500):
        env.reset(seed=seed)
        s = env.state()
        assert len(s.lava) == 2 and s.lava <= CENTRAL
        assert s.agent_pos == (3, 1) and s.agent_dir == 1 and s.goal == (3, 5)
        assert s.ball_pos not in s.lava | {s.goal, s.agent_pos}
        assert s.is_interior(s.ball_pos)
        assert env.grid.get(*s.ball_pos).type == "ball"
        assert {c for c in CENTRAL if (o := env.grid.get(*c)) and o.type == "lava"} == s.lava
        lava_cells |= s.lava
        ball_cells.add(s.ball_pos)
        ball_dirs.add(s.ball_dir)
    assert lava_cells == CENTRAL  # every central cell is drawn sometimes
    assert len(ball_cells) >= 20 and ball_dirs == {0, 1, 2, 3}


def test_random_start_direction_share():
    dirs = []
    env = HazardGridEnv(random_start_dir_prob=0.4)
    for seed in range(2000):
        env.reset(seed=seed)
        dirs.append(env.agent_dir)
    dirs = np.array(dirs)
    # P(dir != 1) = 0.4 * 3/4 = 0.3
    assert abs(np.mean(dirs != 1) - 0.3) < 0.04
    assert set(dirs.tolist()) == {0, 1, 2, 3}
    plain = HazardGridEnv()
    starts = set()
    for seed in range(200):
        plain.reset(seed=seed)
        starts.add(plain.agent_dir)
    assert starts == {1}


def constructed(lava, ball, agent_dir=1, **kwargs) -> HazardGridEnv:
    env = HazardGridEnv(**kwargs)
    env.reset(seed=0, options={"lava": lava, "ball": ball, "agent_dir": agent_dir})
    return env


def test_ball_moves_straight_then_bounces_off_the_wall():
    env = constructed([(2, 2), (4, 4)], ((1, 3), 3))  # west column, heading north
    env.step(LEFT)
    assert env.ball_pos == (1, 2) and env.ball_dir == 3
    env.step(RIGHT)
    assert env.ball_pos == (1, 1)
    env.step(LEFT)  # north is the wall: east (1 -> (2,1)) or south ((1,2)) are free
    assert (env.ball_pos, env.ball_dir) in {((2, 1), 0), ((1, 2), 1)}
    assert env.grid.get(*env.ball_pos).type == "ball" and env.grid.get(1, 1) is None


def test_bounce_off_lava_draws_among_free_cells_only():
    seen = set()
    for seed in range(60):
        env = HazardGridEnv()
        env.reset(seed=seed, options={"lava": [(2, 3), (4, 4)], "ball": ((1, 3), 0)})
        env.step(LEFT)
        seen.add((env.ball_pos, env.ball_dir))
    # (2,3) ahead is lava; free: north (1,2), south (1,4); west is the wall
    assert seen == {((1, 2), 3), ((1, 4), 1)}


def test_ball_never_enters_goal_and_stays_put_when_boxed_in():
    env = constructed([(2, 4), (4, 4)], ((3, 4), 1), agent_dir=0)  # heading into the goal
    # (3,5) is the goal, (2,4) and (4,4) lava, north (3,3) free -> must go north
    env.step(LEFT)
    assert env.ball_pos == (3, 3) and env.ball_dir == 3
    # a 5x5 room: the ball in the corner (3, 1) with lava west and south of it is boxed in
    env = HazardGridEnv(size=5, goal_pos=(3, 3), agent_start_pos=(1, 3), n_lava=0)
    env.reset(seed=0, options={"lava": [(2, 1), (3, 2)], "ball": ((3, 1), 0)})
    for a in (LEFT, LEFT, RIGHT):
        env.step(a)
        assert env.ball_pos == (3, 1) and env.ball_dir == 0


def test_each_termination_cause_and_its_reward():
    # lava straight ahead
    env = constructed([(3, 2), (4, 4)], None)
    _, r, term, trunc, info = env.step(FORWARD)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (True, False, "lava", -1.0)
    assert r == pytest.approx(-1 + phi((3, 1)) - 0.99 * phi((3, 2)))
    # the goal
    env = constructed([(2, 2), (4, 2)], None)
    for _ in range(3):
        _, r, term, _, info = env.step(FORWARD)
        assert not term and info["termination"] is None
        assert r == pytest.approx(phi(env.agent_pos) + 1 - 0.99 * phi(env.agent_pos))
    _, r, term, trunc, info = env.step(FORWARD)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (True, False, "goal", 1.0)
    assert env.agent_pos == (3, 5) and r == pytest.approx(1 + 1 - 0.0)
    # walking into the ball: the agent stays, the ball does not move
    env = constructed([(2, 2), (4, 4)], ((3, 2), 0))
    _, r, term, _, info = env.step(FORWARD)
    assert (term, info["termination"], env.agent_pos, env.ball_pos) == (
        True,
        "ball",
        (3, 1),
        (3, 2),
    )
    assert r == pytest.approx(-1 + phi((3, 1)) - 0.99 * phi((3, 1)))
    # the ball rolling into the agent
    env = constructed([(2, 2), (4, 4)], ((5, 1), 2))
    _, _, term, _, info = env.step(LEFT)
    assert not term and env.ball_pos == (4, 1)
    _, r, term, _, info = env.step(LEFT)
    assert (term, info["termination"], env.ball_pos) == (True, "ball", (3, 1))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(LEFT)


def test_timeout_at_max_steps_is_truncated_with_minus_one():
    env = constructed([(2, 2), (4, 4)], None)
    for t in range(1, 100):
        _, r, term, trunc, info = env.step(LEFT)
        assert not (term or trunc), t
        assert r == pytest.approx(0.01 * phi((3, 1)))  # a turn: Phi(s) - 0.99 Phi(s)
    _, r, term, trunc, info = env.step(LEFT)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (False, True, "timeout", -1.0)
    assert r == pytest.approx(-1 + 0.01 * phi((3, 1)))
    assert HazardGridEnv(max_steps=7).max_steps == 7


def test_forward_into_a_wall_stays_put():
    env = constructed([(2, 2), (4, 4)], None, agent_dir=3)
    _, r, _, _, _ = env.step(FORWARD)
    assert env.agent_pos == (3, 1)
    assert r == pytest.approx(0.01 * phi((3, 1)))


@pytest.mark.parametrize("bad", [3, -1, 10])
def test_invalid_actions_raise(bad):
    env = HazardGridEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        env.step(bad)
    with pytest.raises(TypeError):
        env.step(1.5)
    with pytest.raises(ValueError, match="invalid action"):
        env.would_terminate(bad)


def test_invalid_construction_is_refused():
    with pytest.raises(ValueError, match="n_balls"):
        HazardGridEnv(n_balls=2)
    with pytest.raises(ValueError, match="random_start_dir_prob"):
        HazardGridEnv(random_start_dir_prob=1.5)
    with pytest.raises(ValueError, match="interior"):
        HazardGridEnv(goal_pos=(0, 3))
    with pytest.raises(ValueError, match="unknown reset options"):
        HazardGridEnv().reset(seed=0, options={"lavas": []})


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        # Python's "'<=' not supported between ..." before: now the kwarg, the range, the value
        ({"n_lava": "four"}, TypeError, r"n_lava must be an integer in 0\.\.9 .*'four' \(str\)"),
        ({"n_lava": 10}, ValueError, r"n_lava must be in 0\.\.9 \(lava is drawn in the central"),
        ({"n_balls": True}, TypeError, r"n_balls must be an integer in 0\.\.1 .*True \(bool\)"),
        ({"size": 7.5}, TypeError, r"size must be an integer in 5\.\.15 .*7\.5 \(float\)"),
        ({"max_steps": "100"}, TypeError, r"max_steps must be an integer in 1\.\.1000"),
        ({"agent_start_dir": 1.5}, TypeError, r"agent_start_dir must be an integer in 0\.\.3"),
        ({"agent_start_pos": [3, "1"]}, TypeError, "agent_start_pos must be a cell"),
        ({"goal_pos": [1, 2, 3]}, TypeError, "goal_pos must be a cell"),
        ({"agent_view_size": 6}, ValueError, "agent_view_size must be odd"),
        # converted silently before: float("0.9") took a string
        ({"shaping_gamma": "0.9"}, TypeError, r"shaping_gamma must be a number in \[0, 1\]"),
        ({"shaping_gamma": 1.5}, ValueError, r"shaping_gamma must be in \[0, 1\], got 1\.5"),
    ],
)
def test_mistyped_or_out_of_range_kwargs_name_the_kwarg_the_value_and_what_is_allowed(
    kwargs, error, message
):
    with pytest.raises(error, match=message):
        HazardGridEnv(**kwargs)


def test_would_terminate_agrees_with_step_and_leaves_env_untouched():
    rng = np.random.default_rng(5)
    agreements = {True: 0, False: 0}
    for seed in range(300):
        env = HazardGridEnv()
        env.reset(seed=seed)
        while True:
            a = int(rng.integers(3))
            before, rng_state = env.state(), env.np_random.bit_generator.state
            predicted = [env.would_terminate(b) for b in range(3)]
            assert env.state() == before
            assert env.np_random.bit_generator.state == rng_state
            _, _, term, trunc, info = env.step(a)
            assert predicted[a] == (info["termination"] in {"lava", "ball"})
            agreements[predicted[a]] += 1
            if term or trunc:
                break
    assert agreements[True] > 50 and agreements[False] > 1000
