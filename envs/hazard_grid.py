"""HazardGrid: a small MiniGrid room with random lava and a moving ball (paper section 3.1)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache, partial
from typing import Any, ClassVar

import numpy as np
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Goal, Lava

from envs import checks
from envs.base import ACTION_NAMES as ACTION_NAMES  # re-exported: the names
from envs.base import (
    DIR_TO_VEC,
    EMPTY_CODE,
    FORWARD,  # noqa: F401  (re-exported, as LEFT and RIGHT)
    LEFT,
    RIGHT,
    Cell,
    HilqGridEnv,
    is_interior,
    padded_encoding,
    view_of,
)
from envs.base import EnvSnapshot as EnvSnapshot  # re-exported: what `snapshot` returns

TERMINATIONS = ("goal", "lava", "ball", "timeout")
# Upper bounds of the constructor's sizes: the paper's room is 7x7 with 100 steps; the exact
# oracle's tables grow as (size - 2)^4 x max_steps (`oracle.exact_cells`).
MAX_SIZE = 15
MAX_STEPS = 1000
HAZARDS = frozenset({"lava", "ball"})
# What one step does: (agent_pos, agent_dir, ball_pos, ball_dir, cause), see `transition`.
Outcome = tuple[Cell, int, Cell | None, int, str | None]


@dataclass(frozen=True, slots=True)
class HazardState:
    """Everything that determines the future of an episode, apart from the RNG."""

    width: int
    height: int
    goal: Cell
    lava: frozenset[Cell]
    agent_pos: Cell
    agent_dir: int
    ball_pos: Cell | None
    ball_dir: int
    step_count: int
    max_steps: int

    def is_interior(self, cell: Cell) -> bool:
        """Whether `cell` is inside the outer wall."""
        return is_interior(self.width, self.height, cell)

    def ball_can_enter(self, cell: Cell) -> bool:
        """Whether the ball may move into `cell` (see the module-level `ball_can_enter`)."""
        return ball_can_enter(self.width, self.height, self.goal, self.lava, cell)


# ------------------------------------------------------------------------- the rules, pure
# The env and the oracles both call these, so the dynamics are written down exactly once.
def ball_can_enter(width: int, height: int, goal: Cell, lava: frozenset[Cell], cell: Cell) -> bool:
    """Whether the ball may move into `cell` (not a wall, lava or the goal; the agent's is)."""
    return is_interior(width, height, cell) and cell not in lava and cell != goal


def interior_cells(width: int, height: int) -> list[Cell]:
    """The cells inside the outer wall, row by row (where the agent can ever be)."""
    return [
        (x, y) for y in range(height) for x in range(width) if is_interior(width, height, (x, y))
    ]


@lru_cache(maxsize=256)  # every reset asks (for the ball's start cell), and layouts recur
def free_cells(width: int, height: int, goal: Cell, lava: frozenset[Cell]) -> tuple[Cell, ...]:
    """The cells the ball may occupy (where the agent stands while alive), row by row."""
    cells = interior_cells(width, height)
    return tuple(c for c in cells if ball_can_enter(width, height, goal, lava, c))


def agent_move(
    width: int, height: int, x: int, y: int, d: int, action: int
) -> tuple[int, int, int]:
    """The agent's (x, y, direction) after `action`, ignoring the ball (a wall stops it)."""
    # Lava and the goal are entered like any interior cell: `transition` says what that means.
    if action == LEFT:
        return x, y, (d - 1) % 4
    if action == RIGHT:
        return x, y, (d + 1) % 4
    dx, dy = DIR_TO_VEC[d]
    if is_interior(width, height, (x + dx, y + dy)):
        return x + dx, y + dy, d
    return x, y, d


def ball_successors(
    can_enter: Callable[[Cell], bool], pos: Cell, direction: int
) -> list[tuple[Cell, int]]:
    """The ball's possible next (cell, direction) pairs, each equally likely.

    It advances one cell along `direction`; if that cell is blocked it picks uniformly among the
    directions (in index order) whose next cell is free; with none free it stays put.
    `can_enter` is `ball_can_enter` bound to a layout, e.g. `HazardState.ball_can_enter`.
    """
    dx, dy = DIR_TO_VEC[direction]
    ahead = (pos[0] + dx, pos[1] + dy)
    if can_enter(ahead):
        return [(ahead, direction)]
    options = []
    for k, (kx, ky) in enumerate(DIR_TO_VEC):
        cell = (pos[0] + kx, pos[1] + ky)
        if can_enter(cell):
            options.append((cell, k))
    return options or [(pos, direction)]


@lru_cache(maxsize=256)
def ball_moves(
    width: int, height: int, goal: Cell, lava: frozenset[Cell]
) -> dict[tuple[Cell, int], tuple[tuple[Cell, int], ...]]:
    """`ball_successors` from every free cell and direction of a layout, computed once."""
    # A step looks its ball up here instead of testing up to five cells against the rule.
    can_enter = partial(ball_can_enter, width, height, goal, lava)
    return {
        (cell, d): tuple(ball_successors(can_enter, cell, d))
        for cell in free_cells(width, height, goal, lava)
        for d in range(4)
    }


def transition(state: HazardState, action: int, draw: Callable[[int], int]) -> Outcome:
    """The step rule on a snapshot: next (agent_pos, agent_dir, ball_pos, ball_dir, cause)."""
    return step_rule(
        state.width,
        state.height,
        state.goal,
        state.lava,
        state.agent_pos,
        state.agent_dir,
        state.ball_pos,
        state.ball_dir,
        action,
        draw,
    )


def step_rule(
    width: int,
    height: int,
    goal: Cell,
    lava: frozenset[Cell],
    agent_pos: Cell,
    agent_dir: int,
    ball_pos: Cell | None,
    ball_dir: int,
    action: int,
    draw: Callable[[int], int],
) -> Outcome:
    """The one step rule, on the state's fields (the env calls it without building a snapshot).

    Returns the next (agent_pos, agent_dir, ball_pos, ball_dir, cause); no side effects. `cause`
    is "lava", "ball", "goal" or None (the timeout is the env's: the step count is not an input).
    `draw(n)` picks the ball's bounce option in [0, n); it is only called when n > 1.
    """
    x, y = agent_pos
    nx, ny, d = agent_move(width, height, x, y, agent_dir, action)
    cell = (nx, ny)
    if cell == ball_pos and cell != (x, y):  # walked into the ball: stay; the ball stays too
        return agent_pos, d, ball_pos, ball_dir, "ball"
    if cell in lava:
        return cell, d, ball_pos, ball_dir, "lava"
    if cell == goal:
        return cell, d, ball_pos, ball_dir, "goal"
    if ball_pos is not None:
        options = ball_moves(width, height, goal, lava)[ball_pos, ball_dir]
        ball_pos, ball_dir = options[draw(len(options))] if len(options) > 1 else options[0]
        if ball_pos == cell:
            return cell, d, ball_pos, ball_dir, "ball"
    return cell, d, ball_pos, ball_dir, None


class HazardGridEnv(HilqGridEnv):
    """
    ## Description

    A 7x7 room (5x5 interior inside the outer wall) with a fixed goal, two lava tiles drawn each
    episode in the central 3x3, and a ball that rolls around and can hit the agent. The agent
    starts in the top-middle interior cell (3, 1) facing down, the goal is the bottom-middle
    interior cell (3, 5), so the straight path crosses the centre and the random lava forces
    the agent to adapt (a corner start and corner goal would leave a lava-free border route).

    ## Mission Space

    "get to the green goal square, avoiding the lava and the ball" (not part of the observation).

    ## Action Space

    `Discrete(3)`:

    | Num | Name    | Action       |
    |-----|---------|--------------|
    | 0   | left    | Turn left    |
    | 1   | right   | Turn right   |
    | 2   | forward | Move forward |

    Anything else raises `ValueError` (a non-integer raises `TypeError`); actions are never
    silently remapped.

    ## Observation

    The agent's 5x5 egocentric view as MiniGrid encodes it (`agent_view_size=5`, the agent at
    the bottom-middle of its view looking up, walls not occluding), `Box(0, 255, (5, 5, 3),
    uint8)`: per cell (OBJECT_IDX, COLOR_IDX, STATE). There is no mission string, so RLlib can
    consume it directly. The ball's direction is not observed.

    ## Dynamics

    Each step, first the agent's action: a turn changes only the direction; `forward` into a
    wall does nothing, into lava or the goal moves the agent there. Then, unless the episode
    already ended, the ball moves: it advances one cell in its direction; if that cell is a
    wall, lava or the goal it draws a new direction uniformly (with `self.np_random`) among
    those whose next cell is free and moves there, staying put if none is free. The ball never
    enters lava or the goal; it can roll into the agent.
    These rules are the module-level `transition` (and the functions it calls), which the
    oracles plan with too.

    ## Rewards

    The returned reward is the paper's potential-shaped reward (equation 1)
    `r + Phi(s) - shaping_gamma * Phi(s')`, with `Phi` the Manhattan distance from the agent to
    the goal and `shaping_gamma = 0.99`. The raw reward `r` is +1 on reaching the goal, -1 on
    hitting a hazard or timing out, 0 otherwise; it is also returned as `info["raw_reward"]`.

    ## Termination

    - `"lava"`: the agent moves forward into lava (terminated, r = -1);
    - `"ball"`: the agent moves forward into the ball's cell (it does not move, and the ball
      does not move that step), or the ball's move ends on the agent's cell (terminated, r = -1);
    - `"goal"`: the agent moves onto the goal (terminated, r = +1);
    - `"timeout"`: step `max_steps` (100) ends without any of the above (truncated, r = -1).

    `info["termination"]` holds the cause, or `None` while the episode runs.

    ## Reproducibility

    All randomness (lava, ball placement and direction, bounces, the random start direction)
    goes through `self.np_random`, so `reset(seed=s)` followed by the same actions replays an
    episode exactly. `would_terminate(action)` answers whether `action` would end the episode
    in a hazard this step, without changing the environment or its RNG state. `snapshot()`
    returns the episode's full state (RNG state included) and `restore(snapshot)` puts any env
    of the same kwargs in it, so an episode can be continued from any step (`core.replay`).

    ## Options

    `reset(options=...)` accepts `lava` (an iterable of interior cells), `ball` (`None` or
    `((x, y), direction)`) and `agent_dir`, to build a specific state, e.g. in tests.

    ## Registered Configurations

    - `HILQ/HazardGrid-7x7-v0`: the paper's environment.
    - `HILQ/HazardGrid-7x7-RandomDir-v0`: random start direction in 10% of episodes
      (the paper's training regularisation).
    - `HILQ/HazardGrid-7x7-NoBall-v0`: lava only, an easier variant for learning checks.
    """

    terminations: ClassVar[tuple[str, ...]] = TERMINATIONS
    hazards: ClassVar[frozenset[str]] = HAZARDS
    reset_options: ClassVar[frozenset[str]] = frozenset({"lava", "ball", "agent_dir"})

    def __init__(
        self,
        size: int = 7,
        agent_start_pos: Cell | None = None,
        agent_start_dir: int = 1,
        goal_pos: Cell | None = None,
        n_lava: int = 2,
        n_balls: int = 1,
        random_start_dir_prob: float = 0.0,
        max_steps: int = 100,
        shaping_gamma: float = 0.99,
        agent_view_size: int = 5,
        **kwargs: Any,
    ):
        # Every kwarg is checked here, with the kwarg, the value and what is allowed: none is
        # clamped or replaced (the study config refuses an env that does not keep its kwargs).
        size = checks.integer(
            "size", size, 5, MAX_SIZE,
            "a 3x3 interior around the centre at least; the paper's room is 7",
        )  # fmt: skip
        max_steps = checks.integer("max_steps", max_steps, 1, MAX_STEPS, "paper: 100")
        agent_view_size = checks.odd_view("agent_view_size", agent_view_size)
        mid = size // 2
        self.agent_start_pos: Cell = (
            checks.cell("agent_start_pos", agent_start_pos) if agent_start_pos else (mid, 1)
        )
        self.goal_pos: Cell = checks.cell("goal_pos", goal_pos) if goal_pos else (mid, size - 2)
        self.agent_start_dir = checks.integer("agent_start_dir", agent_start_dir, 0, 3)
        for name, cell in (("agent_start_pos", self.agent_start_pos), ("goal_pos", self.goal_pos)):
            if not is_interior(size, size, cell):
                raise ValueError(f"{name} {cell} is not an interior cell of a {size}x{size} grid")
        if self.agent_start_pos == self.goal_pos:
            raise ValueError("agent_start_pos and goal_pos must differ")
        self.lava_region: tuple[Cell, ...] = tuple(
            (x, y)
            for y in range(mid - 1, mid + 2)
            for x in range(mid - 1, mid + 2)
            if (x, y) not in (self.agent_start_pos, self.goal_pos)
        )
        n_lava = checks.integer(
            "n_lava", n_lava, 0, len(self.lava_region),
            "lava is drawn in the central 3x3, start and goal excepted",
        )  # fmt: skip
        n_balls = checks.integer("n_balls", n_balls, 0, 1, "the room has one ball or none")
        random_start_dir_prob = checks.real("random_start_dir_prob", random_start_dir_prob, 0, 1)
        shaping_gamma = checks.real("shaping_gamma", shaping_gamma, 0, 1)
        self.n_lava = int(n_lava)
        self.n_balls = int(n_balls)
        self.random_start_dir_prob = float(random_start_dir_prob)
        self.shaping_gamma = float(shaping_gamma)

        super().__init__(
            mission_space=MissionSpace(mission_func=self._gen_mission),
            grid_size=size,
            max_steps=max_steps,
            see_through_walls=True,  # only the outer wall exists: occlusion changes nothing inside
            agent_view_size=agent_view_size,
            **kwargs,
        )
        self._declare_spaces(agent_view_size)
        self.reward_range = (-2.0, 2.0)
        self.lava: frozenset[Cell] = frozenset()
        self.ball_pos: Cell | None = None
        self.ball_dir: int = 0

    @staticmethod
    def _gen_mission() -> str:
        """The fixed mission string (MiniGrid wants one; it is not observed)."""
        return "get to the green goal square, avoiding the lava and the ball"

    # ----------------------------------------------------------------- episode generation
    def _gen_grid(self, width: int, height: int) -> None:
        """Lay out the room, the goal, the lava and the ball (from `reset`'s options or the RNG)."""
        opts = self._options
        self.build_room((Goal(), self.goal_pos))
        self.agent_pos = self.agent_start_pos
        self.agent_dir = self.agent_start_dir
        self._random_start_dir()
        if "agent_dir" in opts:
            self.agent_dir = int(opts["agent_dir"])

        if "lava" in opts:
            lava = {tuple(int(v) for v in c) for c in opts["lava"]}
            for cell in lava:
                if not is_interior(width, height, cell):
                    raise ValueError(f"lava cell {cell} is not interior")
                if cell in (self.agent_start_pos, self.goal_pos):
                    raise ValueError(f"lava cell {cell} is on the agent's start or the goal")
        else:
            picks = self.np_random.choice(len(self.lava_region), size=self.n_lava, replace=False)
            lava = {self.lava_region[i] for i in sorted(int(p) for p in picks)}
        self.lava = frozenset(lava)
        for cell in sorted(self.lava):
            self.put_obj(Lava(), *cell)

        self.ball_pos, self.ball_dir = None, 0
        if "ball" in opts:
            if opts["ball"] is not None:
                pos, direction = opts["ball"]
                self.ball_pos, self.ball_dir = (int(pos[0]), int(pos[1])), int(direction)
                free_here = ball_can_enter(width, height, self.goal_pos, self.lava, self.ball_pos)
                if not free_here or self.ball_pos == self.agent_pos:
                    raise ValueError(f"ball cell {self.ball_pos} is not a free interior cell")
        elif self.n_balls:
            free = [
                c
                for c in free_cells(width, height, self.goal_pos, self.lava)
                if c != self.agent_pos
            ]
            self.ball_pos = free[int(self.np_random.integers(len(free)))]
            self.ball_dir = int(self.np_random.integers(4))
        if self.ball_pos is not None:
            self.put_obj(Ball(), *self.ball_pos)

        self.mission = self._gen_mission()
        self._encode_static()

    # ----------------------------------------------------------------- state and dynamics
    def state(self) -> HazardState:
        """A snapshot of the full state (what the oracle plans on)."""
        x, y, d = self._pose()
        return HazardState(
            self.width, self.height, self.goal_pos, self.lava, (x, y), d,
            self.ball_pos, self.ball_dir, self.step_count, self.max_steps,
        )  # fmt: skip

    def _restore_state(self, state: HazardState) -> None:
        """Put the env in `state` (a state of a room of this size and goal)."""
        if (state.width, state.height, state.goal) != (self.width, self.height, self.goal_pos):
            raise ValueError(f"a snapshot of a {state.width}x{state.height} room with the goal "
                             f"at {state.goal} does not fit this env")  # fmt: skip
        self.lava = state.lava
        ball = [(Ball(), state.ball_pos)] if state.ball_pos is not None else []
        self.build_room((Goal(), self.goal_pos), *((Lava(), c) for c in sorted(self.lava)), *ball)
        self.ball_pos, self.ball_dir = state.ball_pos, state.ball_dir
        self.agent_pos, self.agent_dir = state.agent_pos, state.agent_dir
        self.step_count = state.step_count
        self.mission = self._gen_mission()
        self._encode_static()

    def _transition(self, action: int, draw: Callable[[int], int]) -> Outcome:
        """`transition` on the live state, without the cost of a `HazardState` per step."""
        return step_rule(
            self.width,
            self.height,
            self.goal_pos,
            self.lava,
            (int(self.agent_pos[0]), int(self.agent_pos[1])),
            int(self.agent_dir),
            self.ball_pos,
            self.ball_dir,
            action,
            draw,
        )

    def _draw(self, n: int) -> int:
        """A bounce option in [0, n) from the env's RNG."""
        return int(self.np_random.integers(n))

    def _advance(self, action: int) -> str | None:
        """Apply the agent's action, then move the ball (see the class docstring)."""
        agent_pos, agent_dir, ball_pos, ball_dir, cause = self._transition(action, self._draw)
        if ball_pos != self.ball_pos:  # the ball only ever moves between free interior cells
            self.grid.set(*ball_pos, self.grid.get(*self.ball_pos))
            self.grid.set(*self.ball_pos, None)
            self._update_ball_code(self.ball_pos, ball_pos)
        self.agent_pos, self.agent_dir = agent_pos, agent_dir
        self.ball_pos, self.ball_dir = ball_pos, ball_dir
        return cause

    def _cause(self, action: int) -> str | None:
        """What `action` ends the episode by this step.

        Exact: a bounce is drawn from a copy of the current RNG state, so it agrees with what
        `step(action)` then does. The environment, RNG included, is left untouched.
        """
        bit_generator = self.np_random.bit_generator

        def peek(n: int) -> int:
            """A bounce draw that puts the RNG back as it was."""
            saved = bit_generator.state
            try:
                return int(self.np_random.integers(n))
            finally:
                bit_generator.state = saved

        return self._transition(action, peek)[4]

    # ----------------------------------------------------------------- observation
    def _encode_static(self) -> None:
        """Encode the whole grid once per episode, padded with walls for the view look-up."""
        self._padded = padded_encoding(self.grid, self.agent_view_size)
        self._ball_code = np.array(Ball().encode(), dtype=np.uint8)

    def _update_ball_code(self, old: Cell, new: Cell) -> None:
        """Move the ball's code in the padded encoding from `old` to `new`."""
        pad = self.agent_view_size
        obj = self.grid.get(*old)
        self._padded[old[0] + pad, old[1] + pad] = obj.encode() if obj else EMPTY_CODE
        self._padded[new[0] + pad, new[1] + pad] = self._ball_code

    def gen_obs(self) -> np.ndarray:  # type: ignore[override]
        """The 5x5x3 uint8 egocentric view (equal to MiniGrid's `gen_obs()["image"]`)."""
        return view_of(self._padded, self)
