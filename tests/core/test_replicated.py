"""Replicate statistics: hand-counted per-episode sums, hierarchical bootstrap, verdicts."""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from core import metrics, replicated
from core.replicated import (
    RATIOS,
    ClaimTest,
    Term,
    all_of,
    check_claim,
    combine,
    decide,
    difference_stats,
    half_width,
    hierarchical,
    holm,
    p_value,
    per_episode,
    pooled_stats,
    verdict,
)
from tests.core.test_metrics import HAND, HAND_EPISODES, frame

SUCCESS = metrics.SUCCESS_RATE
ACCURACY = metrics.QUERYING_ACCURACY


def hand_steps() -> pd.DataFrame:
    """test_metrics' HAND arm with agent, study and raw_reward (+1 on the last step of the
    successful episodes 0 and 2), plus a second arm that ran episodes 1 and 0 only."""
    steps = frame(HAND)
    steps["agent"], steps["study"] = "ppo", "s1"
    last = steps.groupby("episode_id")["t"].transform("max") == steps["t"]
    steps["raw_reward"] = np.where(last & steps["episode_id"].isin([0, 2]), 1.0, 0.0)
    other = steps[steps["episode_id"] <= 1].iloc[::-1].copy()
    other["arm"], other["method"] = "aaa-0.5", "aaa"
    other["queried"] = True
    out = pd.concat([steps, other], ignore_index=True)
    out["expert_acting"] = out["queried"] | (out["t"] == 1)  # some hand-overs last 2 steps
    return out


# Episodes of both arms of `hand_steps`; "aaa" shares episodes 0 (success) and 1 (failure).
BOTH_EPISODES = pd.concat(
    [HAND_EPISODES, HAND_EPISODES.iloc[:2].assign(arm="aaa-0.5", method="aaa")],
    ignore_index=True,
)


def synthetic(arm: str, n: int, rng: np.random.Generator, p_wrong: float = 0.3) -> pd.DataFrame:
    """Per-episode rows of one arm with random queries, errors and outcomes."""
    queries = rng.integers(0, 4, n).astype(np.float64)
    wrong = rng.binomial(queries.astype(int), p_wrong).astype(np.float64)
    frame = pd.DataFrame(
        {
            "arm": arm,
            "episode_id": np.arange(n, dtype=np.int64),
            "steps": queries + 5,
            "queries": queries,
            "wrong": wrong,
            "not_optimal": np.minimum(wrong, rng.integers(0, 2, n)),
            "avoided": (rng.random(n) < 0.4).astype(np.float64),
            "success": (rng.random(n) < 0.6).astype(np.float64),
            "expert_steps": queries + rng.integers(0, 3, n),
        }
    )
    frame["raw_return"] = 2 * frame["success"] - 1  # +1 on the goal, -1 otherwise
    return frame


def rates(arm: str, success: list[int]) -> pd.DataFrame:
    """Per-episode rows with the given successes and one query per episode."""
    n = len(success)
    ones = np.ones(n)
    return pd.DataFrame(
        {
            "arm": arm,
            "episode_id": np.arange(n, dtype=np.int64),
            "steps": ones,
            "queries": ones,
            "wrong": ones * 0,
            "not_optimal": ones * 0,
            "avoided": ones * 0,
            "success": np.asarray(success, dtype=np.float64),
            "expert_steps": ones,
            "raw_return": 2 * np.asarray(success, dtype=np.float64) - 1,
        }
    )


def row(table: pd.DataFrame, stat: str | None = None) -> pd.Series:
    """The row of statistic `stat` (default: the first row)."""
    return table.iloc[0] if stat is None else table.set_index("stat").loc[stat]


# ---------------------------------------------------------------------------------------------
# per_episode


def test_per_episode_hand_counts_and_types():
    got = per_episode(hand_steps(), BOTH_EPISODES)
    assert list(got.columns) == [
        "arm",
        "episode_id",
        "steps",
        "queries",
        "wrong",
        "not_optimal",
        "avoided",
        "success",
        "expert_steps",
        "raw_return",
    ]
    assert list(got["arm"]) == ["aaa-0.5"] * 2 + ["epinet-0.5"] * 4
    assert list(got["episode_id"]) == [0, 1, 0, 1, 2, 3]
    assert list(got["raw_return"]) == [1.0, 0.0, 1.0, 0.0, 1.0, 0.0]  # the goal's +1
    assert got["episode_id"].dtype == np.int64
    assert all(got[c].dtype == np.float64 for c in got.columns[2:])
    hand = got[got["arm"] == "epinet-0.5"]
    # ep 0: 3 steps, 2 queries both wrong, one not optimal, avoided; ep 1: one right query;
    # ep 2: 2 queries wrong, not optimal, would terminate; ep 3: none queried.
    assert hand["steps"].tolist() == [3, 2, 4, 2]
    assert hand["queries"].tolist() == [2, 1, 2, 0]
    assert hand["wrong"].tolist() == [2, 0, 2, 0]
    assert hand["not_optimal"].tolist() == [1, 0, 2, 0]
    assert hand["avoided"].tolist() == [1, 0, 1, 0]
    assert hand["success"].tolist() == [1, 0, 1, 0]
    # Every step of "aaa" queried: ep 0 has 3 queries, (0,1) and (0,2) wrong, (0,2) not optimal
    # and would terminate; ep 1 has 2 queries, none wrong.
    other = got[got["arm"] == "aaa-0.5"]
    assert other[["queries", "wrong", "not_optimal", "avoided"]].values.tolist() == [
        [3, 2, 1, 1],
        [2, 0, 0, 0],
    ]


def test_per_episode_success_from_steps_or_episodes_must_agree():
    steps = hand_steps()
    without = per_episode(steps)
    assert without["success"].tolist() == [1, 0, 1, 0, 1, 0]
    bad = HAND_EPISODES.assign(success=[False, False, True, False])
    with pytest.raises(ValueError, match="success differs"):
        per_episode(steps[steps["method"] == "epinet"], bad)
    bare = steps.drop(columns=["raw_reward", "agent_action_optimal"])
    got = per_episode(bare)
    assert got["success"].isna().all() and got["not_optimal"].isna().all()
    assert per_episode(steps.iloc[:0]).columns.tolist() == list(without.columns)


def test_ratios_of_per_episode_sums_equal_summary_table():
    steps = hand_steps()
    ep = per_episode(steps, BOTH_EPISODES)
    table = metrics.summary_table(steps, BOTH_EPISODES, n_resamples=0)
    for arm, rows in ep.groupby("arm"):
        for metric, (num, den) in RATIOS.items():
            expected = table[(table["arm"] == arm) & (table["metric"] == metric)]["value"]
            total = rows[den].sum() if den else len(rows)
            assert rows[num].sum() / total == pytest.approx(expected.item()), (arm, metric)


# ---------------------------------------------------------------------------------------------
# hierarchical


def test_one_replicate_gets_the_interval_of_its_episode_bootstrap():
    ep = synthetic("x", 300, np.random.default_rng(4))
    got = hierarchical(ep, {7: {"m": "x"}}, pooled_stats(["m"], RATIOS), n_resamples=500, seed=3)
    # Recomputed by hand: the one episode set draws from the seed's first child stream.
    rng = np.random.default_rng(np.random.SeedSequence(3).spawn(1)[0])
    counts = metrics.bootstrap_counts(300, 500, rng)
    for metric, (num, den) in RATIOS.items():
        d = ep[den].to_numpy() if den else np.ones(len(ep))
        value = ep[num].sum() / d.sum()
        sd = np.std((counts @ ep[num].to_numpy()) / (counts @ d), ddof=1)
        r = row(got, f"m:{metric}")
        assert r.value == pytest.approx(value), metric
        want = (value - 1.959964 * sd, value + 1.959964 * sd)  # normal, unbounded metrics
        if replicated.RANGES[metric] == (0.0, 1.0):  # a rate: joined with its score interval
            score = replicated.score_interval(value, 1.959964 * sd, d.sum())
            assert r.denominator == d.sum()  # the score side that is longer is towards 1/2
            assert (score[1] - value > value - score[0]) == (value < 0.5), metric
            if want[0] <= 0 or want[1] >= 1:  # only where the symmetric one reaches a bound
                want = (min(want[0], score[0]), max(want[1], score[1]))
        else:
            assert math.isnan(r.denominator)
        assert (r.ci_low, r.ci_high) == pytest.approx(want, rel=1e-6), metric
        assert r.degenerate == ""
        assert r.n_replicates == 1 and r.n_episodes == 300 and r.per_replicate == [r.value]
        assert math.isnan(r.var_replicates) and r.var_shared == pytest.approx(sd**2)
        assert r.var_episodes == pytest.approx(sd**2)


def test_pooled_value_is_the_mean_of_replicate_ratios():
    # Accuracies 1/4, 3/4 and 2/2 over replicates with 4, 4 and 2 queries on the same four
    # episodes: mean 2/3, not 6/10 pooled.
    r2 = rates("r2", [1, 1, 0, 0]).assign(queries=[1.0, 1.0, 0.0, 0.0])
    per_ep = pd.concat([rates("r0", [1, 0, 0, 0]), rates("r1", [1, 1, 1, 0]), r2])
    per_ep["wrong"] = per_ep["success"]
    arm_of = {0: {"a": "r0"}, 1: {"a": "r1"}, 2: {"a": "r2"}}
    got = row(hierarchical(per_ep, arm_of, pooled_stats(["a"], [ACCURACY]), n_resamples=200))
    assert got.per_replicate == [0.25, 0.75, 1.0]
    assert got.value == pytest.approx(2 / 3)
    assert got.n_replicates == 3 and got.n_episodes == 4  # one episode set, shared
    assert got.ci_low < got.value < got.ci_high


def test_paired_differences_of_identical_arms_are_exactly_zero():
    rng = np.random.default_rng(5)
    parts, arm_of = [], {}
    for r in range(3):
        a = synthetic(f"a{r}", 50 + 10 * r, rng)
        parts += [a, a.assign(arm=f"b{r}")]  # a distinct arm with the same episodes
        arm_of[r] = {"a": f"a{r}", "b": f"b{r}"}
    stats = {
        **difference_stats([("a", "b", m) for m in RATIOS]),
        "self": (Term(1.0, "a", ACCURACY), Term(-1.0, "a", ACCURACY)),
    }
    got = hierarchical(pd.concat(parts), arm_of, stats, n_resamples=300).set_index("stat")
    assert (got["value"] == 0.0).all() and (got["degenerate"] == "all replicates equal").all()
    # A rate's difference is never zero-width: +-z / n at least (n: the replicates' mean
    # denominator); unbounded metrics have no such floor.
    for key, terms in stats.items():
        metric = terms[0].metric
        den = RATIOS[metric][1]
        n = np.mean([len(p) if den is None else p[den].sum() for p in parts[::2]])
        half = 1.959964 / n if replicated.RANGES[metric] == (0.0, 1.0) else 0.0
        assert (got.ci_low[key], got.ci_high[key]) == pytest.approx((-half, half), rel=1e-6)
        assert check_claim(got.loc[key], "greater").reason.startswith("degenerate"), key


def test_replicates_that_disagree_in_sign_give_a_ci_containing_zero():
    # Replicate 0: a succeeds 80% and b 40%; replicate 1 the other way round.
    n = 200
    hi, lo = [1] * 160 + [0] * 40, [1] * 80 + [0] * 120
    per_ep = pd.concat([rates("a0", hi), rates("b0", lo), rates("a1", lo), rates("b1", hi)])
    arm_of = {0: {"a": "a0", "b": "b0"}, 1: {"a": "a1", "b": "b1"}}
    stats = difference_stats([("a", "b", SUCCESS)])
    for r, sign in ((0, 1), (1, -1)):
        own = row(hierarchical(per_ep, {r: arm_of[r]}, stats, n_resamples=500))
        assert own.value == pytest.approx(0.4 * sign)
        assert own.ci_low > 0 or own.ci_high < 0  # each replicate alone is clear
    both = row(hierarchical(per_ep, arm_of, stats, n_resamples=500))
    assert both.value == pytest.approx(0.0) and both.n_episodes == n  # distinct ids
    assert both.ci_low < -0.3 and both.ci_high > 0.3  # the replicate level dominates


def test_replicates_share_one_episode_draw():
    # Two copies of one replicate: they ran the same episodes, so every draw resamples them
    # alike; the copies add no information and the interval is the one replicate's (the old,
    # independent draws shrank it by about 1/sqrt(2)).
    ep = synthetic("x0", 400, np.random.default_rng(6))
    per_ep = pd.concat([ep, ep.assign(arm="x1")])
    stats = pooled_stats(["x"], [ACCURACY])
    one = row(hierarchical(per_ep, {0: {"x": "x0"}}, stats, n_resamples=2000))
    two = row(hierarchical(per_ep, {0: {"x": "x0"}, 1: {"x": "x1"}}, stats, n_resamples=2000))
    assert two.value == one.value and two.var_replicates == 0.0
    assert two.var_shared == pytest.approx(one.var_shared)
    assert (two.ci_low, two.ci_high) == pytest.approx((one.ci_low, one.ci_high))


def test_the_interval_adds_the_replicate_spread_and_the_shared_part_in_quadrature():
    rng = np.random.default_rng(9)
    per_rep = np.array([0.31, 0.35, 0.28, 0.40])
    draws = per_rep + rng.normal(0, 0.01, (3000, 1)) + rng.normal(0, 0.02, (3000, 4))
    iv = combine(per_rep, draws)
    cov = np.cov(draws, rowvar=False)
    shared = (cov.sum() - np.trace(cov)) / 12
    spread = np.var(per_rep, ddof=1) / 4
    assert iv.var_shared == pytest.approx(shared) and shared == pytest.approx(1e-4, rel=0.2)
    assert iv.var_replicates == pytest.approx(spread)
    episodes = cov.sum() / 16
    assert iv.var_episodes == pytest.approx(episodes)
    half = math.sqrt(stats.t.ppf(0.975, 3) ** 2 * spread + stats.norm.ppf(0.975) ** 2 * shared)
    assert (iv.ci_low, iv.ci_high) == pytest.approx((per_rep.mean() - half, per_rep.mean() + half))
    episodes = cov.sum() / 16
    assert iv.var_episodes == pytest.approx(episodes)
    assert half > stats.norm.ppf(0.975) * math.sqrt(episodes)  # the replicates' part decides
    # Replicates that agree by chance: never narrower than the episodes alone make it.
    same = combine(np.full(4, 0.3), draws)
    floor = stats.norm.ppf(0.975) * math.sqrt(episodes)
    assert same.var_replicates == 0.0 and same.ci_high - 0.3 == pytest.approx(floor)
    # Undefined draws are dropped and counted; an undefined replicate value has no interval.
    draws[:5, 1] = np.nan
    assert combine(per_rep, draws).undefined_resamples == 5
    assert math.isnan(combine(np.array([0.3, np.nan]), draws[:, :2]).ci_low)


def test_p_values_agree_with_the_intervals():
    rng = np.random.default_rng(10)
    for _ in range(200):
        r = int(rng.integers(1, 8))
        value, spread, shared = rng.normal(0, 0.05), rng.exponential(4e-4), rng.exponential(2e-4)
        parts = (spread, shared, shared + rng.exponential(4e-4) / r, r)
        half = half_width(*parts)
        p = p_value(value, *parts)
        assert (p < 0.05) == (abs(value) > half), (value, half, p)
        # At the interval's edge the p-value is exactly 1 - confidence.
        assert p_value(value, *parts, null=value - half) == pytest.approx(0.05)
    parts = (1e-4, 1e-4, 2e-4, 3)
    assert p_value(0.0, *parts) == 1.0 and math.isnan(p_value(np.nan, *parts))
    assert p_value(0.5, 0.0, 0.0, 0.0, 3) == 1e-15  # no variance at all: as small as it resolves


def test_holm_adjusts_step_down_and_skips_undefined():
    got = holm([0.01, 0.04, 0.03, np.nan])
    assert got[:3] == pytest.approx([0.03, 0.06, 0.06]) and math.isnan(got[3])
    assert holm([0.5, 0.9]).tolist() == [1.0, 1.0]
    assert holm([]).size == 0


def test_draws_in_blocks_are_the_draws_at_once(monkeypatch):
    # Counts are drawn in blocks of bounded size (memory bounded for any study size); the
    # stream is the same, so the block size changes no number.
    rng = np.random.default_rng(11)
    per_ep = pd.concat([synthetic(f"{s}{r}", 120, rng) for r in range(2) for s in "ab"])
    arm_of = {r: {"a": f"a{r}", "b": f"b{r}"} for r in range(2)}
    stats = {**pooled_stats(["a"], RATIOS), **difference_stats([("a", "b", ACCURACY)])}
    whole = hierarchical(per_ep, arm_of, stats, n_resamples=100, seed=2)
    monkeypatch.setattr(replicated, "_COUNT_BLOCK", 7 * 120)
    pd.testing.assert_frame_equal(
        whole, hierarchical(per_ep, arm_of, stats, n_resamples=100, seed=2)
    )


def test_arms_on_disjoint_episodes_are_resampled_apart():
    # A validation arm and a test arm (other seeds): their difference's variance is the sum of
    # theirs, the two resampled independently.
    rng = np.random.default_rng(12)
    val = synthetic("v", 400, rng).assign(episode_id=lambda f: f["episode_id"] + 10_000)
    test = synthetic("t", 400, rng)
    per_ep = pd.concat([val, test])
    arm_of = {0: {"v": "v", "t": "t"}}
    each = hierarchical(per_ep, arm_of, pooled_stats(["v", "t"], [SUCCESS]), n_resamples=4000)
    diff = row(hierarchical(per_ep, arm_of, difference_stats([("v", "t", SUCCESS)]),
                            n_resamples=4000))  # fmt: skip
    assert diff.var_shared == pytest.approx(each["var_shared"].sum(), rel=0.1)
    assert diff.n_episodes == 800


def test_no_resamples_gives_nan_intervals_and_undefined_ratios_are_nan():
    per_ep = pd.concat([rates("a", [1, 0]), rates("b", [1, 1]).assign(queries=0.0)])
    arm_of = {0: {"x": "a"}, 1: {"x": "b"}}
    got = hierarchical(per_ep, arm_of, pooled_stats(["x"], [SUCCESS, ACCURACY]), n_resamples=0)
    success, accuracy = row(got, f"x:{SUCCESS}"), row(got, f"x:{ACCURACY}")
    assert success.value == 0.75 and math.isnan(success.ci_low) and math.isnan(success.ci_high)
    assert accuracy.per_replicate[0] == 0.0 and math.isnan(accuracy.per_replicate[1])
    assert math.isnan(accuracy.value)


def test_seeded_output_is_deterministic():
    rng = np.random.default_rng(8)
    per_ep = pd.concat([synthetic(f"{s}{r}", 80 + r, rng) for r in range(3) for s in "ab"])
    arm_of = {r: {"a": f"a{r}", "b": f"b{r}"} for r in range(3)}
    stats = {**pooled_stats(["a", "b"], RATIOS), **difference_stats([("a", "b", ACCURACY)])}
    first = hierarchical(per_ep, arm_of, stats, n_resamples=300, seed=11)
    again = hierarchical(per_ep, arm_of, stats, n_resamples=300, seed=11)
    pd.testing.assert_frame_equal(first, again)
    other = hierarchical(per_ep, arm_of, stats, n_resamples=300, seed=12)
    assert not np.array_equal(first["ci_low"], other["ci_low"])
    assert list(first["stat"]) == list(stats)


def test_bad_inputs_raise():
    per_ep = pd.concat([rates("a", [1, 0, 1]), rates("b", [1, 1, 0])])
    stats = difference_stats([("x", "y", SUCCESS)])
    shifted = per_ep.assign(episode_id=[0, 1, 2, 0, 1, 5])
    with pytest.raises(ValueError, match="different episode ids that overlap"):
        hierarchical(shifted, {0: {"x": "a", "y": "b"}}, stats, n_resamples=10)
    with pytest.raises(ValueError, match="no arm for 'y'"):
        hierarchical(per_ep, {0: {"x": "a", "y": "b"}, 1: {"x": "a"}}, stats)
    with pytest.raises(ValueError, match="'c' has no episodes"):
        hierarchical(per_ep, {0: {"x": "a", "y": "c"}}, stats)
    duplicated = per_ep.assign(episode_id=[0, 0, 1, 0, 0, 1])
    with pytest.raises(ValueError, match="duplicate"):
        hierarchical(duplicated, {0: {"x": "a", "y": "b"}}, stats)
    with pytest.raises(ValueError, match="unknown metric"):
        hierarchical(per_ep, {0: {"x": "a"}}, {"s": [Term(1.0, "x", "auroc_not_optimal")]})
    with pytest.raises(ValueError, match="no terms"):
        hierarchical(per_ep, {0: {"x": "a"}}, {"s": []})
    with pytest.raises(ValueError, match="replicate"):
        hierarchical(per_ep, {}, stats)


def test_builders():
    assert pooled_stats(["a"], [SUCCESS, ACCURACY]) == {
        f"a:{SUCCESS}": (Term(1.0, "a", SUCCESS),),
        f"a:{ACCURACY}": (Term(1.0, "a", ACCURACY),),
    }
    assert difference_stats([("a", "b", SUCCESS)]) == {
        f"a-b:{SUCCESS}": (Term(1.0, "a", SUCCESS), Term(-1.0, "b", SUCCESS))
    }


# ---------------------------------------------------------------------------------------------
# verdict


@pytest.mark.parametrize(
    ("low", "high", "claim", "margin", "expected"),
    [
        (0.1, 0.3, "greater", 0.0, "supported"),
        (-0.3, -0.1, "greater", 0.0, "refuted"),
        (-0.1, 0.3, "greater", 0.0, "inconclusive"),
        (0.0, 0.3, "greater", 0.0, "inconclusive"),  # strict: a bound on 0 decides nothing
        (-0.3, -0.1, "less", 0.0, "supported"),
        (0.1, 0.3, "less", 0.0, "refuted"),
        (-0.3, 0.1, "less", 0.0, "inconclusive"),
        (-0.04, 0.2, "not_less", 0.05, "supported"),
        (-0.2, -0.06, "not_less", 0.05, "refuted"),
        (-0.2, -0.01, "not_less", 0.05, "inconclusive"),  # worse, but not beyond the margin
        (-0.01, 0.2, "not_less", 0.0, "inconclusive"),
        (float("nan"), 0.3, "greater", 0.0, "inconclusive"),
        (0.1, float("nan"), "not_less", 0.05, "inconclusive"),
    ],
)
def test_verdict_rules(low, high, claim, margin, expected):
    assert verdict(low, high, claim, margin=margin) == expected


def test_verdict_rejects_unknown_claims_and_misplaced_margins():
    with pytest.raises(ValueError, match="unknown claim"):
        verdict(0.1, 0.2, "bigger")
    with pytest.raises(ValueError, match="margin"):
        verdict(0.1, 0.2, "greater", margin=0.1)
    with pytest.raises(ValueError, match="margin"):
        verdict(0.1, 0.2, "not_less", margin=-0.1)


# ---------------------------------------------------------------------------------------------
# claims: tests, combinations, a family's verdicts


def stat_row(value, per_replicate, spread=1e-4, shared=1e-4, undefined=0):
    """A `hierarchical` row with the given value and variance parts."""
    return pd.Series(
        {
            "value": value,
            "per_replicate": per_replicate,
            "var_replicates": spread,
            "var_shared": shared,
            "var_episodes": shared,
            "n_replicates": len(per_replicate),
            "undefined_resamples": undefined,
        }
    )


def test_a_claim_is_tested_against_its_null_on_its_side():
    up = stat_row(0.05, [0.04, 0.05, 0.06])
    greater = check_claim(up, "greater")
    assert greater.direction == 1 and greater.p_value == p_value(0.05, 1e-4, 1e-4, 1e-4, 3)
    assert check_claim(up, "less").direction == -1
    # Non-inferiority: the null is -margin; -0.5 points is on the claim's side of -1 point.
    slight = stat_row(-0.005, [-0.004, -0.005, -0.006], 1e-6, 1e-6)
    ni = check_claim(slight, "not_less", margin=0.01)
    assert ni.direction == 1 and ni.p_value == p_value(-0.005, 1e-6, 1e-6, 1e-6, 3, null=-0.01)
    assert check_claim(slight, "greater").direction == -1


@pytest.mark.parametrize(
    ("row_", "why"),
    [
        (stat_row(0.05, [0.05]), "one replicate"),
        (stat_row(np.nan, [0.05, np.nan, 0.02]), r"replicate\(s\) \[1\]"),
        (stat_row(0.05, [0.04, 0.06], undefined=30), "3.0% of resamples"),
    ],
)
def test_a_claim_it_cannot_decide_says_why(row_, why):
    got = check_claim(row_, "greater", n_resamples=1000)
    assert got.direction == 0 and math.isnan(got.p_value)
    assert re.search(why, got.reason)
    assert decide([got])[0].verdict == "inconclusive"


def test_all_of_supports_by_the_weakest_and_refutes_by_holm():
    a = ClaimTest(0.01, 1, "", 6)
    b = ClaimTest(0.04, 1, "", 6)
    assert all_of([a, b]) == (ClaimTest(0.04, 1, "", 6), 1)  # intersection-union: max p
    against = ClaimTest(0.03, -1, "", 6)
    combined, k = all_of([b, against])  # Holm: the smaller p of two counts twice
    assert k == 1 and combined.direction == -1 and combined.p_value == pytest.approx(0.06)
    broken, k = all_of([a, ClaimTest(math.nan, 0, "one replicate: x", 1)])
    assert k == 1 and "comparison 1: one replicate" in broken.reason


def test_decide_corrects_the_family_and_marks_few_replicates_provisional():
    tests = [
        ClaimTest(0.01, 1, "", 6),
        ClaimTest(0.02, -1, "", 6),
        ClaimTest(0.04, 1, "", 3),
        ClaimTest(math.nan, 0, "one replicate: x", 1),
    ]
    got = decide(tests)
    # Holm over the three decidable claims: 0.03, 0.04, 0.04.
    assert [d.p_adjusted for d in got[:3]] == pytest.approx([0.03, 0.04, 0.04])
    assert [d.verdict for d in got] == ["supported", "refuted", "supported", "inconclusive"]
    assert [d.provisional for d in got] == [False, False, True, False]
    assert got[3].reason == "one replicate: x" and math.isnan(got[3].p_adjusted)
    assert decide([ClaimTest(0.06, 1, "", 6)])[0].verdict == "inconclusive"


def test_a_rate_at_its_bound_has_p_values_that_agree_with_its_interval():
    # The union with the score interval where the symmetric one reaches the bound: p < 0.05
    # exactly when the 95% interval excludes the null, on either side and at the bound.
    rng = np.random.default_rng(13)
    for _ in range(60):
        n = int(rng.integers(50, 400))
        parts = [rates(f"r{r}", list((rng.random(n) < rng.uniform(0.97, 1.0)).astype(int)))
                 for r in range(int(rng.integers(2, 7)))]  # fmt: skip
        arm_of = {r: {"a": f"r{r}"} for r in range(len(parts))}
        got = row(hierarchical(pd.concat(parts), arm_of, pooled_stats(["a"], [SUCCESS]),
                               n_resamples=200))  # fmt: skip
        assert got.ci_high - got.ci_low > 0 and got.ci_low <= got.value <= got.ci_high
        parts_ = (got.var_replicates, got.var_shared, got.var_episodes, int(got.n_replicates))
        for null in np.linspace(got.ci_low - 0.02, 0.9999, 25):
            if min(abs(null - got.ci_low), abs(null - got.ci_high)) < 1e-7:
                continue
            p = p_value(got.value, *parts_, null=null, denominator=got.denominator)
            outside = null < got.ci_low or null > got.ci_high
            assert (p < 0.05) == outside, (null, got.ci_low, got.ci_high, p)


def test_the_looks_are_the_rows_of_each_look_s_replicates():
    rng = np.random.default_rng(14)
    per_ep = pd.concat([synthetic(f"{s}{r}", 90, rng) for r in range(4) for s in "ab"])
    arm_of = {r: {"a": f"a{r}", "b": f"b{r}"} for r in range(4)}
    stats = {**pooled_stats(["a"], RATIOS), **difference_stats([("a", "b", SUCCESS)])}
    looks = replicated.hierarchical_looks(per_ep, arm_of, stats, [2, 4], n_resamples=200, seed=4)
    for n, got in zip((2, 4), looks, strict=True):
        first = {r: arm_of[r] for r in range(n)}
        want = hierarchical(per_ep, first, stats, n_resamples=200, seed=4)
        pd.testing.assert_frame_equal(got, want)


# ---------------------------------------------------------------------------------------------
# equivalence: two one-sided tests on the report's interval


@pytest.mark.parametrize("value", [0.0, 0.004, -0.006, 0.009, 0.02])
def test_tost_p_is_below_alpha_exactly_when_the_90_percent_interval_is_inside(value):
    parts = (4e-6, 1e-6, 2e-6, 6)
    half90 = half_width(*parts, confidence=0.90)
    p = replicated.tost_p(value, *parts, margin=0.01)
    inside = -0.01 < value - half90 and value + half90 < 0.01
    assert (p < 0.05) == inside
    if inside:  # at the p itself the (1 - 2p) interval touches a margin
        edge = half_width(*parts, confidence=1 - 2 * p)
        assert min(value - edge + 0.01, 0.01 - value - edge) == pytest.approx(0, abs=1e-9)
    assert replicated.one_sided_p(value, *parts, -0.01, +1) <= 0.5 or value <= -0.01
    with pytest.raises(ValueError):
        replicated.tost_p(value, *parts, margin=0.0)


def test_equivalence_is_a_fourth_verdict_with_its_own_holm_family():
    near = stat_row(0.001, [0.0, 0.001, 0.002], spread=1e-6, shared=1e-6)
    far = stat_row(0.05, [0.04, 0.05, 0.06], spread=1e-5, shared=1e-5)
    eq = [replicated.check_equivalence(r, 0.01) for r in (near, far, stat_row(0.1, [0.1]))]
    assert eq[0].direction == 1 and eq[0].p_value < 0.01 and eq[1].p_value > 0.5
    assert "one replicate" in eq[2].reason
    tests = [check_claim(r, "greater") for r in (near, far, stat_row(0.1, [0.1]))]
    got = replicated.with_equivalence(decide(tests), eq)
    verdicts = [d.verdict for d, _ in got]
    # The near-zero claim is undecided by its own test, equivalent by the TOST; the far one
    # keeps its directional verdict; the one-replicate claim stays inconclusive, untested.
    assert verdicts == ["equivalent", "supported", "inconclusive"]
    assert [d.p_adjusted for d, _ in got][:2] == [d.p_adjusted for d in decide(tests)][:2]
    # Holm over the two tested TOST p's: the smaller one counts twice.
    assert got[0][1] == pytest.approx(2 * eq[0].p_value) and math.isnan(got[2][1])
    # A claim over several comparisons is equivalent only when each one is (the largest p).
    both, k = replicated.all_equivalent([eq[0], eq[1]])
    assert k == 1 and both.p_value == eq[1].p_value
    lo, hi = replicated.interval_at(near, 0.90)
    assert lo == pytest.approx(0.001 - half_width(1e-6, 1e-6, 1e-6, 3, 0.90))
    assert hi == pytest.approx(0.001 + half_width(1e-6, 1e-6, 1e-6, 3, 0.90))
