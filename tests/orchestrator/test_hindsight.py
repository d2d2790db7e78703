"""The hindsight stage of the session's smoke study: its help rows, their resumption, and the
report's ceiling section recomputed from the Parquet rows."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest

from core import ceiling, help_data, replicated, results
from core.arms import AGENT_ALONE, replicate_arm
from orchestrator.cli import load_config
from orchestrator.study import Study, load_study_config
from tests.orchestrator.helpers import ROOT


def _test_arm(root, arm: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    data = root / "evaluate"
    steps = results.read_dataset(data, "steps", arm=[arm], split="test").to_pandas()
    episodes = results.read_dataset(data, "episodes", arm=[arm], split="test").to_pandas()
    return steps, episodes


def test_help_rows_replay_every_step_of_the_agent_alone_episodes(smoke_study):
    cfg = load_config(ROOT / "tune_configs" / "smoke.yaml")
    n = cfg.hindsight.episodes
    rows = help_data.read_help(smoke_study / "hindsight")
    assert rows is not None
    for r, agent in enumerate(["base", "member_0"]):  # the rotation's acting agents
        mine = rows[rows["agent"] == agent]
        _, episodes = _test_arm(smoke_study, replicate_arm(AGENT_ALONE, r))
        first = episodes[episodes["episode_id"] < n].set_index("episode_id")
        assert set(mine["episode_id"]) == set(range(n))
        # One row per step of each agent-alone episode, its outcome alone carried as played.
        assert len(mine) == int(first["length"].sum())
        by_episode = mine.groupby("episode_id")
        np.testing.assert_array_equal(by_episode["t"].max() + 1, first["length"])
        alone = by_episode["alone_success"].first()
        assert alone.astype(bool).tolist() == first["success"].astype(bool).tolist()
        left = mine["help_length"] - mine["t"]
        steps = cfg.evaluation.handover_steps
        np.testing.assert_array_equal(mine["expert_steps"], np.minimum(steps, left))


def test_the_ceiling_table_is_recomputed_from_the_rows(smoke_study):
    report = smoke_study / "report"
    assert "## Beyond the paper: the ceiling of asking" in (report / "report.md").read_text()
    assert (report / "ceiling.png").stat().st_size > 0
    table = pd.read_parquet(report / "ceiling.parquet")
    help_rows = help_data.read_help(smoke_study / "hindsight")
    assert help_rows is not None and set(table["replicate"]) == {0, 1}
    assert {"entropy", "risk+safe", "random"} <= set(table["name"])
    for row in table.itertuples(index=False):
        mine = help_rows[help_rows["agent"] == row.agent]
        res = ceiling.rescues({k: mine[k].to_numpy() for k in mine.columns})
        steps, episodes = _test_arm(smoke_study, replicate_arm(row.name, row.replicate))
        per_ep = replicated.per_episode(steps, episodes)
        per_ep = per_ep[per_ep["episode_id"].isin(res.episode_id)]
        assert row.episodes == res.n == len(per_ep)
        assert row.success == pytest.approx(per_ep["success"].mean())
        assert row.switches == pytest.approx(per_ep["queries"].mean())
        assert row.expert_steps == pytest.approx(per_ep["expert_steps"].mean())
        assert row.ceiling_at_switches == pytest.approx(
            ceiling.ceiling_by_switches(res, row.switches)
        )
        assert row.ceiling_at_expert_steps == pytest.approx(
            ceiling.ceiling_by_expert_steps(res, row.expert_steps)
        )
        assert row.ceiling_at_switches >= row.alone_success


def test_a_rerun_writes_only_missing_or_corrupt_shards_and_the_same_bytes(
    smoke_study, ray_local, tmp_path
):
    root = tmp_path / "smoke"
    shutil.copytree(smoke_study, root, symlinks=True)
    shards = sorted((root / "hindsight").glob("agent=*/split=test/*.parquet"))
    assert len(shards) == 2
    before = {p: p.read_bytes() for p in shards}
    shards[0].unlink()
    shards[1].write_bytes(b"not parquet")
    study = Study(load_study_config(root), root, progress=lambda _: None)
    info = study.run_hindsight()
    assert info["shards"] == 2 and info["episodes"] == 20
    assert {p: p.read_bytes() for p in shards} == before
    again = study.run_hindsight()
    assert again["shards"] == 0  # nothing left to do
