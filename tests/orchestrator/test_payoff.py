"""Asking that pays off: hand-over rules as arms, the stage-2 fits a study's methods need, and
the report's payoff section recomputed from the smoke study's Parquet rows."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from core import results
from core.arms import split_replicate
from core.pooled import arm_map, payoff_names, won_lost
from orchestrator.config import StudyConfig
from orchestrator.paths import StudyError, StudyPaths
from orchestrator.study import Study, check_folder
from orchestrator.thresholds import ThresholdError, select_success

GRIDS = {"ensemble": "auto", "epinet": "auto", "entropy": "auto", "risk": [0.1, 0.2]}
SAFE = {"rule": "until_safe", "release_fraction": 0.25, "agree_steps": 3, "max_steps": 5}


def config(**evaluation) -> StudyConfig:
    """A local-sized config with the risk method and the given evaluation section."""
    return StudyConfig(
        study="p",
        methods=["random", "ensemble", "epinet", "entropy", "risk"],
        train={"members": 2},
        thresholds={"grids": GRIDS},
        replicates={"count": 2},
        evaluation=evaluation,
    )


def test_each_hand_over_rule_is_an_arm_per_chosen_method_and_replicate(tmp_path):
    cfg = config(handovers={"safe": SAFE, "h3": {"steps": 3}}, handover_methods=["entropy", "risk"])
    study = Study(cfg, tmp_path)
    names = study.tuned_names()
    assert names == [
        "ensemble",
        "epinet",
        "entropy",
        "risk",
        "entropy+safe",
        "risk+safe",
        "entropy+h3",
        "risk+h3",
    ]
    tuned, randoms = study.threshold_templates()
    by_id = {a.id: a for a in tuned}
    arm = by_id["risk+safe.r1"]
    assert (arm.method, arm.agent, arm.members) == ("risk", "member_0", ())
    assert arm.handover == {**SAFE, "steps": 1}
    assert by_id["entropy+h3"].handover["steps"] == 3 and by_id["entropy"].handover == {}
    assert split_replicate(arm.id) == ("risk+safe", 1)
    # random stays paired with the paper's hand-over of its partner
    assert [(a.id, m) for a, m in randoms] == [("random", "epinet"), ("random.r1", "epinet.r1")]
    # the risk estimator is fitted (stage 2) because a method reads it; the reference epinet not
    assert study.fits() == ["epinet", "risk"]


def test_hand_over_settings_are_checked():
    with pytest.raises(ValueError, match="hand-over names"):
        config(handovers={"Bad name": SAFE})
    with pytest.raises(ValueError, match="not tuned methods"):
        config(handovers={"safe": SAFE}, handover_methods=["random"])
    with pytest.raises(ValueError, match="handovers is empty"):
        config(handover_methods=["risk"])
    with pytest.raises(ValueError, match="release_fraction"):
        config(handovers={"safe": {**SAFE, "release_fraction": 2.0}})
    with pytest.raises(ValueError, match="rule"):
        config(handovers={"safe": {"rule": "forever"}})


def test_a_study_saved_before_the_new_sections_existed_is_not_a_changed_config(tmp_path):
    cfg = config()
    saved = cfg.model_dump(mode="json")
    for key in ("risk", "epinet_ref"):
        saved.pop(key)
    saved["seeds"].pop("risk_data")
    for key in ("handovers", "handover_methods", "handover"):
        saved["evaluation"].pop(key)
    StudyPaths(tmp_path).config.parent.mkdir(parents=True, exist_ok=True)
    StudyPaths(tmp_path).config.write_text(json.dumps(saved))
    check_folder(cfg, tmp_path, fresh=False, rerun_from=None)  # no refusal
    with pytest.raises(StudyError, match="--rerun-from thresholds"):
        check_folder(config(handovers={"safe": SAFE}), tmp_path, fresh=False, rerun_from=None)


def test_won_lost_counts_discordant_episodes_over_replicates():
    rows = []
    # replicate 0: a wins episodes 0-3, loses 4; replicate 1: a wins 0-1; ties elsewhere
    for arm, wins in (("a", [1, 1, 1, 1, 0, 1]), ("b", [0, 0, 0, 0, 1, 1])):
        rows += [{"arm": arm, "episode_id": e, "success": float(s)} for e, s in enumerate(wins)]
    for arm, wins in (("a.r1", [1, 1, 0]), ("b.r1", [0, 0, 0])):
        rows += [{"arm": arm, "episode_id": e, "success": float(s)} for e, s in enumerate(wins)]
    per_ep = pd.DataFrame(rows)
    arms = arm_map(sorted(set(per_ep["arm"])))
    assert won_lost(per_ep, arms, "a", "b") == (6, 1)
    assert won_lost(per_ep, arms, "a", "a") == (0, 0)
    assert won_lost(per_ep, arms, "a", "c") is None


def test_the_payoff_section_is_recomputed_from_the_rows(smoke_study):
    root = smoke_study
    cfg = StudyConfig.model_validate(json.loads((root / "config.json").read_text()))
    for agent in ("base", "member_0"):  # stage 2 fitted what the smoke methods read
        for path in (
            StudyPaths(root).fit_params("epinet_ref", agent),
            StudyPaths(root).fit_params("risk", agent),
        ):
            assert path.is_file(), path
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    arms = arm_map(sorted(set(steps["arm"])))
    names = payoff_names(arms, cfg.methods)
    assert "risk+safe" in names and "risk_epinet" in names and "random" not in names
    pooled = pd.read_parquet(root / "report" / "payoff.parquet").set_index("stat")

    def per_replicate(name: str, value) -> float:
        return float(np.mean([value(m[name], m["agent"]) for m in arms.values()]))

    def expert_steps(arm: str, _agent: str) -> float:
        rows = steps[steps["arm"] == arm]
        return rows["expert_acting"].sum() / rows["episode_id"].nunique()

    def success_gain(arm: str, agent: str) -> float:
        won = episodes.set_index(["arm", "episode_id"])["success"]
        return float(won[arm].mean() - won[agent].mean())

    for name in ("risk+safe", "risk"):
        got = pooled.loc[f"{name}:expert_steps_per_episode", "value"]
        assert got == pytest.approx(per_replicate(name, expert_steps))
        got = pooled.loc[f"{name}-agent:success_rate", "value"]
        assert got == pytest.approx(per_replicate(name, success_gain))
    # Each row's p-value agrees with its interval (the pooled McNemar it replaced did not).
    gains = pooled[pooled.index.str.endswith("-agent:success_rate")]
    assert len(gains) >= 4
    for r in gains.itertuples():
        assert (r.p_value < 0.05) == (r.ci_low > 0 or r.ci_high < 0), r
    # one step per query under the paper's rule; the until-safe rule may keep the expert longer
    risk = steps[steps["arm"] == "risk"]
    assert risk["expert_acting"].sum() == risk["queried"].sum()
    safe = steps[steps["arm"].str.startswith("risk+safe")]
    assert safe["expert_acting"].sum() >= safe["queried"].sum() > 0
    report = (root / "report" / "report.md").read_text()
    assert "## Does asking pay off?" in report and "payoff.png" in report
    assert "Learned risk*" in report  # marked: its score reads the intended action


def test_the_success_rule_picks_the_best_validation_success_inside_the_band():
    table = pd.DataFrame(
        {
            "name": "risk",
            "arm": ["a", "b", "c", "d"],
            "tau": [0.9, 0.8, 0.7, 0.6],
            "queries_per_episode": [0.1, 0.25, 0.35, 0.6],  # a and d lie outside the band
            "success_rate": [0.95, 0.78, 0.81, 0.99],
            "expert_steps_per_episode": [0.1, 0.5, 0.9, 2.0],
            "querying_accuracy": [0.9, 0.95, 0.6, 0.5],
        }
    )
    assert select_success(table, (0.2, 0.4))["arm"] == "c"
    tied = table.assign(success_rate=[0.5, 0.8, 0.8, 0.5])
    assert select_success(tied, (0.2, 0.4))["arm"] == "b"  # the same success, less burden
    with pytest.raises(ThresholdError, match="widen"):
        select_success(table, (0.4, 0.5))
