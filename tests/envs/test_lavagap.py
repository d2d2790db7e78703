"""MiniGrid LavaGap under HILQ's protocol (`envs.lavagap`): conformance, stock layouts and
dynamics, determinism, snapshots, would_terminate, rewards, and the exact oracle against an
independent solver that only steps the env."""

from __future__ import annotations

import dataclasses
import math
import pickle
from collections import deque
from functools import cache

import gymnasium as gym
import minigrid.envs
import numpy as np
import pytest

from envs.hazard_grid import HazardGridEnv
from envs.lavagap import (
    FORWARD,
    LEFT,
    RIGHT,
    LavaGapEnv,
    exact_success_rate,
    lava_wall,
    layouts,
    query,
)
from envs.protocol import HilqEnv, check_env_protocol
from envs.registry import env_entry, known_envs
from tests.envs.helpers import (
    assert_traces_equal,
    check_env_quietly,
    mid_episode,
    play_prefix,
    rollout,
)

LAVAGAP_IDS = [i for i in known_envs() if "LavaGap" in i]
SIZES = (5, 6, 7)


def pose_of(env) -> tuple[int, int, int]:
    return int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir)


def phi(pos, goal) -> float:
    return abs(pos[0] - goal[0]) + abs(pos[1] - goal[1])


def step_alike(envs, action):
    """Step every env with `action`; all must return the same thing. Returns the first's."""
    results = [e.step(action) for e in envs]
    for obs, *rest in results[1:]:
        np.testing.assert_array_equal(obs, results[0][0])
        assert rest == list(results[0][1:])
    return results[0]


# ------------------------------------------------------------------ the independent solver
@cache
def layout_seeds(size: int) -> dict[tuple[int, int], int]:
    """The first seed that draws each gap (column, row), from the generator itself."""
    env, seeds = LavaGapEnv(size=size), {}
    for seed in range(400):
        env.reset(seed=seed)
        seeds.setdefault(env.gap_pos, seed)
    return seeds


@cache
def solve(size: int, gap: tuple[int, int]):
    """Explore every pose reachable from the start by stepping copies of the env (restore, step),
    then value-iterate the fewest steps to the goal. Returns (snapshots, edges, dist) per pose."""
    env = LavaGapEnv(size=size)
    env.reset(seed=layout_seeds(size)[gap])
    start = pose_of(env)
    snaps, edges, queue = {start: env.snapshot()}, {}, deque([start])
    while queue:
        pose = queue.popleft()
        outs = []
        for a in range(3):
            env.restore(snaps[pose])
            _, _, _, truncated, info = env.step(a)
            assert not truncated
            if info["termination"] in ("goal", "lava"):
                outs.append(info["termination"])
                continue
            nxt = pose_of(env)
            outs.append(nxt)
            if nxt not in snaps:
                snaps[nxt] = env.snapshot()
                queue.append(nxt)
        edges[pose] = outs
    dist = dict.fromkeys(edges, math.inf)

    def cost(out) -> float:
        return 1.0 if out == "goal" else math.inf if out == "lava" else 1.0 + dist[out]

    changed = True
    while changed:  # Bellman-Ford: relax until nothing changes
        changed = False
        for pose, outs in edges.items():
            best = min(cost(o) for o in outs)
            if best < dist[pose]:
                dist[pose], changed = best, True
    costs = {pose: [cost(o) for o in outs] for pose, outs in edges.items()}
    return snaps, costs, dist


# ------------------------------------------------------------------ conformance
@pytest.mark.parametrize("env_id", LAVAGAP_IDS)
def test_check_env_on_every_registered_lavagap_id(env_id):
    env = env_entry(env_id).make()
    check_env_quietly(env)
    assert isinstance(env, LavaGapEnv) and env.width == env_entry(env_id).kwargs["size"]
    assert env.observation_space == gym.spaces.Box(0, 255, (5, 5, 3), np.uint8)
    assert env.action_space == gym.spaces.Discrete(3)
    assert isinstance(gym.make(env_id).unwrapped, LavaGapEnv)


@pytest.mark.parametrize("env_id", LAVAGAP_IDS)
def test_every_registered_lavagap_id_offers_the_protocol(env_id):
    env = env_entry(env_id).make()
    assert isinstance(env, HilqEnv)
    assert env.action_names == ("left", "right", "forward")
    assert set(env.hazards) == {"lava"} and set(env.terminations) == {"goal", "lava", "timeout"}
    for seed in range(5):
        check_env_protocol(env, seed=seed)
    assert env_entry(env_id).expert() is query


def test_agent_view_size_sets_the_observation_shape():
    env = LavaGapEnv(size=7, agent_view_size=7)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (7, 7, 3) == env.observation_space.shape
    assert env.observation_space.contains(obs)


# ------------------------------------------------------------------ stock layouts and dynamics
@pytest.mark.parametrize("size", SIZES)
def test_layouts_are_stock_and_enumerated_with_their_probabilities(size):
    env = LavaGapEnv(size=size)
    enumerated = dict(layouts(size, size))
    assert math.fsum(enumerated.values()) == pytest.approx(1.0)
    drawn = set()
    for seed in range(200):
        env.reset(seed=seed)
        s = env.state()
        assert env.gap_pos in enumerated and s.lava == lava_wall(size, size, env.gap_pos)
        on_grid = {
            (x, y)
            for x in range(size)
            for y in range(size)
            if (o := env.grid.get(x, y)) is not None and o.type == "lava"
        }
        assert on_grid == s.lava
        assert (s.agent_pos, s.agent_dir, s.goal) == ((1, 1), 0, (size - 2, size - 2))
        drawn.add(env.gap_pos)
    assert drawn == set(enumerated)  # different seeds draw every layout, and no other


@pytest.mark.parametrize("size", SIZES)
def test_dynamics_and_observations_match_stock_minigrid(size):
    rng = np.random.default_rng(size)
    ours, stock = LavaGapEnv(size=size), minigrid.envs.LavaGapEnv(size=size, agent_view_size=5)
    steps = 0
    for seed in range(25):
        obs, _ = ours.reset(seed=seed)
        stock_obs, _ = stock.reset(seed=seed)
        np.testing.assert_array_equal(obs, stock_obs["image"])
        assert tuple(stock.gap_pos) == ours.gap_pos
        while True:
            a = int(rng.choice(3, p=[0.2, 0.2, 0.6]))
            obs, _, term, trunc, info = ours.step(a)
            stock_obs, stock_r, stock_term, stock_trunc, _ = stock.step(a)
            steps += 1
            np.testing.assert_array_equal(obs, stock_obs["image"])
            assert pose_of(ours) == (*map(int, stock.agent_pos), int(stock.agent_dir))
            assert (term, trunc) == (stock_term, stock_trunc)
            assert (info["termination"] == "goal") == (stock_r > 0)
            if term or trunc:
                break
    assert steps > 100


# ------------------------------------------------------------------ determinism, pickling
def test_seeded_rollout_is_deterministic():
    actions = np.random.default_rng(7).integers(0, 3, size=100).tolist()
    for size in SIZES:
        for seed in range(6):
            a, b = LavaGapEnv(size=size), LavaGapEnv(size=size)
            assert_traces_equal(rollout(a, seed, actions), rollout(b, seed, actions))
    env = LavaGapEnv(size=7)
    firsts = set()
    for seed in range(20):
        env.reset(seed=seed)
        firsts.add(env.state().lava)
    assert len(firsts) > 5


def test_pickle_round_trip_mid_episode():
    env = mid_episode(LavaGapEnv(size=7), 3, (RIGHT, FORWARD, LEFT))
    clone = pickle.loads(pickle.dumps(env))
    assert clone.state() == env.state() and clone.termination is None
    np.testing.assert_array_equal(clone.grid.encode(), env.grid.encode())
    rng = np.random.default_rng(0)
    for _ in range(60):
        _, _, term, trunc, _ = step_alike((env, clone), int(rng.choice(3, p=[0.3, 0.3, 0.4])))
        if term or trunc:
            break
    # both start the next episode alike too
    np.testing.assert_array_equal(env.reset(seed=9)[0], clone.reset(seed=9)[0])


@pytest.mark.parametrize("size", SIZES)
def test_snapshot_restore_continues_the_episode_exactly(size):
    rng = np.random.default_rng(11)
    continued = 0
    for seed in range(20):
        actions = rng.choice(3, size=60, p=[0.25, 0.25, 0.5]).tolist()
        env = LavaGapEnv(size=size)
        env.reset(seed=seed)
        k = int(rng.integers(0, 6))
        if not play_prefix(env, actions[:k]):
            continue
        snap = env.snapshot()
        assert isinstance(snap.state.lava, frozenset) and isinstance(snap.state.agent_pos, tuple)
        assert len(pickle.dumps(snap)) < 2000  # plain values, no Grid
        fresh = LavaGapEnv(size=size)
        used = LavaGapEnv(size=size)
        used.reset(seed=seed + 1000)
        used.step(FORWARD)
        for clone in (fresh, used):
            obs = clone.restore(snap)
            np.testing.assert_array_equal(obs, env.gen_obs()["image"])
            np.testing.assert_array_equal(clone.grid.encode(), env.grid.encode())
            assert clone.state() == env.state() and clone.gap_pos == env.gap_pos
        trace = []
        for a in actions[k:]:
            out = step_alike((env, fresh, used), a)
            trace.append((out[0].copy(), *out[1:]))
            if out[2] or out[3]:
                break
        env.restore(snap)  # back into the env that went on past it (its grid kept)
        fresh.restore(snap)
        np.testing.assert_array_equal(env.grid.encode(), fresh.grid.encode())
        for a, expected in zip(actions[k:], trace, strict=False):
            obs, *rest = env.step(a)
            np.testing.assert_array_equal(obs, expected[0])
            assert tuple(rest) == expected[1:]
        continued += 1
    assert continued > 10


def test_restore_carries_the_rng_state_to_the_next_reset():
    a, b = LavaGapEnv(size=7), LavaGapEnv(size=7)
    a.reset(seed=5)
    a.step(LEFT)
    b.restore(a.snapshot())
    firsts = [(a.reset()[0], b.reset()[0]) for _ in range(5)]  # unseeded: the RNG goes on
    assert all(np.array_equal(x, y) for x, y in firsts)


def test_a_snapshot_of_another_room_is_refused():
    env = LavaGapEnv(size=7)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="does not fit"):
        LavaGapEnv(size=6).restore(env.snapshot())
    with pytest.raises(ValueError, match="does not fit"):
        LavaGapEnv(size=7, max_steps=10).restore(env.snapshot())


# ------------------------------------------------------------------ would_terminate
def test_would_terminate_agrees_with_step_and_leaves_the_env_unchanged():
    rng = np.random.default_rng(3)
    verdicts = []
    for size in SIZES:
        env, probe = LavaGapEnv(size=size), LavaGapEnv(size=size)
        for seed in range(8):
            env.reset(seed=seed)
            while True:
                snap = env.snapshot()
                for a in (LEFT, RIGHT, FORWARD, np.int64(FORWARD)):
                    dies = env.would_terminate(a)
                    assert isinstance(dies, bool)
                    after = env.snapshot()
                    assert (after.state, after.termination) == (snap.state, snap.termination)
                    assert after.rng == snap.rng
                    probe.restore(snap)
                    _, _, term, _, info = probe.step(a)
                    assert dies == (term and info["termination"] == "lava")
                    verdicts.append(dies)
                _, _, term, trunc, _ = env.step(int(rng.choice(3, p=[0.2, 0.2, 0.6])))
                if term or trunc:
                    break
    assert any(verdicts) and not all(verdicts)


# ------------------------------------------------------------------ rewards and termination
def test_lava_ends_the_episode_with_minus_one():
    env = LavaGapEnv(size=5)
    seed = next(s for s in range(50) if env.reset(seed=s) and env.gap_pos[1] != 1)
    env.reset(seed=seed)  # lava at (2, 1), straight ahead of the start
    assert env.would_terminate(FORWARD)
    _, r, term, trunc, info = env.step(FORWARD)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (True, False, "lava", -1.0)
    assert env.agent_pos == (2, 1)
    assert r == pytest.approx(-1 + phi((1, 1), (3, 3)) - 0.99 * phi((2, 1), (3, 3)))
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(LEFT)


def test_timeout_truncates_with_minus_one():
    env = LavaGapEnv(size=5, max_steps=3)
    env.reset(seed=0)
    for _ in range(2):
        _, r, term, trunc, info = env.step(LEFT)
        assert (term, trunc, info["termination"], info["raw_reward"]) == (False, False, None, 0.0)
        assert r == pytest.approx((1 - 0.99) * phi((1, 1), (3, 3)))
    _, r, term, trunc, info = env.step(LEFT)
    assert (term, trunc, info["termination"], info["raw_reward"]) == (False, True, "timeout", -1.0)
    assert r == pytest.approx(-1 + (1 - 0.99) * phi((1, 1), (3, 3)))
    with pytest.raises(RuntimeError):
        env.step(LEFT)


@pytest.mark.parametrize("size", SIZES)
def test_goal_reward_and_the_shaping_formula_on_every_step(size):
    gamma = 0.9
    for gap in layout_seeds(size):
        d = int(solve(size, gap)[2][(1, 1, 0)])
        seed = layout_seeds(size)[gap]
        # the goal on the very last allowed step counts as the goal; one step fewer times out
        for max_steps, cause in ((d, "goal"), (d - 1, "timeout")):
            env = LavaGapEnv(size=size, max_steps=max_steps, shaping_gamma=gamma)
            _, info = env.reset(seed=seed)
            assert info == {"termination": None, "raw_reward": 0.0}
            goal = env.state().goal
            for t in range(1, max_steps + 1):
                before = env.agent_pos
                _, r, term, trunc, info = env.step(query(env).action)
                raw = info["raw_reward"]
                assert r == pytest.approx(
                    raw + phi(before, goal) - gamma * phi(env.agent_pos, goal)
                )
                if t < max_steps:
                    assert (term, trunc, info["termination"], raw) == (False, False, None, 0.0)
            assert info["termination"] == cause
            if cause == "goal":
                assert (term, trunc, raw, env.agent_pos) == (True, False, 1.0, goal)
            else:
                assert (term, trunc, raw) == (False, True, -1.0)


# ------------------------------------------------------------------ the oracle
@pytest.mark.parametrize("size", SIZES)
def test_following_the_oracle_reaches_the_goal_on_200_seeds(size):
    env = LavaGapEnv(size=size)
    for seed in range(200):
        env.reset(seed=seed)
        plan = query(env).value
        assert plan == solve(size, env.gap_pos)[2][pose_of(env)]
        for t in range(1, int(plan) + 1):
            astar, optimal = query(env, "astar"), query(env, "optimal")
            assert astar.safe and optimal.safe and optimal.value == 1.0
            assert optimal.action == astar.action and astar.value == plan - t + 1
            _, _, term, trunc, info = env.step(astar.action)
        assert (term, trunc, info["termination"]) == (True, False, "goal")


def _first_by_tie_order(actions) -> int:
    return next(a for a in (FORWARD, LEFT, RIGHT) if a in actions)


@pytest.mark.parametrize("size", SIZES)
def test_oracle_matches_an_independent_solver_in_every_reachable_state(size):
    env = LavaGapEnv(size=size)
    checked, ties = 0, 0
    for gap in layout_seeds(size):
        snaps, costs, dist = solve(size, gap)
        assert len(snaps) >= 4 * (gap[0] - 1) * (size - 2)  # every pose left of the lava
        for pose, snap in snaps.items():
            env.restore(snap)
            answer = query(env, "astar")
            shortest = frozenset(a for a in range(3) if costs[pose][a] == dist[pose])
            assert (answer.value, answer.safe, answer.kind) == (dist[pose], True, "astar")
            # every optimal action is on a shortest path, every other action is not
            assert answer.optimal_actions == shortest
            assert answer.action == _first_by_tie_order(shortest)
            ties += {LEFT, RIGHT} <= shortest
            for steps_left in (int(dist[pose]) - 1, int(dist[pose]), int(dist[pose]) + 2):
                state = dataclasses.replace(snap.state, step_count=env.max_steps - steps_left)
                env.restore(dataclasses.replace(snap, state=state))
                best = query(env, "optimal", horizon=1)
                in_time = frozenset(a for a in range(3) if costs[pose][a] <= steps_left)
                if in_time:
                    assert (best.value, best.safe, best.optimal_actions) == (1.0, True, in_time)
                else:
                    assert (best.value, best.safe, best.optimal_actions) == (0.0, False, {0, 1, 2})
                assert best.action == answer.action and best.kind == "optimal"
            checked += 1
    assert checked == sum(len(solve(size, g)[0]) for g in layout_seeds(size)) and ties > 0


@pytest.mark.parametrize("size", SIZES)
def test_exact_success_rate_agrees_with_the_independent_solver(size):
    assert env_entry(f"HILQ/MiniGrid-LavaGapS{size}-v0").exact_success_rate() == 1.0
    starts = sorted(solve(size, gap)[2][(1, 1, 0)] for gap in layout_seeds(size))
    assert len(layout_seeds(size)) == len(layouts(size, size))
    for max_steps in sorted({1, *(int(d) for d in starts), int(starts[-1]) + 1}):
        expected = np.mean([d <= max_steps for d in starts])
        assert exact_success_rate(size=size, max_steps=max_steps) == pytest.approx(expected)


def test_query_reads_through_wrappers_and_rejects_other_envs():
    wrapped = gym.make("HILQ/MiniGrid-LavaGapS6-v0")
    wrapped.reset(seed=4)
    wrapped.step(FORWARD)
    assert query(wrapped) == query(wrapped.unwrapped) == query(wrapped, horizon=30)
    assert query(wrapped, "optimal") == query(wrapped.unwrapped, "optimal")
    other = HazardGridEnv()
    other.reset(seed=0)
    with pytest.raises(TypeError, match="LavaGapEnv"):
        query(other)
    with pytest.raises(TypeError, match="LavaGapEnv"):
        query(object())
    with pytest.raises(ValueError, match="'astar', 'optimal'"):
        query(wrapped, "dijkstra")


def test_a_layout_without_a_path_is_unsafe_for_both_kinds():
    env = LavaGapEnv(size=6)
    env.reset(seed=0)
    snap = env.snapshot()
    wall = frozenset((2, y) for y in range(1, 5))  # the lava column with no gap
    env.restore(dataclasses.replace(snap, state=dataclasses.replace(snap.state, lava=wall)))
    assert env.gap_pos is None and env.would_terminate(FORWARD)
    astar, optimal = query(env, "astar"), query(env, "optimal")
    assert (astar.safe, astar.value, astar.optimal_actions) == (False, math.inf, {LEFT, RIGHT})
    assert (optimal.safe, optimal.value, optimal.optimal_actions) == (False, 0.0, {0, 1, 2})
    assert astar.action == optimal.action == LEFT  # never into the lava


def test_query_on_an_ended_episode_is_refused():
    env = LavaGapEnv(size=5)
    seed = next(s for s in range(50) if env.reset(seed=s) and env.gap_pos[1] != 1)
    env.reset(seed=seed)
    env.step(FORWARD)  # into the lava
    with pytest.raises(ValueError, match="ended"):
        query(env)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    ("action", "error"),
    [(3, ValueError), (-1, ValueError), (6, ValueError), (2.0, TypeError), ("forward", TypeError)],
)
def test_invalid_actions_are_refused_and_change_nothing(action, error):
    env = LavaGapEnv(size=6)
    env.reset(seed=1)
    before = env.snapshot()
    with pytest.raises(error):
        env.step(action)
    with pytest.raises(error):
        env.would_terminate(action)
    after = env.snapshot()
    assert (after.state, after.termination, after.rng) == (before.state, None, before.rng)
    env.step(np.int64(FORWARD))  # numpy integers are actions


@pytest.mark.parametrize(
    ("kwargs", "error"),
    [
        ({"size": 4}, ValueError),
        ({"size": 16}, ValueError),
        ({"size": 5.0}, TypeError),
        ({"size": 7, "max_steps": 0}, ValueError),
        ({"size": 7, "agent_view_size": 4}, ValueError),
        ({"size": 7, "see_through_walls": True}, TypeError),  # stock occlusion is fixed
    ],
)
def test_bad_constructor_arguments_are_refused(kwargs, error):
    with pytest.raises(error):
        LavaGapEnv(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"size": "7"}, TypeError, r"size must be an integer in 5\.\.15 .*'7' \(str\)"),
        ({"size": 16}, ValueError, r"size must be in 5\.\.15 \(stock MiniGrid asserts 5"),
        ({"size": 7, "agent_view_size": 7.0}, TypeError, "agent_view_size must be an integer"),
        ({"size": 7, "agent_view_size": 4}, ValueError, "agent_view_size must be odd"),
        ({"size": 7, "max_steps": True}, TypeError, "max_steps must be an integer"),
        ({"size": 7, "shaping_gamma": "x"}, TypeError, "shaping_gamma must be a number"),
    ],
)
def test_refused_kwargs_say_which_kwarg_and_what_is_allowed(kwargs, error, message):
    with pytest.raises(error, match=message):
        LavaGapEnv(**kwargs)


def test_reset_options_are_refused():
    with pytest.raises(ValueError, match="no reset options"):
        LavaGapEnv(size=5).reset(seed=0, options={"lava": []})
    LavaGapEnv(size=5).reset(seed=0, options={})  # gymnasium's checker passes an empty dict
