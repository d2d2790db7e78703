"""MiniGrid's Dynamic-Obstacles room with HILQ's environment protocol, and its two oracles.

`DynamicObstaclesEnv` is the stock `minigrid.envs.DynamicObstaclesEnv` (same layout, same
obstacle moves, drawn from the same random numbers) made to offer `envs.protocol.HilqEnv`:
HILQ's rewards, `termination` in `info`, `would_terminate`, `snapshot` / `restore`, and actions
that are never remapped. The rules of one obstacle move are written down once, in
`obstacle_moves`, for the oracles; the env itself moves its obstacles with the stock
`place_obj`, so that it draws exactly the stock random numbers (the tests check the two agree).

The oracles (`query(env, kind)`):

- `astar`: a space-time A* over (x, y, direction, t). In this room only one thing is dangerous:
  `forward` when the cell in front holds a wall or an obstacle *at decision time* (an obstacle
  that moves into the cell the agent steps to merely blocks it, and none can enter the agent's
  own cell). So the plan never takes `forward` at time t into a wall or into a cell some
  obstacle may occupy at t: at t = 0 the obstacles' cells exactly, at 1 <= t <= `horizon` every
  cell within Chebyshev distance t of an obstacle (each step moves an obstacle by at most one
  cell, diagonals included), past the horizon no obstacle. The remaining cost past the horizon,
  and the (consistent) heuristic, is the obstacle-free distance. Guarantees: the action
  returned never ends the episode (the check at t = 0 is exact), so an agent that follows the
  oracle at every step never collides; a plan always exists (turning in place is never
  dangerous), so `safe` is True and `value` finite for every state of this room. `value` is the
  plan's length: a forward that an obstacle blocks only delays it, so it is a lower bound on
  the steps that plan takes.
- `optimal`: exact finite-horizon value iteration of P(reach the goal within the steps left)
  over (agent pose, obstacle cells in order), with the exact stock move distribution (the
  101 rejection-sampling draws of `place_obj(max_tries=100)`, the obstacles moving one after the
  other). The obstacles' joint move is applied as the product of one sparse kernel per obstacle
  (at most nine outcomes each), so a step of the iteration costs O(states x 9 x obstacles).
  Feasible for the 5x5 room (1,344 states, 100 steps: ~0.1 s) and the 6x6 room with three
  obstacles (131,040 states, 144 steps: ~10 s, ~170 MB of tables); not for 8x8 with four
  (`exact_feasible`, `MAX_EXACT_ENTRIES`). Reaching the goal within the step limit is all but
  certain in these rooms (the 5x5 ceiling is 1 - 7e-13), so early in an episode nearly every
  action that does not collide is within `TIE_TOL` of the best: `optimal_actions` is wide.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from itertools import permutations
from typing import Any, ClassVar, Literal

import numpy as np
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Goal
from minigrid.envs import DynamicObstaclesEnv as StockDynamicObstaclesEnv

from envs import checks
from envs.base import (
    ACTIONS,
    DEFAULT_HORIZON,
    DIR_TO_VEC,
    FORWARD,
    LEFT,
    RIGHT,
    TIE_TOL,
    Cell,
    GridOracle,
    HilqGridEnv,
    Pose,
    astar_costs,
    best_of,
    goal_distances,
    is_interior,
    padded_encoding,
    pick,
    view_of,
)
from envs.base import EnvSnapshot as EnvSnapshot  # re-exported: what `snapshot` returns
from envs.protocol import OracleAnswer

TERMINATIONS = ("goal", "obstacle", "wall", "timeout")
HAZARDS = frozenset({"obstacle", "wall"})
# The stock step re-places each obstacle with `place_obj(max_tries=100)`, which gives up (and
# leaves the obstacle where it is) only once `num_tries > max_tries`: after 101 draws.
PLACE_MAX_TRIES = 100
PLACE_DRAWS = PLACE_MAX_TRIES + 1
# The exact tables hold (max_steps + 1) x 4 x (agent cell, obstacle cells) float64 values and
# uint8 masks: bounded so that one table stays within a few hundred MB (6x6 with 3: 19.0M).
MAX_EXACT_ENTRIES = 2**25
# A room's side (walls included): a free cell besides the start and the goal at least, up to
# the largest stock MiniGrid registers (5, 6, 8 and 16).
MIN_SIZE, MAX_SIZE = 4, 16

OracleKind = Literal["astar", "optimal"]


@dataclass(frozen=True, slots=True)
class DynamicObstaclesState:
    """Everything that determines the future of an episode, apart from the RNG."""

    width: int
    height: int
    goal: Cell
    agent_pos: Cell
    agent_dir: int
    obstacles: tuple[Cell, ...]  # in the order they move
    step_count: int
    max_steps: int

    @property
    def front(self) -> Cell:
        """The cell in front of the agent."""
        dx, dy = DIR_TO_VEC[self.agent_dir]
        return self.agent_pos[0] + dx, self.agent_pos[1] + dy

    def collision(self, action: int) -> str | None:
        """The hazard `action` runs into now ("wall", "obstacle") or None (see `collision`)."""
        return collision(self.width, self.height, self.obstacles, self.front, action)


# ------------------------------------------------------------------------- the rules, pure
def goal_of(width: int, height: int) -> Cell:
    """The goal's cell: the bottom-right interior corner (as stock)."""
    return width - 2, height - 2


def max_obstacles(size: int) -> int:
    """The most obstacles a `size` x `size` room holds as asked: stock MiniGrid keeps
    `n <= size / 2 + 1` (it reduces more to size / 2), and each needs a free cell of its own
    besides the agent's (more would make the stock placement loop forever)."""
    return min(size // 2 + 1, len(free_cells(size, size)) - 1)


def free_cells(width: int, height: int) -> tuple[Cell, ...]:
    """The interior cells other than the goal, row by row (where agent and obstacles can be)."""
    goal = goal_of(width, height)
    return tuple(
        (x, y) for y in range(1, height - 1) for x in range(1, width - 1) if (x, y) != goal
    )


def collision(
    width: int, height: int, obstacles: Iterable[Cell], front: Cell, action: int
) -> str | None:
    """What `action` collides with, read before anything moves: forward into a wall or an
    obstacle ends the episode ("wall" / "obstacle"); anything else (the goal included) is None."""
    if action != FORWARD:
        return None
    if not is_interior(width, height, front):
        return "wall"
    return "obstacle" if front in tuple(obstacles) else None


def obstacle_moves(
    width: int, height: int, agent: Cell, others: Iterable[Cell], pos: Cell
) -> tuple[tuple[Cell, float], ...]:
    """The distribution of one obstacle's next cell, as the stock step draws it.

    `place_obj(top=pos - (1, 1), size=(3, 3), max_tries=100)` draws a cell uniformly from the
    3x3 block around `pos` (clipped to the grid) up to 101 times, rejecting any cell that holds
    an object (a wall, the goal, another obstacle, the obstacle itself) or the agent; if every
    draw is rejected the obstacle stays. `others` are the other obstacles' cells at the moment
    it moves (the earlier ones already moved). Returns (cell, probability) pairs, the staying
    one last, summing to 1.
    """
    goal, blocked = goal_of(width, height), {agent, pos, *others}
    x0, y0 = max(pos[0] - 1, 0), max(pos[1] - 1, 0)
    block = [(x, y) for y in range(y0, min(y0 + 3, height)) for x in range(x0, min(x0 + 3, width))]
    free = [c for c in block if is_interior(width, height, c) and c != goal and c not in blocked]
    stay = (1.0 - len(free) / len(block)) ** PLACE_DRAWS
    each = (1.0 - stay) / len(free) if free else 0.0
    return (*((c, each) for c in free), (pos, stay))


def obstacles_distribution(
    width: int, height: int, agent: Cell, obstacles: tuple[Cell, ...]
) -> dict[tuple[Cell, ...], float]:
    """The distribution of all obstacles' next cells: they move one after the other, each by
    `obstacle_moves` given the cells of the others at that moment (the agent's is excluded)."""
    dist = {tuple(obstacles): 1.0}
    for i in range(len(obstacles)):
        nxt: dict[tuple[Cell, ...], float] = {}
        for cells, p in dist.items():
            others = cells[:i] + cells[i + 1 :]
            for cell, q in obstacle_moves(width, height, agent, others, cells[i]):
                if q > 0.0:
                    key = (*cells[:i], cell, *cells[i + 1 :])
                    nxt[key] = nxt.get(key, 0.0) + p * q
        dist = nxt
    return dist


# ------------------------------------------------------------------------- the env
class DynamicObstaclesEnv(HilqGridEnv, StockDynamicObstaclesEnv):
    """
    ## Description

    MiniGrid's Dynamic-Obstacles room, unchanged in layout and dynamics: an empty room inside
    an outer wall, the green goal in the bottom-right interior corner (size - 2, size - 2), and
    `n_obstacles` balls that jump at random every step. The agent starts in the top-left
    interior corner (1, 1) facing east (or, with `agent_start_pos=None`, on a uniformly random
    free cell facing a random direction); the obstacles start on uniformly random free cells.
    Walking forward into an obstacle, or into the wall, ends the episode.

    ## Mission Space

    "get to the green goal square" (not part of the observation).

    ## Action Space

    | Num | Name    | Action       |
    |-----|---------|--------------|
    | 0   | left    | Turn left    |
    | 1   | right   | Turn right   |
    | 2   | forward | Move forward |

    `Discrete(3)`. Any other value raises ValueError, a non-integer TypeError (stock maps an
    invalid action to 0 silently; HILQ never remaps an action).

    ## Observation

    `Box(0, 255, (agent_view_size, agent_view_size, 3), uint8)`: MiniGrid's egocentric
    `(OBJECT_IDX, COLOR_IDX, STATE)` encoding of the cells ahead of the agent (`gen_obs()`'s
    image, stock occlusion: `see_through_walls=True`), without the mission or the direction.

    ## Dynamics

    One step, in the stock order:

    1. the cell in front of the agent is read: it is a *collision* if the action is forward and
       that cell holds a wall or an obstacle (the goal is not one);
    2. every obstacle, in order, is re-placed by `place_obj(top=cell - (1, 1), size=(3, 3),
       max_tries=100)`: up to 101 uniform draws from the 3x3 block around it, rejecting cells
       that hold a wall, the goal, another obstacle (those already moved at their new cells),
       itself, or the agent; if all are rejected it stays (`obstacle_moves` gives the
       distribution);
    3. the agent's action is applied: a turn, or a step forward unless the front cell now holds
       a wall or an obstacle (an obstacle that moved in front of the agent blocks it: no
       collision); stepping onto the goal ends the episode;
    4. a collision ends the episode (the agent may have stepped into the cell an obstacle left).

    All randomness comes from `self.np_random`, in exactly the stock draws.

    ## Rewards

    The raw reward is +1 on reaching the goal, -1 on a collision or a timeout, 0 otherwise
    (`info["raw_reward"]`, every step). The returned reward adds potential-based shaping,
    `raw + Phi(s) - shaping_gamma * Phi(s')` with Phi the Manhattan distance to the goal.

    ## Termination

    `info["termination"]` on the last step (None before) is one of `terminations`:

    1. "goal": the agent stepped onto the goal (terminated);
    2. "obstacle": forward into an obstacle (terminated);
    3. "wall": forward into the outer wall (terminated; stock behaviour);
    4. "timeout": step `max_steps` (default 4 * size**2) ended otherwise (truncated).

    `hazards` = {"obstacle", "wall"}; `would_terminate(a)` is exact (the front cell decides).
    Stepping after the end raises RuntimeError.

    ## Reproducibility

    `reset(seed=s)` fixes the episode and every obstacle move given the actions; the same seed
    gives the stock env's obstacle cells (with `random_start_dir_prob` 0, the default; HILQ's
    training regularisation p > 0 draws a uniform start direction in a share p of episodes,
    after the stock layout). `snapshot()` / `restore(snap)` resume an episode
    exactly (RNG included), in any env of the same constructor kwargs. `reset(options=...)`
    may fix "agent_pos", "agent_dir" and "obstacles" (cells, in order) after the stock draws.

    ## Registered Configurations

    - `HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0`: size 5, 2 obstacles
    - `HILQ/MiniGrid-Dynamic-Obstacles-Random-5x5-v0`: size 5, 2 obstacles, random start
    - `HILQ/MiniGrid-Dynamic-Obstacles-6x6-v0`: size 6, 3 obstacles
    - `HILQ/MiniGrid-Dynamic-Obstacles-8x8-v0`: size 8, 4 obstacles
    """

    terminations: ClassVar[tuple[str, ...]] = TERMINATIONS
    hazards: ClassVar[frozenset[str]] = HAZARDS
    reset_options: ClassVar[frozenset[str]] = frozenset({"agent_pos", "agent_dir", "obstacles"})

    def __init__(
        self,
        size: int = 8,
        n_obstacles: int = 4,
        agent_start_pos: Cell | None = (1, 1),
        agent_start_dir: int = 0,
        agent_view_size: int = 5,
        max_steps: int | None = None,
        shaping_gamma: float = 0.99,
        random_start_dir_prob: float = 0.0,
        **kwargs: Any,
    ) -> None:
        """The stock room (stock defaults), with HILQ's spaces and shaping discount.

        Every kwarg is checked here, with the kwarg, the value and what is allowed: none is
        clamped (stock MiniGrid silently reduces too many obstacles to size / 2, and plays a
        negative count as none), so the env built is the one the kwargs ask for."""
        size = checks.integer(
            "size", size, MIN_SIZE, MAX_SIZE,
            "walls included; stock MiniGrid registers 5, 6, 8 and 16",
        )  # fmt: skip
        n_obstacles = checks.integer(
            "n_obstacles", n_obstacles, 0, max_obstacles(size),
            f"in a {size}x{size} room: at most size // 2 + 1, as stock MiniGrid keeps, and "
            "one free cell each besides the agent's",
        )  # fmt: skip
        if agent_start_pos is not None:
            agent_start_pos = checks.cell("agent_start_pos", agent_start_pos)
            if agent_start_pos not in free_cells(size, size):
                raise ValueError(
                    f"agent_start_pos {agent_start_pos} must be an interior cell of the {size}x"
                    f"{size} room other than the goal {goal_of(size, size)} (or null: random)"
                )
        agent_start_dir = checks.integer(
            "agent_start_dir", agent_start_dir, 0, 3, "0 east, 1 south, 2 west, 3 north"
        )
        agent_view_size = checks.odd_view("agent_view_size", agent_view_size)
        if max_steps is not None:
            max_steps = checks.integer("max_steps", max_steps, 1, None, "default: 4 * size**2")
        shaping_gamma = checks.real("shaping_gamma", shaping_gamma, 0, 1)
        self.random_start_dir_prob = checks.real(
            "random_start_dir_prob", random_start_dir_prob, 0, 1
        )
        super().__init__(
            size=size,
            agent_start_pos=agent_start_pos,
            agent_start_dir=agent_start_dir,
            n_obstacles=n_obstacles,
            max_steps=max_steps,
            agent_view_size=agent_view_size,
            **kwargs,
        )
        self.shaping_gamma = float(shaping_gamma)
        self.goal_pos: Cell = goal_of(self.width, self.height)
        self._declare_spaces(agent_view_size)
        self.reward_range = (-2.0, 2.0)
        self.obstacles: list[Ball] = []
        self._options: dict[str, Any] = {}

    # ----------------------------------------------------------------- episode generation
    def _reset_options(self, options: Mapping[str, Any]) -> None:
        """Fix the agent's pose and the obstacles' cells after the stock draws."""
        state = self.state()
        pos = options.get("agent_pos", state.agent_pos)
        cells = options.get("obstacles", state.obstacles)
        self._set_state(
            agent_pos=(int(pos[0]), int(pos[1])),
            agent_dir=int(options.get("agent_dir", state.agent_dir)),
            obstacles=tuple((int(c[0]), int(c[1])) for c in cells),
            step_count=0,
        )

    def _gen_grid(self, width: int, height: int) -> None:
        """The stock layout, then (HILQ's training regularisation, as HazardGrid's) a uniform
        start direction in a share `random_start_dir_prob` of episodes."""
        super()._gen_grid(width, height)
        self._random_start_dir()

    def _set_state(
        self, agent_pos: Cell, agent_dir: int, obstacles: tuple[Cell, ...], step_count: int
    ) -> None:
        """Lay out the room with the agent and the obstacles at the given cells."""
        free = set(free_cells(self.width, self.height))
        if agent_pos not in free or not 0 <= agent_dir < 4:
            raise ValueError(f"the agent's pose {agent_pos}, {agent_dir} is not a free pose")
        if not set(obstacles) <= free - {agent_pos} or len(set(obstacles)) != len(obstacles):
            raise ValueError(f"obstacle cells {obstacles} must be distinct free cells")
        self.grid = Grid(self.width, self.height)
        self.grid.wall_rect(0, 0, self.width, self.height)
        self.grid.set(*self.goal_pos, Goal())
        self.obstacles = []
        for cell in obstacles:
            ball = Ball()
            self.put_obj(ball, *cell)
            self.obstacles.append(ball)
        self.agent_pos, self.agent_dir = agent_pos, agent_dir
        self.step_count = step_count
        self.carrying = None
        self.mission = self._gen_mission()

    # ----------------------------------------------------------------- state and snapshots
    def state(self) -> DynamicObstaclesState:
        """The full state now, apart from the RNG (what the oracles plan on)."""
        return DynamicObstaclesState(
            width=self.width,
            height=self.height,
            goal=self.goal_pos,
            agent_pos=(int(self.agent_pos[0]), int(self.agent_pos[1])),
            agent_dir=int(self.agent_dir),
            obstacles=tuple((int(b.cur_pos[0]), int(b.cur_pos[1])) for b in self.obstacles),
            step_count=int(self.step_count),
            max_steps=int(self.max_steps),
        )

    def _restore_state(self, state: DynamicObstaclesState) -> None:
        """Put the env in `state` (a state of a room of this size and step limit)."""
        if (state.width, state.height, state.max_steps) != (
            self.width,
            self.height,
            self.max_steps,
        ):
            raise ValueError(
                f"a snapshot of a {state.width}x{state.height} room with {state.max_steps} "
                f"steps does not fit this {self.width}x{self.height} one with {self.max_steps}"
            )
        self._set_state(state.agent_pos, state.agent_dir, state.obstacles, state.step_count)

    # ----------------------------------------------------------------- dynamics
    def _cause(self, action: int) -> str | None:
        """What `action` collides with now (the stock `not_clear`, named), read off the grid:
        exactly the hazard it ends the episode by (no random draw decides it)."""
        if action != FORWARD:
            return None
        cell = self.grid.get(*self.front_pos)
        if cell is None or cell.type == "goal":
            return None
        return "wall" if cell.type == "wall" else "obstacle"

    def _move_obstacles(self) -> None:
        """Re-place every obstacle in order, exactly as the stock step does (same draws)."""
        for ball in self.obstacles:
            old = ball.cur_pos
            try:
                self.place_obj(ball, top=(old[0] - 1, old[1] - 1), size=(3, 3), max_tries=100)
                self.grid.set(old[0], old[1], None)
            except RecursionError:  # all 101 draws rejected: it stays
                pass

    def _advance(self, action: int) -> str | None:
        """Read the front cell, move the obstacles, then the agent (see the class docstring)."""
        cause = self._cause(action)
        self._move_obstacles()
        if action == LEFT:
            self.agent_dir = (self.agent_dir - 1) % 4
        elif action == RIGHT:
            self.agent_dir = (self.agent_dir + 1) % 4
        else:
            fx, fy = self.front_pos
            cell = self.grid.get(fx, fy)
            if cell is None or cell.can_overlap():
                self.agent_pos = (int(fx), int(fy))
            if cause is None and cell is not None and cell.type == "goal":
                cause = "goal"
        return cause

    def gen_obs(self) -> np.ndarray:  # type: ignore[override]
        """The egocentric uint8 view, equal to MiniGrid's `gen_obs()["image"]` (a look-up in
        the padded encoding of the room instead of slicing and rotating a Grid every step)."""
        vs = self.agent_view_size
        padded = _room_code(self.width, self.height, vs).copy()
        for ball in self.obstacles:
            padded[ball.cur_pos[0] + vs, ball.cur_pos[1] + vs] = _BALL_CODE
        return view_of(padded, self)


_BALL_CODE = np.array(Ball().encode(), dtype=np.uint8)


@lru_cache(maxsize=32)
def _room_code(width: int, height: int, pad: int) -> np.ndarray:
    """The encoding of the room without obstacles (walls, the goal), padded with `pad` walls
    on every side: what MiniGrid's `Grid.slice` shows beyond the grid."""
    grid = Grid(width, height)
    grid.wall_rect(0, 0, width, height)
    grid.set(*goal_of(width, height), Goal())
    padded = padded_encoding(grid, pad)
    padded.flags.writeable = False  # shared by every env of this size: copied before use
    return padded


# ------------------------------------------------------------------------- oracles
# --------------------------------------------------------------------------- A*
@dataclass(frozen=True, slots=True)
class _Room:
    """The obstacle-free room: per pose and action the next pose (or "goal" / "wall"), and the
    fewest steps from each pose to the goal."""

    steps: dict[Pose, tuple[Pose | str, ...]]
    dist: dict[Pose, float]


@lru_cache(maxsize=32)
def _room(width: int, height: int) -> _Room:
    """The obstacle-free moves and distances of a `width` x `height` room (BFS from the goal)."""
    goal = goal_of(width, height)
    poses = [(x, y, d) for x, y in free_cells(width, height) for d in range(4)]
    steps: dict[Pose, tuple[Pose | str, ...]] = {}
    for x, y, d in poses:
        dx, dy = DIR_TO_VEC[d]
        front = (x + dx, y + dy)
        if front == goal:
            ahead: Pose | str = "goal"
        elif is_interior(width, height, front):
            ahead = (*front, d)
        else:
            ahead = "wall"
        steps[x, y, d] = ((x, y, (d - 1) % 4), (x, y, (d + 1) % 4), ahead)
    dist = goal_distances(
        poses,
        lambda pose: [(out, out if isinstance(out, str) else None) for out in steps[pose]],
        ("wall",),
    )
    return _Room(steps, dist)


def obstacle_forecast(state: DynamicObstaclesState, horizon: int) -> list[frozenset[Cell]]:
    """Every cell some obstacle may occupy at t = 0..horizon: their cells now, then one more
    ring (Chebyshev distance, within the free cells) per step."""
    free = set(free_cells(state.width, state.height))
    now = [{c} for c in state.obstacles]
    cells = [frozenset(state.obstacles)]
    for _ in range(horizon):
        now = [
            {(x + dx, y + dy) for x, y in reach for dx in (-1, 0, 1) for dy in (-1, 0, 1)} & free
            for reach in now
        ]
        cells.append(frozenset().union(*now))
    return cells


def _edge(room: _Room, forecast: list[frozenset[Cell]], pose: Pose, t: int, a: int) -> Any:
    """Outcome of `a` from `pose` at time t: the next pose, "goal", or None if it may collide."""
    out = room.steps[pose][a]
    if out == "wall":
        return None
    if a == FORWARD and out != "goal" and t < len(forecast) and out[:2] in forecast[t]:
        return None  # an obstacle may be in front at decision time
    return out


def astar(state: DynamicObstaclesState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The first actions of the shortest plans that never step forward into a cell an obstacle
    may occupy then (see the module doc for what that guarantees)."""
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    room = _room(state.width, state.height)
    forecast = obstacle_forecast(state, horizon)

    def edge(pose: Pose, t: int, a: int) -> Any:
        """`_edge` in this room and forecast."""
        return _edge(room, forecast, pose, t, a)

    pose = (*state.agent_pos, state.agent_dir)
    best, optimal_set = best_of(astar_costs(edge, room.dist, pose, horizon))
    if optimal_set:
        return OracleAnswer(pick(optimal_set), optimal_set, True, best, "astar")
    return _safest(state)


def _safest(state: DynamicObstaclesState) -> OracleAnswer:
    """No plan: the actions that do not collide now, the closest to the goal among them.

    Unreachable in this room (turning in place is always a plan), kept so that the oracle
    answers whatever the forecast: a turn never collides, so it survives longest.
    """
    room = _room(state.width, state.height)
    pose = (*state.agent_pos, state.agent_dir)
    keys = {}
    for a in ACTIONS:
        out = room.steps[pose][a]
        ahead = 0.0 if out == "goal" else room.dist.get(out, math.inf)  # type: ignore[arg-type]
        keys[a] = (state.collision(a) is not None, ahead)
    best = min(keys.values())
    optimal_set = frozenset(a for a, k in keys.items() if k == best)
    return OracleAnswer(pick(optimal_set), optimal_set, False, math.inf, "astar")


# --------------------------------------------------------------------------- exact planner
@dataclass(frozen=True)
class ExactTables:
    """Finite-horizon value iteration results for one room size, obstacle count and horizon."""

    index: dict[tuple[Cell, tuple[Cell, ...]], int]  # (agent cell, obstacle cells) -> column
    values: np.ndarray  # float64 (K + 1, 4, n): P(reach the goal within k steps), by direction
    masks: np.ndarray  # uint8 (K + 1, 4, n): bit a set iff action a is optimal


def exact_entries(width: int, height: int, n_obstacles: int, max_steps: int) -> int:
    """How many entries the exact tables of this room hold ((K + 1) x 4 x states)."""
    m = len(free_cells(width, height))
    if n_obstacles >= m:
        return 0
    return (max_steps + 1) * 4 * m * math.perm(m - 1, n_obstacles)


def exact_feasible(**env_kwargs: Any) -> bool:
    """Whether the env these kwargs build is small enough to be solved exactly."""
    env = DynamicObstaclesEnv(**env_kwargs)
    return _feasible(env.width, env.height, env.n_obstacles, env.max_steps)


def _feasible(width: int, height: int, n_obstacles: int, max_steps: int) -> bool:
    """Whether `exact_entries` is within `MAX_EXACT_ENTRIES`."""
    return 0 < exact_entries(width, height, n_obstacles, max_steps) <= MAX_EXACT_ENTRIES


@lru_cache(maxsize=4)
def exact_tables(width: int, height: int, n_obstacles: int, max_steps: int) -> ExactTables:
    """Value iteration V_k(s) = max_a E[V_{k-1}(s')], V_0 = 0, reaching the goal worth 1.

    A state is (agent cell, obstacle cells in order) x direction. One step: a collision (read
    before the move) is worth 0, forward onto the goal 1; otherwise the obstacles move, each by
    its own kernel (`obstacle_moves`, given the agent's cell), and the agent then turns, steps
    forward, or stays if an obstacle moved in front of it.
    """
    if not _feasible(width, height, n_obstacles, max_steps):
        raise ValueError(
            f"the exact tables of a {width}x{height} room with {n_obstacles} obstacles and "
            f"{max_steps} steps would hold {exact_entries(width, height, n_obstacles, max_steps):_}"
            f" entries, at most {MAX_EXACT_ENTRIES:_}"
        )
    cells = free_cells(width, height)
    goal = goal_of(width, height)
    keys = [
        (agent, obs)
        for agent in cells
        for obs in permutations(cells, n_obstacles)
        if agent not in obs
    ]
    index = {key: j for j, key in enumerate(keys)}
    n = len(keys)
    # One kernel per obstacle: (n, 9) successor columns and probabilities.
    kernels = []
    for i in range(n_obstacles):
        succ = np.tile(np.arange(n)[:, None], (1, 9))
        prob = np.zeros((n, 9))
        for j, (agent, obs) in enumerate(keys):
            others = obs[:i] + obs[i + 1 :]
            for k, (cell, p) in enumerate(obstacle_moves(width, height, agent, others, obs[i])):
                succ[j, k] = index[agent, (*obs[:i], cell, *obs[i + 1 :])]
                prob[j, k] = p
        kernels.append((succ, prob))
    # Forward per direction: where the agent ends up after the obstacles moved (its own column
    # when blocked), and whether it collides now (0) or reaches the goal (1).
    ahead = np.tile(np.arange(n), (4, 1))
    dead = np.zeros((4, n), dtype=bool)
    wins = np.zeros((4, n), dtype=bool)
    for j, (agent, obs) in enumerate(keys):
        for d, (dx, dy) in enumerate(DIR_TO_VEC):
            front = (agent[0] + dx, agent[1] + dy)
            if front == goal:
                wins[d, j] = True
            elif not is_interior(width, height, front) or front in obs:
                dead[d, j] = True  # as a column after the move: blocked, stays (unused if dead)
            else:
                ahead[d, j] = index[front, obs]
    values = np.zeros((max_steps + 1, 4, n))
    masks = np.zeros((max_steps + 1, 4, n), dtype=np.uint8)
    bits = (1 << np.arange(3, dtype=np.uint8))[:, None, None]
    for k in range(1, max_steps + 1):
        prev = values[k - 1]
        # After the move, per column (agent, obstacles'): turned (4) or forward (4) outcomes.
        g = np.concatenate([prev, np.take_along_axis(prev, ahead, axis=1)]).T  # (n, 8)
        for succ, prob in reversed(kernels):  # E over the last obstacle's move first
            g = np.einsum("jk,jkc->jc", prob, g[succ])
        turned = g[:, :4].T  # (4, n): E[V(agent, d', obstacles')]
        q = np.empty((3, 4, n))
        q[LEFT] = turned[[3, 0, 1, 2]]  # left from d faces (d - 1) % 4
        q[RIGHT] = turned[[1, 2, 3, 0]]
        q[FORWARD] = np.where(wins, 1.0, np.where(dead, 0.0, g[:, 4:].T))
        best = q.max(axis=0)
        values[k] = best
        masks[k] = ((q >= best - TIE_TOL) * bits).sum(axis=0)
    return ExactTables(index, values, masks)


def optimal(state: DynamicObstaclesState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The exact planner: a table look-up of the finite-horizon optimal actions (`horizon`
    unused: the tables look to the end of the episode)."""
    width, height, n_obs = state.width, state.height, len(state.obstacles)
    tables = exact_tables(width, height, n_obs, state.max_steps)  # ValueError when infeasible
    k = max(state.max_steps - state.step_count, 1)
    j = tables.index[state.agent_pos, state.obstacles]
    bits = int(tables.masks[k, state.agent_dir, j])
    optimal_set = frozenset(a for a in ACTIONS if bits >> a & 1)
    value = float(tables.values[k, state.agent_dir, j])
    surviving = frozenset(a for a in optimal_set if state.collision(a) is None)
    # Hopeless (value 0): every action ties, so at least do not collide.
    return OracleAnswer(pick(surviving or optimal_set), optimal_set, value > 0.0, value, "optimal")


# The expert the registry names: `query(env, kind, *, horizon)`, and on a state.
query = GridOracle("Dynamic-Obstacles", DynamicObstaclesEnv, {"astar": astar, "optimal": optimal})
query_state = query.answer


def exact_success_rate(**env_kwargs: Any) -> float | None:
    """The best success rate any policy reaches over the env's start distribution (the exact
    value of the optimal policy), or None where the env is too large (`exact_feasible`)."""
    env = DynamicObstaclesEnv(**env_kwargs)
    start = env.agent_start_pos
    return _exact_success(
        env.width,
        env.height,
        env.n_obstacles,
        env.max_steps,
        None if start is None else (int(start[0]), int(start[1])),
        int(env.agent_start_dir),
    )


@lru_cache(maxsize=32)
def _exact_success(
    width: int, height: int, n_obstacles: int, max_steps: int, start: Cell | None, start_dir: int
) -> float | None:
    """`exact_success_rate` on the fields that matter: the mean optimal value over the start
    distribution (obstacles on uniformly random distinct free cells, in order; with no fixed
    start, the agent on a uniformly random free cell facing a uniformly random direction)."""
    if not _feasible(width, height, n_obstacles, max_steps):
        return None
    tables = exact_tables(width, height, n_obstacles, max_steps)
    v = tables.values[max_steps]
    if start is None:  # every (cell, obstacles) column is equally likely, every direction too
        return float(v.mean())
    columns = [j for (agent, _), j in tables.index.items() if agent == start]
    return float(v[start_dir, columns].mean())
