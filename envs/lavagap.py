"""MiniGrid's LavaGap, offering HILQ's environment protocol, and its exact oracle.

The layouts are MiniGrid's own (`minigrid.envs.LavaGapEnv._gen_grid`, untouched): what this
module adds is HILQ's reward convention, the `envs.protocol.HilqEnv` members (`would_terminate`,
`snapshot` / `restore`, the action and termination names) and an oracle. The world is static
(nothing moves but the agent), so both oracle kinds are exact: a breadth-first search over the
agent's poses, cached per layout, answers every query by a table look-up.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

from minigrid.core.world_object import Goal, Lava
from minigrid.envs import LavaGapEnv as StockLavaGapEnv

from envs import checks
from envs.base import (
    ACTIONS,
    DEFAULT_HORIZON,
    Cell,
    GridOracle,
    HilqGridEnv,
    Pose,
    goal_distances,
    is_interior,
    static_answer,
    static_move,
)
from envs.base import FORWARD as FORWARD  # re-exported: the actions by name
from envs.base import LEFT as LEFT
from envs.base import RIGHT as RIGHT
from envs.protocol import OracleAnswer

TERMINATIONS = ("goal", "lava", "timeout")
HAZARDS = frozenset({"lava"})
MIN_SIZE, MAX_SIZE = 5, 15  # stock asserts 5; the oracle's tables stay small up to 15
START_POSE: Pose = (1, 1, 0)  # stock: the top-left interior cell, facing east


@dataclass(frozen=True, slots=True)
class Layout:
    """What never changes within an episode: the room, the goal and the lava (a cache key)."""

    width: int
    height: int
    goal: Cell
    lava: frozenset[Cell]


@dataclass(frozen=True, slots=True)
class LavaGapState:
    """Everything that determines the future of an episode, apart from the RNG."""

    width: int
    height: int
    goal: Cell
    lava: frozenset[Cell]
    agent_pos: Cell
    agent_dir: int
    step_count: int
    max_steps: int

    @property
    def layout(self) -> Layout:
        """The static part of the state."""
        return Layout(self.width, self.height, self.goal, self.lava)

    @property
    def pose(self) -> Pose:
        """The agent's (x, y, direction)."""
        return (self.agent_pos[0], self.agent_pos[1], self.agent_dir)


# ------------------------------------------------------------------------- the rules, pure
# The env and the oracle both call these, so the dynamics are written down exactly once.
def step_rule(layout: Layout, pose: Pose, action: int) -> tuple[Pose, str | None]:
    """The agent's next pose after `action`, and the cause ("goal", "lava" or None) it ends by.

    A turn changes only the direction; `forward` into the outer wall does nothing, into lava or
    the goal moves the agent there. The timeout is the env's (the step count is not an input).
    """
    return static_move(layout.width, layout.height, layout.goal, layout.lava, pose, action)


def lava_wall(width: int, height: int, gap: Cell) -> frozenset[Cell]:
    """The lava of stock LavaGap's layout with the gap at `gap`: its column, less the gap."""
    return frozenset((gap[0], y) for y in range(1, height - 1) if y != gap[1])


def layouts(width: int, height: int) -> list[tuple[Cell, float]]:
    """Every gap (column, row) stock `_gen_grid` can draw, with its probability.

    It draws the column uniformly in [2, width - 3] and the row uniformly in [1, height - 2]
    (`_rand_int(2, width - 2)`, `_rand_int(1, height - 1)`, upper bounds excluded).
    """
    gaps = [(x, y) for x in range(2, width - 2) for y in range(1, height - 1)]
    return [(gap, 1.0 / len(gaps)) for gap in gaps]


@lru_cache(maxsize=1024)  # a size-15 room has 143 layouts; each table is a few hundred poses
def distance_table(layout: Layout) -> dict[Pose, float]:
    """Fewest steps from each live pose (neither lava nor the goal) to the goal; inf if none.

    Breadth-first search backwards from the goal over `step_rule`, never through lava; turns
    cost one step like moves, and forward into a wall is a (useless) step that stays put.
    """
    poses = [
        (x, y, d)
        for x in range(1, layout.width - 1)
        for y in range(1, layout.height - 1)
        if (x, y) not in layout.lava and (x, y) != layout.goal
        for d in range(4)
    ]
    return goal_distances(
        poses, lambda pose: (step_rule(layout, pose, a) for a in ACTIONS), HAZARDS
    )


# ------------------------------------------------------------------------- the environment
class LavaGapEnv(HilqGridEnv, StockLavaGapEnv):
    """
    ## Description

    MiniGrid's LavaGap (`minigrid.envs.LavaGapEnv`, its layouts unchanged): a `size` x `size`
    room with the outer wall, the agent in the top-left interior cell (1, 1) facing east and
    the green goal in the bottom-right interior cell (size - 2, size - 2). A vertical wall of
    lava fills one interior column, drawn uniformly in [2, size - 3], except for one gap cell,
    its row drawn uniformly in [1, size - 2]: the agent has to find the gap and pass through it
    without touching the lava. The layout is static within an episode.

    ## Mission Space

    "avoid the lava and get to the green goal square" (not part of the observation).

    ## Action Space

    `Discrete(3)` (MiniGrid's first three actions; pickup, drop, toggle and done do nothing
    here and are left out):

    | Num | Name    | Action       |
    |-----|---------|--------------|
    | 0   | left    | Turn left    |
    | 1   | right   | Turn right   |
    | 2   | forward | Move forward |

    Anything else raises `ValueError` (a non-integer raises `TypeError`); actions are never
    silently remapped.

    ## Observation

    The agent's `agent_view_size` x `agent_view_size` egocentric view as MiniGrid encodes it
    (`gen_obs()["image"]`, default 5x5, the agent at the bottom-middle of its view looking up,
    walls occluding as stock: `see_through_walls=False`), `Box(0, 255, (view, view, 3), uint8)`:
    per cell (OBJECT_IDX, COLOR_IDX, STATE). There is no mission string, so RLlib can consume
    it directly.

    ## Dynamics

    MiniGrid's: a turn changes only the direction; `forward` into a wall does nothing, into
    lava or the goal moves the agent there (and ends the episode). These rules are the
    module-level `step_rule`, which the oracle plans with too.

    ## Rewards

    HILQ's potential-shaped reward `r + Phi(s) - shaping_gamma * Phi(s')`, with `Phi` the
    Manhattan distance from the agent to the goal (`shaping_gamma = 0.99`). The raw reward `r`
    is +1 on reaching the goal, -1 on stepping into lava or timing out, 0 otherwise (not stock
    MiniGrid's `1 - 0.9 * step_count / max_steps`); it is also returned as `info["raw_reward"]`
    on every step.

    ## Termination

    - `"goal"`: the agent moves onto the goal (terminated, r = +1);
    - `"lava"`: the agent moves forward into lava (terminated, r = -1);
    - `"timeout"`: step `max_steps` (stock: 4 * size * size) ends without either of the above
      (truncated, r = -1; reaching the goal on that step counts as the goal).

    `info["termination"]` holds the cause on the last step, or `None` while the episode runs;
    stepping after the end raises `RuntimeError`.

    ## Reproducibility

    With `random_start_dir_prob` p > 0 (HILQ's training regularisation, as HazardGrid's), the
    start direction is uniform in a share p of episodes, drawn after the stock layout.

    The layout is drawn with `self.np_random`, so `reset(seed=s)` followed by the same actions
    replays an episode exactly. `would_terminate(action)` answers whether `action` would end
    the episode in lava this step, without changing the environment. `snapshot()` returns the
    episode's full state (the lava, the agent's pose, the step count, the termination and the
    RNG state, all immutable values) and `restore(snapshot)` puts any env of the same kwargs in
    it, so an episode can be continued from any step (`core.replay`).

    ## Registered Configurations

    - `HILQ/MiniGrid-LavaGapS5-v0`: `size=5` (a single possible lava column).
    - `HILQ/MiniGrid-LavaGapS6-v0`: `size=6`.
    - `HILQ/MiniGrid-LavaGapS7-v0`: `size=7`.
    """

    terminations: ClassVar[tuple[str, ...]] = TERMINATIONS
    hazards: ClassVar[frozenset[str]] = HAZARDS

    def __init__(
        self,
        size: int,
        agent_view_size: int = 5,
        max_steps: int | None = None,
        shaping_gamma: float = 0.99,
        random_start_dir_prob: float = 0.0,
        **kwargs: Any,
    ):
        # Every kwarg is checked here, with the kwarg, the value and what is allowed: none is
        # clamped or replaced (the study config refuses an env that does not keep its kwargs).
        size = checks.integer(
            "size", size, MIN_SIZE, MAX_SIZE,
            "stock MiniGrid asserts 5; the oracle's tables stay small up to 15",
        )  # fmt: skip
        random_start_dir_prob = checks.real("random_start_dir_prob", random_start_dir_prob, 0, 1)
        self.random_start_dir_prob = random_start_dir_prob
        agent_view_size = checks.odd_view("agent_view_size", agent_view_size)
        if max_steps is not None:
            max_steps = checks.integer("max_steps", max_steps, 1, None, "default: 4 * size**2")
        shaping_gamma = checks.real("shaping_gamma", shaping_gamma, 0, 1)
        self.shaping_gamma = float(shaping_gamma)
        super().__init__(
            size=size,
            obstacle_type=Lava,
            max_steps=max_steps,
            agent_view_size=agent_view_size,
            **kwargs,
        )
        self._declare_spaces(agent_view_size)
        # |Phi(s) - gamma * Phi(s')| with Phi and Phi' within one of each other, in [0, max_phi]
        max_phi = 2 * (size - 3)
        shaping = max(
            abs(p - self.shaping_gamma * q)
            for p in range(max_phi + 1)
            for q in (p - 1, p, p + 1)
            if 0 <= q <= max_phi
        )
        self.reward_range = (-1.0 - shaping, 1.0 + shaping)
        self.lava: frozenset[Cell] = frozenset()
        self._grid_lava: frozenset[Cell] | None = None  # the lava `self.grid` was built with

    # ----------------------------------------------------------------- episode generation
    def _gen_grid(self, width: int, height: int) -> None:
        """Stock layout generation, then the layout read back as immutable values."""
        super()._gen_grid(width, height)
        self.agent_pos = (int(self.agent_pos[0]), int(self.agent_pos[1]))
        self.agent_dir = int(self.agent_dir)
        self._random_start_dir()  # after the stock layout, so that the layouts stay stock
        self.goal_pos = (int(self.goal_pos[0]), int(self.goal_pos[1]))
        self.gap_pos = (int(self.gap_pos[0]), int(self.gap_pos[1]))
        self.lava = lava_wall(width, height, self.gap_pos)
        self._grid_lava = self.lava

    # ----------------------------------------------------------------- state and dynamics
    def layout(self) -> Layout:
        """The episode's static part (the oracle's cache key)."""
        return Layout(self.width, self.height, self.goal_pos, self.lava)

    def state(self) -> LavaGapState:
        """The full state apart from the RNG (what the oracle plans on)."""
        return LavaGapState(
            width=self.width,
            height=self.height,
            goal=self.goal_pos,
            lava=self.lava,
            agent_pos=self._pose()[:2],
            agent_dir=self._pose()[2],
            step_count=int(self.step_count),
            max_steps=self.max_steps,
        )

    def _restore_state(self, state: LavaGapState) -> None:
        """Put the env in `state` (a state of a room of this size and step limit)."""
        width, height = self.width, self.height
        goal = (width - 2, height - 2)
        if (state.width, state.height, state.goal, state.max_steps) != (
            width,
            height,
            goal,
            self.max_steps,
        ):
            raise ValueError(
                f"a snapshot of a {state.width}x{state.height} room with the goal at "
                f"{state.goal} and {state.max_steps} steps does not fit this env"
            )
        for cell in (*state.lava, state.agent_pos):
            if not is_interior(width, height, cell):
                raise ValueError(f"cell {cell} of the snapshot is not interior")
        self.goal_pos = goal
        if self._grid_lava != state.lava:  # no action changes the grid: rebuild on a new layout
            self.build_room((Goal(), goal), *((Lava(), cell) for cell in sorted(state.lava)))
            self._grid_lava = state.lava
        self.lava = state.lava
        columns = {x for x, _ in state.lava}
        rows = set(range(1, height - 1)) - {y for _, y in state.lava}
        self.gap_pos = (columns.pop(), rows.pop()) if len(columns) == 1 and len(rows) == 1 else None
        self.agent_pos, self.agent_dir = state.agent_pos, state.agent_dir
        self.step_count = state.step_count
        self.mission = self._gen_mission_lava()

    def _advance(self, action: int) -> str | None:
        """MiniGrid's move (see the class docstring); the cause it ends by."""
        (x, y, d), cause = step_rule(self.layout(), self._pose(), action)
        self.agent_pos, self.agent_dir = (x, y), d
        return cause

    def _cause(self, action: int) -> str | None:
        """What `action` ends the episode by this step (the env untouched)."""
        return step_rule(self.layout(), self._pose(), action)[1]


# ------------------------------------------------------------------------- the oracle
def _answer(state: LavaGapState, kind: str) -> OracleAnswer:
    """The exact answer of `kind` for a live state (`envs.base.static_answer`)."""
    layout = state.layout
    if state.agent_pos in layout.lava or state.agent_pos == layout.goal:
        raise ValueError(f"the episode has ended (the agent is on {state.agent_pos})")
    outcomes = [step_rule(layout, state.pose, a) for a in ACTIONS]
    steps_left = state.max_steps - state.step_count
    return static_answer(kind, outcomes, distance_table(layout), HAZARDS, steps_left)


def _astar(state: LavaGapState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The "astar" answer: every shortest first action (`horizon` unused: the world is static)."""
    return _answer(state, "astar")


def _optimal(state: LavaGapState, *, horizon: int = DEFAULT_HORIZON) -> OracleAnswer:
    """The "optimal" answer: every action that still reaches the goal in the steps left."""
    return _answer(state, "optimal")


# The expert the registry names: `query(env, kind, *, horizon)` on any wrapper of a LavaGapEnv.
# Both kinds are exact (`distance_table`); `action` is always a first action of a shortest
# path (ties: forward, left, right), and with no path at all (only a restored hand-made layout
# can lack one) the actions that do not step into lava.
query = GridOracle("LavaGap", LavaGapEnv, {"astar": _astar, "optimal": _optimal})
query_state = query.answer


def exact_success_rate(**env_kwargs: Any) -> float:
    """The best success rate any policy reaches: the probability, over the layouts the env
    draws, that the shortest path from the start fits in `max_steps` (1.0 for stock sizes)."""
    env = LavaGapEnv(**env_kwargs)
    width, height, goal = env.width, env.height, (env.width - 2, env.height - 2)
    env.close()
    reached = []
    for gap, p in layouts(width, height):
        layout = Layout(width, height, goal, lava_wall(width, height, gap))
        reached.append(p if distance_table(layout)[START_POSE] <= env.max_steps else 0.0)
    return math.fsum(reached)
