"""A MiniGrid base for HILQ's envs: what every one of them shares, so that an env is its rules.

`HilqGridEnv` (a `MiniGridEnv`) owns HILQ's side of an env (`envs.protocol.HilqEnv`): the
three named actions (never remapped), the seeded `reset` and its options, the step's
bookkeeping (the step count, the timeout, the raw reward, the potential shaping, `info`),
`would_terminate`, and `snapshot` / `restore` of the full state, RNG included. An env adds, as
a MiniGrid env does, a constructor and `_gen_grid`, plus its rules:

- `state()`: an immutable value of everything but the RNG (what the oracles plan on);
- `_restore_state(state)`: the env put in that state (the grid rebuilt);
- `_advance(action) -> cause`: one step of the world (the termination it ends by, or None);
- `_cause(action) -> cause`: what `_advance` would end by, the env left untouched;
- the class attributes `terminations` and `hazards` (and `reset_options`, if any).

The oracle side: `GridOracle` is the `query(env, kind, *, horizon)` of an env (the kinds'
dispatch, the env type check), `goal_distances` the breadth-first tables to the goal, and
`static_answer` the exact answer of a world where only the agent moves. `view_index` and
`padded_encoding` make a fast egocentric view equal to MiniGrid's.
"""

from __future__ import annotations

import heapq
import math
import operator
from collections import deque
from collections.abc import Callable, Container, Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from minigrid.core.grid import Grid
from minigrid.core.world_object import Wall
from minigrid.minigrid_env import MiniGridEnv

from envs.protocol import OracleAnswer

Cell = tuple[int, int]
Pose = tuple[int, int, int]  # (x, y, direction)

LEFT, RIGHT, FORWARD = 0, 1, 2
ACTIONS = (LEFT, RIGHT, FORWARD)  # MiniGrid's first three actions: an action is its own index
ACTION_NAMES = ("left", "right", "forward")
# MiniGrid's direction convention: 0 east, 1 south, 2 west, 3 north (y grows downwards).
DIR_TO_VEC: tuple[Cell, ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
TIE_ORDER = (FORWARD, LEFT, RIGHT)  # the oracles' choice among tied actions
TIE_TOL = 1e-9  # "optimal" actions are those this close to the best value
DEFAULT_HORIZON = 6  # the oracles' look-ahead (unused where the world is static)
EMPTY_CODE = np.array([1, 0, 0], dtype=np.uint8)  # MiniGrid's code of an empty cell


@dataclass(frozen=True, slots=True)
class EnvSnapshot:
    """An episode's full state at one step, RNG included: `restore` continues it exactly."""

    state: Any  # the env's `state()`: an immutable value
    termination: str | None
    rng: dict[str, Any]  # the env RNG's bit-generator state


def is_interior(width: int, height: int, cell: Cell) -> bool:
    """Whether `cell` is inside the outer wall of a `width` x `height` room."""
    return 0 < cell[0] < width - 1 and 0 < cell[1] < height - 1


def static_move(
    width: int, height: int, goal: Cell, lava: Container[Cell], pose: Pose, action: int
) -> tuple[Pose, str | None]:
    """MiniGrid's move in a room where only the agent moves: the next pose after `action`, and
    the cause ("goal", "lava" or None) it ends by. A turn changes only the direction; `forward`
    into the outer wall does nothing, into lava or the goal moves the agent there."""
    x, y, d = pose
    if action == LEFT:
        return (x, y, (d - 1) % 4), None
    if action == RIGHT:
        return (x, y, (d + 1) % 4), None
    dx, dy = DIR_TO_VEC[d]
    cell = (x + dx, y + dy)
    if not is_interior(width, height, cell):
        return pose, None
    if cell in lava:
        return (*cell, d), "lava"
    if cell == goal:
        return (*cell, d), "goal"
    return (*cell, d), None


class HilqGridEnv(MiniGridEnv):
    """A MiniGrid env with HILQ's protocol (see the module doc for what a subclass adds)."""

    # What HILQ reads beyond gymnasium's API (`envs.protocol.HilqEnv`).
    action_names: ClassVar[tuple[str, ...]] = ACTION_NAMES
    terminations: ClassVar[tuple[str, ...]]
    hazards: ClassVar[frozenset[str]]
    reset_options: ClassVar[frozenset[str]] = frozenset()  # what `reset(options=...)` may fix

    termination: str | None
    shaping_gamma: float
    random_start_dir_prob: float
    goal_pos: Cell

    def _declare_spaces(self, agent_view_size: int) -> None:
        """MiniGrid's first three actions (what the rules move by) and the uint8 egocentric
        view (after MiniGrid's constructor, which declares its own); no episode ended yet."""
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.Box(
            low=0, high=255, shape=(agent_view_size, agent_view_size, 3), dtype=np.uint8
        )
        self.termination = None

    # ----------------------------------------------------------------- what an env adds
    def state(self) -> Any:
        """The full state apart from the RNG, an immutable value (what the oracles plan on)."""
        raise NotImplementedError

    def _restore_state(self, state: Any) -> None:
        """Put the env in `state` (ValueError where it does not fit this env)."""
        raise NotImplementedError

    def _advance(self, action: int) -> str | None:
        """One step of the world's rules for `action`: the termination it ends by, or None."""
        raise NotImplementedError

    def _cause(self, action: int) -> str | None:
        """What `_advance(action)` would end by, the env (RNG included) left untouched."""
        raise NotImplementedError

    def _reset_options(self, options: Mapping[str, Any]) -> None:
        """Apply `reset`'s options after the layout was drawn (default: `_gen_grid` reads
        `self._options` itself)."""

    # ----------------------------------------------------------------- episodes
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; every random choice of it derives from `seed`."""
        if options and not set(options) <= self.reset_options:
            if not self.reset_options:
                raise ValueError(
                    f"{type(self).__name__} takes no reset options, got {sorted(options)}"
                )
            raise ValueError(
                f"unknown reset options {sorted(set(options) - self.reset_options)}; "
                f"known: {sorted(self.reset_options)}"
            )
        self._options = dict(options or {})
        self.termination = None
        obs, _ = super().reset(seed=seed)
        if options:
            self._reset_options(options)
            obs = self.gen_obs()
        return _image(obs), {"termination": None, "raw_reward": 0.0}

    def _random_start_dir(self) -> None:
        """HILQ's training regularisation: a uniform start direction in a share
        `random_start_dir_prob` of episodes (drawn after the layout)."""
        if (
            self.random_start_dir_prob > 0.0
            and self.np_random.random() < self.random_start_dir_prob
        ):
            self.agent_dir = int(self.np_random.integers(4))

    def snapshot(self) -> EnvSnapshot:
        """The episode's full state now (random state included), for `restore`."""
        return EnvSnapshot(self.state(), self.termination, self.np_random.bit_generator.state)

    def restore(self, snap: EnvSnapshot) -> np.ndarray:
        """Put the env in the state `snap` was taken in (any env of the same constructor
        kwargs) and return its observation; stepping on replays the episode exactly."""
        self._restore_state(snap.state)
        self.termination = snap.termination
        self.carrying = None
        self._options = {}
        self.np_random.bit_generator.state = snap.rng
        return self.observe()

    # ----------------------------------------------------------------- steps
    def _check_action(self, action: Any) -> int:
        """`action` as an int, or TypeError / ValueError: actions are never remapped."""
        a = operator.index(action)  # TypeError for floats, strings, arrays
        if not 0 <= a < self.action_space.n:
            named = ", ".join(f"{k} ({name})" for k, name in enumerate(self.action_names))
            raise ValueError(f"invalid action {action!r}: the actions are {named}")
        return a

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the world's rules (`_advance`), then HILQ's step: the step count, the timeout,
        the raw reward (+1 goal, -1 any other end, 0 otherwise) and the shaped one."""
        if self.termination is not None:
            raise RuntimeError("step() called after the episode ended; call reset()")
        a = self._check_action(action)
        phi_before = self._potential(self.agent_pos)
        cause = self._advance(a)
        self.step_count += 1
        truncated = False
        if cause is None and self.step_count >= self.max_steps:
            cause, truncated = "timeout", True
        raw = 0.0 if cause is None else (1.0 if cause == "goal" else -1.0)
        reward = raw + phi_before - self.shaping_gamma * self._potential(self.agent_pos)
        self.termination = cause
        if self.render_mode == "human":
            self.render()
        info = {"termination": cause, "raw_reward": raw}
        return self.observe(), float(reward), cause is not None and not truncated, truncated, info

    def would_terminate(self, action: Any) -> bool:
        """Whether `action` would end the episode in a hazard this step (the env untouched)."""
        return self._cause(self._check_action(action)) in self.hazards

    def _pose(self) -> Pose:
        """The agent's (x, y, direction) as ints."""
        return (int(self.agent_pos[0]), int(self.agent_pos[1]), int(self.agent_dir))

    def _potential(self, pos: Iterable[int]) -> float:
        """The shaping potential Phi: Manhattan distance from `pos` to the goal."""
        x, y = pos
        return float(abs(x - self.goal_pos[0]) + abs(y - self.goal_pos[1]))

    def observe(self) -> np.ndarray:
        """The egocentric uint8 view (MiniGrid's `gen_obs()["image"]`)."""
        return _image(self.gen_obs())

    def build_room(self, *objects: tuple[Any, Cell]) -> None:
        """A new grid: the outer wall, then each (world object, cell) placed."""
        self.grid = Grid(self.width, self.height)
        self.grid.wall_rect(0, 0, self.width, self.height)
        for obj, cell in objects:
            self.put_obj(obj, *cell)


def _image(obs: Any) -> np.ndarray:
    """The image of an observation (stock MiniGrid's is a dict, a fast view's the array)."""
    return obs["image"] if isinstance(obs, dict) else obs


# ------------------------------------------------------------------------- a fast view
@lru_cache(maxsize=32)
def view_index(width: int, height: int, vs: int) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates, in an encoding padded with `vs` walls, of each view cell for every agent
    pose (x, y, direction): `padded[xs[x, y, d], ys[x, y, d]]` is MiniGrid's view there."""
    xs = np.zeros((width, height, 4, vs, vs), dtype=np.intp)
    ys = np.zeros_like(xs)
    i, j = np.meshgrid(np.arange(vs), np.arange(vs), indexing="ij")
    for x in range(width):
        for y in range(height):
            for d, (fx, fy) in enumerate(DIR_TO_VEC):
                rx, ry = -fy, fx
                # as MiniGrid's get_view_exts + rotation: the agent sits at (vs // 2, vs - 1)
                tx = x + fx * (vs - 1) - rx * (vs // 2)
                ty = y + fy * (vs - 1) - ry * (vs // 2)
                xs[x, y, d] = tx - fx * j + rx * i + vs
                ys[x, y, d] = ty - fy * j + ry * i + vs
    return xs, ys


def padded_encoding(grid: Grid, pad: int) -> np.ndarray:
    """`grid` encoded, padded with `pad` walls on every side (what MiniGrid shows beyond it)."""
    padded = np.empty((grid.width + 2 * pad, grid.height + 2 * pad, 3), dtype=np.uint8)
    padded[:] = Wall().encode()
    padded[pad:-pad, pad:-pad] = grid.encode()
    return padded


def view_of(padded: np.ndarray, env: MiniGridEnv) -> np.ndarray:
    """The egocentric view of `env`'s agent in `padded` (its own cell cleared, as MiniGrid)."""
    vs = env.agent_view_size
    xs, ys = view_index(env.width, env.height, vs)
    x, y, d = int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir)
    image = padded[xs[x, y, d], ys[x, y, d]]
    image[vs // 2, vs - 1] = EMPTY_CODE
    return image


# ------------------------------------------------------------------------- the oracle side
def pick(actions: Iterable[int]) -> int:
    """A deterministic choice among tied actions: forward first, then left, then right."""
    actions = frozenset(actions)
    for a in TIE_ORDER:
        if a in actions:
            return a
    raise ValueError("empty action set")


Planner = Callable[..., OracleAnswer]  # planner(state, *, horizon) -> OracleAnswer


@dataclass(frozen=True, eq=False)
class GridOracle:
    """An env's expert, `query(env, kind="astar", *, horizon)`: the full state of `env` (any
    wrapper of `env_type`) handed to the planner of `kind`."""

    name: str  # for messages: "the <name> oracle plans on ..."
    env_type: type
    planners: Mapping[str, Planner]  # kind -> planner(state, *, horizon)

    def __call__(
        self, env: Any, kind: str = "astar", *, horizon: int = DEFAULT_HORIZON
    ) -> OracleAnswer:
        """The expert's answer for the current state of `env`."""
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, self.env_type):
            raise TypeError(
                f"the {self.name} oracle plans on a {self.env_type.__name__}, "
                f"got {type(base).__name__}"
            )
        return self.answer(base.state(), kind, horizon=horizon)

    def answer(
        self, state: Any, kind: str = "astar", *, horizon: int = DEFAULT_HORIZON
    ) -> OracleAnswer:
        """The expert's answer for a full-state value (`env.state()`)."""
        planner = self.planners.get(kind)
        if planner is None:
            known = ", ".join(map(repr, self.planners))
            raise ValueError(f"unknown oracle kind {kind!r}; known: {known}")
        return planner(state, horizon=horizon)


def goal_distances(
    poses: Sequence[Pose],
    outcomes: Callable[[Pose], Iterable[tuple[Pose, str | None]]],
    hazards: Iterable[str],
) -> dict[Pose, float]:
    """Fewest steps from each of `poses` to the goal (inf where none): a breadth-first search
    backwards from the goal over `outcomes(pose)` (per action: next pose, cause), never through
    a hazard. Turns cost one step like moves."""
    hazards = frozenset(hazards)
    preds: dict[Pose | str, list[Pose]] = {}  # node -> the poses that reach it in one action
    for pose in poses:
        for nxt, cause in outcomes(pose):
            if cause not in hazards:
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


def static_answer(
    kind: str,
    outcomes: Sequence[tuple[Pose, str | None]],
    dist: Mapping[Pose, float],
    hazards: Iterable[str],
    steps_left: int,
) -> OracleAnswer:
    """The exact answer where only the agent moves: `outcomes[a]` is action a's next pose and
    cause, `dist` the `goal_distances` table.

    A first action costs 1 onto the goal, inf into a hazard, else 1 + the next pose's distance;
    `action` is one of a shortest path (`pick`; with no path, one that ends nothing). "astar":
    the optimal set is every shortest first action (with no path, those that end nothing),
    `safe` whether a path exists, `value` its length; "optimal": `value` is the probability
    (1.0 or 0.0) of reaching the goal in the steps left, the optimal set every action within
    `TIE_TOL` of it (every action that still reaches the goal in time).
    """
    hazards = frozenset(hazards)
    costs = {
        a: 1.0 if cause == "goal" else math.inf if cause in hazards else 1.0 + dist[nxt]
        for a, (nxt, cause) in enumerate(outcomes)
    }
    best = min(costs.values())
    if best < math.inf:
        shortest = frozenset(a for a, c in costs.items() if c == best)
    else:  # only a hand-made layout or a plan past its time lacks a path
        shortest = frozenset(a for a, (_, cause) in enumerate(outcomes) if cause is None)
    action = pick(shortest)
    if kind == "astar":
        return OracleAnswer(action, shortest, best < math.inf, best, "astar")
    values = {a: 1.0 if c <= steps_left else 0.0 for a, c in costs.items()}
    value = max(values.values())
    optimal_set = frozenset(a for a, v in values.items() if v >= value - TIE_TOL)
    return OracleAnswer(action, optimal_set, value > 0.0, value, "optimal")


Edge = Callable[[Pose, int, int], Pose | str | None]  # (pose, t, action) -> pose, "goal", None


def astar_costs(
    edge: Edge, dist: Mapping[Pose, float], pose: Pose, horizon: int
) -> dict[int, float]:
    """A space-time A* over (pose, t) from `pose` at t = 0: per first action tried, the fewest
    steps to the goal starting with it (inf where none), for the shortest ones at least.

    `edge(pose, t, a)` is a's outcome at time t (the next pose, "goal", or None where it is
    unsafe); past `horizon` nothing constrains the plan and `dist` (a consistent heuristic,
    exact past the horizon) is the remaining cost. First actions are tried in order of their
    optimistic cost, so a later one only searches if it could tie or beat the best so far.
    """
    firsts = []
    for a in ACTIONS:
        nxt = edge(pose, 0, a)
        if nxt == "goal":
            firsts.append((1.0, a, None))
        elif nxt is not None:
            firsts.append((1.0 + dist[nxt], a, nxt))  # type: ignore[index]
    firsts.sort(key=lambda item: item[:2])
    costs: dict[int, float] = {}
    best = math.inf
    for optimistic, a, nxt in firsts:
        if optimistic > best:
            break
        cost = optimistic if nxt is None else _astar_cost(edge, dist, nxt, best, horizon)
        costs[a] = cost
        best = min(best, cost)
    return costs


def _astar_cost(
    edge: Edge, dist: Mapping[Pose, float], start: Pose, bound: float, horizon: int
) -> float:
    """Fewest total steps (counted from t = 0) from `start` at t = 1 to the goal, or inf (or
    inf beyond `bound`). Nodes are (pose, t); each step costs 1, so g = t."""
    h0 = dist[start]
    if 1 + h0 > bound:
        return math.inf
    # Entries (f, t, pose); pose None marks the goal reached at cost f = t.
    heap: list[tuple[float, int, Pose | None]] = [(1 + h0, 1, start)]
    closed: set[tuple[Pose, int]] = set()
    while heap:
        f, t, pose = heapq.heappop(heap)
        if f > bound:
            return math.inf
        if pose is None or t > horizon:
            return f  # the goal, or past the horizon where `dist` is exact
        if (pose, t) in closed:
            continue
        closed.add((pose, t))
        for a in ACTIONS:
            nxt = edge(pose, t, a)
            if nxt is None:
                continue
            if nxt == "goal":
                heapq.heappush(heap, (t + 1, t + 1, None))
            elif dist[nxt] < math.inf and (nxt, t + 1) not in closed:  # type: ignore[index]
                heapq.heappush(heap, (t + 1 + dist[nxt], t + 1, nxt))  # type: ignore[index]
    return math.inf


def best_of(costs: Mapping[int, float]) -> tuple[float, frozenset[int]]:
    """The least cost and the actions that reach it (an empty set where none is finite)."""
    best = min(costs.values(), default=math.inf)
    return best, frozenset(a for a, c in costs.items() if c == best and c < math.inf)
