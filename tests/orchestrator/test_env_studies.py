"""A smoke study of each MiniGrid benchmark env through the real CLI: the env id reaches
training, the oracles, the rows and the report (real Ray, RLlib, Tune, JAX, Parquet)."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from core import results
from core.arms import AGENT_ALONE, ORACLE_ALONE
from envs.registry import env_entry
from orchestrator.paths import StudyPaths
from tests.orchestrator.helpers import hilq, paper_methods_smoke

ENVS = ["HILQ/MiniGrid-LavaGapS5-v0", "HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0"]


@pytest.mark.study  # a study per env (~1 min each)
@pytest.mark.timeout(900)  # a whole study in the test body (its own 900 s bound)
@pytest.mark.parametrize("env_id", ENVS)
def test_a_smoke_study_of_each_minigrid_env_runs_end_to_end(tmp_path, env_id):
    config = paper_methods_smoke(tmp_path, train={"env": env_id, "unregularized": 0})
    run = hilq("run", config, "--storage", str(tmp_path))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    paths = StudyPaths(tmp_path / "smoke")
    env = env_entry(env_id).make()
    assert json.loads(paths.config.read_text())["train"]["env"] == env_id
    # training logged the env's own terminations (HazardGrid's ball is not among them)
    curves = pd.read_parquet(paths.learning_curves)
    rates = {c.removesuffix("_rate") for c in curves.columns if c.endswith("_rate")}
    assert rates == {"success", *(t for t in env.terminations if t != "goal")}, rates
    episodes = results.read_dataset(paths.test_data, "episodes").to_pandas()
    steps = results.read_dataset(paths.test_data, "steps").to_pandas()
    assert set(episodes["termination"]) <= set(env.terminations)
    n = len(episodes[episodes.arm == AGENT_ALONE])
    assert n > 0 and (episodes.groupby("arm").size() == n).all()
    # the env's own expert acted: the oracle alone reaches the goal where its exact
    # ceiling says it can (both envs' oracles never step into a hazard)
    oracle = episodes[episodes.arm == ORACLE_ALONE]
    assert not oracle["termination"].isin(sorted(env.hazards)).any(), oracle["termination"]
    alone = steps[steps.arm == AGENT_ALONE]
    assert alone["oracle_action"].isin(range(env.action_space.n)).all()
    # the report names the env, and its numbers are the rows'
    assert f"Environment: `{env_id}`" in paths.report_md.read_text()
    saved = pd.read_parquet(paths.metrics).set_index(["arm", "metric"])["value"]
    assert saved[(ORACLE_ALONE, "success_rate")] == pytest.approx(oracle["success"].mean())
    assert saved[(AGENT_ALONE, "queries_per_episode")] == 0.0
