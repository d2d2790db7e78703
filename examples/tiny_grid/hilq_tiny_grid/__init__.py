"""A HILQ env plugin: `TinyGridEnv`, a 5x5 MiniGrid room with one lava tile, and its oracle.

Installed, this package declares `ENTRIES` through the `hilq.envs` entry point (see its
pyproject.toml), so that a study config can name `train: {env: TinyGrid/Lava-5x5-v0}` and
`hilq envs` lists it. The env is built on `envs.base.HilqGridEnv`, which owns what HILQ asks of
an env beyond MiniGrid (`envs.protocol`: seeded resets, the step's rewards and `info`,
`would_terminate`, `snapshot` / `restore`): what is left here is the env's rules and layout,
and its oracle, an `envs.base.GridOracle` over the exact answer of a static world.
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Goal, Lava

from envs.base import (
    ACTIONS,
    Cell,
    GridOracle,
    HilqGridEnv,
    Pose,
    goal_distances,
    static_answer,
    static_move,
)
from envs.protocol import OracleAnswer
from envs.registry import EnvEntry

SIZE = 5  # the room, its outer wall included: a 3x3 interior
START: Pose = (1, 1, 0)  # the top-left interior cell, facing east
GOAL: Cell = (3, 3)  # the bottom-right interior cell
MISSION = "avoid the lava and get to the green goal square"
HAZARDS = frozenset({"lava"})


# ------------------------------------------------------------------------- the rules, pure
# The env and the oracle both call these, so the dynamics are written down exactly once.
def is_interior(cell: Cell) -> bool:
    """Whether `cell` is inside the outer wall."""
    return 0 < cell[0] < SIZE - 1 and 0 < cell[1] < SIZE - 1


def step_rule(lava: Cell, pose: Pose, action: int) -> tuple[Pose, str | None]:
    """The agent's next pose after `action`, and the cause ("goal", "lava" or None) it ends by.

    A turn changes only the direction; `forward` into the wall does nothing, into the lava or
    the goal moves the agent there. The timeout is the env's (the step count is not an input).
    """
    return static_move(SIZE, SIZE, GOAL, (lava,), pose, action)


@lru_cache(maxsize=16)
def distance_table(lava: Cell) -> dict[Pose, float]:
    """Fewest steps from each live pose (neither the lava nor the goal) to the goal, inf if
    none: a breadth-first search backwards from the goal over `step_rule`, never into lava."""
    poses = [
        (x, y, d)
        for x in range(1, SIZE - 1)
        for y in range(1, SIZE - 1)
        if (x, y) not in (lava, GOAL)
        for d in range(4)
    ]
    return goal_distances(poses, lambda p: [step_rule(lava, p, a) for a in ACTIONS], HAZARDS)


# The interior cells the lava may take: not the start, not the goal, and a path left around it.
LAVA_CELLS: tuple[Cell, ...] = tuple(
    (x, y)
    for y in range(1, SIZE - 1)
    for x in range(1, SIZE - 1)
    if (x, y) not in (START[:2], GOAL) and distance_table((x, y))[START] < math.inf
)


@dataclass(frozen=True, slots=True)
class TinyState:
    """Everything that determines the future of an episode, apart from the RNG."""

    lava: Cell
    agent_pos: Cell
    agent_dir: int
    step_count: int
    max_steps: int

    @property
    def pose(self) -> Pose:
        """The agent's (x, y, direction)."""
        return (self.agent_pos[0], self.agent_pos[1], self.agent_dir)


# ------------------------------------------------------------------------- the environment
class TinyGridEnv(HilqGridEnv):
    """
    ## Description

    A 5x5 room (its outer wall around a 3x3 interior), the agent at (1, 1) facing east, the
    green goal at (3, 3), and one lava tile drawn uniformly among the interior cells other
    than the start and the goal that leave a path to the goal (all seven do). The layout is
    static within an episode: the agent has to walk around the lava to the goal.

    ## Action Space

    `Discrete(3)`: 0 left (turn left), 1 right (turn right), 2 forward (move forward).
    Anything else raises `ValueError` (a non-integer `TypeError`).

    ## Observation

    The agent's `agent_view_size` x `agent_view_size` egocentric view as MiniGrid encodes it
    (`gen_obs()["image"]`, default 5x5), `Box(0, 255, (view, view, 3), uint8)`.

    ## Dynamics

    MiniGrid's: a turn changes only the direction; `forward` into the wall does nothing, into
    the lava or the goal moves the agent there and ends the episode (`step_rule`, which the
    oracle plans with too).

    ## Rewards

    HILQ's convention (`envs.base`): `r + Phi(s) - shaping_gamma * Phi(s')`, `Phi` the
    Manhattan distance from the agent to the goal (`shaping_gamma = 0.99`), the raw reward `r`
    +1 on the goal, -1 in the lava or on the timeout, 0 otherwise; `info["raw_reward"]` holds
    `r` on every step.

    ## Termination

    `"goal"` (terminated, r = +1), `"lava"` (terminated, r = -1), `"timeout"`: step
    `max_steps` (default 20) ends without either (truncated, r = -1). `info["termination"]`
    holds the cause on the last step (None before); stepping after the end raises
    `RuntimeError`.

    ## Reproducibility

    The lava is drawn with `self.np_random`, so `reset(seed=s)` and the same actions replay an
    episode. With `random_start_dir_prob` p > 0 (HILQ's training regularisation) the start
    direction is uniform in a share p of episodes, drawn after the layout.
    `would_terminate(a)` says, the env untouched, whether `a` steps into the lava;
    `snapshot()` / `restore(snap)` resume an episode exactly (RNG state included).
    """

    terminations: ClassVar[tuple[str, ...]] = ("goal", "lava", "timeout")
    hazards: ClassVar[frozenset[str]] = HAZARDS

    def __init__(
        self,
        agent_view_size: int = 5,
        max_steps: int = 20,
        shaping_gamma: float = 0.99,
        random_start_dir_prob: float = 0.0,
        **kwargs: Any,
    ):
        agent_view_size = operator.index(agent_view_size)
        if agent_view_size < 3 or agent_view_size % 2 == 0:
            raise ValueError(f"agent_view_size must be odd and at least 3, got {agent_view_size}")
        max_steps = operator.index(max_steps)
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        if not 0.0 <= random_start_dir_prob <= 1.0:
            raise ValueError(
                f"random_start_dir_prob must be in [0, 1], got {random_start_dir_prob}"
            )
        self.random_start_dir_prob = float(random_start_dir_prob)
        self.shaping_gamma = float(shaping_gamma)
        super().__init__(
            mission_space=MissionSpace(mission_func=_mission),
            grid_size=SIZE,
            max_steps=max_steps,
            agent_view_size=agent_view_size,
            **kwargs,
        )
        self._declare_spaces(agent_view_size)
        # |Phi(s) - gamma * Phi(s')| with Phi and Phi' within one of each other, in [0, 4]
        span = max(
            abs(p - self.shaping_gamma * q)
            for p in range(5)
            for q in (p - 1, p, p + 1)
            if 0 <= q <= 4
        )
        self.reward_range = (-1.0 - span, 1.0 + span)
        self.goal_pos = GOAL
        self.lava: Cell = LAVA_CELLS[0]
        self._grid_lava: Cell | None = None  # the lava `self.grid` was built with

    def _gen_grid(self, width: int, height: int) -> None:
        """The room, the goal, the lava (from the RNG), then the start direction."""
        self.lava = LAVA_CELLS[int(self.np_random.integers(len(LAVA_CELLS)))]
        self._build_grid()
        self.agent_pos, self.agent_dir = START[:2], START[2]
        self._random_start_dir()
        self.mission = MISSION

    def _build_grid(self) -> None:
        """The grid of `self.lava`."""
        self.build_room((Goal(), GOAL), (Lava(), self.lava))
        self._grid_lava = self.lava

    # ----------------------------------------------------------------- the rules
    def state(self) -> TinyState:
        """The full state apart from the RNG (what the oracle plans on)."""
        x, y, d = self._pose()
        return TinyState(self.lava, (x, y), d, int(self.step_count), int(self.max_steps))

    def _restore_state(self, state: TinyState) -> None:
        """Put the env in `state` (ValueError where it is no TinyGrid state)."""
        if state.lava not in LAVA_CELLS or not is_interior(state.agent_pos):
            raise ValueError(f"{state} is not a TinyGrid state")
        self.lava = state.lava
        if self._grid_lava != self.lava:  # no action changes the grid: rebuild on a new layout
            self._build_grid()
        self.agent_pos, self.agent_dir = state.agent_pos, state.agent_dir
        self.step_count = state.step_count
        self.mission = MISSION

    def _advance(self, action: int) -> str | None:
        """MiniGrid's move (`step_rule`); the cause it ends the episode by, or None."""
        (x, y, d), cause = step_rule(self.lava, self._pose(), action)
        self.agent_pos, self.agent_dir = (x, y), d
        return cause

    def _cause(self, action: int) -> str | None:
        """What `action` ends the episode by this step (the env untouched)."""
        return step_rule(self.lava, self._pose(), action)[1]


def _mission() -> str:
    """The fixed mission string (MiniGrid wants one; it is not observed)."""
    return MISSION


# ------------------------------------------------------------------------- the oracle
def _answer(state: TinyState, kind: str) -> OracleAnswer:
    """The exact answer of `kind` (`envs.base.static_answer` over `distance_table`)."""
    if state.agent_pos in (state.lava, GOAL):
        raise ValueError(f"the episode has ended (the agent is on {state.agent_pos})")
    outcomes = [step_rule(state.lava, state.pose, a) for a in ACTIONS]
    steps_left = state.max_steps - state.step_count
    return static_answer(kind, outcomes, distance_table(state.lava), HAZARDS, steps_left)


def astar(state: TinyState, *, horizon: int = 6) -> OracleAnswer:
    """Every first action of a shortest path (`horizon` unused: the world is static)."""
    return _answer(state, "astar")


def optimal(state: TinyState, *, horizon: int = 6) -> OracleAnswer:
    """Every action that still reaches the goal in the steps left (value 1.0 or 0.0)."""
    return _answer(state, "optimal")


# The expert: `query(env, kind="astar", *, horizon)` on a TinyGridEnv or a wrapper of one.
query = GridOracle("TinyGrid", TinyGridEnv, {"astar": astar, "optimal": optimal})

ENTRIES = (
    EnvEntry(
        "TinyGrid/Lava-5x5-v0",
        TinyGridEnv,
        query,
        {},
        None,
        "a 5x5 room with one lava tile (the env plugin example)",
        oracle_name="shortest-path oracle",
    ),
)
