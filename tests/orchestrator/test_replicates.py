"""Replicates: rotation and independent agents, the config that keeps stages, the lcb rule, and
the smoke study's two replicates recomputed from their Parquet rows."""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest

from core import metrics, replicated, results
from core.arms import Arm, replicate_arm, split_replicate
from core.claims import claims, paper_claims
from core.pooled import arm_map
from orchestrator.config import EquivalenceMargins, StudyConfig
from orchestrator.study import Study, first_affected_stage, identity
from orchestrator.thresholds import ThresholdError, run_thresholds, select_lcb, wilson_low
from orchestrator.training import trial_specs
from tests.orchestrator.recompute_intervals import compare

GRIDS = {"ensemble": "auto", "epinet": "auto", "entropy": "auto"}


def config(**replicates) -> StudyConfig:
    """A local-sized config with the given `replicates` section."""
    return StudyConfig(
        study="r", train={"members": 2}, thresholds={"grids": GRIDS}, replicates=replicates
    )


def test_arm_ids_of_replicates_round_trip():
    assert replicate_arm("ensemble", 0) == "ensemble"
    assert replicate_arm("ensemble", 3) == "ensemble.r3"
    for name in ("ensemble", "agent_unregularized", "human-epinet.oracle", "x.r0", "a.rb"):
        for r in (0, 1, 12):
            assert split_replicate(replicate_arm(name, r)) == (name, r)
    with pytest.raises(ValueError):
        replicate_arm("epinet", -1)


def test_rotation_gives_each_agent_a_turn_and_the_others_as_its_ensemble(tmp_path):
    study = Study(config(count=3), tmp_path)
    reps = study.replicates()
    assert [(r.agent, r.members, r.unregularized) for r in reps] == [
        ("base", ("member_0", "member_1"), "base_unregularized"),
        ("member_0", ("base", "member_1"), None),
        ("member_1", ("base", "member_0"), None),
    ]
    assert study.agents == ["base", "member_0", "member_1", "base_unregularized"]
    tuned, randoms = study.threshold_templates()
    by_id = {a.id: a for a in tuned}
    assert by_id["ensemble.r2"].members == ("base", "member_0")
    assert by_id["ensemble.r2"].agent == "member_1"
    assert by_id["epinet.r1"].members == () and by_id["epinet.r1"].agent == "member_0"
    assert "epinet_unregularized" in by_id and "epinet_unregularized.r1" not in by_id
    assert [(a.id, m) for a, m in randoms] == [
        ("random", "epinet"),
        ("random.r1", "epinet.r1"),
        ("random.r2", "epinet.r2"),
    ]
    with_actor = Study(config(count=2, ensemble_with_actor=True), tmp_path)
    arm = {a.id: a for a in with_actor.threshold_templates()[0]}["ensemble_with_actor.r1"]
    assert (arm.method, arm.agent, arm.members) == (
        "ensemble",
        "member_0",
        ("member_0", "base", "member_1"),
    )


def test_rotation_gives_the_first_replicates_an_unregularised_agent_each(tmp_path):
    cfg = StudyConfig(
        study="r",
        train={"members": 2, "unregularized": 3},
        thresholds={"grids": GRIDS},
        replicates={"count": 3},
    )
    specs = trial_specs(cfg.train)
    assert [(s.name, s.seed, s.regularized) for s in specs][3:] == [
        ("base_unregularized", 999, False),
        ("base_unregularized_1", 998, False),
        ("base_unregularized_2", 997, False),
    ]
    study = Study(cfg, tmp_path)
    assert [r.unregularized for r in study.replicates()] == [
        "base_unregularized",
        "base_unregularized_1",
        "base_unregularized_2",
    ]
    tuned, _ = study.threshold_templates()
    unreg = {a.id: a.agent for a in tuned if a.id.startswith("epinet_unregularized")}
    assert unreg == {
        "epinet_unregularized": "base_unregularized",
        "epinet_unregularized.r1": "base_unregularized_1",
        "epinet_unregularized.r2": "base_unregularized_2",
    }
    two = cfg.model_copy(update={"train": cfg.train.model_copy(update={"unregularized": 2})})
    assert [r.unregularized for r in Study(two, tmp_path).replicates()][2] is None
    for unreg, replicates, why in (
        (4, {"count": 3}, r"at most replicates\.count=3"),
        (2, {"count": 2, "mode": "independent"}, "independent replicates train one each"),
    ):
        with pytest.raises(ValueError, match=why):
            StudyConfig(
                study="r",
                train={"members": 2, "unregularized": unreg},
                thresholds={"grids": GRIDS},
                replicates=replicates,
            )


def test_a_saved_train_unregularized_flag_reads_as_a_count():
    legacy = {**config().model_dump(mode="json")}
    legacy["train"] = {**legacy["train"], "train_unregularized": False}
    del legacy["train"]["unregularized"]
    assert StudyConfig.model_validate(legacy).train.unregularized == 0
    legacy["train"]["unregularized"] = 1
    with pytest.raises(ValueError, match="not also train_unregularized"):
        StudyConfig.model_validate(legacy)


def test_independent_replicates_train_their_own_agents_seeded_as_seed_plus_r(tmp_path):
    cfg = config(count=2, mode="independent")
    specs = trial_specs(cfg.train, 2)
    assert [(s.name, s.seed) for s in specs] == [
        ("base", 0),
        ("member_0", 1),
        ("member_1", 2),
        ("base_unregularized", 999),
        ("base.r1", 1000),
        ("member_0.r1", 1001),
        ("member_1.r1", 1002),
        ("base_unregularized.r1", 1999),
    ]
    # Replicate 1's trials are those a study with train.seed = 1 trains.
    one = trial_specs(cfg.train.model_copy(update={"seed": 1}))
    assert [s.seed for s in one] == [s.seed for s in specs[4:]]
    reps = Study(cfg, tmp_path).replicates()
    assert (reps[1].agent, reps[1].members, reps[1].unregularized) == (
        "base.r1",
        ("member_0.r1", "member_1.r1"),
        "base_unregularized.r1",
    )


def test_rotation_needs_as_many_agents_as_replicates():
    config(count=3)
    with pytest.raises(ValueError, match="needs as many regularised agents"):
        config(count=4)
    config(count=4, mode="independent")
    with pytest.raises(ValueError, match="ensemble_with_actor needs"):
        StudyConfig(
            study="r",
            methods=["random", "epinet"],
            thresholds={"grids": {"epinet": "auto"}},
            replicates={"ensemble_with_actor": True},
        )


def test_rotation_replicates_keep_the_trained_agents_independent_ones_do_not():
    old = identity(config())
    del old["replicates"]  # a study saved before replicates existed: the defaults
    assert first_affected_stage(old, identity(config())) is None
    assert first_affected_stage(old, identity(config(count=3))) == "fit"
    assert first_affected_stage(old, identity(config(count=2, mode="independent"))) == "train"


def test_the_lcb_rule_prefers_an_accuracy_resting_on_more_queries():
    table = pd.DataFrame(
        {
            "name": "m",
            "arm": ["m-grid00", "m-grid01", "m-grid02"],
            "tau": [1.0, 2.0, 3.0],
            "queries_per_episode": [0.5, 0.35, 0.25],
            "querying_accuracy": [0.99, 0.70, 0.80],
            "n_queries": [500, 350, 10],
        }
    )
    # The paper rule takes tau 3 (80% of 10 queries); lcb takes tau 2 (70% of 350).
    assert select_lcb(table, (0.2, 0.4))["tau"] == 2.0
    assert wilson_low(8, 10) < wilson_low(245, 350) < 0.70
    assert wilson_low(0, 0) == 0.0
    with pytest.raises(ThresholdError, match="widen"):
        select_lcb(table, (0.6, 0.9))


def test_each_replicates_random_matches_its_own_partner():
    def run(points, phase):
        rows = []
        for p in points:
            rate = 3.0 / (1.0 + p.arm.tau) if p.arm.method != "random" else 10 * (1 - p.arm.tau)
            rows.append(
                {
                    "name": p.name,
                    "arm": p.arm.id,
                    "phase": phase,
                    "tau": p.arm.tau,
                    "queries_per_episode": rate,
                    "querying_accuracy": 0.5,
                    "mean_length": 10.0 if p.name.endswith(".r1") else 20.0,
                    "n_queries": 100,
                }
            )
        return pd.DataFrame(rows)

    tuned = [Arm("epinet", "epinet"), Arm("epinet.r1", "epinet", "member_0")]
    randoms = [(Arm("random", "random"), "epinet"), (Arm("random.r1", "random"), "epinet.r1")]
    _, selected = run_thresholds(
        tuned, randoms, {"epinet": [5.0, 10.0, 20.0]}, "lcb", (0.2, 0.4), 0.3, run
    )
    assert selected["epinet"]["tau"] == selected["epinet.r1"]["tau"] == 10.0
    q = 3.0 / 11.0
    assert selected["random"]["tau"] == pytest.approx(1 - q / 20.0)
    assert selected["random.r1"]["tau"] == pytest.approx(1 - q / 10.0)


# ---------------------------------------------------------------------------------------------
# The smoke study: two replicates by rotation, recomputed from the rows


def test_replicate_one_acts_with_member_0_and_its_table_1_is_its_rows(smoke_study):
    root = smoke_study
    cfg = StudyConfig.model_validate(json.loads((root / "config.json").read_text()))
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    r1 = steps[steps.arm.str.endswith(".r1")]
    assert set(r1.agent) == {"member_0"}
    assert set(r1.arm) >= {f"{m}.r1" for m in cfg.methods} | {"agent.r1"}
    saved = pd.read_parquet(root / "report" / "metrics.parquet")
    # One replicate's Table 1: the summary of its rows alone (per-arm bootstrap: independent
    # of which other arms are present).
    mine = metrics.summary_table(
        r1, episodes[episodes.arm.isin(set(r1.arm))], n_resamples=cfg.report.bootstrap, seed=0
    )
    theirs = saved[saved.replicate == 1].drop(columns=["name", "replicate"])
    pd.testing.assert_frame_equal(mine.reset_index(drop=True), theirs.reset_index(drop=True))
    # Their seeds are replicate 0's: paired on the same test episodes.
    seeds = episodes.groupby("arm")["seed"].apply(lambda s: tuple(sorted(s)))
    assert seeds["epinet.r1"] == seeds["epinet"]


def test_the_pooled_ci_and_the_claims_are_recomputed_from_the_rows(smoke_study):
    root = smoke_study
    cfg = StudyConfig.model_validate(json.loads((root / "config.json").read_text()))
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    arms = arm_map(sorted(set(steps.arm)))
    assert sorted(arms) == [0, 1]
    per_ep = replicated.per_episode(steps, episodes)
    stat = replicated.difference_stats([("epinet", "random", "querying_accuracy")])
    mine = replicated.hierarchical(per_ep, arms, stat, n_resamples=cfg.report.bootstrap, seed=0)
    pooled = pd.read_parquet(root / "report" / "pooled.parquet")
    theirs = pooled[pooled.stat == "epinet-random:querying_accuracy"]
    assert len(theirs) == 1
    np.testing.assert_allclose(
        theirs[["value", "ci_low", "ci_high"]].to_numpy(float),
        mine[["value", "ci_low", "ci_high"]].to_numpy(float),
        equal_nan=True,
    )
    # The pooled value is the mean of the two replicates' own figures.
    per_rep = [
        metrics.threshold_table(steps[steps.arm == a]).querying_accuracy.iloc[0]
        - metrics.threshold_table(steps[steps.arm == b]).querying_accuracy.iloc[0]
        for a, b in (("epinet", "random"), ("epinet.r1", "random.r1"))
    ]
    assert mine.value.iloc[0] == pytest.approx(np.mean(per_rep), nan_ok=True)
    np.testing.assert_allclose(theirs["p_value"].to_numpy(float), mine["p_value"], equal_nan=True)
    # The claims: each one's comparisons tested on their pooled rows, decided as one family.
    table = pd.read_parquet(root / "report" / "claims.parquet")
    assert len(table) >= 6
    rows = pooled.set_index("stat")
    tests = []
    for claim in paper_claims(cfg.methods, {}):
        each = [
            replicated.check_claim(rows.loc[k], claim.kind, margin=claim.margin,
                                   n_resamples=cfg.report.bootstrap)
            for k in claim.stats
        ]  # fmt: skip
        tests.append(replicated.all_of(each)[0])
    decisions = replicated.decide(tests)
    assert list(table.verdict) == [d.verdict for d in decisions]
    np.testing.assert_allclose(table.p_holm, [d.p_adjusted for d in decisions], equal_nan=True)
    # Two replicates: every decidable verdict is provisional; the unregularised agent is in
    # replicate 0 only, so Table 2's "hurt" claim reads inconclusive, saying why.
    assert table[table.reason == ""].provisional.all()
    hurt = table[table.claim.str.contains("hurt the unregularised")].iloc[0]
    assert hurt.verdict == "inconclusive" and hurt.reason.startswith("one replicate")
    highest = table[table.claim.str.startswith("Success: Epinet's is the highest")].iloc[0]
    assert highest.n_comparisons == 2 and "(vs random, ensemble)" in highest.claim
    text = (root / "report" / "report.md").read_text()
    assert text.index("## The paper's claims") < text.index("## Table 1")
    assert "## Table 2 over replicates" in text and "Do the chosen thresholds carry over" in text
    for verdict in table.verdict:
        assert f"**{verdict}**" in text
    # An undefined figure (no queries in a replicate: entropy's in the smoke study) is a named
    # n/a or a verdict's reason, never a bare NaN.
    assert not re.search(r"\bnan\b", text, flags=re.IGNORECASE)


def test_an_independent_recomputation_matches_the_report(smoke_study):
    # From the Parquet rows, without core's statistics: one shared episode draw per resample.
    # The report's method rebuilt from scratch must give the report's widths within Monte
    # Carlo error; the plain two-level bootstrap (replicates resampled too, percentile
    # bounds) is narrower on most rows (no Student's t) and its width follows the variance
    # formula that says why it is wider on others (it counts own episode noise twice).
    # The report drew 200 resamples (smoke.yaml), so a rare event's variance is noisy there.
    got = compare(smoke_study, n_resamples=2000)
    same = got[~got.clipped & ~got.replicates_agree]
    assert len(same) >= 10
    assert same.same_method_ratio.median() == pytest.approx(1.0, abs=0.1), same
    assert same.same_method_ratio.between(0.7, 1.4).all(), same
    differ = got[~got.replicates_agree]
    assert differ.width_ratio.median() > 1.2, differ
    assert differ.predicted_two_level.median() == pytest.approx(1.0, abs=0.25), differ


def test_claims_have_verdicts_that_follow_their_tests():
    def stat(key: str, value: float, spread: float = 1e-4, r: int = 6) -> dict:
        return {
            "stat": key, "value": value, "ci_low": np.nan, "ci_high": np.nan,
            "p_value": np.nan, "var_replicates": spread, "var_shared": 1e-5, "var_episodes": 2e-5,
            "undefined_resamples": 0, "n_replicates": r, "per_replicate": [value] * r,
            "n_episodes": 30,
        }  # fmt: skip

    rows = pd.DataFrame(
        [
            stat("epinet-ensemble:querying_accuracy", 0.1),
            stat("ensemble-random:querying_accuracy", -0.1),
            stat("epinet-random:querying_accuracy", 0.0),
            stat("epinet-random:success_rate", 0.05, r=3),
            stat("epinet-ensemble:success_rate", 0.001),  # the weakest comparison decides
        ]
    )
    from core.pooled import Pooled

    out = claims(
        Pooled(rows), ["random", "ensemble", "epinet"], {}, 2000, EquivalenceMargins()
    ).set_index("claim")
    assert out.loc["Querying accuracy: Epinet > Deep ensemble", "verdict"] == "supported"
    assert out.loc["Querying accuracy: Deep ensemble > Random", "verdict"] == "refuted"
    # No difference, and a 90% CI of +-2 points inside the 5-point margin: equivalent.
    assert out.loc["Querying accuracy: Epinet > Random", "verdict"] == "equivalent"
    highest = out.loc["Success: Epinet's is the highest (vs random, ensemble)"]
    assert highest.stat == "epinet-ensemble:success_rate" and highest.verdict == "inconclusive"
    assert not out.loc["Querying accuracy: Epinet > Deep ensemble", "provisional"]
    # A 1-point margin for that claim alone (a per-claim override): no longer equivalent.
    strict = EquivalenceMargins(claims={"accuracy_epinet_random": 0.01})
    out = claims(Pooled(rows), ["random", "ensemble", "epinet"], {}, 2000, strict)
    row = out.set_index("claim").loc["Querying accuracy: Epinet > Random"]
    assert row.verdict == "inconclusive" and row.equivalence_margin == 0.01
    assert row.p_equivalence_holm >= 0.05 and row.ci90_low < -0.01


def interval_row(key: str, value: float, spread: float, r: int = 6) -> dict:
    """A pooled row whose 95% CI is the report's, from its variance parts."""
    parts = (spread, 1e-6, 1e-5)
    half = replicated.half_width(*parts, r)
    return {
        "stat": key, "value": value, "ci_low": value - half, "ci_high": value + half,
        "p_value": replicated.p_value(value, *parts, r), "var_replicates": spread,
        "var_shared": 1e-6, "var_episodes": 1e-5, "undefined_resamples": 0, "n_replicates": r,
        "per_replicate": [value] * r, "n_episodes": 1000,
    }  # fmt: skip


def test_claims_say_what_they_rule_out():
    from core.claims import CLAIM_COLUMNS, PAPER_QUERIES_EFFECT_UNREGULARISED
    from core.pooled import Pooled
    from orchestrator.report.sections.claims import PAPER, claims_table, rules_out

    rows = pd.DataFrame(
        [
            # Table 2 as measured here: +0.5 [-0.7, +1.7] where the paper saw -17.2 points.
            interval_row("epinet_unregularized-agent_unregularized:success_rate", 0.005, 2.5e-5),
            interval_row("epinet-agent:success_rate", 0.002, 4e-6),
            interval_row("epinet-ensemble:querying_accuracy", 0.15, 2.5e-3, r=3),
        ]
    )
    out = claims(Pooled(rows), ["ensemble", "epinet"], PAPER, 2000, EquivalenceMargins())
    assert list(out.columns) == list(CLAIM_COLUMNS)
    by = out.set_index("key")
    hurt = by.loc["table2_unregularised_hurt"]
    assert hurt.paper_effect == pytest.approx(PAPER_QUERIES_EFFECT_UNREGULARISED)
    assert hurt.verdict == "inconclusive" and hurt.paper_size_refuted
    assert hurt.largest_allowed == hurt.ci_low < 0  # "less": the most negative effect allowed
    assert (hurt.kind, hurt.null) == ("less", 0.0)
    # The regularised agent: within 1 point both ways, so equivalent where "greater" is not
    # decided; non-inferiority (null -1 point) is supported by the same interval.
    alone = by.loc["success_over_alone"]
    assert alone.verdict == "equivalent" and alone.equivalence_margin == 0.01
    assert -0.01 < alone.ci90_low and alone.ci90_high < 0.01
    assert alone.ci_low < alone.ci90_low and alone.ci90_high < alone.ci_high
    assert alone.largest_allowed == alone.ci_high and alone.paper_size_refuted
    not_hurt = by.loc["table2_regularised_not_hurt"]
    assert not_hurt.verdict == "supported" and not_hurt.null == -0.01
    # Epinet vs the ensemble: the paper's +9.9 points lies inside our wide CI.
    acc = by.loc["accuracy_epinet_ensemble"]
    assert acc.paper_effect == pytest.approx(PAPER["epinet:querying_accuracy"] - 0.8576)
    assert not acc.paper_size_refuted and acc.ci_low < acc.paper_effect < acc.ci_high
    for name in ("var_replicates", "var_shared", "var_episodes"):
        np.testing.assert_allclose(by[name], rows.set_index("stat").loc[by.stat, name])
    # The printed table carries the three cells.
    size, allowed, equivalence = rules_out(hurt)
    assert size == "**refuted**" and allowed.endswith(" pts") and "90% CI" in equivalence
    text = claims_table(out, {})
    assert "**equivalent**" in text and "The paper's size" in text and "**refuted**" in text
