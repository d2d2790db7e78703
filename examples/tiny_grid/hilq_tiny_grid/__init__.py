"""A HILQ env plugin: `TinyGridEnv`, a 5x5 MiniGrid room with one lava tile, and its oracle.

Installed, this package declares `ENTRIES` through the `hilq.envs` entry point (see its
pyproject.toml), so that a study config can name `train: {env: TinyGrid/Lava-5x5-v0}` and
`hilq envs` lists it. What HILQ asks of an env is `envs.protocol` (`check_env_protocol`
checks a live one); the oracle is a `query(env, kind, *, horizon) -> OracleAnswer`.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Goal, Lava
from minigrid.minigrid_env import MiniGridEnv

from envs.protocol import OracleAnswer
from envs.registry import EnvEntry

Cell = tuple[int, int]
Pose = tuple[int, int, int]  # (x, y, direction)

SIZE = 5  # the room, its outer wall included: a 3x3 interior
LEFT, RIGHT, FORWARD = 0, 1, 2
ACTIONS = (LEFT, RIGHT, FORWARD)  # MiniGrid's first three actions: an action is its own index
# MiniGrid's direction convention: 0 east, 1 south, 2 west, 3 north (y grows downwards).
DIR_TO_VEC: tuple[Cell, ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
START: Pose = (1, 1, 0)  # the top-left interior cell, facing east
GOAL: Cell = (3, 3)  # the bottom-right interior cell
TIE_ORDER = (FORWARD, LEFT, RIGHT)  # the oracle's choice among tied actions
ORACLE_KINDS = ("astar", "optimal")
MISSION = "avoid the lava and get to the green goal square"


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
    x, y, d = pose
    if action == LEFT:
        return (x, y, (d - 1) % 4), None
    if action == RIGHT:
        return (x, y, (d + 1) % 4), None
    dx, dy = DIR_TO_VEC[d]
    cell = (x + dx, y + dy)
    if not is_interior(cell):
        return pose, None
    if cell == lava:
        return (*cell, d), "lava"
    if cell == GOAL:
        return (*cell, d), "goal"
    return (*cell, d), None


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
    preds: dict[Pose | str, list[Pose]] = {}  # node -> the poses that reach it in one action
    for pose in poses:
        for a in ACTIONS:
            nxt, cause = step_rule(lava, pose, a)
            if cause != "lava":
                preds.setdefault("goal" if cause == "goal" else nxt, []).append(pose)
    dist: dict[Pose, float] = dict.fromkeys(poses, math.inf)
    queue: deque[tuple[Pose | str, int]] = deque([("goal", 0)])
    while queue:
        node, level = queue.popleft()
        for pose in preds.get(node, ()):
            if dist[pose] == math.inf:
                dist[pose] = float(level + 1)
                queue.append((pose, level + 1))
    return dist


def action_costs(lava: Cell, pose: Pose) -> dict[int, float]:
    """Per action, the fewest steps to the goal when starting with it (inf into lava)."""
    dist = distance_table(lava)
    costs = {}
    for a in ACTIONS:
        nxt, cause = step_rule(lava, pose, a)
        costs[a] = 1.0 if cause == "goal" else math.inf if cause == "lava" else 1.0 + dist[nxt]
    return costs


# The interior cells the lava may take: not the start, not the goal, and a path left around it.
LAVA_CELLS: tuple[Cell, ...] = tuple(
    (x, y)
    for y in range(1, SIZE - 1)
    for x in range(1, SIZE - 1)
    if (x, y) not in (START[:2], GOAL) and distance_table((x, y))[START] < math.inf
)


@dataclass(frozen=True, slots=True)
class TinySnapshot:
    """An episode's full state at one step, RNG included: `restore` continues it exactly."""

    lava: Cell
    agent_pos: Cell
    agent_dir: int
    step_count: int
    termination: str | None
    rng: dict[str, Any]  # the env RNG's bit-generator state


# ------------------------------------------------------------------------- the environment
class TinyGridEnv(MiniGridEnv):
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

    HILQ's convention: `r + Phi(s) - shaping_gamma * Phi(s')`, `Phi` the Manhattan distance
    from the agent to the goal (`shaping_gamma = 0.99`), the raw reward `r` +1 on the goal, -1
    in the lava or on the timeout, 0 otherwise; `info["raw_reward"]` holds `r` on every step.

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

    # What HILQ reads beyond gymnasium's API (`envs.protocol.HilqEnv`).
    action_names: ClassVar[tuple[str, ...]] = ("left", "right", "forward")
    terminations: ClassVar[tuple[str, ...]] = ("goal", "lava", "timeout")
    hazards: ClassVar[frozenset[str]] = frozenset({"lava"})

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
        self.action_space = spaces.Discrete(3)
        self.observation_space = spaces.Box(
            low=0, high=255, shape=(agent_view_size, agent_view_size, 3), dtype=np.uint8
        )
        # |Phi(s) - gamma * Phi(s')| with Phi and Phi' within one of each other, in [0, 4]
        span = max(
            abs(p - self.shaping_gamma * q)
            for p in range(5)
            for q in (p - 1, p, p + 1)
            if 0 <= q <= 4
        )
        self.reward_range = (-1.0 - span, 1.0 + span)
        self.lava: Cell = LAVA_CELLS[0]
        self._grid_lava: Cell | None = None  # the lava `self.grid` was built with
        self.termination: str | None = None

    # ----------------------------------------------------------------- episode generation
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; there are no reset options."""
        if options:
            raise ValueError(f"TinyGridEnv takes no reset options, got {sorted(options)}")
        self.termination = None
        obs, _ = super().reset(seed=seed)
        return obs["image"], {"termination": None, "raw_reward": 0.0}

    def _gen_grid(self, width: int, height: int) -> None:
        """The room, the goal, the lava (from the RNG), then the start direction."""
        self.lava = LAVA_CELLS[int(self.np_random.integers(len(LAVA_CELLS)))]
        self._build_grid(width, height)
        self.agent_pos, self.agent_dir = START[:2], START[2]
        if (
            self.random_start_dir_prob > 0.0
            and self.np_random.random() < self.random_start_dir_prob
        ):
            self.agent_dir = int(self.np_random.integers(4))
        self.mission = MISSION

    def _build_grid(self, width: int, height: int) -> None:
        """The grid of `self.lava`."""
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.put_obj(Goal(), *GOAL)
        self.put_obj(Lava(), *self.lava)
        self._grid_lava = self.lava

    # ----------------------------------------------------------------- state and dynamics
    def pose(self) -> Pose:
        """The agent's (x, y, direction) as ints."""
        return (int(self.agent_pos[0]), int(self.agent_pos[1]), int(self.agent_dir))

    def snapshot(self) -> TinySnapshot:
        """The episode's full state now (random state included), for `restore`."""
        x, y, d = self.pose()
        return TinySnapshot(
            self.lava, (x, y), d, int(self.step_count), self.termination,
            self.np_random.bit_generator.state,
        )  # fmt: skip

    def restore(self, snap: TinySnapshot) -> np.ndarray:
        """Put the env (any TinyGridEnv of the same kwargs) in the state of `snap`; returns its
        observation, and stepping on replays the episode exactly."""
        if snap.lava not in LAVA_CELLS or not is_interior(snap.agent_pos):
            raise ValueError(f"{snap} is not a TinyGrid state")
        self.lava = snap.lava
        if self._grid_lava != self.lava:  # no action changes the grid: rebuild on a new layout
            self._build_grid(self.width, self.height)
        self.agent_pos, self.agent_dir = snap.agent_pos, snap.agent_dir
        self.step_count, self.termination = snap.step_count, snap.termination
        self.carrying = None
        self.mission = MISSION
        self.np_random.bit_generator.state = snap.rng
        return self.gen_obs()["image"]

    @staticmethod
    def _check_action(action: Any) -> int:
        """`action` as an int, or TypeError / ValueError: actions are never remapped."""
        a = operator.index(action)  # TypeError for floats, strings, arrays
        if a not in ACTIONS:
            raise ValueError(
                f"invalid action {action!r}: the actions are 0 (left), 1 (right), 2 (forward)"
            )
        return a

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the agent's action; see the class docstring for the rules and rewards."""
        if self.termination is not None:
            raise RuntimeError("step() called after the episode ended; call reset()")
        a = self._check_action(action)
        self.step_count += 1
        pose = self.pose()
        (x, y, d), cause = step_rule(self.lava, pose, a)
        self.agent_pos, self.agent_dir = (x, y), d
        truncated = False
        if cause is None and self.step_count >= self.max_steps:
            cause, truncated = "timeout", True
        raw = 0.0 if cause is None else (1.0 if cause == "goal" else -1.0)
        reward = raw + _potential(pose[:2]) - self.shaping_gamma * _potential((x, y))
        terminated = cause is not None and not truncated
        self.termination = cause
        if self.render_mode == "human":
            self.render()
        info = {"termination": cause, "raw_reward": raw}
        return self.gen_obs()["image"], float(reward), terminated, truncated, info

    def would_terminate(self, action: Any) -> bool:
        """Whether `action` would step into the lava this step (the env left untouched)."""
        a = self._check_action(action)
        return step_rule(self.lava, self.pose(), a)[1] in self.hazards


def _mission() -> str:
    """The fixed mission string (MiniGrid wants one; it is not observed)."""
    return MISSION


def _potential(pos: Cell) -> float:
    """The shaping potential Phi: Manhattan distance from `pos` to the goal."""
    return float(abs(pos[0] - GOAL[0]) + abs(pos[1] - GOAL[1]))


# ------------------------------------------------------------------------- the oracle
def query(env: Any, kind: str = "astar", *, horizon: int = 6) -> OracleAnswer:
    """The expert's answer for the current state of `env` (a TinyGridEnv or a wrapper of one).

    Exact (`distance_table`, a BFS over (x, y, direction) avoiding the lava); `action` is a
    first action of a shortest path (ties: forward, left, right). `horizon` is accepted for
    the `Oracle` signature and unused (the world is static).

    - "astar": `optimal_actions` are the first actions of all shortest paths, `safe` whether
      a path exists, `value` its length in steps;
    - "optimal": `value` is the probability (1.0 or 0.0) of reaching the goal in the steps
      left, `optimal_actions` every action that still does (all three when none does).
    """
    del horizon
    if kind not in ORACLE_KINDS:
        raise ValueError(f"unknown oracle kind {kind!r}; known: {', '.join(ORACLE_KINDS)}")
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, TinyGridEnv):
        raise TypeError(f"the TinyGrid oracle plans on a TinyGridEnv, got {type(base).__name__}")
    if base.termination is not None:
        raise ValueError(f"the episode has ended ({base.termination})")
    pose = base.pose()
    costs = action_costs(base.lava, pose)
    best = min(costs.values())
    if best < math.inf:
        shortest = frozenset(a for a, c in costs.items() if c == best)
    else:  # only a timed-out plan lacks a path; stay out of the lava
        shortest = frozenset(a for a in ACTIONS if step_rule(base.lava, pose, a)[1] is None)
    action = next(a for a in TIE_ORDER if a in shortest)
    if kind == "astar":
        return OracleAnswer(action, shortest, best < math.inf, best, "astar")
    steps_left = base.max_steps - base.step_count
    values = {a: 1.0 if c <= steps_left else 0.0 for a, c in costs.items()}
    value = max(values.values())
    optimal = frozenset(a for a, v in values.items() if v >= value)
    return OracleAnswer(action, optimal, value > 0.0, value, "optimal")


ENTRIES = (
    EnvEntry(
        "TinyGrid/Lava-5x5-v0",
        TinyGridEnv,
        query,
        {},
        None,
        "a 5x5 room with one lava tile (the env plugin example)",
    ),
)
