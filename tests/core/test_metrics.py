"""Metrics on hand-built rows with hand-computed answers; bootstrap and ranking properties."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from core import metrics
from core.metrics import (
    auroc,
    average_precision,
    bootstrap_counts,
    bootstrap_ratio,
    summary_table,
    threshold_table,
)

STEP_FIELDS = (
    "episode_id",
    "t",
    "score",
    "queried",
    "agent_action",
    "oracle_action",
    "agent_action_optimal",
    "agent_would_terminate",
)


def frame(rows: list[tuple], *, method: str = "epinet", tau: float = 0.5) -> pd.DataFrame:
    """Steps from (episode_id, t, score, queried, agent, oracle, optimal, would) tuples."""
    out = pd.DataFrame(rows, columns=list(STEP_FIELDS))
    out.insert(0, "arm", f"{method}-{tau}")
    out.insert(0, "method", method)
    out.insert(1, "tau", tau)
    out.insert(2, "split", "test")
    return out


# Four episodes, written so that every number below can be counted by eye.
#   ep 0: query at t=1 with agent 0 != oracle 1 but 0 is also optimal (a tie);
#         query at t=2, agent wrong and not optimal, would terminate    -> avoided
#   ep 1: query at t=0 where agent == oracle                             -> not avoided
#   ep 2: two queries whose intended actions would both terminate        -> avoided, once
#   ep 3: no query; an unqueried step would terminate                    -> not avoided
HAND = [
    (0, 0, 0.1, False, 2, 2, True, False),
    (0, 1, 0.7, True, 0, 1, True, False),
    (0, 2, 0.9, True, 2, 0, False, True),
    (1, 0, 0.6, True, 1, 1, True, False),
    (1, 1, 0.2, False, 2, 2, True, False),
    (2, 0, 0.8, True, 2, 1, False, True),
    (2, 1, 0.3, False, 2, 2, True, False),
    (2, 2, 0.9, True, 0, 2, False, True),
    (2, 3, 0.1, False, 2, 2, True, False),
    (3, 0, 0.2, False, 2, 2, True, False),
    (3, 1, 0.4, False, 2, 1, False, True),
]
HAND_EPISODES = pd.DataFrame(
    {
        "arm": "epinet-0.5",
        "method": "epinet",
        "tau": 0.5,
        "split": "test",
        "episode_id": [0, 1, 2, 3],
        "success": [True, False, True, False],
    }
)


def by_metric(table: pd.DataFrame) -> dict[str, pd.Series]:
    return {row.metric: row for row in table.itertuples(index=False)}


# ---------------------------------------------------------------------------------------------
# Hand-counted ratios


def test_hand_counted_ratios():
    got = by_metric(summary_table(frame(HAND), HAND_EPISODES, n_resamples=200))
    # 5 queries: (0,1) (0,2) (1,0) (2,0) (2,2); agent != oracle in 4 of them.
    assert got["querying_accuracy"].value == pytest.approx(4 / 5)
    assert got["querying_accuracy"].n == 5
    # Not optimal: (0,2) (2,0) (2,2); the tie at (0,1) is not counted against the agent.
    assert got["querying_not_optimal"].value == pytest.approx(3 / 5)
    # Episodes 0 and 2 avoided a terminal state (episode 2 twice, counted once); 3 never queried.
    assert got["terminal_avoidance"].value == pytest.approx(2 / 4)
    assert got["terminal_avoidance"].n == 4
    assert got["success_rate"].value == pytest.approx(2 / 4)
    assert got["queries_per_episode"].value == pytest.approx(5 / 4)
    assert {r.n_episodes for r in got.values()} == {4}


def test_ranking_rows_use_all_steps_and_match_the_direct_functions():
    steps = frame(HAND)
    got = by_metric(summary_table(steps, n_resamples=0))
    not_optimal = ~steps["agent_action_optimal"].to_numpy()
    would = steps["agent_would_terminate"].to_numpy()
    score = steps["score"].to_numpy()
    assert got["auroc_not_optimal"].value == pytest.approx(auroc(score, not_optimal))
    assert got["auprc_not_optimal"].value == pytest.approx(average_precision(score, not_optimal))
    assert got["auroc_would_terminate"].value == pytest.approx(auroc(score, would))
    assert got["auroc_would_terminate"].n == len(HAND)
    # By hand for "would terminate": positives 0.9, 0.8, 0.9, 0.4; negatives 0.1 0.7 0.6 0.2
    # 0.3 0.1 0.2. The 0.9s and 0.8 beat all 7; 0.4 beats 5 (0.1 0.2 0.3 0.1 0.2) -> 26/28.
    assert got["auroc_would_terminate"].value == pytest.approx(26 / 28)
    # Thresholds 0.9 (2 tp), 0.8 (3 tp), 0.7 and 0.6 (fp), 0.4 (4 tp of 6 seen):
    # AP = 0.5 * 1 + 0.25 * 1 + 0.25 * 4/6.
    assert got["auprc_would_terminate"].value == pytest.approx(0.5 + 0.25 + 0.25 * 4 / 6)
    assert math.isnan(got["auroc_would_terminate"].ci_low)  # n_resamples=0: no interval


def test_success_is_omitted_without_episodes_and_checked_with_them():
    names = set(summary_table(frame(HAND), n_resamples=0)["metric"])
    assert "success_rate" not in names and "querying_accuracy" in names
    with pytest.raises(ValueError, match="episode ids differ"):
        summary_table(frame(HAND), HAND_EPISODES.iloc[:3], n_resamples=0)


def test_success_is_recomputed_from_the_steps_raw_reward():
    steps = frame(HAND)
    last = steps.groupby("episode_id")["t"].transform("max") == steps["t"]
    # episodes 0 and 2 end at the goal (+1), 1 and 3 in a hazard or timeout (-1)
    goal = steps["episode_id"].isin([0, 2])
    steps["raw_reward"] = np.where(last, np.where(goal, 1.0, -1.0), 0.0)
    got = by_metric(summary_table(steps, n_resamples=0))
    assert got["success_rate"].value == 0.5 and got["success_rate"].n_episodes == 4
    agree = by_metric(summary_table(steps, HAND_EPISODES, n_resamples=0))
    assert agree["success_rate"].value == 0.5
    wrong = HAND_EPISODES.assign(success=[True, True, True, False])
    with pytest.raises(ValueError, match="success differs"):
        summary_table(steps, wrong, n_resamples=0)


def test_groups_by_arm():
    steps = pd.concat(
        [
            frame(HAND, method="epinet", tau=0.5),
            frame(HAND[:5], method="epinet", tau=0.9),  # episodes 0 and 1 only
            frame(HAND[9:], method="random", tau=0.5),  # episode 3 only: no queries
        ]
    )
    table = summary_table(steps, n_resamples=0)
    keys = list(dict.fromkeys(zip(table["arm"], table["method"], table["tau"], strict=True)))
    expected = [("epinet-0.5", "epinet", 0.5), ("epinet-0.9", "epinet", 0.9)]
    assert keys == [*expected, ("random-0.5", "random", 0.5)]
    high = by_metric(table[table["arm"] == "epinet-0.9"])
    assert high["querying_accuracy"].value == pytest.approx(2 / 3)
    assert high["queries_per_episode"].value == pytest.approx(3 / 2)
    rand = by_metric(table[table["method"] == "random"])
    assert math.isnan(rand["querying_accuracy"].value)  # no queries: undefined, not 0
    assert rand["querying_accuracy"].n == 0
    assert rand["queries_per_episode"].value == 0.0


def test_pyarrow_and_pandas_inputs_agree():
    steps = frame(HAND)
    a = summary_table(steps, HAND_EPISODES, n_resamples=100, seed=3)
    b = summary_table(
        pa.Table.from_pandas(steps), pa.Table.from_pandas(HAND_EPISODES), n_resamples=100, seed=3
    )
    pd.testing.assert_frame_equal(a, b)


def test_mixed_splits_are_refused():
    steps = frame(HAND)
    steps.loc[0, "split"] = "validation"
    with pytest.raises(ValueError, match="split"):
        summary_table(steps)
    with pytest.raises(ValueError, match="split"):
        threshold_table(steps)


def test_missing_column_is_named():
    with pytest.raises(ValueError, match="oracle_action"):
        summary_table(frame(HAND).drop(columns=["oracle_action"]))


def test_threshold_table_counts():
    steps = pd.concat([frame(HAND, tau=0.5), frame(HAND[:5], tau=0.9)])
    table = threshold_table(steps).set_index("tau")
    assert table.loc[0.5, "n_steps"] == 11 and table.loc[0.5, "n_queries"] == 5
    assert table.loc[0.5, "query_rate"] == pytest.approx(5 / 11)
    assert table.loc[0.5, "queries_per_episode"] == pytest.approx(5 / 4)
    assert table.loc[0.5, "querying_accuracy"] == pytest.approx(4 / 5)
    assert table.loc[0.5, "querying_not_optimal"] == pytest.approx(3 / 5)
    assert table.loc[0.9, "n_episodes"] == 2
    assert table.loc[0.9, "query_rate"] == pytest.approx(3 / 5)


# ---------------------------------------------------------------------------------------------
# AUROC and average precision


def test_auroc_with_tied_scores_by_hand():
    scores = [0.9, 0.8, 0.8, 0.5, 0.5, 0.1]
    labels = [1, 1, 0, 1, 0, 0]
    # Pairs (pos, neg): 0.9 beats 3; 0.8 ties 1 and beats 2; 0.5 loses 1, ties 1, beats 1.
    # U = 3 + 2.5 + 1.5 = 7 of 9. (Average ranks: 6 + 4.5 + 2.5 = 13, 13 - 3*4/2 = 7.)
    assert auroc(scores, labels) == pytest.approx(7 / 9)


def test_average_precision_with_tied_scores_by_hand():
    scores = [0.9, 0.8, 0.8, 0.5, 0.5, 0.1]
    labels = [1, 1, 0, 1, 0, 0]
    # Thresholds 0.9: P=1, R=1/3; 0.8 (tie grouped): P=2/3, R=2/3; 0.5: P=3/5, R=1.
    assert average_precision(scores, labels) == pytest.approx(1 / 3 + 2 / 9 + 1 / 5)


def test_all_tied_scores():
    assert auroc([0.3] * 4, [1, 0, 0, 0]) == pytest.approx(0.5)
    assert average_precision([0.3] * 4, [1, 0, 0, 0]) == pytest.approx(0.25)


def test_perfect_and_reversed_rankings():
    assert auroc([3, 2, 1, 0], [1, 1, 0, 0]) == 1.0
    assert auroc([3, 2, 1, 0], [0, 0, 1, 1]) == 0.0
    assert average_precision([3, 2, 1, 0], [1, 1, 0, 0]) == 1.0
    # Reversed: positives at ranks 3 and 4 -> (1/3 + 2/4) / 2.
    assert average_precision([3, 2, 1, 0], [0, 0, 1, 1]) == pytest.approx((1 / 3 + 2 / 4) / 2)


def test_single_class_labels_give_nan():
    for f in (auroc, average_precision):
        assert math.isnan(f([0.1, 0.2, 0.3], [0, 0, 0]))
        assert math.isnan(f([0.1, 0.2, 0.3], [1, 1, 1]))
        assert math.isnan(f([], []))
    steps = frame(HAND)
    steps["agent_would_terminate"] = False
    got = by_metric(summary_table(steps, n_resamples=50))
    assert math.isnan(got["auroc_would_terminate"].value)
    assert math.isnan(got["auprc_would_terminate"].ci_high)
    assert not math.isnan(got["auroc_not_optimal"].value)


def test_weights_equal_duplicated_rows():
    rng = np.random.default_rng(7)
    scores = rng.integers(0, 4, 30).astype(float)  # many ties
    labels = rng.random(30) < 0.4
    weights = rng.integers(0, 4, 30)
    rows = np.repeat(np.arange(30), weights)
    assert auroc(scores, labels, weights) == pytest.approx(auroc(scores[rows], labels[rows]))
    assert average_precision(scores, labels, weights) == pytest.approx(
        average_precision(scores[rows], labels[rows])
    )


def test_auroc_matches_pairwise_definition_on_random_ties():
    rng = np.random.default_rng(11)
    for _ in range(20):
        scores = rng.integers(0, 5, 25).astype(float)
        labels = rng.random(25) < 0.5
        pos, neg = scores[labels][:, None], scores[~labels][None, :]
        expected = ((pos > neg).sum() + 0.5 * (pos == neg).sum()) / (pos.size * neg.size)
        assert auroc(scores, labels) == pytest.approx(expected)


def test_nan_scores_are_refused():
    with pytest.raises(ValueError, match="NaN"):
        auroc([0.1, float("nan")], [0, 1])


# ---------------------------------------------------------------------------------------------
# Bootstrap


def synthetic(n_episodes: int, seed: int) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Random episodes of 1-9 steps; about 30% of steps queried."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, 10, n_episodes)
    n = int(lengths.sum())
    ep = np.repeat(np.arange(n_episodes), lengths)
    steps = pd.DataFrame(
        {
            "arm": "epinet",
            "method": "epinet",
            "tau": 0.5,
            "episode_id": ep,
            "score": rng.random(n),
            "queried": rng.random(n) < 0.3,
            "expert_acting": rng.random(n) < 0.4,
            "agent_action": rng.integers(0, 3, n),
            "oracle_action": rng.integers(0, 3, n),
            "agent_action_optimal": rng.random(n) < 0.6,
            "agent_would_terminate": rng.random(n) < 0.1,
        }
    )
    episodes = pd.DataFrame(
        {
            "arm": "epinet",
            "method": "epinet",
            "tau": 0.5,
            "episode_id": np.arange(n_episodes),
            "success": rng.random(n_episodes) < 0.7,
        }
    )
    # The env's raw reward: +1 on the goal (the last step of a success), -1 on a failure's end.
    last = np.cumsum(lengths) - 1
    raw = np.zeros(n)
    raw[last] = np.where(episodes["success"], 1.0, -1.0)
    steps["raw_reward"] = raw
    return steps, episodes


def test_bootstrap_counts_resample_every_episode_total():
    counts = bootstrap_counts(50, 300, np.random.default_rng(0))
    assert counts.shape == (300, 50)
    assert (counts.sum(axis=1) == 50).all()
    # Each episode is drawn once per resample on average.
    assert counts.mean() == pytest.approx(1.0)
    assert abs(counts.mean(axis=0) - 1).max() < 0.3


def test_bootstrap_ratio_two_episodes_by_hand():
    # Resamples of {1, 0}: both 1 (p=1/4), one each (1/2), both 0 (1/4) -> 95% interval [0, 1].
    assert bootstrap_ratio([1.0, 0.0], [1.0, 1.0], n_resamples=2000) == (0.5, 0.0, 1.0)


def test_bootstrap_is_over_episodes_not_steps():
    # Every episode is one right and one wrong query: any episode resample gives exactly 0.5.
    rows = []
    for e in range(20):
        rows += [(e, 0, 0.9, True, 0, 1, False, False), (e, 1, 0.9, True, 1, 1, True, False)]
    got = by_metric(summary_table(frame(rows), n_resamples=500))
    acc = got["querying_accuracy"]
    assert (acc.value, acc.ci_low, acc.ci_high) == (0.5, 0.5, 0.5)


def test_ci_contains_point_estimate():
    steps, episodes = synthetic(200, seed=1)
    table = summary_table(steps, episodes, n_resamples=500)
    assert len(table) == len(metrics.METRICS)
    for row in table.itertuples():
        assert row.ci_low <= row.value <= row.ci_high, row.metric
        assert row.ci_low < row.ci_high, row.metric


def test_ci_shrinks_with_more_episodes():
    small = summary_table(*synthetic(50, seed=2), n_resamples=500).set_index("metric")
    large = summary_table(*synthetic(800, seed=2), n_resamples=500).set_index("metric")
    width_small = small["ci_high"] - small["ci_low"]
    width_large = large["ci_high"] - large["ci_low"]
    # 16x the episodes: about a quarter of the width; allow slack for the noise.
    assert (width_large < width_small / 2).all(), (width_small / width_large).to_dict()


def test_bootstrap_is_deterministic_under_a_seed():
    steps, episodes = synthetic(100, seed=3)
    a = summary_table(steps, episodes, n_resamples=300, seed=5)
    b = summary_table(steps, episodes, n_resamples=300, seed=5)
    c = summary_table(steps, episodes, n_resamples=300, seed=6)
    pd.testing.assert_frame_equal(a, b)
    assert (a["value"] == c["value"]).all()
    assert (a["ci_low"] != c["ci_low"]).any()


def test_group_results_do_not_depend_on_other_groups():
    steps, episodes = synthetic(60, seed=4)
    other_steps, other_eps = synthetic(30, seed=9)
    other_steps["arm"] = other_eps["arm"] = "ensemble"
    alone = summary_table(steps, episodes, n_resamples=200)
    both = summary_table(
        pd.concat([other_steps, steps]), pd.concat([other_eps, episodes]), n_resamples=200
    )
    pd.testing.assert_frame_equal(alone, both[both["arm"] == "epinet"].reset_index(drop=True))


def test_ranking_bootstrap_matches_recomputation_on_resampled_episodes():
    steps, _ = synthetic(40, seed=8)
    episode = steps["episode_id"].to_numpy()
    score = steps["score"].to_numpy()
    label = steps["agent_would_terminate"].to_numpy()
    counts = bootstrap_counts(40, 5, np.random.default_rng(0))
    (_, lo, hi), (_, ap_lo, ap_hi) = metrics._ranking_with_ci(score, label, episode, counts, 0.5)
    # Recompute each resample by literally repeating its episodes' rows.
    aucs, aps = [], []
    for row in counts.astype(int):
        take = np.concatenate([np.flatnonzero(episode == e) for e in np.repeat(np.arange(40), row)])
        aucs.append(auroc(score[take], label[take]))
        aps.append(average_precision(score[take], label[take]))
    assert (lo, hi) == pytest.approx(tuple(np.quantile(aucs, [0.25, 0.75])), rel=1e-6)
    assert (ap_lo, ap_hi) == pytest.approx(tuple(np.quantile(aps, [0.25, 0.75])), rel=1e-6)


def test_paired_difference_is_the_mean_difference_with_a_pair_bootstrap():
    a = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    b = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    value, lo, hi = metrics.paired_difference(a, b, n_resamples=500, seed=1)
    assert value == pytest.approx(2 / 6)
    assert 0.0 <= lo <= value <= hi <= 1.0  # every pair differs by 0 or +1
    same = metrics.paired_difference(a, a, n_resamples=200)
    assert same == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="paired"):
        metrics.paired_difference(a, b[:3])


def test_switches_and_expert_steps_are_counted_apart():
    # ep 0: one query and a 3-step hand-over; ep 1: two one-step queries; ep 2: none
    rows = [
        (0, 0, 0.9, True, 0, 1, False, False),
        (0, 1, 0.5, False, 1, 1, True, False),
        (0, 2, 0.5, False, 1, 1, True, False),
        (0, 3, 0.1, False, 2, 2, True, False),
        (1, 0, 0.9, True, 0, 0, True, False),
        (1, 1, 0.9, True, 0, 0, True, False),
        (2, 0, 0.1, False, 0, 0, True, False),
    ]
    steps = frame(rows).assign(expert_acting=[True, True, True, False, True, True, False])
    got = by_metric(summary_table(steps, n_resamples=0))
    assert got["queries_per_episode"].value == pytest.approx(3 / 3)
    assert got["expert_steps_per_episode"].value == pytest.approx(5 / 3)
    assert "expert_steps_per_episode" not in by_metric(summary_table(frame(rows), n_resamples=0))


# ---------------------------------------------------------------------------------------------
# Metric declarations and the one formatter


def test_a_metric_declared_once_is_in_the_tables_and_prints_as_declared(monkeypatch):
    # ep 0 (won): 3 expert steps; ep 1 (lost): 2; ep 2 (won): none -> 5 / 2 per success.
    rows = [
        (0, 0, 0.9, True, 0, 1, False, False),
        (0, 1, 0.5, False, 1, 1, True, False),
        (0, 2, 0.5, False, 1, 1, True, False),
        (1, 0, 0.9, True, 0, 0, True, False),
        (1, 1, 0.9, True, 0, 0, True, False),
        (2, 0, 0.1, False, 0, 0, True, False),
    ]
    steps = frame(rows).assign(expert_acting=[True, True, True, True, True, False])
    episodes = HAND_EPISODES.iloc[:3].assign(success=[True, False, True])
    new = metrics.Metric(
        "expert_steps_per_success", "expert_steps", "success", metrics.RATE, "Burden per win", 2
    )
    monkeypatch.setattr(metrics, "METRIC_DEFS", (*metrics.METRIC_DEFS, new))
    got = by_metric(summary_table(steps, episodes, n_resamples=200))
    row = got["expert_steps_per_success"]
    assert (row.value, row.n, row.n_episodes) == (2.5, 2, 3)
    assert row.ci_low <= row.value <= row.ci_high
    assert threshold_table(steps, episodes)["expert_steps_per_success"].iloc[0] == 2.5
    assert metrics.format_value(row.metric, row.value) == "2.50"
    text = metrics.format_interval(row.metric, row.value, row.ci_low, row.ci_high)
    assert text == f"2.50 [{row.ci_low:.2f}, {row.ci_high:.2f}]"
    assert metrics.metric_def("expert_steps_per_success").label == "Burden per win"


def test_format_value_prints_each_unit_as_the_reports_do():
    f = metrics.format_value
    assert f(metrics.SUCCESS_RATE, 0.7245) == "72.5%"
    assert f(metrics.SUCCESS_RATE, 0.0125, points=True, signed=True) == "+1.2"
    assert f(metrics.SUCCESS_RATE, -0.0125, points=True, signed=True, decimals=2) == "-1.25"
    assert f(metrics.SUCCESS_RATE, 0.25, points=True) == "25.0"
    assert f(metrics.QUERIES_PER_EPISODE, 0.25) == "0.250"
    assert f(metrics.QUERIES_PER_EPISODE, 0.25, points=True) == "0.250"  # not a share
    assert f(metrics.AUROC_NOT_OPTIMAL, 0.91666) == "0.917"
    assert f(metrics.MEDIAN_LATENCY_S, 1.234) == "1.23 s"
    assert f(metrics.AGREEMENT_WITH_ORACLE, 0.5) == "50.0%"
    assert f(metrics.SUCCESS_RATE, float("nan")) == f(metrics.SUCCESS_RATE, None) == "n/a"
    with pytest.raises(ValueError, match="undeclared metric 's'"):
        f("s", 0.5)
    g = metrics.format_interval
    assert g(metrics.SUCCESS_RATE, 0.5, 0.25, 0.75) == "50.0% [25.0%, 75.0%]"
    assert g(metrics.SUCCESS_RATE, 0.5, np.nan, np.nan) == "50.0% [n/a, n/a]"
    assert g(metrics.SUCCESS_RATE, np.nan, 0.1, 0.2) == "n/a"
    both = g(metrics.SUCCESS_RATE, 0.012, -0.001, 0.025, points=True, signed=True, suffix=" pts")
    assert both == "+1.2 pts [-0.1, +2.5]"


def test_a_misdeclared_metric_fails_at_once():
    with pytest.raises(ValueError, match="'wins' not in"):
        metrics.Metric("x", "wins", None, metrics.RATE, "x", 3)
    with pytest.raises(ValueError, match="unit 'pct'"):
        metrics.Metric("x", "success", None, "pct", "x", 1)
