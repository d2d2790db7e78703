"""The ceiling of asking, against exhaustive search over one-switch coordinators."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from core.ceiling import (
    ceiling_by_expert_steps,
    ceiling_by_switches,
    rescues,
    share_of_ceiling,
)


def _random_table(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """A help table of `n` episodes of 1-4 steps, outcomes and hand-over costs at random."""
    rows: dict[str, list] = {k: [] for k in ("episode_id", "t", "alone_success",
                                             "help_success", "expert_steps")}  # fmt: skip
    for e in range(n):
        alone = bool(rng.random() < 0.4)
        for t in range(int(rng.integers(1, 5))):
            rows["episode_id"].append(e)
            rows["t"].append(t)
            rows["alone_success"].append(alone)
            rows["help_success"].append(bool(rng.random() < 0.5))
            rows["expert_steps"].append(int(rng.integers(1, 4)))
    return {k: np.asarray(v) for k, v in rows.items()}


def _exhaustive(table: dict[str, np.ndarray]) -> list[tuple[int, int, int]]:
    """Every one-switch coordinator's (switches, expert steps, successes)."""
    episodes = np.unique(table["episode_id"])
    options = []
    for e in episodes:
        rows = np.flatnonzero(table["episode_id"] == e)
        alone = int(table["alone_success"][rows[0]])
        asks = [(1, int(table["expert_steps"][i]), int(table["help_success"][i])) for i in rows]
        options.append([(0, 0, alone), *asks])
    return [tuple(map(sum, zip(*pick, strict=True))) for pick in itertools.product(*options)]


@pytest.mark.parametrize("seed", range(40))
def test_the_ceiling_is_the_best_one_switch_coordinator(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    table = _random_table(rng, n)
    plays = _exhaustive(table)
    r = rescues(table)
    assert r.n == n
    first_rows = np.unique(table["episode_id"], return_index=True)[1]
    assert r.base == pytest.approx(table["alone_success"][first_rows].mean())
    for k in range(n + 1):
        best = max(s for q, _, s in plays if q <= k)
        assert ceiling_by_switches(r, k / n) * n == pytest.approx(best)
    for c in range(3 * 4 * n + 1):
        best = max(s for _, x, s in plays if x <= c)
        assert ceiling_by_expert_steps(r, c / n) * n == pytest.approx(best), c
    # Non-decreasing in the budget, from the agent alone to every rescue.
    grid = np.linspace(0, 2, 41)
    for curve in (ceiling_by_switches(r, grid), ceiling_by_expert_steps(r, 4 * grid)):
        assert (np.diff(curve) >= 0).all()
        assert curve[0] == pytest.approx(r.base)
        assert curve[-1] == pytest.approx(r.base + r.rescuable / n)


def test_rows_that_disagree_on_the_success_alone_are_refused():
    table = {
        "episode_id": np.array([0, 0]),
        "alone_success": np.array([True, False]),
        "help_success": np.array([True, True]),
        "expert_steps": np.array([1, 1]),
    }
    with pytest.raises(ValueError, match="disagree"):
        rescues(table)


def test_share_of_ceiling():
    assert share_of_ceiling(0.6, 0.5, 0.7) == pytest.approx(0.5)
    assert share_of_ceiling(0.4, 0.5, 0.7) == pytest.approx(-0.5)
    assert np.isnan(share_of_ceiling(0.6, 0.5, 0.5))
