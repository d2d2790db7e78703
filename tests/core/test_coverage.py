"""Coverage of the report's 95% intervals, by simulation against a known truth.

Simulated studies (`tests.core.coverage_sim`) share episode difficulty across replicates, vary
from agent to agent and have a known population value; the report's own code
(`core.replicated.hierarchical`) must cover it at least 95% of the time within Monte Carlo
error, and not much more (it is conservative by design, about 97%), in every scenario (R = 3
and 6; querying accuracy, a ratio, and success, a rate; one arm and a paired difference). The
interval HILQ printed before (replicates resampled, each one's episodes afresh, percentile
bounds) is run on the same studies and must fail the same check.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.core.coverage_sim import (
    SCENARIOS,
    Scenario,
    coverage,
    floored_interval,
    old_interval,
    report_interval,
    simulate,
)

N_STUDIES = 300
N_RESAMPLES = 300
NOMINAL = 0.95
# Three Monte Carlo standard errors of a coverage estimate from N_STUDIES studies.
TOLERANCE = 3 * math.sqrt(NOMINAL * (1 - NOMINAL) / N_STUDIES)


def small(sc: Scenario) -> Scenario:
    """The scenario at 200 episodes per arm (the test's budget; the shapes are the same)."""
    return Scenario(sc.name, sc.metric, sc.replicates, sc.difference, n_episodes=200)


def test_the_report_intervals_cover_95_percent_and_the_old_ones_do_not():
    scenarios = [small(sc) for sc in SCENARIOS]
    new = {sc.name: coverage(sc, report_interval, N_STUDIES, N_RESAMPLES, 1) for sc in scenarios}
    # Never below 95% beyond Monte Carlo error; conservative by design (the floor at the
    # episodes' own noise), but not by more than 4 points in any scenario or 3 on average.
    off = {k: v for k, v in new.items() if not NOMINAL - TOLERANCE < v < NOMINAL + 0.04}
    assert not off, f"coverage outside ({NOMINAL - TOLERANCE:.3f}, 0.99): {off} (all: {new})"
    pooled = float(np.mean(list(new.values())))
    assert NOMINAL - TOLERANCE / math.sqrt(len(new)) < pooled < NOMINAL + 0.03, new
    # The same check fails for the interval that resampled each replicate's episodes apart:
    # with R = 3 and shared difficulty it covers about 80% (the test is able to fail).
    worst = scenarios[0]
    assert (worst.metric, worst.replicates, worst.difference) == ("success_rate", 3, False)
    old = coverage(worst, old_interval, N_STUDIES, N_RESAMPLES, seed=1)
    assert old < NOMINAL - TOLERANCE, old


def test_the_floor_comparison_rebuilds_the_report_interval():
    # `compare_floors` (the README's floor figures) recomputes the interval from the variance
    # parts; with the report's floor it must give the report's interval.
    rng = np.random.default_rng(3)
    for sc in SCENARIOS[::3]:
        per_ep, arm_of = simulate(small(sc), rng)
        want = report_interval(per_ep, arm_of, sc, 200, 5)
        got = floored_interval("episodes")(per_ep, arm_of, sc, 200, 5)
        assert got == pytest.approx(want, abs=1e-9), sc.name
