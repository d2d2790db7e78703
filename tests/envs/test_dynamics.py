"""One step rule: the env steps with `transition`; the oracles' risks and tables agree with it."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from envs import FORWARD, LEFT, RIGHT, HazardGridEnv, HazardState, ball_successors
from envs.hazard_grid import (
    HAZARDS,
    agent_move,
    ball_can_enter,
    ball_moves,
    free_cells,
    interior_cells,
    transition,
)
from envs.oracle import _death_risk, _layout, exact_tables


def random_env(rng: np.random.Generator) -> HazardGridEnv:
    """An env in a random live state: random lava, ball cell and direction, agent pose."""
    env = HazardGridEnv()
    lava = [env.lava_region[i] for i in rng.choice(len(env.lava_region), 2, replace=False)]
    free = free_cells(env.width, env.height, env.goal_pos, frozenset(lava))
    balls = [c for c in free if c != env.agent_start_pos]  # reset places the agent there
    ball = balls[int(rng.integers(len(balls)))]
    options = {
        "lava": lava,
        "ball": (ball, int(rng.integers(4))),
        "agent_dir": int(rng.integers(4)),
    }
    env.reset(seed=int(rng.integers(2**31)), options=options)
    agents = [c for c in free if c != ball]
    env.agent_pos = agents[int(rng.integers(len(agents)))]
    return env


def every_option(state, action: int) -> list:
    """`transition` for each of the ball's successor options (counted by `ball_successors`)."""
    ball = state.ball_pos
    n = 1 if ball is None else len(ball_successors(state.ball_can_enter, ball, state.ball_dir))
    return [transition(state, action, lambda _n, k=k: k) for k in range(n)]


def test_rule_functions_on_a_known_layout():
    lava = frozenset({(2, 2), (4, 4)})
    assert agent_move(7, 7, 3, 1, 3, FORWARD) == (3, 1, 3)  # the wall stops the agent
    assert agent_move(7, 7, 3, 1, 1, FORWARD) == (3, 2, 1)
    assert agent_move(7, 7, 2, 1, 1, FORWARD) == (2, 2, 1)  # lava is entered like any cell
    assert agent_move(7, 7, 3, 1, 1, LEFT) == (3, 1, 0)
    assert agent_move(7, 7, 3, 1, 0, RIGHT) == (3, 1, 1)
    free = free_cells(7, 7, (3, 5), lava)
    assert len(interior_cells(7, 7)) == 25 and len(free) == 22
    assert set(free) == {c for c in interior_cells(7, 7) if c not in lava | {(3, 5)}}
    assert not ball_can_enter(7, 7, (3, 5), lava, (3, 5))
    assert not ball_can_enter(7, 7, (3, 5), lava, (0, 3))
    assert ball_can_enter(7, 7, (3, 5), lava, (3, 1))  # the agent's cell: the ball may roll in
    env = HazardGridEnv()
    env.reset(seed=0, options={"lava": sorted(lava), "ball": ((1, 1), 0)})
    state = env.state()
    for (cell, d), options in ball_moves(7, 7, (3, 5), lava).items():
        assert state.ball_can_enter(cell)
        assert list(options) == ball_successors(state.ball_can_enter, cell, d)


def test_step_is_transition_of_the_snapshot():
    """`step` does what `transition` says on `state()`, drawing the same bounce from the RNG."""
    rng = np.random.default_rng(0)
    causes = set()
    for _ in range(1000):
        env = random_env(rng)
        action = int(rng.integers(3))
        twin_rng = copy.deepcopy(env.np_random)
        expected = transition(env.state(), action, lambda n, g=twin_rng: int(g.integers(n)))
        _, _, _, _, info = env.step(action)
        assert (env.agent_pos, env.agent_dir, env.ball_pos, env.ball_dir) == expected[:4]
        assert info["termination"] == expected[4]
        assert env.np_random.bit_generator.state == twin_rng.bit_generator.state
        assert env.grid.get(*env.ball_pos).type == "ball"
        causes.add(expected[4])
    assert causes == {None, "lava", "ball", "goal"}


def test_oracle_death_risk_is_the_share_of_ball_options_that_transition_kills():
    """And `would_terminate` agrees with what `step` then does, and with the risk's extremes."""
    rng = np.random.default_rng(1)
    seen = {"lava": 0, "certain": 0, "gamble": 0, "safe": 0}
    for _ in range(600):
        env = random_env(rng)
        state = env.state()
        for action in (LEFT, RIGHT, FORWARD):
            outcomes = every_option(state, action)
            deaths = sum(cause in HAZARDS for *_, cause in outcomes)
            into_lava = outcomes[0][4] == "lava"
            assert _death_risk(state, action) == (deaths / len(outcomes), into_lava)
            twin = pickle.loads(pickle.dumps(env))
            predicted = twin.would_terminate(action)
            _, _, _, _, info = twin.step(action)
            assert predicted == (info["termination"] in HAZARDS)
            if deaths == 0:
                assert not predicted
            elif deaths == len(outcomes):
                assert predicted
            certain = deaths == len(outcomes)
            seen[
                "lava" if into_lava else "certain" if certain else "gamble" if deaths else "safe"
            ] += 1
    assert min(seen.values()) > 20, seen


@pytest.mark.parametrize("has_ball", [True, False])
def test_exact_tables_are_bellman_backups_of_transition(has_ball):
    """Every live state's value is the best expected value over `transition`'s outcomes."""
    env = HazardGridEnv()
    env.reset(seed=0)
    layout = _layout(env.state())
    tables = exact_tables(layout, has_ball, env.max_steps)
    balls = list(tables.ball_index) if has_ball else [None]
    # (row, column, per action [(probability, outcome)]), for states where the agent is alive
    backups = []
    for pose, i in tables.agent_index.items():
        for ball in balls:
            if ball is not None and ball[0] == pose[:2]:
                continue  # the ball on the agent: the episode has already ended
            ball_pos, ball_dir = ball if ball is not None else (None, 0)
            state = HazardState(
                *(layout.width, layout.height, layout.goal, layout.lava),
                *(pose[:2], pose[2], ball_pos, ball_dir, 0, env.max_steps),
            )
            per_action = []
            for action in (LEFT, RIGHT, FORWARD):
                outs = every_option(state, action)
                per_action.append([(1 / len(outs), out) for out in outs])
            backups.append((i, tables.ball_index[ball] if ball else 0, per_action))

    def worth(out, previous: np.ndarray) -> float:
        """The value of one outcome, given the values with one step fewer left."""
        pos, d, ball_pos, ball_dir, cause = out
        if cause is not None:
            return 1.0 if cause == "goal" else 0.0
        j = tables.ball_index[ball_pos, ball_dir] if ball_pos is not None else 0
        return float(previous[tables.agent_index[(*pos, d)], j])

    for k in (1, 2, env.max_steps):
        for i, j, per_action in backups:
            q = [
                sum(p * worth(out, tables.values[k - 1]) for p, out in outs) for outs in per_action
            ]
            best = max(q)
            assert abs(tables.values[k, i, j] - best) <= 1e-12, (k, i, j, q)
            bits = int(tables.masks[k, i, j])
            for a, qa in enumerate(q):
                if qa >= best - 0.5e-9:
                    assert bits >> a & 1, (k, i, j, q)
                elif qa < best - 2e-9:
                    assert not bits >> a & 1, (k, i, j, q)
