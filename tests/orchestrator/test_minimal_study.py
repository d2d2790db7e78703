"""The default suite's end-to-end check: the smallest whole study (one agent, random and entropy,
no fits, tested in training's env and under one shift) through the real CLI, its rows and its
report. The smoke study's tests (every method, replicates, hand-over rules, hindsight) are
`study` tests: CI runs them after this suite."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import yaml

from core import metrics, results
from orchestrator.paths import STAGES
from orchestrator.report.sections import conditions
from tests.orchestrator.helpers import hilq

ROOT = Path(__file__).resolve().parents[2]
METHODS = ["random", "entropy"]
EPISODES = 20
SHIFT = {"more_lava": {"env_kwargs": {"n_lava": 4}}}  # HazardGrid with four lava tiles, not two


def minimal_config(folder: Path) -> Path:
    """smoke.yaml cut to what this module checks: one agent (no members, no unregularised
    agent), random and entropy (nothing to fit), one replicate, no hand-over rules, no
    hindsight; tested in training's env and in one test condition."""
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    for section in ("epinet", "epinet_ref", "risk", "help", "hindsight"):
        data.pop(section)
    data.update(study="minimal", methods=METHODS, replicates={"count": 1})
    data["seeds"] = {
        k: v for k, v in data["seeds"].items() if k not in ("epinet_data", "risk_data")
    }
    data["train"].update(members=0, unregularized=0)
    data["thresholds"].update(random_matches="entropy", grids={"entropy": "auto"})
    data["evaluation"] = {
        "episodes": EPISODES, "shard_episodes": 10, "batch_size": 10, "conditions": SHIFT,
    }  # fmt: skip
    path = folder / "minimal.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def minimal(tmp_path_factory):
    """The minimal study's folder and its `hilq run` result (about a minute)."""
    storage = tmp_path_factory.mktemp("minimal")
    run = hilq("run", str(minimal_config(storage)), "--storage", str(storage))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return storage / "minimal", run


def test_every_stage_ran_and_the_config_was_saved(minimal):
    root, run = minimal
    for stage in STAGES:
        assert (root / stage / "_DONE").exists(), stage
        assert f"stage {stage}: done in" in run.stdout
    assert json.loads((root / "config.json").read_text())["methods"] == METHODS
    assert set(json.loads((root / "train" / "checkpoints.json").read_text())) == {"base"}
    grid = pd.read_parquet(root / "thresholds" / "thresholds.parquet")
    assert set(grid["method"]) == set(METHODS)
    assert set(grid.loc[grid["selected"], "name"]) == set(METHODS)


def test_every_arm_has_every_test_episode_on_seeds_disjoint_from_validation(minimal):
    root, _ = minimal
    test = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    val = results.read_dataset(root / "thresholds" / "data", "episodes").to_pandas()
    assert set(test["arm"]) == {"agent", "oracle", *METHODS}
    for arm, eps in test.groupby("arm"):
        assert sorted(eps["episode_id"]) == list(range(EPISODES)), arm
    assert set(test["seed"]).isdisjoint(set(val["seed"]))
    for split in ("test", "test@more_lava"):
        steps = results.read_dataset(root / "evaluate", "steps", split=split)
        episodes = results.read_dataset(root / "evaluate", "episodes", split=split)
        results.check_episodes_match_steps(steps, episodes)
        assert sorted(set(episodes.column("arm").to_pylist())) == sorted(set(test["arm"]))


def test_the_report_s_table_1_is_recomputed_from_the_rows(minimal):
    root, _ = minimal
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    cfg = json.loads((root / "config.json").read_text())
    summary = metrics.summary_table(steps, episodes, n_resamples=cfg["report"]["bootstrap"], seed=0)
    saved = pd.read_parquet(root / "report" / "metrics.parquet")
    pd.testing.assert_frame_equal(saved.drop(columns=["name", "replicate"]), summary)
    table1 = (root / "report" / "report.md").read_text().split("## Table 1: ")[1]
    for method in METHODS:
        for metric in ("querying_accuracy", "success_rate", "queries_per_episode"):
            row = summary[(summary.arm == method) & (summary.metric == metric)].iloc[0]
            assert metrics.format_value(metric, row.value) in table1, (method, metric)


def test_each_condition_s_rows_replay_in_its_own_env(minimal):
    # The agent-alone arm's executed actions, stepped in an env built from the split's spec
    # and seed, give the rows' rewards and endings: training's rows in training's env, the
    # condition's in the shifted one (and the two differ on the same seeds).
    from orchestrator.cli import load_config

    root, _ = minimal
    cfg = load_config(root / "config.json")
    splits = {"test": cfg.env_spec, "test@more_lava": cfg.condition_spec("more_lava")}
    assert splits["test@more_lava"].to_dict() == {"n_lava": 4}
    by_split = {}
    for split, spec in splits.items():
        steps = results.read_dataset(root / "evaluate", "steps", arm="agent", split=split)
        steps = steps.to_pandas().sort_values(["episode_id", "t"])
        by_split[split] = steps
        for _, ep in steps.groupby("episode_id"):
            env = spec.make()
            env.reset(seed=int(ep["seed"].iloc[0]))
            for row in ep.itertuples(index=False):
                _, reward, terminated, truncated, _ = env.step(int(row.executed_action))
                assert (reward, terminated, truncated) == (
                    row.reward,
                    row.terminated,
                    row.truncated,
                ), (split, row.episode_id, row.t)
    a, b = (by_split[s].groupby("episode_id")["raw_reward"].sum() for s in splits)
    assert not a.equals(b) or len(by_split["test"]) != len(by_split["test@more_lava"])


def test_a_condition_s_report_is_recomputed_from_its_own_rows(minimal):
    root, _ = minimal
    folder = root / "report" / "conditions" / "more_lava"
    steps = results.read_dataset(root / "evaluate", "steps", split="test@more_lava").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test@more_lava")
    cfg = json.loads((root / "config.json").read_text())
    summary = metrics.summary_table(
        steps, episodes.to_pandas(), n_resamples=cfg["report"]["bootstrap"], seed=0
    )
    saved = pd.read_parquet(folder / "metrics.parquet")
    pd.testing.assert_frame_equal(saved.drop(columns=["name", "replicate"]), summary)
    text = (folder / "report.md").read_text()
    assert text.startswith("# HILQ study `minimal`, test condition `more_lava`")
    assert "(n_lava=4)" in text
    row = summary[(summary.arm == "agent") & (summary.metric == "success_rate")].iloc[0]
    assert metrics.format_value("success_rate", row.value) in text.split("## Table 1: ")[1]
    main = (root / "report" / "report.md").read_text()
    assert "## The paper's claims by test condition" in main
    assert conditions.NO_CLAIMS in main  # random and entropy: no claim of the paper
    # The claims section says so in one sentence too, with no empty table under it.
    section = main.split("## The paper's claims\n")[1].split("\n## ")[0]
    assert section.strip() == conditions.NO_CLAIMS and "| Claim of the paper" not in main
    assert "`more_lava`: `HILQ/HazardGrid-7x7-v0` (n_lava=4)" in main


def test_the_terminal_shows_hilq_lines_and_the_study_log_keeps_the_rest(minimal):
    root, run = minimal
    (log,) = sorted((root / "logs").glob("run-*.log"))
    kept, shown = log.read_text(), run.stdout + run.stderr
    assert f"hilq: full log in {log}" in run.stdout
    for noise in ("Started a local Ray instance", "== Status ==", "new API stack"):
        assert noise in kept and noise not in shown, noise  # Ray, Tune, RLlib: the log only
    for stage in STAGES:
        assert f"stage {stage}: done in" in kept
    assert "train: 512/512 env steps in " in run.stdout  # each stage's counter, at its end
    assert "evaluate: 160/160 episodes in " in run.stdout
    assert len(run.stdout.splitlines()) <= 30, run.stdout
