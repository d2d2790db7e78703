"""The replicate planner (`core.planning`): its variance model against the report's own
interval, and its power against simulated studies run through `core.replicated`."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pandas as pd
import pytest

from core import metrics, planning, replicated
from core.planning import Parts
from tests.core.coverage_sim import Scenario, simulate, stats_of

N_STUDIES = 400
N_RESAMPLES = 200


def test_the_parts_give_back_the_row_they_came_from():
    parts = Parts.of(2e-4, 1e-5, 8e-5, 4)
    assert parts.sigma2 == pytest.approx(8e-4) and parts.shared == pytest.approx(1e-5)
    np.testing.assert_allclose(parts.at(4), (2e-4, 1e-5, 8e-5))
    # More replicates: the replicate part and the own episodes' part shrink, the shared not.
    rep, shared, episodes = parts.at(16)
    assert rep == pytest.approx(5e-5) and shared == 1e-5 and episodes < 8e-5
    assert episodes == pytest.approx((parts.own + 15 * parts.shared) / 16)
    # The replicate spread is never taken below the replicate values' own episode noise.
    lucky = Parts.of(1e-7, 1e-5, 8e-5, 4)
    assert lucky.sigma2 == pytest.approx(lucky.own - lucky.shared)
    assert not Parts.of(math.nan, 1e-5, 8e-5, 1).known


def test_power_grows_with_the_replicates_and_the_plan_is_the_first_r_that_reaches_it():
    parts = Parts(sigma2=6e-4, shared=5e-6, own=3e-4)
    curve = [planning.power(parts, r, 0.02, 0.05) for r in range(2, 40)]
    assert all(b >= a - 1e-9 for a, b in itertools.pairwise(curve))
    need = planning.replicates_needed(parts, 0.02, 0.05)
    assert need.power >= 0.8 > planning.power(parts, need.replicates - 1, 0.02, 0.05)
    # The sign of the effect does not matter; a stricter level needs more replicates.
    assert planning.replicates_needed(parts, -0.02, 0.05) == need
    assert planning.replicates_needed(parts, 0.02, 0.005).replicates > need.replicates
    # On the null the power is the test's level on one side: at most 2.5% (the floor of
    # the episodes' own noise makes the report's interval conservative at small R).
    assert 0.0 < planning.power(parts, 2, 1e-9, 0.05) <= 0.025 + 1e-9


def test_a_claim_the_shared_episodes_keep_undecidable_is_not_reachable_and_says_why():
    parts = Parts(sigma2=6e-4, shared=2.5e-5, own=3e-4)  # shared sd 0.5 points
    # (z_0.975 + z_0.8) * 0.005 = 1.4 points: below it no R gives 80%.
    need = planning.replicates_needed(parts, 0.012, 0.05)
    assert need.replicates is None and "not reachable" in need.reason
    assert "shared test episodes" in need.reason and need.power < 0.8
    assert need.power == pytest.approx(planning.power(parts, 100_000, 0.012, 0.05), abs=0.01)
    assert planning.replicates_needed(parts, 0.016, 0.05).replicates is not None
    unknown = planning.replicates_needed(Parts.of(math.nan, 1e-5, 1e-4, 1), 0.02, 0.05)
    assert unknown.replicates is None and "one replicate" in unknown.reason
    assert "null" in planning.replicates_needed(parts, 0.0, 0.05).reason


def test_equivalence_needs_the_effect_inside_its_margins():
    parts = Parts(sigma2=6e-4, shared=5e-6, own=3e-4)
    need = planning.replicates_for_equivalence(parts, 0.0, 0.02, 0.05)
    assert need.power >= 0.8 > planning.equivalence_power(parts, need.replicates - 1, 0, 0.02, 0.05)
    assert planning.replicates_for_equivalence(parts, 0.025, 0.02, 0.05).replicates is None
    tight = planning.replicates_for_equivalence(parts, 0.0, 0.004, 0.05)
    assert tight.replicates is None and "not reachable" in tight.reason


def test_what_replicates_cost_by_rotation_and_independently():
    # Rotation: the study's 3 regularised agents act in 3 replicates; 8 need 5 more, and
    # with Table 2 (an unregularised agent per replicate) 5 more of those.
    assert planning.agents_to_train("rotation", 2, 3, 3, 8) == (5, 5)
    assert planning.agents_to_train("rotation", 5, 0, 3, 6) == (0, 0)  # 6 agents already
    assert planning.agents_to_train("independent", 2, 1, 3, 5) == (6, 2)
    assert planning.agents_to_train("independent", 2, 1, 5, 3) == (0, 0)
    assert planning.wall_hours(5, 0.1, 2) == pytest.approx(0.3)
    assert planning.wall_hours(0, 0.1, 2) == 0.0


# ---------------------------------------------------------------------------------------------
# The planner against simulation


def simulated(sc: Scenario, n_studies: int, seed: int, keep: int | None = None) -> list:
    """`hierarchical` rows of simulated studies; with `keep`, also of their first `keep`
    replicates (a study of fewer agents on the same episodes)."""
    rng = np.random.default_rng(seed)
    full, fewer = [], []
    for k in range(n_studies):
        per_ep, arm_of = simulate(sc, rng)
        kw = {"n_resamples": N_RESAMPLES, "seed": seed * 100_003 + k}
        full.append(replicated.hierarchical(per_ep, arm_of, stats_of(sc), **kw).iloc[0])
        if keep is not None:
            sub = {r: arm_of[r] for r in sorted(arm_of)[:keep]}
            fewer.append(replicated.hierarchical(per_ep, sub, stats_of(sc), **kw).iloc[0])
    return [full, fewer]


def mean_parts(rows: list, r: int) -> Parts:
    """The variance parts averaged over pilot studies (each unbiased or nearly so)."""
    f = pd.DataFrame(rows)
    shared = float(f.var_shared.mean())
    own = float((r * f.var_episodes - (r - 1) * f.var_shared).mean())
    return Parts(float((r * f.var_replicates).mean()), shared, own)


def decided(rows: list, alpha: float) -> float:
    """Share of rows whose "greater" claim the report's test supports at `alpha`."""
    tests = [replicated.check_claim(row, "greater") for row in rows]
    return float(np.mean([t.direction > 0 and t.p_value < alpha for t in tests]))


@pytest.mark.parametrize(
    ("metric", "delta", "alpha", "pilot_r", "pilots"),
    [
        # One claim at 5%: the planner's power must match the simulated one.
        (metrics.SUCCESS_RATE, 0.03, 0.05, 6, 150),
        # Holm's worst case in a family of ten claims (alpha / 10), on a ratio metric; the
        # pilot has many agents because a small shared part is overestimated by few (the
        # estimate is clipped at 0), which makes plans from small studies conservative.
        (metrics.QUERYING_ACCURACY, 0.12, 0.005, 30, 60),
    ],
)
def test_a_planned_r_reaches_its_power_in_simulated_studies(metric, delta, alpha, pilot_r, pilots):
    pilot = Scenario("pilot", metric, pilot_r, True, n_episodes=200, delta=delta)
    parts = mean_parts(simulated(pilot, pilots, seed=1)[0], pilot_r)
    need = planning.replicates_needed(parts, delta, alpha)
    assert need.replicates is not None and 5 <= need.replicates <= 15, need
    sc = dataclasses.replace(pilot, replicates=need.replicates)
    full, fewer = simulated(sc, N_STUDIES, seed=2, keep=need.replicates - 2)
    got, short = decided(full, alpha), decided(fewer, alpha)
    mc = math.sqrt(need.power * (1 - need.power) / N_STUDIES)
    # The planned R reaches 80% within Monte Carlo error, and the planner's own figure
    # is the simulated one within it (so the plan is not bought with spare replicates)...
    assert got >= planning.POWER - 3 * mc, (got, need)
    assert abs(got - need.power) < 3.5 * mc, (got, need)
    # ...and two replicates fewer fall short, as the planner says they would.
    assert planning.power(parts, need.replicates - 2, delta, alpha) < planning.POWER
    assert short < planning.POWER, (short, need)
