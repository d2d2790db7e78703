"""Coverage of the report's 95% intervals, by simulation against a known truth.

Simulated studies (`tests.core.coverage_sim`) share episode difficulty across replicates, vary
from agent to agent and have a known population value; the report's own code
(`core.replicated.hierarchical`) must cover it at least 95% of the time within Monte Carlo
error, and not much more (it is conservative by design, about 97%), in every scenario (R = 3
and 6; querying accuracy, a ratio, and success, a rate; one arm and a paired difference). The
interval HILQ printed before (replicates resampled, each one's episodes afresh, percentile
bounds) is run on the same studies and must fail the same check. At a metric's bound
(`BOUNDARY_SCENARIOS`): near 99% the coverage holds with no zero-width interval, every replicate
perfect gets Wilson's interval, a flag and no verdict, and a bimodal agent population with 3
replicates is measured (what no 3-replicate interval can cover).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from core.replicated import check_claim, decide, hierarchical
from tests.core.coverage_sim import (
    BOUNDARY_SCENARIOS,
    SCENARIOS,
    Scenario,
    coverage,
    floored_interval,
    old_interval,
    report_interval,
    simulate,
    stats_of,
    symmetric_interval,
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


# ---------------------------------------------------------------------------------------------
# At a metric's bound (issue 38): single-arm success near 99%, every replicate perfect, and a
# bimodal agent population with 3 replicates.


def _coverage_and_width(sc: Scenario, interval, n_studies: int, seed: int) -> tuple[float, float]:
    """Coverage of the truth and the narrowest interval over `n_studies` simulated studies."""
    rng = np.random.default_rng(seed)
    hits, narrowest = 0, math.inf
    for k in range(n_studies):
        per_ep, arm_of = simulate(sc, rng)
        lo, hi = interval(per_ep, arm_of, sc, N_RESAMPLES, seed * 100_003 + k)
        hits += int(lo <= sc.truth <= hi)
        narrowest = min(narrowest, hi - lo)
    return hits / n_studies, narrowest


def test_near_the_bound_the_intervals_cover_and_are_never_zero_width():
    near = [sc for sc in BOUNDARY_SCENARIOS if "near 99%" in sc.name]
    assert [sc.replicates for sc in near] == [3, 6, 3, 6]
    got = {sc.name: _coverage_and_width(sc, report_interval, N_STUDIES, 2) for sc in near}
    low = {k: v for k, (v, _) in got.items() if v < NOMINAL - TOLERANCE}
    assert not low, got
    assert all(width > 0 for _, width in got.values()), got
    # The symmetric interval the report printed before misses on one side there: with about
    # one failure per replicate and R = 6 it covers about 93% (the score edge fixes it).
    worst = near[1]
    old, _ = _coverage_and_width(worst, symmetric_interval, N_STUDIES, 2)
    assert old < got[worst.name][0] - 0.03, (old, got[worst.name])


def test_every_replicate_perfect_gets_an_honest_interval_a_flag_and_no_verdict():
    for sc in [s for s in BOUNDARY_SCENARIOS if "all perfect" in s.name]:
        per_ep, arm_of = simulate(sc, np.random.default_rng(0))
        row = hierarchical(per_ep, arm_of, stats_of(sc), n_resamples=N_RESAMPLES).iloc[0]
        n, z2 = sc.n_episodes, stats.norm.ppf(0.975) ** 2
        if sc.difference:  # +-z / n: no discordant episode, half a pseudo-episode each way
            want = (-math.sqrt(z2) / n, math.sqrt(z2) / n)
        else:  # Wilson's [n / (n + z^2), 1]
            want = (n / (n + z2), 1.0)
        assert (row.ci_low, row.ci_high) == pytest.approx(want, rel=1e-9), sc.name
        assert row.degenerate == "every replicate at the metric's bound"
        test = check_claim(row, "greater", n_resamples=N_RESAMPLES)
        assert test.reason.startswith("degenerate replicate values")
        assert decide([test])[0].verdict == "inconclusive"


def test_a_bimodal_agent_population_with_three_replicates():
    # One agent in three fails. With probability (2/3)^3 = 30% the three replicates are all
    # good agents and look like a unimodal population: no interval from them can reach the
    # mixture's mean, so a single arm's coverage is about 67% (measured; it cannot be fixed
    # from 3 replicates). Paired differences, where a failing agent moves both arms, keep
    # about 92-98%. Verdicts on 3 replicates are provisional (MIN_FIRM_REPLICATES), and a
    # sequential study spends almost nothing at a 3-replicate look (`core.sequential`).
    bimodal = {sc.name: sc for sc in BOUNDARY_SCENARIOS if "bimodal" in sc.name}
    one = bimodal["success A bimodal agents, R = 3"]
    diff = bimodal["success A - B bimodal agents, R = 3"]
    single, _ = _coverage_and_width(one, report_interval, N_STUDIES, 3)
    paired, _ = _coverage_and_width(diff, report_interval, N_STUDIES, 3)
    assert 0.55 < single < 1 - (2 / 3) ** 3 + TOLERANCE, single
    assert paired > 0.88, paired
