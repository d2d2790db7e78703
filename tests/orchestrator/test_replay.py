"""Shared prefixes (`core.replay`): every arm's rows, byte for byte, as full runs write them."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from core.arms import Arm, split_replicate
from core.replay import Play, run_shared
from core.rollout import Handover, LoopConfig, run_episodes
from envs.spec import EnvSpec
from estimators.simple import EntropyEstimator
from orchestrator.evaluation import EvalWorker, make_shards, shard_groups
from orchestrator.study import Study, load_study_config

EPISODES = 4  # two shards of two


@pytest.fixture(scope="module")
def worker(artifacts, tmp_path_factory):
    root = str(tmp_path_factory.mktemp("w"))
    return EvalWorker(artifacts, LoopConfig(batch_size=8), EnvSpec(), "unit", root)


def replicate0(arms: list[Arm]) -> list[Arm]:
    return [a for a in arms if split_replicate(a.id)[1] == 0]


def validation_arms(study: Study) -> list[Arm]:
    """The thresholds stage's grid arms of replicate 0 (pilots, grids, checks), as it ran them."""
    tuned, randoms = study.threshold_templates()
    templates = {a.id: a for a in [*tuned, *(r for r, _ in randoms)]}
    grid = pd.read_parquet(study.paths.threshold_grid).sort_values("tau")
    grid = grid[grid["name"].isin(templates) & (grid["name"] == grid["name"].str.split(".").str[0])]
    # Per name its lowest and highest tau: arms that query often and seldom.
    ends = pd.concat([grid.groupby("name").head(1), grid.groupby("name").tail(1)])
    return [templates[r.name].at(r.arm, r.tau) for r in ends.drop_duplicates("arm").itertuples()]


@pytest.mark.parametrize("split", ["validation", "test"])
def test_shared_rows_are_byte_identical_to_full_runs(smoke_study, tmp_path, split):
    study = Study(load_study_config(smoke_study), smoke_study, progress=lambda _: None)
    if split == "validation":
        arms, seed_start = validation_arms(study), study.cfg.seeds.validation
    else:
        arms, seed_start = replicate0(study.test_arms()), study.cfg.seeds.test
    # Every method and hand-over rule of the smoke config (and on test the agent and the
    # oracle alone).
    assert {a.method for a in arms} >= {*study.cfg.methods, *([None] if split == "test" else [])}
    assert any(a.handover.get("rule") == "until_safe" for a in arms)
    shards = make_shards(arms, split, EPISODES, seed_start, EPISODES // 2)
    loop = study.cfg.evaluation.loop()
    groups = shard_groups(shards, loop, tasks=1)
    # The arms of one agent share one pass, over both seed ranges.
    assert len(groups) < len(shards) // 2
    assert any(len({s.first_episode for s in g}) == 2 for g in groups)
    shared = EvalWorker(*study.worker_args(tmp_path / "shared"))
    full = EvalWorker(*study.worker_args(tmp_path / "full"))
    cost = {"shared": 0, "full": 0}
    for group in groups:
        cost["shared"] += shared.run_and_write(group)["stats"]["env_steps"]
    for shard in shards:
        cost["full"] += full.run_and_write(shard)["stats"]["env_steps"]
    files = sorted(p.relative_to(tmp_path / "full") for p in (tmp_path / "full").rglob("*.parquet"))
    assert len(files) == 2 * len(shards)
    for rel in files:
        assert (tmp_path / "shared" / rel).read_bytes() == (tmp_path / "full" / rel).read_bytes(), (
            rel
        )
    assert cost["shared"] < cost["full"]


def test_queries_split_episodes_into_shared_prefix_and_suffix(worker):
    """Some episodes query and some do not; a tau of +inf is the agent alone and -inf the
    expert from the first step; the cost counts only what was run."""
    policy = worker.policy("base")
    epinet = worker.estimator(Arm("epinet", "epinet", "base"))
    seeds = list(range(900, 912))
    loop = LoopConfig(batch_size=5)
    pilot = run_episodes(policy, epinet, seeds, math.inf, loop)
    tau = float(np.quantile(pilot.steps["score"], 0.97))
    plays = [
        Play(epinet, tau, loop),
        Play(epinet, tau, loop.with_handover(Handover(rule="until_safe", max_steps=3))),
        Play(None, math.inf, loop),
        Play(None, -math.inf, loop),
    ]
    shared, stats = run_shared(policy, plays, seeds)
    full = [run_episodes(policy, p.estimator, seeds, p.tau, p.loop) for p in plays]
    for a, b in zip(shared, full, strict=True):
        for kind in ("steps", "episodes"):
            pd.testing.assert_frame_equal(
                pd.DataFrame(getattr(a, kind)), pd.DataFrame(getattr(b, kind)), check_exact=True
            )
    asked = full[0].episodes["n_queries"] > 0
    assert asked.any() and not asked.all()
    np.testing.assert_array_equal(full[2].steps["score"], 0.0)
    assert full[3].steps["expert_acting"].all()
    # One agent-alone pass, then the suffixes of the querying episodes only (the oracle alone
    # is all suffix; the agent alone is all prefix).
    suffixes = sum(int((f.episodes["n_queries"] > 0).sum()) for f in full)
    assert stats["shared_episodes"] == len(seeds) and stats["suffix_episodes"] == suffixes
    assert stats["env_steps"] < sum(f.stats["env_steps"] for f in full)


class _Counting(EntropyEstimator):
    """A method with per-env state that cannot be put back: it must be played in full."""

    def _reset(self, batch_size: int) -> None:
        self.steps = np.zeros(batch_size)

    def _reset_envs(self, mask: np.ndarray) -> None:
        self.steps[mask] = 0

    def _score(self, obs, step_out, context):
        self.steps += 1
        return super()._score(obs, step_out, context) + 1e-3 * self.steps


def test_a_method_whose_state_cannot_be_restored_is_played_in_full(worker):
    from estimators.base import resumable

    policy, counting = worker.policy("base"), _Counting()
    assert not resumable(counting) and resumable(EntropyEstimator())
    seeds = list(range(930, 938))
    loop = LoopConfig(batch_size=4)
    tau = float(
        np.quantile(run_episodes(policy, counting, seeds, math.inf, loop).steps["score"], 0.95)
    )
    (shared,), stats = run_shared(policy, [Play(counting, tau, loop)], seeds, EnvSpec())
    full = run_episodes(policy, counting, seeds, tau, loop)
    pd.testing.assert_frame_equal(pd.DataFrame(shared.steps), pd.DataFrame(full.steps))
    assert stats["shared_episodes"] == stats["suffix_episodes"] == 0
    assert stats["env_steps"] == full.stats["env_steps"]


def test_plays_must_agree_on_what_the_prefix_depends_on(worker):
    policy = worker.policy("base")
    plays = [Play(None, 0.0, LoopConfig()), Play(None, 0.0, LoopConfig(oracle_horizon=3))]
    with pytest.raises(ValueError, match="oracle_horizon"):
        run_shared(policy, plays, [1, 2])


def test_shard_groups_merge_seed_ranges_but_keep_enough_tasks(artifacts):
    arms = [Arm("a", "entropy", "base", 1.0), Arm("b", "epinet", "base", 0.1)]
    other = [Arm("c", "entropy", "base_unregularized", 1.0)]
    shards = make_shards([*arms, *other], "test", 40, 0, 10)  # four seed ranges
    loop = LoopConfig()
    one = shard_groups(shards, loop, tasks=1)
    assert [len(g) for g in one] == [8, 4]  # each agent's ranges as one pass
    four = shard_groups(shards, loop, tasks=4)
    assert [len(g) for g in four] == [4, 4, 2, 2]  # two passes of two ranges per agent
    assert all(len({s.arm.agent for s in g}) == 1 for g in four)
    assert sorted(s.arm.id + s.name for g in four for s in g) == sorted(
        s.arm.id + s.name for s in shards
    )
    assert shard_groups(shards, loop, share=False) == [[s] for s in shards]
    person = Arm("human-entropy", "entropy", "base", 1.0, expert="human")
    alone = shard_groups(make_shards([person, *arms], "test", 10, 0, 10), loop)
    assert sorted(len(g) for g in alone) == [1, 2]  # a person's episodes are never replayed
