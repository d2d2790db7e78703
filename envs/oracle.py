"""Experts with full observability: a space-time A* (the paper's oracle) and an exact planner.

`query(env)` reads the full state of a `HazardGridEnv` and returns the expert's action together
with the *set* of optimal first actions, so that an agent's action can be scored against ties.

- `astar`: the first action of a shortest path over (x, y, direction, time) that never shares
  a cell with any cell the ball can possibly occupy at that time, over `horizon` steps (one cell
  while its path is straight, every bounce option after a bounce). Beyond the horizon the ball
  is ignored, and the remaining cost is the exact lava-only distance, which also serves as the
  (consistent) A* heuristic.
- `optimal`: finite-horizon value iteration of the probability of reaching the goal within the
  steps left, over the full state (agent pose x ball pose), per lava layout, vectorised with
  numpy and cached, so a query is a table look-up. Its optimal actions are those within 1e-9 of
  the best value: the ceiling of any policy in this environment.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from itertools import combinations
from pathlib import Path
from typing import Any, Literal

import numpy as np

from envs.base import (
    DEFAULT_HORIZON,
    TIE_ORDER,
    TIE_TOL,
    GridOracle,
    astar_costs,
    best_of,
    goal_distances,
    pick,
)
from envs.hazard_grid import (
    FORWARD,
    HAZARDS,
    LEFT,
    RIGHT,
    Cell,
    HazardGridEnv,
    HazardState,
    Outcome,
    ball_moves,
    free_cells,
    interior_cells,
    transition,
)
from envs.protocol import OracleAnswer

OracleKind = Literal["astar", "optimal"]
ACTIONS = (LEFT, RIGHT, FORWARD)  # == (0, 1, 2): an action is its own index
Pose = tuple[int, int, int]  # (x, y, direction)
Steps = dict[Pose, tuple[tuple[Pose, str | None], ...]]  # pose -> per action (next pose, cause)


# --------------------------------------------------------------------------- static layout
@dataclass(frozen=True, slots=True)
class _Layout:
    """What never changes within an episode: the room, the goal and the lava (a cache key)."""

    width: int
    height: int
    goal: Cell
    lava: frozenset[Cell]


def _layout(state: HazardState) -> _Layout:
    """The static part of `state`."""
    return _Layout(state.width, state.height, state.goal, state.lava)


def _poses(layout: _Layout) -> list[Pose]:
    """Every pose on a free cell (neither lava nor the goal), x-major: the tables' row order."""
    return [(x, y, d) for x, y in sorted(free_cells(*_fields(layout))) for d in range(4)]


def _fields(layout: _Layout) -> tuple[int, int, Cell, frozenset[Cell]]:
    """(width, height, goal, lava), the arguments of the env's layout functions."""
    return layout.width, layout.height, layout.goal, layout.lava


def _snapshot(layout: _Layout, pose: Pose, ball: tuple[Cell, int] | None) -> HazardState:
    """A state of `layout` with the agent at `pose` and the ball at (cell, direction) or none."""
    ball_pos, ball_dir = ball if ball is not None else (None, 0)
    # The step counts are not read by `transition`.
    return HazardState(*_fields(layout), (pose[0], pose[1]), pose[2], ball_pos, ball_dir, 0, 1)


def _option(k: int) -> Callable[[int], int]:
    """A `draw` for `transition` that always takes the ball's bounce option `k`."""
    return lambda n: k


@lru_cache(maxsize=256)
def _agent_steps(layout: _Layout) -> Steps:
    """Per interior pose, what `transition` does for each action with no ball: (pose, cause)."""
    steps = {}
    for x, y in interior_cells(layout.width, layout.height):
        for d in range(4):
            state = _snapshot(layout, (x, y, d), None)
            outcomes = (transition(state, a, _option(0)) for a in ACTIONS)
            steps[x, y, d] = tuple(((*pos, nd), cause) for pos, nd, _, _, cause in outcomes)
    return steps


def _outcomes(state: HazardState, action: int) -> list[Outcome]:
    """`transition` once for each of the ball's equally likely bounce options, in order."""
    n_options = 1

    def first(n: int) -> int:
        """Take the first option, noting how many there are."""
        nonlocal n_options
        n_options = n
        return 0

    outcomes = [transition(state, action, first)]
    outcomes += [transition(state, action, _option(k)) for k in range(1, n_options)]
    return outcomes


def _death_risk(state: HazardState, action: int) -> tuple[float, bool]:
    """The exact chance that `action` ends the episode in a hazard now; whether it is lava."""
    outcomes = _outcomes(state, action)
    deaths = sum(cause in HAZARDS for *_, cause in outcomes)
    return deaths / len(outcomes), outcomes[0][4] == "lava"  # lava does not depend on the ball


@lru_cache(maxsize=256)
def static_distance(layout: _Layout) -> dict[Pose, float]:
    """Fewest steps from each pose to the goal, avoiding lava and ignoring the ball."""
    return goal_distances(_poses(layout), _agent_steps(layout).__getitem__, HAZARDS)


# --------------------------------------------------------------------------- A*
def ball_forecast(state: HazardState, horizon: int) -> list[frozenset[Cell]]:
    """Every cell the ball can occupy at t = 0..horizon (empty sets when there is no ball)."""
    if state.ball_pos is None:
        return [frozenset()] * (horizon + 1)
    moves = ball_moves(state.width, state.height, state.goal, state.lava)
    current = {(state.ball_pos, state.ball_dir)}
    cells = [frozenset({state.ball_pos})]
    for _ in range(horizon):
        current = {nxt for ball in current for nxt in moves[ball]}
        cells.append(frozenset(pos for pos, _ in current))
    return cells


def _edge(
    steps: Steps,
    ball: list[frozenset[Cell]],
    pose: Pose,
    t: int,
    action: int,
) -> Pose | str | None:
    """Outcome of `action` from `pose` at time t: the next pose, "goal", or None if unsafe."""
    horizon = len(ball) - 1
    nxt, cause = steps[pose][action]
    if cause in HAZARDS:
        return None
    cell = (nxt[0], nxt[1])
    if cell != (pose[0], pose[1]) and t <= horizon and cell in ball[t]:
        return None  # walking into a cell the ball may be in now
    if cause == "goal":
        return "goal"
    if t + 1 <= horizon and cell in ball[t + 1]:
        return None  # the ball may roll into us
    return nxt


def astar(state: HazardState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The paper's oracle: the first action of a shortest path avoiding every possible ball cell."""
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    layout = _layout(state)
    dist = static_distance(layout)
    steps = _agent_steps(layout)
    ball = ball_forecast(state, horizon)
    pose = (state.agent_pos[0], state.agent_pos[1], state.agent_dir)

    def edge(here: Pose, t: int, action: int) -> Pose | str | None:
        """`_edge` on this state's tables."""
        return _edge(steps, ball, here, t, action)

    best, optimal_set = best_of(astar_costs(edge, dist, pose, horizon))
    if optimal_set:
        return OracleAnswer(pick(optimal_set), optimal_set, True, best, "astar")
    return _safest(state, steps, dist, ball)


def _survival_depth(steps: Steps, ball: list[frozenset[Cell]], pose: Pose) -> int:
    """How many steps past the first one can surely be survived from `pose` (up to the horizon)."""
    frontier, depth = {pose}, 1
    for t in range(1, len(ball) - 1):
        nxt = set()
        for here in frontier:
            for a in ACTIONS:
                out = _edge(steps, ball, here, t, a)
                if isinstance(out, tuple):
                    nxt.add(out)
        if not nxt:
            break
        frontier, depth = nxt, depth + 1
    return depth


def _safest(
    state: HazardState,
    steps: Steps,
    dist: dict[Pose, float],
    ball: list[frozenset[Cell]],
) -> OracleAnswer:
    """No surely safe path: least chance of dying now, then longest sure survival, then closest."""
    here = (state.agent_pos[0], state.agent_pos[1], state.agent_dir)
    keys = {}
    for a in ACTIONS:
        pose, _ = steps[here][a]
        sure = _edge(steps, ball, here, 0, a)
        depth = _survival_depth(steps, ball, pose) if isinstance(sure, tuple) else 0
        keys[a] = (*_death_risk(state, a), -depth, dist.get(pose, math.inf))
    best = min(keys.values())
    optimal_set = frozenset(a for a, k in keys.items() if k == best)
    return OracleAnswer(pick(optimal_set), optimal_set, False, math.inf, "astar")


# --------------------------------------------------------------------------- exact planner
@dataclass(frozen=True)
class ExactTables:
    """Finite-horizon value iteration results for one layout (and ball on/off)."""

    agent_index: dict[Pose, int]  # pose -> row
    ball_index: dict[tuple[Cell, int], int]  # (cell, direction) -> column; {None: 0} without ball
    values: np.ndarray  # float64 (K + 1, n_agent, n_ball): P(reach the goal within k steps)
    masks: np.ndarray  # uint8 (K + 1, n_agent, n_ball): bit a set iff action a is optimal


@lru_cache(maxsize=128)
def exact_tables(layout: _Layout, has_ball: bool, max_steps: int) -> ExactTables:
    """Value iteration V_k(s) = max_a E[V_{k-1}(s')] with V_0 = 0 and reaching the goal worth 1."""
    poses = _poses(layout)
    agent_index = {p: i for i, p in enumerate(poses)}
    n_a = len(poses)
    steps = _agent_steps(layout)
    balls = [((x, y), d) for x, y, d in poses] if has_ball else []  # the ball roams the same cells
    if has_ball:
        ball_index = {b: j for j, b in enumerate(balls)}
        moves = ball_moves(*_fields(layout))
        trans = np.zeros((len(balls), len(balls)))
        for j, b in enumerate(balls):
            options = moves[b]
            for nxt in options:
                trans[j, ball_index[nxt]] += 1.0 / len(options)
        ball_cell = np.array([layout.width * c[1] + c[0] for c, _ in balls])
    else:
        ball_index = {None: 0}  # type: ignore[dict-item]
        trans = np.ones((1, 1))
        ball_cell = np.array([-1])
    agent_cell = np.array([layout.width * y + x for x, y, _ in poses])
    # collide[i, j]: the ball in column j sits on the cell of agent row i (after both moved,
    # that is `transition`'s ball rolling into the agent).
    collide = agent_cell[:, None] == ball_cell[None, :]
    dead_row, goal_row = n_a, n_a + 1
    nxt_rows = np.empty((3, n_a), dtype=np.intp)
    forward_blocked = np.zeros((n_a, len(ball_cell)), dtype=bool)  # walking into the ball
    for i, pose in enumerate(poses):
        for a, (nxt, cause) in enumerate(steps[pose]):
            if cause in HAZARDS:
                nxt_rows[a, i] = dead_row
            elif cause == "goal":
                nxt_rows[a, i] = goal_row
            else:
                nxt_rows[a, i] = agent_index[nxt]
        # Only a ball on the free cell the agent steps onto can be walked into (a ball anywhere
        # else can only roll in, which `collide` covers); ask the env what happens then.
        nxt, cause = steps[pose][FORWARD]
        if has_ball and cause is None and nxt[:2] != pose[:2]:
            for d in range(4):
                j = ball_index[nxt[:2], d]
                risk, _ = _death_risk(_snapshot(layout, pose, balls[j]), FORWARD)
                forward_blocked[i, j] = risk == 1.0

    values = np.zeros((max_steps + 1, n_a, len(ball_cell)))
    masks = np.zeros((max_steps + 1, n_a, len(ball_cell)), dtype=np.uint8)
    extended = np.zeros((n_a + 2, len(ball_cell)))
    extended[goal_row] = 1.0
    for k in range(1, max_steps + 1):
        # After the agent's move to row r and the ball's move from j to j': alive iff no overlap.
        survive = np.where(collide, 0.0, values[k - 1])
        extended[:n_a] = survive @ trans.T  # [r, j] = E_j'[V_{k-1}(r, j') * alive]
        q = extended[nxt_rows]  # (3, n_a, n_ball)
        q[FORWARD][forward_blocked] = 0.0
        best = q.max(axis=0)
        values[k] = best
        masks[k] = ((q >= best - TIE_TOL) * (1 << np.arange(3))[:, None, None]).sum(axis=0)
    return ExactTables(agent_index, ball_index, values, masks)


# The exact tables hold (max_steps + 1) x agent poses x ball poses values and masks: bounded so
# that one table stays within a few hundred MB (the 7x7 room with 100 steps needs 1.0M).
MAX_EXACT_CELLS = 2**25


def exact_cells(size: int, has_ball: bool, max_steps: int) -> int:
    """How many entries the exact tables of a `size` room with `max_steps` steps hold."""
    poses = (size - 2) ** 2 * 4
    return (max_steps + 1) * poses * (poses if has_ball else 1)


def exact_feasible(**env_kwargs: Any) -> bool:
    """Whether the env is small enough to be solved exactly (`MAX_EXACT_CELLS`)."""
    env = HazardGridEnv(**env_kwargs)
    return exact_cells(env.width, env.n_balls > 0, env.max_steps) <= MAX_EXACT_CELLS


def optimal(state: HazardState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The exact planner: a table look-up of the finite-horizon optimal actions (`horizon`
    unused: the tables look to the end of the episode)."""
    layout = _layout(state)
    cells = exact_cells(layout.width, state.ball_pos is not None, state.max_steps)
    if cells > MAX_EXACT_CELLS:
        raise ValueError(
            f"the exact oracle's tables would hold {cells:_} entries, at most {MAX_EXACT_CELLS:_}"
        )
    tables = exact_tables(layout, state.ball_pos is not None, state.max_steps)
    k = max(state.max_steps - state.step_count, 1)
    i = tables.agent_index[(*state.agent_pos, state.agent_dir)]
    j = tables.ball_index[(state.ball_pos, state.ball_dir)] if state.ball_pos is not None else 0
    bits = int(tables.masks[k, i, j])
    optimal_set = frozenset(a for a in ACTIONS if bits >> a & 1)
    value = float(tables.values[k, i, j])
    action = pick(optimal_set)
    if value == 0.0 and len(optimal_set) > 1:  # hopeless (cornered): at least survive this step
        action = min(
            sorted(optimal_set, key=TIE_ORDER.index),
            key=lambda a: _death_risk(state, a),
        )
    return OracleAnswer(action, optimal_set, value > 0.0, value, "optimal")


# The expert the registry names: `query(env, kind, *, horizon)`, and on a state.
query = GridOracle("HazardGrid", HazardGridEnv, {"astar": astar, "optimal": optimal})
query_state = query.answer


def _layouts(env: HazardGridEnv) -> Iterator[frozenset[Cell]]:
    """Every lava layout the env can draw."""
    for combo in combinations(env.lava_region, env.n_lava):
        yield frozenset(combo)


CACHE_ENV = "HILQ_CACHE_DIR"  # where computed ceilings are kept (default ~/.cache/hilq)


def _cache_file(env_kwargs: dict[str, Any]) -> Path:
    """The ceiling's cache file: keyed by the env kwargs and the source of the rules and of
    the value iteration (any change to either computes afresh)."""
    here = Path(__file__).resolve().parent
    digest = hashlib.sha256(json.dumps(env_kwargs, sort_keys=True, default=str).encode())
    for module in ("oracle.py", "hazard_grid.py"):
        digest.update((here / module).read_bytes())
    root = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "hilq")
    return root / "exact_success_rate" / f"{digest.hexdigest()[:32]}.json"


def exact_success_rate(**env_kwargs: Any) -> float:
    """`compute_exact_success_rate`, kept on disk (`HILQ_CACHE_DIR`, default ~/.cache/hilq):
    the value iteration takes ~15 s, and every report of a study reads it."""
    path = _cache_file(env_kwargs)
    try:
        return float(json.loads(path.read_text())["value"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    value = compute_exact_success_rate(**env_kwargs)
    try:  # a read-only home only costs the recomputation next time
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        tmp.write_text(json.dumps({"value": value, "env_kwargs": env_kwargs}, default=str))
        tmp.replace(path)
    except OSError:
        pass
    return value


def compute_exact_success_rate(**env_kwargs: Any) -> float:
    """The exact probability that an optimal policy reaches the goal, over the env's start
    distribution (uniform lava layout, ball cell and direction, and the random start direction);
    NaN where the env is too large to solve exactly (`exact_feasible`)."""
    if not exact_feasible(**env_kwargs):
        return float("nan")
    env = HazardGridEnv(**env_kwargs)
    p_rand = env.random_start_dir_prob
    total, n_layouts = 0.0, 0
    for lava in _layouts(env):
        layout = _Layout(env.width, env.height, env.goal_pos, lava)
        tables = exact_tables(layout, env.n_balls > 0, env.max_steps)
        v = tables.values[env.max_steps]

        def start_value(direction: int, v: np.ndarray = v, tables: ExactTables = tables) -> float:
            row = v[tables.agent_index[(*env.agent_start_pos, direction)]]
            if env.n_balls == 0:
                return float(row[0])
            cells = [
                j for (cell, _d), j in tables.ball_index.items() if cell != env.agent_start_pos
            ]
            return float(row[cells].mean())

        fixed = start_value(env.agent_start_dir)
        mixed = np.mean([start_value(d) for d in range(4)])
        total += (1 - p_rand) * fixed + p_rand * mixed
        n_layouts += 1
    return total / n_layouts
