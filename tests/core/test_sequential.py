"""Group-sequential boundaries and the family decision over looks, checked against published
boundaries, Brownian motion and simulated studies under the global null."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.replicated import ClaimTest, decide
from core.sequential import (
    POCOCK,
    all_decided,
    boundary,
    decide_over_looks,
    fractions_of,
    look_schedule,
    spent,
)
from tests.core.sequential_sim import Design, error_rates


def test_look_schedule_ends_at_the_maximum():
    assert look_schedule(3, 2, 12) == (3, 5, 7, 9, 11, 12)
    assert look_schedule(3, 3, 12) == (3, 6, 9, 12)
    assert look_schedule(4, 2, 4) == (4,)
    assert fractions_of((3, 6, 9, 12)) == (0.25, 0.5, 0.75, 1.0)
    assert fractions_of((3, 6), maximum=12) == (0.25, 0.5)
    with pytest.raises(ValueError):
        look_schedule(0, 2, 12)
    with pytest.raises(ValueError):
        fractions_of((3, 3, 5))


def test_boundaries_match_the_published_lan_demets_values():
    # K = 5 equally spaced looks, two-sided alpha 0.05 (gsDesign, ldbounds; DeMets & Lan 1994).
    t = (0.2, 0.4, 0.6, 0.8, 1.0)
    obf = boundary(t)
    assert obf.z == pytest.approx((4.8769, 3.3569, 2.6803, 2.2898, 2.0310), abs=2e-3)
    assert obf.spent[-1] == 0.05 and obf.spent == pytest.approx([spent(x, 0.05) for x in t])
    pocock = boundary(t, spending=POCOCK)
    assert pocock.z == pytest.approx((2.438, 2.427, 2.410, 2.397, 2.386), abs=2e-3)
    # The nominal p of each look is its two-sided tail; one look is the plain test at alpha.
    assert obf.nominal[2] == pytest.approx(2 * (1 - 0.99632), abs=1e-4)
    one = boundary((1.0,))
    assert one.nominal == (0.05,) and one.z == pytest.approx((1.959964,))


def test_boundaries_spend_exactly_what_they_say_under_brownian_motion():
    # The 3, 5, ..., 12 schedule at the Holm family's smallest and largest levels: the share
    # of Brownian paths first crossing by each look is the spending function's value there.
    t = np.array(fractions_of(look_schedule(3, 2, 12)))
    rng = np.random.default_rng(0)
    n = 400_000
    steps = rng.normal(0.0, 1.0, (n, t.size)) * np.sqrt(np.diff(t, prepend=0.0))
    z = np.abs(np.cumsum(steps, axis=1)) / np.sqrt(t)
    for alpha in (0.05, 0.005):
        b = boundary(tuple(t), alpha)
        crossed = np.maximum.accumulate(z >= np.array(b.z), axis=1).mean(axis=0)
        se = np.sqrt(np.maximum(np.array(b.spent) * (1 - np.array(b.spent)), 1e-9) / n)
        assert np.abs(crossed - np.array(b.spent)).max() < 4 * se.max() + 1e-5, (alpha, crossed)
    # Spending what is left at a last look before the planned one (a budget stop).
    early = boundary(tuple(t[:3]), final=True)
    assert early.spent[-1] == 0.05 and early.z[:2] == boundary(tuple(t[:3])).z[:2]


def claim_tests(
    p: list[float], direction: int = 1, r: int = 6, reason: str = ""
) -> list[ClaimTest]:
    """Claim tests with these p-values."""
    return [ClaimTest(x, direction if math.isfinite(x) else 0, reason, r) for x in p]


def test_one_look_is_the_fixed_design_holm():
    rng = np.random.default_rng(1)
    for _ in range(300):
        m = int(rng.integers(1, 11))
        tests = [
            ClaimTest(float(p), int(d), "" if ok else "one replicate: x", int(r))
            for p, d, ok, r in zip(
                rng.uniform(0, 0.03, m) ** rng.uniform(0.5, 2, m),
                rng.choice([-1, 1], m),
                rng.random(m) > 0.1,
                rng.integers(2, 9, m),
                strict=True,
            )
        ]
        tests = [t if not t.reason else ClaimTest(math.nan, 0, t.reason, 1) for t in tests]
        want = decide(tests)
        got = decide_over_looks([tests], [int(rng.integers(2, 13))])
        assert [g.verdict for g in got] == [w.verdict for w in want]
        assert [g.provisional for g in got] == [w.provisional for w in want]
        assert [g.look for g in got] == [0 if w.verdict != "inconclusive" else None for w in want]


def test_decided_claims_stay_decided_and_pass_their_level_on():
    looks = (3, 6, 9, 12)
    b = {j: boundary(fractions_of(looks), 0.05 / j) for j in (1, 2, 3)}
    tiny = b[3].nominal[1] / 2  # crosses the alpha / 3 boundary at the second look
    between = (b[2].nominal[1] + b[3].nominal[1]) / 2  # crosses only once a claim has gone
    history = [
        claim_tests([0.5, 0.5, 0.5], r=3),
        claim_tests([tiny, between, 0.5]),
        claim_tests([0.9, 0.9, 0.5], r=9),  # claim 0 later looks null: it stays decided
    ]
    got = decide_over_looks(history, looks[:3], maximum=12)
    assert [g.verdict for g in got] == ["supported", "supported", "inconclusive"]
    assert [g.look for g in got] == [1, 1, None]
    assert got[0].level == pytest.approx(0.05 / 3) and got[0].nominal == b[3].nominal[1]
    assert got[1].level == pytest.approx(0.05 / 2) and got[1].nominal == b[2].nominal[1]
    assert got[0].p_value == tiny and got[0].n_replicates == 6 and not got[0].provisional
    # The undecided claim shows what it would need now: the last claim's alpha at look 3.
    assert got[2].level == 0.05 and got[2].nominal == b[1].nominal[2]
    assert not all_decided(got)
    # Refuted by the sign; a claim that cannot be tested joins the family when it can.
    refuted = decide_over_looks(
        [claim_tests([math.nan], reason="undefined"), claim_tests([1e-9], direction=-1)], (3, 6), 12
    )
    assert refuted[0].verdict == "refuted" and refuted[0].look == 1
    untestable = decide_over_looks([claim_tests([math.nan], reason="undefined")], (3,), 12)
    assert untestable[0].reason == "undefined" and math.isnan(untestable[0].level)


# The CI version of `tests.core.sequential_sim`: 300 studies of ten correlated claims (five on
# success, five on querying accuracy) under the global null, looks at 3, 5, ..., 11, 12.
N_STUDIES = 300
ALPHA = 0.05
SE = math.sqrt(ALPHA * (1 - ALPHA) / N_STUDIES)


def test_the_family_wise_error_over_looks_is_controlled_and_the_naive_design_is_not():
    got = error_rates(Design(n_episodes=200), N_STUDIES, n_resamples=150, seed=7)
    # Spending over the looks and Holm over the claims: at most 5% within Monte Carlo error.
    assert got.sequential <= ALPHA + 2.5 * SE, got
    # Re-testing at full alpha with plain Holm at every look errs far more often than 5%
    # (the check can fail), although any single look (the fixed design) stays near or below it.
    assert got.naive > ALPHA + 3 * SE, got
    assert got.fixed <= ALPHA + 2.5 * SE, got
