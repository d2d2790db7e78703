"""Oracles: A* optimality against a brute-force reference, safety, the exact planner's values."""

from __future__ import annotations

import collections
import math
import pickle

import gymnasium as gym
import numpy as np
import pytest

import envs
from envs import FORWARD, LEFT, RIGHT, HazardGridEnv, ball_successors
from envs.oracle import (
    _death_risk,
    _layout,
    exact_success_rate,
    exact_tables,
    query,
    query_state,
)
from tests.envs.helpers import layered_search, mixed_policy_states


def constructed(lava, ball, agent_dir=1) -> HazardGridEnv:
    env = HazardGridEnv()
    env.reset(seed=0, options={"lava": lava, "ball": ball, "agent_dir": agent_dir})
    return env


def brute_force(state, horizon: int, t_max: int = 60) -> dict[int, float]:
    """Arrival time per first action by exhaustive space-time BFS (the reference for A*)."""
    cells = [{state.ball_pos}] if state.ball_pos else [set()]
    now = {(state.ball_pos, state.ball_dir)} if state.ball_pos else set()
    for _ in range(horizon):
        now = {n for p, d in now for n in ball_successors(state.ball_can_enter, p, d)}
        cells.append({p for p, _ in now})
    cells += [set()] * (t_max - horizon + 1)

    def moves(x, y, d, t):
        for a in (LEFT, RIGHT, FORWARD):
            if a == LEFT:
                nx, ny, nd = x, y, (d - 1) % 4
            elif a == RIGHT:
                nx, ny, nd = x, y, (d + 1) % 4
            else:
                dx, dy = envs.DIR_TO_VEC[d]
                nx, ny, nd = x + dx, y + dy, d
                if not state.is_interior((nx, ny)):
                    nx, ny = x, y
                elif (nx, ny) in cells[t]:
                    continue
            if (nx, ny) in state.lava:
                continue
            if (nx, ny) == state.goal:
                yield a, "goal"
            elif (nx, ny) not in cells[t + 1]:
                yield a, (nx, ny, nd)

    return layered_search(moves, (*state.agent_pos, state.agent_dir), t_max)[0]


def rollout_states(n_episodes: int, seed: int = 0):
    """States visited by a random-ish policy (70% A*, 30% random), for property checks."""
    seeds = range(1000, 1000 + n_episodes)
    return mixed_policy_states(HazardGridEnv(), seeds, lambda e: query(e).action, 0.7, seed)


@pytest.mark.parametrize(
    ("lava", "agent_dir", "cost", "best"),
    [
        ([(2, 2), (4, 4)], 1, 4, {FORWARD}),  # straight down
        ([(3, 3)], 1, 9, {LEFT, RIGHT, FORWARD}),  # around the centre, either side: ties
        ([(3, 3), (2, 4)], 1, 9, {LEFT, FORWARD}),  # east side only, enter the goal sideways
        ([(3, 2), (2, 4)], 1, 9, {LEFT}),  # blocked right away, west side longer
        ([(2, 2), (4, 4)], 3, 6, {LEFT, RIGHT}),  # facing the wall: turn either way
    ],
)
def test_astar_on_mazes_with_known_shortest_paths(lava, agent_dir, cost, best):
    answer = query(constructed(lava, None, agent_dir))
    assert answer.safe and answer.value == cost
    assert answer.optimal_actions == best and answer.action in best


def test_astar_waits_for_or_avoids_a_ball_that_crosses_the_path():
    env = constructed([(2, 4), (4, 4)], ((2, 2), 0))  # the ball enters (3, 2) at t = 1
    answer = query(env)
    assert FORWARD not in answer.optimal_actions and answer.safe
    assert env.would_terminate(FORWARD)
    assert not env.would_terminate(answer.action)


@pytest.mark.parametrize("horizon", [1, 3, 6])
def test_astar_matches_brute_force_space_time_search(horizon):
    checked = 0
    for env in rollout_states(40, seed=horizon):
        state = env.state()
        answer = query_state(state, "astar", horizon=horizon)
        reference = brute_force(state, horizon)
        if reference:
            best = min(reference.values())
            assert answer.safe and answer.value == best, state
            assert answer.optimal_actions == {a for a, c in reference.items() if c == best}, state
            checked += 1
        else:
            assert not answer.safe and math.isinf(answer.value)
    assert checked > 300


def test_astar_never_takes_a_risk_when_a_sure_action_exists():
    unsafe_seen = 0
    for env in rollout_states(150, seed=11):
        state = env.state()
        answer = query(env)
        risks = [_death_risk(state, a)[0] for a in range(3)]
        assert risks[answer.action] == min(risks)
        if min(risks) == 0.0:
            assert not env.would_terminate(answer.action)
        if not answer.safe:
            unsafe_seen += 1
            assert answer.optimal_actions and answer.action in answer.optimal_actions
    assert unsafe_seen > 0  # the fallback was exercised


def test_query_reads_through_wrappers_and_rejects_other_envs():
    env = gym.make(envs.ENV_ID)
    env.reset(seed=4)
    assert query(env) == query(env.unwrapped)
    with pytest.raises(TypeError, match="HazardGridEnv"):
        query(gym.make("MiniGrid-Empty-5x5-v0"))
    with pytest.raises(ValueError, match="unknown oracle kind"):
        query(env, "oracle")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="horizon"):
        query(env, horizon=0)


def test_exact_ceiling(tmp_path, monkeypatch):
    from envs.oracle import CACHE_ENV, compute_exact_success_rate

    ceiling = compute_exact_success_rate()
    assert 0.955 < ceiling < 0.97
    assert compute_exact_success_rate(n_balls=0) == pytest.approx(1.0)
    # a random start direction costs a few steps, never success with 100 steps and no ball
    assert compute_exact_success_rate(n_balls=0, random_start_dir_prob=1.0) == pytest.approx(1.0)
    # kept on disk per env kwargs: the second read is the file's, and other kwargs miss it
    monkeypatch.setenv(CACHE_ENV, str(tmp_path))
    assert exact_success_rate() == ceiling
    (path,) = (tmp_path / "exact_success_rate").glob("*.json")
    path.write_text('{"value": 0.5}')
    assert exact_success_rate() == 0.5
    assert exact_success_rate(n_balls=0) == pytest.approx(1.0)
    path.write_text("not json")  # a corrupt file is recomputed
    assert exact_success_rate() == ceiling


def test_exact_value_agrees_with_monte_carlo_of_its_own_policy():
    """From states where the outcome is uncertain, rerun the optimal policy with fresh bounces."""
    picked = []
    for env in rollout_states(60, seed=3):
        v = query(env, "optimal").value
        if 0.3 < v < 0.9 and len(picked) < 4:
            picked.append((pickle.dumps(env), v))
    assert len(picked) == 4
    n = 400
    for blob, v in picked:
        wins = 0
        for k in range(n):
            env = pickle.loads(blob)
            env.np_random = np.random.default_rng(k)
            while True:
                _, _, term, trunc, info = env.step(query(env, "optimal").action)
                if term or trunc:
                    break
            wins += info["termination"] == "goal"
        se = math.sqrt(v * (1 - v) / n)
        assert abs(wins / n - v) < 4 * se, (wins / n, v)


def test_exact_values_grow_with_the_steps_left_and_are_probabilities():
    env = constructed([(2, 2), (4, 4)], ((1, 1), 0))
    state = env.state()
    layout = _layout(state)
    tables = exact_tables(layout, True, state.max_steps)
    assert np.all(np.diff(tables.values, axis=0) >= -1e-12)
    assert tables.values.min() >= 0.0 and tables.values.max() <= 1.0 + 1e-12
    assert np.all(tables.values[0] == 0.0)
    # in front of the goal with the ball far away: certain success, however it gets there...
    near = HazardGridEnv()
    near.reset(seed=0, options={"lava": [(2, 2), (4, 2)], "ball": ((1, 1), 3)})
    near.agent_pos = (3, 4)
    answer = query(near, "optimal")
    assert answer.value == 1.0 and answer.optimal_actions == {LEFT, RIGHT, FORWARD}
    # ...unless it is the last step: then only forward
    near.step_count = near.max_steps - 1
    answer = query(near, "optimal")
    assert answer.value == 1.0 and answer.optimal_actions == {FORWARD}


def success_rate(kind: str, seeds: range) -> tuple[float, collections.Counter]:
    env = HazardGridEnv()
    causes: collections.Counter = collections.Counter()
    for seed in seeds:
        env.reset(seed=seed)
        while True:
            _, _, term, trunc, info = env.step(query(env, kind).action)
            if term or trunc:
                break
        causes[info["termination"]] += 1
    return causes["goal"] / len(seeds), causes


@pytest.mark.parametrize("kind", ["astar", "optimal"])
def test_oracle_success_rate_on_200_seeds(kind):
    rate, causes = success_rate(kind, range(200))
    assert rate >= 0.92, causes
    assert causes["lava"] == 0 and causes["timeout"] == 0


@pytest.mark.slow
def test_oracle_success_rates_on_1000_seeds():
    astar_rate, causes = success_rate("astar", range(1000))
    assert astar_rate >= 0.945 and causes["lava"] == 0, causes
    optimal_rate, _ = success_rate("optimal", range(1000))
    assert abs(optimal_rate - exact_success_rate()) < 0.015
