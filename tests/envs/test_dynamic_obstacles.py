"""Dynamic-Obstacles: the stock dynamics kept, HILQ's protocol, and the A* and exact oracles."""

from __future__ import annotations

import math
import pickle
import time
from functools import cache

import gymnasium as gym
import numpy as np
import pytest
from minigrid.envs import DynamicObstaclesEnv as StockEnv
from minigrid.minigrid_env import MiniGridEnv

from envs.dynamic_obstacles import (
    DIR_TO_VEC,
    FORWARD,
    HAZARDS,
    LEFT,
    RIGHT,
    DynamicObstaclesEnv,
    DynamicObstaclesState,
    EnvSnapshot,
    _safest,
    exact_feasible,
    exact_success_rate,
    exact_tables,
    obstacle_moves,
    obstacles_distribution,
    query,
    query_state,
)
from envs.hazard_grid import HazardGridEnv
from envs.protocol import HilqEnv, check_env_protocol
from envs.registry import env_entry, known_envs
from tests.envs.helpers import (
    assert_pickle_round_trip,
    assert_traces_equal,
    check_env_quietly,
    layered_search,
    mid_episode,
    mixed_policy_states,
    play_prefix,
    rollout,
)

IDS = [i for i in known_envs() if "Dynamic-Obstacles" in i]
FIVE = "HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0"
SIX = "HILQ/MiniGrid-Dynamic-Obstacles-6x6-v0"


def make(env_id: str = FIVE, **overrides) -> DynamicObstaclesEnv:
    return env_entry(env_id).make(**overrides)


def constructed(agent_pos, agent_dir, obstacles, env_id: str = FIVE, seed: int = 0, **kw):
    env = make(env_id, **kw)
    env.reset(seed=seed, options={"agent_pos": agent_pos, "agent_dir": agent_dir,
                                  "obstacles": obstacles})  # fmt: skip
    return env


def phi(pos, goal) -> float:
    return abs(pos[0] - goal[0]) + abs(pos[1] - goal[1])


def visited_states(env_id: str, n_episodes: int, seed: int = 0):
    """States of episodes played by a mix of the A* (60%) and random actions (40%)."""
    seeds = range(seed * 1000, seed * 1000 + n_episodes)
    return mixed_policy_states(make(env_id), seeds, lambda e: query(e).action, 0.6, seed)


@cache
def astar_episodes(env_id: str, n: int) -> tuple[list[str], int]:
    """Terminations of `n` seeded A* episodes, and how many of its actions would collide."""
    env = make(env_id)
    causes, risky = [], 0
    for seed in range(n):
        env.reset(seed=seed)
        while True:
            answer = query(env)
            assert answer.safe and math.isfinite(answer.value)
            assert answer.action in answer.optimal_actions
            risky += env.would_terminate(answer.action)
            _, _, term, trunc, info = env.step(answer.action)
            if term or trunc:
                causes.append(info["termination"])
                break
    return causes, risky


# ------------------------------------------------------------------------- spec and protocol
@pytest.mark.parametrize("env_id", IDS)
def test_check_env_on_every_registered_id(env_id):
    env = make(env_id)
    check_env_quietly(env)
    assert env.observation_space == gym.spaces.Box(0, 255, (5, 5, 3), np.uint8)
    assert env.action_space == gym.spaces.Discrete(3)


@pytest.mark.parametrize("env_id", IDS)
def test_every_registered_id_offers_the_protocol(env_id):
    env = make(env_id)
    assert isinstance(env, HilqEnv)
    for seed in range(5):
        check_env_protocol(env, seed=seed)
    assert isinstance(gym.make(env_id).unwrapped, DynamicObstaclesEnv)


def test_registered_kwargs_reach_the_env():
    sizes = {}
    for env_id in IDS:
        env = make(env_id)
        sizes[env_id] = (env.width, env.n_obstacles, env.agent_start_pos, env.max_steps)
    assert sizes[FIVE] == (5, 2, (1, 1), 100)
    assert sizes["HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0"] == (5, 2, None, 100)
    assert sizes[SIX] == (6, 3, (1, 1), 144)
    assert sizes["HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0"] == (8, 4, (1, 1), 256)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"size": 5, "n_obstacles": 2},
        {"size": 5, "n_obstacles": 2, "agent_start_pos": None},
        {"size": 6, "n_obstacles": 3, "agent_view_size": 7},
        {"size": 8, "n_obstacles": 4},
    ],
)
def test_obstacles_observations_and_endings_equal_the_stock_env(kwargs):
    """Same seed and actions: the same obstacle cells, agent pose, image and episode end."""
    view = kwargs.get("agent_view_size", 5)
    ours = DynamicObstaclesEnv(**kwargs)
    stock = StockEnv(**{**kwargs, "agent_view_size": view})
    rng = np.random.default_rng(5)
    steps = 0
    for seed in range(40):
        obs, _ = ours.reset(seed=seed)
        stock_obs, _ = stock.reset(seed=seed)
        np.testing.assert_array_equal(obs, stock_obs["image"])
        for _ in range(60):
            # mostly turns, so that episodes last and obstacles get to move a lot
            a = int(rng.choice(3, p=[0.4, 0.4, 0.2]))
            obs, _, term, trunc, info = ours.step(a)
            stock_obs, stock_reward, s_term, s_trunc, _ = stock.step(a)
            cells = tuple(tuple(int(v) for v in b.cur_pos) for b in stock.obstacles)
            assert ours.state().obstacles == cells
            assert ours.state().agent_pos == tuple(int(v) for v in stock.agent_pos)
            assert ours.agent_dir == stock.agent_dir
            np.testing.assert_array_equal(obs, stock_obs["image"])
            assert (term or trunc) == (s_term or s_trunc)
            assert (info["termination"] in HAZARDS) == (stock_reward == -1)
            steps += 1
            if term or trunc:
                break
    assert steps > 300


@pytest.mark.parametrize(("env_id", "view"), [(FIVE, 5), (FIVE, 3), (SIX, 7)])
def test_gen_obs_equals_minigrids_image_in_every_pose(env_id, view):
    env = make(env_id, agent_view_size=view)
    env.reset(seed=1)
    checked = 0
    for x in range(1, env.width - 1):
        for y in range(1, env.height - 1):
            if (x, y) in {*env.state().obstacles, env.goal_pos}:
                continue
            for d in range(4):
                env.agent_pos, env.agent_dir = (x, y), d
                image = MiniGridEnv.gen_obs(env)["image"]
                np.testing.assert_array_equal(env.gen_obs(), image)
                checked += 1
    assert checked >= 4 * 5


def test_seeded_rollout_is_deterministic():
    actions = np.random.default_rng(7).choice(3, size=100, p=[0.4, 0.4, 0.2]).tolist()
    for seed in range(15):
        assert_traces_equal(
            rollout(make(), seed, actions, True), rollout(make(), seed, actions, True)
        )
    env, starts = make(), set()
    for seed in range(15):  # and different seeds, different episodes
        env.reset(seed=seed)
        starts.add(env.state().obstacles)
    assert len(starts) > 5


def test_pickle_round_trip_mid_episode():
    env = mid_episode(make("HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0"), 3, (LEFT, LEFT, RIGHT))
    assert_pickle_round_trip(env, [0.4, 0.4, 0.2])


@pytest.mark.parametrize("env_id", [FIVE, "HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0", SIX])
def test_snapshot_restore_continues_the_episode_exactly(env_id):
    rng = np.random.default_rng(11)
    continued = 0
    for seed in range(25):
        actions = rng.choice(3, size=80, p=[0.4, 0.4, 0.2]).tolist()
        env = make(env_id)
        env.reset(seed=seed)
        k = int(rng.integers(0, 8))
        if not play_prefix(env, actions[:k]):
            continue
        snap = env.snapshot()
        assert isinstance(snap.state.obstacles, tuple) and len(pickle.dumps(snap)) < 2000
        fresh = make(env_id)  # never reset, and one mid-way through another episode
        used = make(env_id)
        used.reset(seed=seed + 1000)
        used.step(LEFT)
        for clone in (fresh, used):
            np.testing.assert_array_equal(clone.restore(snap), env.gen_obs())
            assert clone.state() == env.state()
        continued += 1
        for a in actions[k:]:
            out = env.step(a)
            for clone in (fresh, used):
                again = clone.step(a)
                np.testing.assert_array_equal(out[0], again[0])
                assert out[1:] == again[1:]
                assert clone.state() == env.state()
            if out[2] or out[3]:
                break
        env.restore(snap)  # and back again, in the env itself
        assert env.state() == snap.state and env.termination is None
    assert continued > 15


def test_a_snapshot_of_another_room_is_refused():
    six = make(SIX)
    six.reset(seed=0)
    snap = six.snapshot()
    with pytest.raises(ValueError, match="does not fit"):
        make(FIVE).restore(snap)
    with pytest.raises(ValueError, match="does not fit"):
        make(SIX, max_steps=10).restore(snap)


def test_would_terminate_agrees_with_step_and_leaves_env_untouched():
    deaths, checked = 0, 0
    for env in visited_states(FIVE, 60, seed=2):
        snap = env.snapshot()
        for a in (LEFT, RIGHT, FORWARD):
            rng_state = env.np_random.bit_generator.state
            dies = env.would_terminate(a)
            assert env.np_random.bit_generator.state == rng_state
            assert env.state() == snap.state
            _, _, term, _, info = env.step(a)
            assert dies == (info["termination"] in HAZARDS)
            assert dies <= term
            deaths += dies
            checked += 1
            env.restore(snap)
    assert checked > 1000 and deaths > 100


# ------------------------------------------------------------------------- rewards, endings
def test_forward_into_an_obstacle_ends_the_episode():
    env = constructed((1, 1), 0, [(2, 1), (1, 3)])
    assert env.would_terminate(FORWARD) and not env.would_terminate(LEFT)
    _, reward, term, trunc, info = env.step(FORWARD)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (True, False, "obstacle", -1.0)
    # the obstacle may have left the cell, and the agent stepped in (stock behaviour)
    expected = -1.0 + phi((1, 1), (3, 3)) - 0.99 * phi(env.agent_pos, (3, 3))
    assert reward == pytest.approx(expected)
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(LEFT)


def test_forward_into_the_wall_ends_the_episode_in_place():
    env = constructed((1, 1), 3, [(3, 1), (1, 3)])  # facing north
    assert env.would_terminate(FORWARD)
    _, reward, term, _, info = env.step(FORWARD)
    assert (term, info["termination"], info["raw_reward"]) == (True, "wall", -1.0)
    assert env.state().agent_pos == (1, 1)
    assert reward == pytest.approx(-1.0 + 4 - 0.99 * 4)


@pytest.mark.parametrize(("max_steps", "agent_dir"), [(100, 1), (3, 3)])
def test_reaching_the_goal_even_on_the_last_step(max_steps, agent_dir):
    env = constructed((3, 2), agent_dir, [(1, 1), (1, 3)], max_steps=max_steps)
    turns = (1 - agent_dir) % 4  # right turns until facing south, onto the goal at (3, 3)
    for _ in range(turns):
        assert env.step(RIGHT)[4] == {"termination": None, "raw_reward": 0.0}
    assert not env.would_terminate(FORWARD)
    _, reward, term, trunc, info = env.step(FORWARD)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (True, False, "goal", 1.0)
    assert env.step_count == 1 + turns and env.state().agent_pos == (3, 3)
    assert reward == pytest.approx(1.0 + 1.0 - 0.0)


def test_timeout_at_max_steps_is_truncated_with_minus_one():
    env = constructed((1, 1), 0, [(3, 1), (1, 3)], max_steps=3)
    for _ in range(2):
        _, reward, term, trunc, info = env.step(LEFT)
        assert (term, trunc, info) == (False, False, {"termination": None, "raw_reward": 0.0})
        assert reward == pytest.approx(4 - 0.99 * 4)
    _, reward, term, trunc, info = env.step(LEFT)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (False, True, "timeout", -1.0)
    assert reward == pytest.approx(-1.0 + 4 - 0.99 * 4)
    with pytest.raises(RuntimeError):
        env.step(LEFT)


def test_an_obstacle_that_moves_in_front_blocks_without_a_collision():
    blocked = 0
    env = constructed((1, 1), 0, [(3, 1), (1, 3)])
    start = env.snapshot()
    for seed in range(60):  # the first obstacle jumps to (2, 1) with probability 1/3
        rng = np.random.default_rng(seed).bit_generator.state
        env.restore(EnvSnapshot(start.state, None, rng))
        assert not env.would_terminate(FORWARD)
        _, _, term, trunc, info = env.step(FORWARD)
        assert not term and not trunc and info["termination"] is None
        if (2, 1) in env.state().obstacles:
            assert env.state().agent_pos == (1, 1)
            blocked += 1
        else:
            assert env.state().agent_pos == (2, 1)
    assert 8 < blocked < 32


@pytest.mark.parametrize("bad", [3, -1, 1.0, "2", np.array([1]), None])
def test_invalid_actions_raise(bad):
    env = make()
    env.reset(seed=0)
    error = ValueError if isinstance(bad, int) else TypeError
    with pytest.raises(error):
        env.step(bad)
    with pytest.raises(error):
        env.would_terminate(bad)
    assert env.step_count == 0
    env.step(np.int64(LEFT))  # numpy integers are integers


def test_invalid_reset_options_are_refused():
    env = make()
    with pytest.raises(ValueError, match="unknown reset options"):
        env.reset(seed=0, options={"lava": []})
    for options in (
        {"agent_pos": (3, 3)},  # the goal
        {"agent_pos": (0, 1)},  # the wall
        {"obstacles": [(1, 1), (2, 2)]},  # on the agent
        {"obstacles": [(2, 2), (2, 2)]},
        {"agent_dir": 4},
    ):
        with pytest.raises(ValueError):
            env.reset(seed=0, options=options)


# ------------------------------------------------------------------------- the rules, pure
def test_obstacle_moves_by_hand():
    # (2, 1) in the 5x5 room, the agent at (3, 1): the free cells of its block are
    # (1, 1), (1, 2), (2, 2), (3, 2) (walls above, the agent, itself): 4 of 9.
    moves = dict(obstacle_moves(5, 5, (3, 1), [(1, 3)], (2, 1)))
    stay = (5 / 9) ** 101  # place_obj(max_tries=100) gives up after 101 rejected draws
    assert set(moves) == {(1, 1), (1, 2), (2, 2), (3, 2), (2, 1)}
    assert moves[(2, 1)] == pytest.approx(stay, rel=1e-12, abs=0)
    # one free cell of 9, (1, 2): it fails to move with probability (8/9) ** 101 ~ 7e-6
    cornered = dict(obstacle_moves(5, 5, (2, 2), [(2, 1)], (1, 1)))
    assert cornered[(1, 1)] == pytest.approx((8 / 9) ** 101, rel=1e-12, abs=0)
    assert cornered[(1, 2)] == pytest.approx(1 - (8 / 9) ** 101, rel=1e-12, abs=0)
    assert moves[(3, 2)] == pytest.approx((1 - stay) / 4)
    # boxed in (4x4 room: the agent and the other obstacle fill the free cells): it stays
    assert obstacle_moves(4, 4, (1, 1), [(1, 2)], (2, 1)) == (((2, 1), 1.0),)
    env = constructed((1, 1), 0, [(2, 1), (1, 2)], env_id=FIVE, size=4)
    for _ in range(30):
        env.step(LEFT)
        assert env.state().obstacles == ((2, 1), (1, 2))
    # it never enters the goal, the agent's cell or the wall
    for pos in [(3, 2), (2, 3), (1, 1), (2, 2)]:
        for cell, p in obstacle_moves(5, 5, (1, 2), [], pos):
            assert cell not in {(3, 3), (1, 2)} and 0 < cell[0] < 4 and 0 < cell[1] < 4
            assert p > 0


@pytest.mark.parametrize(
    ("agent", "obstacles"),
    [((1, 1), ((2, 1), (2, 2))), ((2, 2), ((3, 2), (1, 3)))],
)
def test_the_exact_models_move_distribution_matches_the_env(agent, obstacles):
    """The empirical joint distribution of the obstacles' next cells (many RNG draws from one
    state) against `obstacles_distribution`, cell by cell within 4.5 standard errors."""
    env = constructed(agent, 3, list(obstacles))
    start = env.state()
    model = obstacles_distribution(5, 5, agent, obstacles)
    assert sum(model.values()) == pytest.approx(1.0)
    n, counts = 4000, {}
    env.np_random = np.random.default_rng(123)
    for _ in range(n):
        env.restore(EnvSnapshot(start, None, env.np_random.bit_generator.state))
        env.step(LEFT)
        key = env.state().obstacles
        counts[key] = counts.get(key, 0) + 1
    assert set(counts) <= set(model)  # nothing the model rules out
    for key, p in model.items():
        se = math.sqrt(p * (1 - p) / n)
        assert abs(counts.get(key, 0) / n - p) <= 4.5 * se + 1e-12, (key, p, counts.get(key))
    # and the first obstacle's marginal (it moves first: the others still at their cells)
    marginal = dict(obstacle_moves(5, 5, agent, obstacles[1:], obstacles[0]))
    for cell, p in marginal.items():
        freq = sum(c for key, c in counts.items() if key[0] == cell) / n
        assert abs(freq - p) <= 4.5 * math.sqrt(p * (1 - p) / n) + 1e-12


def test_the_move_distribution_depends_on_the_order():
    # The first obstacle, at (2, 1), has 3 free cells: (3, 1), (1, 2), (2, 2). The second, at
    # (3, 2), then sees (2, 1) freed and (3, 1) or (2, 2) taken: it reaches (2, 2) with
    # probability 1/3 * 1/3 (first went to (3, 1)) + 1/3 * 1/4 (first went to (1, 2)).
    dist = obstacles_distribution(5, 5, (1, 1), ((2, 1), (3, 2)))
    assert sum(dist.values()) == pytest.approx(1.0)
    assert not any(a == b for a, b in dist)
    first = sum(p for (a, _), p in dist.items() if a == (2, 2))
    second = sum(p for (_, b), p in dist.items() if b == (2, 2))
    assert first == pytest.approx(1 / 3, abs=1e-9)
    assert second == pytest.approx(1 / 9 + 1 / 12, abs=1e-9)


# ------------------------------------------------------------------------- A*
def forecast_reference(state: DynamicObstaclesState, t: int) -> set:
    if t == 0:
        return set(state.obstacles)
    goal = state.goal
    return {
        (x, y)
        for x in range(1, state.width - 1)
        for y in range(1, state.height - 1)
        if (x, y) != goal and any(max(abs(x - ox), abs(y - oy)) <= t for ox, oy in state.obstacles)
    }


def static_reference(width: int, height: int) -> dict:
    goal = (width - 2, height - 2)
    poses = [(x, y, d) for x in range(1, width - 1) for y in range(1, height - 1) for d in range(4)]
    dist = {}
    for pose in poses:  # BFS forwards from each pose (tiny rooms)
        frontier, seen, level = [pose], {pose}, 0
        while frontier and pose not in dist:
            level += 1
            nxt = []
            for x, y, d in frontier:
                dx, dy = DIR_TO_VEC[d]
                if (x + dx, y + dy) == goal:
                    dist[pose] = level
                    break
                options = [(x, y, (d - 1) % 4), (x, y, (d + 1) % 4)]
                if 0 < x + dx < width - 1 and 0 < y + dy < height - 1:
                    options.append((x + dx, y + dy, d))
                for o in options:
                    if o not in seen:
                        seen.add(o)
                        nxt.append(o)
            frontier = nxt
    return dist


def astar_reference(state: DynamicObstaclesState, horizon: int) -> dict[int, float]:
    """Arrival time per first action by exhaustive layered search (the reference for A*)."""
    static = static_reference(state.width, state.height)
    forecasts = [forecast_reference(state, t) for t in range(horizon + 1)]

    def moves(x, y, d, t):
        yield LEFT, (x, y, (d - 1) % 4)
        yield RIGHT, (x, y, (d + 1) % 4)
        dx, dy = DIR_TO_VEC[d]
        front = (x + dx, y + dy)
        if front == state.goal:
            yield FORWARD, "goal"
        elif 0 < front[0] < state.width - 1 and 0 < front[1] < state.height - 1:
            if t > horizon or front not in forecasts[t]:
                yield FORWARD, (*front, d)

    arrival, unreached = layered_search(moves, (*state.agent_pos, state.agent_dir), horizon + 1)
    for first, (frontier, t) in unreached.items():  # past the horizon: the obstacle-free distance
        arrival[first] = float(min(t + static[p] for p in frontier))
    return arrival


@pytest.mark.parametrize(("env_id", "horizon"), [(FIVE, 1), (FIVE, 6), (SIX, 3)])
def test_astar_matches_a_brute_force_space_time_search(env_id, horizon):
    checked = 0
    for env in visited_states(env_id, 18, seed=horizon):
        state = env.state()
        answer = query_state(state, "astar", horizon=horizon)
        reference = astar_reference(state, horizon)
        best = min(reference.values())
        assert answer.safe and answer.value == best, state
        assert answer.optimal_actions == {a for a, c in reference.items() if c == best}, state
        checked += 1
    assert checked > 100


def test_astar_on_hand_checked_states():
    env = constructed((1, 1), 0, [(2, 1), (1, 3)])  # an obstacle in front: never forward
    answer = query(env)
    assert FORWARD not in answer.optimal_actions and env.would_terminate(FORWARD)
    assert not env.would_terminate(answer.action)
    env = constructed((3, 1), 1, [(2, 1), (1, 3)])  # two forwards; the goal is never occupied
    answer = query(env)
    assert answer.optimal_actions == {FORWARD} and answer.value == 2.0
    # 6x6, the goal at (4, 4), the agent at (4, 1) facing south: forward into (4, 2) at t = 0,
    # (4, 3) at t = 1, the goal at t = 2, unless an obstacle may be at (4, 3) at t = 1.
    far = constructed((4, 1), 1, [(2, 2), (1, 3), (1, 4)], env_id=SIX)
    assert query(far).value == 3.0 and query(far).optimal_actions == {FORWARD}
    # From (3, 2), (4, 3) is within reach for t >= 1 (and (3, 4) for t >= 2): step to (4, 2)
    # now, wait there facing south until the horizon (6) is passed, then go: 1 + 6 + 2 steps.
    near = constructed((4, 1), 1, [(3, 2), (1, 3), (1, 4)], env_id=SIX)
    assert query(near).value == 9.0 and query(near).optimal_actions == {FORWARD}
    assert query(near, horizon=1).value < 9.0


def test_safest_fallback_never_collides():
    env = constructed((1, 1), 0, [(2, 1), (1, 3)])
    answer = _safest(env.state())
    assert not answer.safe and math.isinf(answer.value)
    assert FORWARD not in answer.optimal_actions and answer.action in answer.optimal_actions
    env = constructed((1, 1), 3, [(2, 2), (1, 3)])  # facing the wall: turn towards the goal
    assert _safest(env.state()).optimal_actions == {RIGHT}


@pytest.mark.parametrize(("env_id", "n"), [(FIVE, 300), (SIX, 60)])
def test_astar_never_collides_and_nearly_always_reaches_the_goal(env_id, n):
    causes, risky = astar_episodes(env_id, n)
    assert risky == 0
    assert not HAZARDS & set(causes)
    # observed 300/300 (5x5) and 200/200 (6x6, 8x8): the only failure left is a timeout
    assert causes.count("goal") / n >= 0.97


def test_astar_on_random_starts_never_collides():
    causes, risky = astar_episodes("HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0", 60)
    assert risky == 0 and causes.count("goal") / 60 >= 0.95


def test_astar_success_is_within_a_few_points_of_the_exact_ceiling():
    n = 300
    causes, _ = astar_episodes(FIVE, n)
    rate, ceiling = causes.count("goal") / n, exact_success_rate(**env_entry(FIVE).kwargs)
    se = math.sqrt(ceiling * (1 - ceiling) / n)
    assert rate <= ceiling + 4 * se + 1e-9  # nothing beats the optimal policy
    assert ceiling - rate <= max(4 * se, 0.03)


def test_query_reads_through_wrappers_and_rejects_bad_input():
    wrapped = gym.make(FIVE)
    wrapped.reset(seed=0)
    assert query(wrapped) == query(wrapped.unwrapped)
    assert query(wrapped, "optimal").kind == "optimal"
    hazard = HazardGridEnv()
    hazard.reset(seed=0)
    for other in (hazard, object()):
        with pytest.raises(TypeError, match="DynamicObstaclesEnv"):
            query(other)
    with pytest.raises(ValueError, match="unknown oracle kind"):
        query(wrapped, "dijkstra")
    with pytest.raises(ValueError, match="horizon"):
        query(wrapped, horizon=0)


# ------------------------------------------------------------------------- the exact solver
@cache
def reference_value(agent, d, obstacles, k, size=5) -> float:
    """P(reach the goal within k steps) by plain recursion over `obstacles_distribution`."""
    if k == 0:
        return 0.0
    goal = (size - 2, size - 2)
    dx, dy = DIR_TO_VEC[d]
    front = (agent[0] + dx, agent[1] + dy)
    moved = obstacles_distribution(size, size, agent, obstacles)
    best = 0.0
    for a in (LEFT, RIGHT, FORWARD):
        if a == FORWARD:
            if front == goal:
                q = 1.0
            elif not (0 < front[0] < size - 1 and 0 < front[1] < size - 1) or front in obstacles:
                q = 0.0
            else:
                q = sum(
                    p * reference_value(agent if front in o else front, d, o, k - 1, size)
                    for o, p in moved.items()
                )
        else:
            nd = (d - 1) % 4 if a == LEFT else (d + 1) % 4
            q = sum(p * reference_value(agent, nd, o, k - 1, size) for o, p in moved.items())
        best = max(best, q)
    return best


def test_exact_tables_equal_a_plain_recursion():
    tables = exact_tables(5, 5, 2, 100)
    rng = np.random.default_rng(4)
    keys = list(tables.index)
    fractional = 0
    for i in rng.choice(len(keys), size=40, replace=False):
        agent, obstacles = keys[i]
        d = int(rng.integers(4))
        for k in (1, 2, 3, 4):
            value = tables.values[k, d, tables.index[agent, obstacles]]
            assert value == pytest.approx(reference_value(agent, d, obstacles, k), abs=1e-12)
            fractional += 0.01 < value < 0.99
    assert fractional > 10
    assert np.all(np.diff(tables.values, axis=0) >= -1e-12)  # more steps never hurt
    assert tables.values.min() >= 0.0 and tables.values.max() <= 1.0 + 1e-12


def test_exact_solver_on_a_hand_checkable_state():
    # Facing south at (3, 1), two steps from the goal at (3, 3): forward now, then forward
    # again, unless the obstacle at (2, 1) jumps to (3, 2) first (1 of its 4 free cells).
    env = constructed((3, 1), 1, [(2, 1), (1, 3)], max_steps=2)
    answer = query(env, "optimal")
    stay = (5 / 9) ** 101  # place_obj(max_tries=100) gives up after 101 rejected draws
    assert answer.value == pytest.approx(1 - (1 - stay) / 4, abs=1e-12)
    assert answer.optimal_actions == {FORWARD} and answer.safe
    env.step(RIGHT)  # one step left, not next to the goal: hopeless, every action ties
    answer = query(env, "optimal")
    assert answer.value == 0.0 and not answer.safe
    assert answer.optimal_actions == {LEFT, RIGHT, FORWARD}
    assert not env.would_terminate(answer.action)  # but it does not walk into the wall
    boxed = constructed((1, 1), 0, [(2, 1), (1, 2)], size=4)  # no way past the obstacles
    assert query(boxed, "optimal").value == 0.0


def test_exact_values_agree_with_monte_carlo_of_the_optimal_policy():
    tables = exact_tables(5, 5, 2, 100)
    k = 4
    picks = [
        (key, d)
        for key, j in tables.index.items()
        for d in range(4)
        if 0.3 < tables.values[k, d, j] < 0.7
    ][::40][:3]
    assert len(picks) == 3
    n = 300
    env = make(FIVE)
    for (agent, obstacles), d in picks:
        start = DynamicObstaclesState(5, 5, (3, 3), agent, d, obstacles, 100 - k, 100)
        value = query_state(start, "optimal").value
        env.np_random = np.random.default_rng(9)
        wins = 0
        for _ in range(n):
            env.restore(EnvSnapshot(start, None, env.np_random.bit_generator.state))
            while True:
                _, _, term, trunc, info = env.step(query(env, "optimal").action)
                if term or trunc:
                    break
            wins += info["termination"] == "goal"
        assert abs(wins / n - value) <= 4 * math.sqrt(value * (1 - value) / n), (start, value)


def test_exact_success_rate_and_feasibility():
    kwargs = dict(env_entry(FIVE).kwargs)
    started = time.perf_counter()
    ceiling = exact_success_rate(**kwargs)
    assert time.perf_counter() - started < 30
    assert 0.99 < ceiling <= 1.0
    assert exact_success_rate(**kwargs) == ceiling  # cached
    random_kwargs = dict(env_entry("HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0").kwargs)
    assert 0.99 < exact_success_rate(**random_kwargs) <= 1.0
    # With few steps the ceiling drops: from (1, 1) facing east the goal is 5 steps away, and
    # a random start is closer on average.
    short = exact_success_rate(**kwargs, max_steps=5)
    assert 0.0 < short < ceiling
    assert exact_success_rate(**kwargs, max_steps=4) == 0.0
    assert exact_success_rate(**random_kwargs, max_steps=5) > short
    assert exact_feasible(**kwargs) and exact_feasible(**env_entry(SIX).kwargs)
    eight = dict(env_entry("HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0").kwargs)
    assert not exact_feasible(**eight)
    assert exact_success_rate(**eight) is None
    env = make("HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="at most"):
        query(env, "optimal")


@pytest.mark.slow
def test_six_by_six_exact_ceiling_and_astar():
    started = time.perf_counter()
    ceiling = exact_success_rate(**env_entry(SIX).kwargs)
    elapsed = time.perf_counter() - started
    assert 0.99 < ceiling <= 1.0 and elapsed < 120
    causes, risky = astar_episodes(SIX, 500)
    assert risky == 0 and ceiling - causes.count("goal") / 500 <= 0.03


@pytest.mark.slow
def test_astar_on_eight_by_eight():
    causes, risky = astar_episodes("HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0", 300)
    assert risky == 0 and causes.count("goal") / 300 >= 0.97


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        # stock MiniGrid plays a negative count as none and reduces too many to size / 2
        ({"size": 6, "n_obstacles": -3}, ValueError, r"n_obstacles must be in 0\.\.4 .*got -3"),
        ({"size": 5, "n_obstacles": 1_000_000}, ValueError, r"n_obstacles must be in 0\.\.3 "),
        ({"size": 6, "n_obstacles": 5}, ValueError, r"in a 6x6 room: at most size // 2 \+ 1"),
        ({"size": 4, "n_obstacles": 3}, ValueError, "one free cell each"),  # stock never ends
        # an empty reason before (MiniGrid's bare assert), Python's comparison error for a str
        ({"size": -5}, ValueError, r"size must be in 4\.\.16 \(walls included.*got -5"),
        ({"size": "6"}, TypeError, r"size must be an integer in 4\.\.16 .*'6' \(str\)"),
        ({"n_obstacles": "four"}, TypeError, r"n_obstacles must be an integer .*'four' \(str\)"),
        ({"n_obstacles": 2.0}, TypeError, r"n_obstacles must be an integer .*2\.0 \(float\)"),
        ({"n_obstacles": True}, TypeError, r"n_obstacles must be an integer .*True \(bool\)"),
        ({"agent_start_pos": (3, 3)}, ValueError, r"agent_start_pos \(3, 3\) must be .* goal"),
        ({"agent_start_pos": (0, 1)}, ValueError, "must be an interior cell"),
        ({"agent_start_pos": "ab"}, TypeError, "agent_start_pos must be a cell"),
        ({"agent_start_dir": 4}, ValueError, r"agent_start_dir must be in 0\.\.3"),
        ({"agent_view_size": 4}, ValueError, "agent_view_size must be odd"),
        ({"max_steps": 0}, ValueError, r"max_steps must be in 1\.\.inf"),
        ({"shaping_gamma": "0.9"}, TypeError, r"shaping_gamma must be a number in \[0, 1\]"),
    ],
)
def test_kwargs_the_stock_env_would_clamp_or_misread_are_refused_with_the_reason(
    kwargs, error, message
):
    # Through the registry (the 5x5 id's own kwargs under these), as a study builds it.
    with pytest.raises(error, match=message):
        make(FIVE, **kwargs)


def test_every_accepted_obstacle_count_is_the_one_built_and_played():
    from envs.dynamic_obstacles import MAX_SIZE, MIN_SIZE, max_obstacles

    assert max_obstacles(5) == 3 and max_obstacles(8) == 5 and max_obstacles(4) == 2
    for size in (MIN_SIZE, 5, 6, 8, MAX_SIZE):
        for n in range(max_obstacles(size) + 1):
            env = make(FIVE, size=size, n_obstacles=n)
            env.reset(seed=size + n)
            # stock MiniGrid keeps each of these counts too (no clamp at the bound)
            assert env.n_obstacles == StockEnv(size=size, n_obstacles=n).n_obstacles == n
            assert len(env.state().obstacles) == n
        with pytest.raises(ValueError, match="n_obstacles must be in"):
            make(FIVE, size=size, n_obstacles=max_obstacles(size) + 1)


def test_a_built_env_that_changed_a_kwarg_is_named_by_the_honour_check():
    # Stock MiniGrid clamps: the check names the kwarg, the value asked and the one built.
    from envs.checks import not_honoured

    stock = StockEnv(size=6, n_obstacles=1_000_000)
    assert not_honoured(stock, {"size": 6, "n_obstacles": 1_000_000}) == [
        "n_obstacles: asked 1000000, built 3"
    ]
    # Ours keeps every kwarg it accepts (None asks for the default: nothing to compare).
    asked = {"size": 6, "n_obstacles": 4, "agent_start_pos": (2, 3), "max_steps": None}
    assert not_honoured(make(SIX, **asked), asked) == []
