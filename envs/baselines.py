"""Scripted reference policies: what a learner must beat to show it uses its observations.

Each policy maps a full-state snapshot to an action. "Blind" ones ignore the lava and the ball
entirely; the others read the lava layout (never the ball).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from envs.hazard_grid import DIR_TO_VEC, FORWARD, LEFT, RIGHT, Cell, HazardState

ScriptedPolicy = Callable[[HazardState], int]


def straight_path(state: HazardState) -> list[Cell]:
    """Cells strictly between the top-middle start and the goal: the direct route."""
    x, y0 = state.goal[0], 1
    return [(x, y) for y in range(y0 + 1, state.goal[1])]


def straight_path_blocked(state: HazardState) -> bool:
    """Whether lava lies on the direct route from the top-middle start to the goal."""
    return any(cell in state.lava for cell in straight_path(state))


def _follow(route: list[Cell], state: HazardState) -> int:
    """Turn towards the next cell of `route` after the agent's cell, then go forward."""
    pos = state.agent_pos
    if pos not in route or route.index(pos) == len(route) - 1:
        return FORWARD
    nxt = route[route.index(pos) + 1]
    want = DIR_TO_VEC.index((nxt[0] - pos[0], nxt[1] - pos[1]))
    turn = (want - state.agent_dir) % 4
    return FORWARD if turn == 0 else RIGHT if turn == 1 else LEFT


def west_border_route(state: HazardState) -> list[Cell]:
    """Top row west, down the west column, bottom row east into the goal."""
    (sx, sy), (gx, gy) = (state.goal[0], 1), state.goal
    return (
        [(x, sy) for x in range(sx, 0, -1)]
        + [(1, y) for y in range(sy + 1, gy + 1)]
        + [(x, gy) for x in range(2, gx + 1)]
    )


def blind_straight(state: HazardState) -> int:
    """Walk straight down, whatever lies ahead."""
    return _follow([(state.goal[0], 1), *straight_path(state), state.goal], state)


def blind_west_border(state: HazardState) -> int:
    """The lava-free west border route, blind to the ball."""
    return _follow(west_border_route(state), state)


def straight_else_border(state: HazardState) -> int:
    """The direct route if no lava blocks it, else the west border route."""
    if straight_path_blocked(state):
        return blind_west_border(state)
    return blind_straight(state)


def lava_shortest(state: HazardState) -> int:
    """A shortest lava-free path, ignoring the ball (the oracle with no ball forecast)."""
    from envs.oracle import query_state

    return query_state(dataclasses.replace(state, ball_pos=None), "astar").action


SCRIPTED: dict[str, ScriptedPolicy] = {
    "blind_straight": blind_straight,
    "blind_west_border": blind_west_border,
    "straight_else_border": straight_else_border,
    "lava_shortest_path": lava_shortest,
}
