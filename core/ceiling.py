"""The ceiling of asking: the best success any coordinator could reach at a budget, from the
hindsight help table (`core.hindsight`), and a method's share of it.

A coordinator that knows every episode's future asks, in each episode, at most once: in an
episode the agent fails alone, at a step where help turns the failure into a success (at the
step where that takes the fewest expert steps); never in an episode the agent wins alone.
Every rescue is worth one success, so:

- at a budget of `b` switches per episode (N episodes), the best is to rescue any
  `min(b N, R)` of the R rescuable episodes: `success_alone + min(b, R / N)`;
- at a budget of `x` expert steps per episode, the best is to rescue the cheapest episodes
  first, as many as fit in `x N` steps (unit gains: taking the cheapest is optimal).

Both are exact over coordinators that switch at most once per episode (`tests/core/
test_ceiling.py` checks them against exhaustive search). A coordinator that switches twice in
an episode can rescue episodes no single switch rescues, so it may exceed this ceiling; the
report says so where a method does.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Rescues:
    """Per episode (sorted by id): its success alone, and the fewest expert steps of a single
    switch that turns its failure into a success (`inf`: none does, or it succeeds alone)."""

    episode_id: np.ndarray  # int64 [N]
    alone_success: np.ndarray  # bool [N]
    cost: np.ndarray  # float64 [N]

    @property
    def n(self) -> int:
        """Episodes."""
        return int(self.episode_id.size)

    @property
    def base(self) -> float:
        """Success rate of the agent alone."""
        return float(self.alone_success.mean()) if self.n else float("nan")

    @property
    def rescuable(self) -> int:
        """Episodes one switch can rescue."""
        return int(np.isfinite(self.cost).sum())


def rescues(table: Mapping[str, np.ndarray]) -> Rescues:
    """Fold a help table (one row per episode and step) into per-episode rescues."""
    episode = np.asarray(table["episode_id"], dtype=np.int64)
    ids, inverse = np.unique(episode, return_inverse=True)
    alone = np.zeros(ids.size, dtype=bool)
    alone[inverse] = np.asarray(table["alone_success"], dtype=bool)
    if not np.array_equal(alone[inverse], np.asarray(table["alone_success"], dtype=bool)):
        raise ValueError("an episode's rows disagree on its success alone")
    rescue = np.asarray(table["help_success"], dtype=bool) & ~alone[inverse]
    cost = np.full(ids.size, np.inf)
    steps = np.asarray(table["expert_steps"], dtype=np.float64)
    np.minimum.at(cost, inverse[rescue], steps[rescue])
    return Rescues(ids, alone, cost)


def ceiling_by_switches(r: Rescues, switches: np.ndarray | float) -> np.ndarray:
    """The best success rate at each budget of switches per episode."""
    b = np.clip(np.asarray(switches, dtype=np.float64), 0.0, None)
    if r.n == 0:
        return np.full(b.shape, np.nan)
    return r.base + np.minimum(np.floor(b * r.n + 1e-9), r.rescuable) / r.n


def ceiling_by_expert_steps(r: Rescues, expert_steps: np.ndarray | float) -> np.ndarray:
    """The best success rate at each budget of expert steps per episode (one switch per
    episode at most)."""
    x = np.clip(np.asarray(expert_steps, dtype=np.float64), 0.0, None)
    if r.n == 0:
        return np.full(x.shape, np.nan)
    spent = np.cumsum(np.sort(r.cost[np.isfinite(r.cost)]))
    fits = np.searchsorted(spent, x * r.n + 1e-9, side="right")
    return r.base + fits / r.n


def share_of_ceiling(success: float, base: float, ceiling: float) -> float:
    """A method's gain over the agent alone as a share of the ceiling's gain at its budget
    (nan where the ceiling gains nothing)."""
    room = ceiling - base
    return float((success - base) / room) if room > 0 else float("nan")
