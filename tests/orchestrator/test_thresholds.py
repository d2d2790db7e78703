"""Threshold selection rules on grids with known answers, and the full stage logic."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from core.arms import Arm
from orchestrator.thresholds import (
    ThresholdError,
    auto_grid,
    calibrate_random,
    expected_rate,
    extend_taus,
    interpolate_budget,
    refine_taus,
    run_thresholds,
    select_paper,
)


def grid(method: str, rows: list[tuple[float, float, float]]) -> pd.DataFrame:
    """(tau, queries_per_episode, querying_accuracy) rows; episodes are 10 steps long."""
    return pd.DataFrame(
        [
            {
                "name": method,
                "arm": f"{method}-grid{k:02d}",
                "tau": t,
                "queries_per_episode": q,
                "querying_accuracy": a,
                "mean_length": 10.0,
            }
            for k, (t, q, a) in enumerate(rows)
        ]
    )


def rows_of(points, q, accuracy=lambda p: 0.5, length=10.0) -> pd.DataFrame:
    """The grid rows `run` returns: each point with queries/episode `q(point)`."""
    return pd.DataFrame(
        [
            {
                "name": p.name,
                "arm": p.arm.id,
                "phase": p.phase,
                "tau": p.arm.tau,
                "queries_per_episode": q(p),
                "querying_accuracy": accuracy(p),
                "mean_length": length,
            }
            for p in points
        ]
    )


ENSEMBLE = grid(
    "ensemble", [(1.0, 0.9, 0.70), (2.0, 0.35, 0.80), (3.0, 0.25, 0.90), (4.0, 0.1, 0.99)]
)


def test_paper_rule_takes_the_best_accuracy_inside_the_band():
    assert select_paper(ENSEMBLE, (0.2, 0.4))["tau"] == 3.0  # 0.99 is outside the band
    assert select_paper(ENSEMBLE, (0.3, 1.0))["tau"] == 2.0


def test_paper_rule_fails_clearly_when_no_tau_is_in_the_band():
    with pytest.raises(ThresholdError, match=r"ensemble.*\[0.5, 0.6\].*widen"):
        select_paper(ENSEMBLE, (0.5, 0.6))


def test_budget_rule_interpolates_in_log_query_rate():
    tau = interpolate_budget(ENSEMBLE, 0.3)
    assert 2.0 < tau < 3.0
    # exactly halfway in log space between q=0.35 (tau 2) and q=0.25 (tau 3)
    w = (math.log(0.35) - math.log(0.3)) / (math.log(0.35) - math.log(0.25))
    assert tau == pytest.approx(2.0 + w)
    assert interpolate_budget(ENSEMBLE, 5.0) == 1.0  # off the grid: the nearest end


def test_random_is_calibrated_to_the_paired_query_rate():
    # 0.3 queries in 10-step episodes = 3% of steps: uniform scores above 0.97
    row = pd.Series({"queries_per_episode": 0.3, "mean_length": 10.0})
    assert calibrate_random(row) == pytest.approx(0.97)


def test_the_stage_grids_selects_and_checks_calibrated_taus():
    calls: list[tuple[str, list]] = []

    def run(points, phase):
        calls.append((phase, list(points)))
        return rows_of(
            points,
            lambda p: 3.0 / (1.0 + p.arm.tau) if p.name != "random" else 10 * (1 - p.arm.tau),
            lambda p: 0.5 + 0.1 * p.arm.tau,
        )

    tuned = [Arm("epinet", "epinet")]
    table, selected = run_thresholds(
        tuned,
        [(Arm("random", "random"), "epinet")],
        {"epinet": [5.0, 8.0, 10.0, 20.0]},
        "paper",
        (0.2, 0.4),
        0.3,
        run,
    )
    # q = 3 / (1 + tau): 0.5, 0.33, 0.27, 0.14 -> in band: 8 and 10; best accuracy: 10
    assert selected["epinet"] == {"arm": "epinet-grid02", "tau": 10.0}
    assert selected["random"]["arm"] == "random-check00"
    assert selected["random"]["tau"] == pytest.approx(1 - (3 / 11) / 10)
    assert [phase for phase, _ in calls] == ["grid", "check"]
    assert set(table["phase"]) == {"grid", "check"}
    # grid arms are ids with taus as values: the tau is never part of the key
    assert [p.arm.id for p in calls[0][1]] == [f"epinet-grid{k:02d}" for k in range(4)]
    assert all(p.arm.method == "epinet" for p in calls[0][1])

    _, budget = run_thresholds(
        tuned, [], {"epinet": [5.0, 8.0, 10.0, 20.0]}, "budget", (0.2, 0.4), 0.3, run
    )
    assert 8.0 < budget["epinet"]["tau"] < 10.0 and budget["epinet"]["arm"] == "epinet-check00"


def test_a_grid_that_steps_over_the_band_is_refined_inside_it():
    coarse = grid("ensemble", [(1.0, 0.9, 0.7), (2.0, 0.1, 0.8)])  # 0.9 -> 0.1: over the band
    taus = refine_taus(coarse, (0.2, 0.4))
    assert len(taus) == 3 and all(1.0 < t < 2.0 for t in taus) and taus == sorted(taus)
    assert refine_taus(ENSEMBLE, (0.2, 0.4)) == []  # already has taus in the band
    assert refine_taus(ENSEMBLE, (1.5, 2.0)) == []  # wholly below the band: widen instead

    def run(points, phase):
        # q = 0.9 at tau 1 falling to 0.1 at tau 2, log-linear in between
        return rows_of(
            points,
            lambda p: 0.9 * (0.1 / 0.9) ** (p.arm.tau - 1.0),
            lambda p: 0.5 + 0.1 * p.arm.tau,
        )

    table, selected = run_thresholds(
        [Arm("ensemble", "ensemble")],
        [],
        {"ensemble": [1.0, 2.0]},
        "paper",
        (0.2, 0.4),
        0.3,
        run,
    )
    assert list(table["phase"]) == ["grid", "grid", "refine", "refine", "refine"]
    refined = table[table["phase"] == "refine"]
    assert refined["queries_per_episode"].between(0.2, 0.4).all()
    # best accuracy in the band: the largest tau, the one aimed at 0.25 queries per episode
    assert selected["ensemble"]["tau"] == pytest.approx(refined["tau"].max())
    assert selected["ensemble"]["arm"].startswith("ensemble-refine")
    assert 0.24 < refined.loc[refined["tau"].idxmax(), "queries_per_episode"] < 0.26


def test_auto_grid_spans_the_band_in_expected_queries():
    scores = np.linspace(0.0, 1.0, 10_001)  # 100 episodes of ~100 steps: 100 steps per query/ep
    taus = auto_grid(scores, 100, (0.2, 0.4))
    expected = [np.mean(scores > t) * scores.size / 100 for t in taus]
    assert taus == sorted(taus) and len(taus) == 9
    assert min(expected) == pytest.approx(0.1, abs=0.02)  # half the band's low end
    assert max(expected) == pytest.approx(0.8, abs=0.02)  # twice its high end
    assert sum(0.2 <= q <= 0.4 for q in expected) == 5
    with pytest.raises(ThresholdError, match="pilot"):
        auto_grid(np.array([np.nan]), 100, (0.2, 0.4))


def test_an_auto_grid_comes_from_the_pilot_and_lands_in_the_band():
    rng = np.random.default_rng(0)
    scores = rng.exponential(5.0, 20_000)  # 200 episodes x 100 steps, scale unknown up front

    piloted = []

    def run(points, phase):
        if phase == "pilot":
            piloted.extend(points)
        return rows_of(points, lambda p: float((scores > p.arm.tau).sum() / 200), length=100.0)

    def pilot(arm_id):
        assert arm_id in [p.arm.id for p in piloted]
        return scores, 200

    table, selected = run_thresholds(
        [Arm("ensemble", "ensemble"), Arm("entropy", "entropy")],
        [],
        {"ensemble": "auto", "entropy": [0.1, 100.0]},
        "paper",
        (0.2, 0.4),
        0.3,
        run,
        pilot,
    )
    assert [(p.arm.id, p.arm.tau) for p in piloted] == [("ensemble-pilot00", math.inf)]
    ens = table[table["name"] == "ensemble"]
    assert (ens["phase"] == "grid").all() and ens["queries_per_episode"].between(0.2, 0.4).any()
    chosen = ens[ens["arm"] == selected["ensemble"]["arm"]]
    assert 0.2 <= float(chosen["queries_per_episode"].iloc[0]) <= 0.4
    with pytest.raises(ThresholdError, match="need pilot scores"):
        run_thresholds(
            [Arm("ensemble", "ensemble")],
            [],
            {"ensemble": "auto"},
            "paper",
            (0.2, 0.4),
            0.3,
            run,
        )


@pytest.mark.parametrize("factor", [0.2, 4.0])
def test_an_auto_grid_that_misses_the_band_is_extended_across_it(factor):
    """Hand-overs scale the pilot's query rate by `factor`: a whole grid below (0.2) or above
    (4.0) the band; the refine phase rescales by the factor at the grid's edge and lands in it."""
    rng = np.random.default_rng(1)
    scores = rng.gamma(0.5, 2.0, 20_000)  # 200 episodes x 100 steps

    def measured(p):
        return factor * expected_rate(scores, 200, p.arm.tau)

    phases = []

    def run(points, phase):
        phases.append(phase)
        return rows_of(points, measured, length=100.0)

    table, selected = run_thresholds(
        [Arm("help_value", "help_value")],
        [],
        {"help_value": "auto"},
        "paper",
        (0.2, 0.4),
        0.3,
        run,
        lambda arm_id: (scores, 200),
    )
    assert phases == ["pilot", "grid", "refine"]
    grid_rows = table[table.phase == "grid"]
    assert not grid_rows["queries_per_episode"].between(0.2, 0.4).any()  # the grid missed
    refine = table[table.phase == "refine"]
    assert len(refine) == 5 and refine["queries_per_episode"].between(0.2, 0.4).all()
    assert selected["help_value"]["arm"] in set(refine["arm"])
    # an explicit grid is not extended: the same miss is an error that names the grid
    with pytest.raises(ThresholdError, match=r"widen thresholds\.grids\.help_value"):
        run_thresholds(
            [Arm("help_value", "help_value")],
            [],
            {"help_value": list(grid_rows["tau"])},
            "paper",
            (0.2, 0.4),
            0.3,
            run,
        )


def test_extend_taus_leaves_grids_that_reach_or_step_over_the_band_alone():
    scores = np.linspace(0.0, 1.0, 10_001)
    assert extend_taus(ENSEMBLE, scores, 100, (0.2, 0.4)) == []  # has taus in the band
    over = grid("ensemble", [(1.0, 0.9, 0.7), (4.0, 0.1, 0.99)])
    assert extend_taus(over, scores, 100, (0.2, 0.4)) == []  # refine_taus interpolates
    never = grid("ensemble", [(0.5, 0.0, 0.0), (0.9, 0.0, 0.0)])  # no queries at all
    taus = extend_taus(never, scores, 100, (0.2, 0.4))
    assert taus and max(taus) < 0.5  # lower taus, down to querying every step
    assert extend_taus(never, np.array([np.nan]), 100, (0.2, 0.4)) == []


def test_random_needs_a_tuned_partner():
    with pytest.raises(ThresholdError, match=r"random is paired with \['ensemble'\]"):
        run_thresholds(
            [Arm("epinet", "epinet")],
            [(Arm("random", "random"), "ensemble")],
            {"epinet": [1.0]},
            "budget",
            (0.2, 0.4),
            0.3,
            lambda points, phase: rows_of(points, lambda p: 0.3),
        )


def test_the_cost_rule_takes_the_best_net_return_with_the_expert_measured_first():
    calls: list[str] = []

    def run(points, phase):
        calls.append(phase)
        # More asking: more expert steps and a better return, with diminishing gains.
        frame = rows_of(points, lambda p: 0.0 if p.name == "oracle" else 3.0 / (1.0 + p.arm.tau))
        expert = frame["name"] == "oracle"
        frame["expert_steps_per_episode"] = np.where(expert, 10.0, frame["queries_per_episode"])
        q = frame["queries_per_episode"]
        frame["raw_return_per_episode"] = np.where(expert, 1.0, -0.5 + 0.6 * np.sqrt(q))
        frame.loc[expert, "mean_length"] = 2.0  # c: 0.5 per step
        return frame

    tuned = [Arm("epinet", "epinet")]
    taus = [0.0, 1.0, 3.0, 9.0, 29.0]  # q = 3, 1.5, 0.75, 0.3, 0.1
    oracle = Arm("oracle", None, tau=-math.inf)
    chosen = {}
    for alpha in (0.0, 1.0):
        table, selected = run_thresholds(tuned, [], {"epinet": taus}, "cost", (0.2, 0.4), 0.3,
                                         run, expert=oracle, alpha=alpha)  # fmt: skip
        chosen[alpha] = selected["epinet"]["tau"]
        # net = -0.5 + 0.6 sqrt(q) - alpha c q, best by hand:
        q = 3.0 / (1.0 + np.array(taus))
        best = taus[int(np.argmax(-0.5 + 0.6 * np.sqrt(q) - alpha * 0.5 * q))]
        assert chosen[alpha] == best
        assert "oracle-pilot00" in set(table["arm"])  # the evidence for c stays in the grid
    assert chosen[0.0] == 0.0 and chosen[1.0] > chosen[0.0]  # a dearer expert: ask less
    assert calls[:2] == ["pilot", "grid"]
    with pytest.raises(ThresholdError, match="oracle-alone"):
        run_thresholds(tuned, [], {"epinet": taus}, "cost", (0.2, 0.4), 0.3, run)
