"""HIL evaluation: the loop's limits, determinism, Ray actors with a kill, and shard reuse."""

from __future__ import annotations

import collections
import math

import numpy as np
import pandas as pd
import pytest

from agents.policy import Policy, sample_actions
from envs import HazardGridEnv
from envs.oracle import query
from orchestrator import metrics, results
from orchestrator.evaluation import (
    Arm,
    EvaluationError,
    EvalWorker,
    evaluate,
    make_shards,
    shard_done,
    write_result,
)
from orchestrator.hil_loop import LoopSettings, run_episodes

SEEDS = list(range(1_000_000, 1_000_030))


@pytest.fixture(scope="module")
def worker(artifacts, tmp_path_factory):
    return EvalWorker(
        artifacts, LoopSettings(batch_size=8), "unit", str(tmp_path_factory.mktemp("w"))
    )


def oracle_alone_success(seeds) -> float:
    env, wins = HazardGridEnv(), 0
    for seed in seeds:
        env.reset(seed=seed)
        while True:
            _, _, term, trunc, info = env.step(query(env).action)
            if term or trunc:
                break
        wins += info["termination"] == "goal"
    return wins / len(seeds)


def test_sample_actions_inverts_the_cdf():
    probs = np.array([[0.2, 0.3, 0.5]] * 4)
    u = np.array([0.0, 0.25, 0.5, 0.999])
    assert sample_actions(probs, u).tolist() == [0, 1, 2, 2]
    draws = sample_actions(
        np.tile([[0.1, 0.6, 0.3]], (20000, 1)), np.random.default_rng(0).random(20000)
    )
    assert np.allclose(np.bincount(draws) / 20000, [0.1, 0.6, 0.3], atol=0.02)


def test_tau_plus_inf_never_queries_and_matches_the_agent_alone(worker):
    policy, estimator = worker.policy("base"), worker.estimator("base", "ensemble")
    settings = LoopSettings(batch_size=8)
    alone = run_episodes(policy, None, SEEDS, math.inf, settings)
    scored = run_episodes(policy, estimator, SEEDS, math.inf, settings)
    assert not scored.steps["queried"].any() and not scored.steps["expert_acting"].any()
    for key in ("success", "length", "termination"):
        np.testing.assert_array_equal(alone.episodes[key], scored.episodes[key])
    assert np.all(scored.steps["score"] >= 0) and np.unique(scored.steps["score"]).size > 10


def test_tau_minus_inf_is_the_oracle_alone(worker):
    out = run_episodes(worker.policy("base"), None, SEEDS, -math.inf, LoopSettings(batch_size=8))
    assert out.steps["queried"].all()
    np.testing.assert_array_equal(out.steps["executed_action"], out.steps["oracle_action"])
    assert out.episodes["success"].mean() == pytest.approx(oracle_alone_success(SEEDS))
    # querying accuracy is then the agent-oracle disagreement rate over all steps
    disagree = np.mean(out.steps["agent_action"] != out.steps["oracle_action"])
    frame = pd.DataFrame(out.steps).assign(method="x", split="test", tau=-math.inf)
    table = metrics.threshold_table(frame)
    assert table["querying_accuracy"].iloc[0] == pytest.approx(disagree)


def test_handover_steps_keep_the_expert_in_control(worker):
    settings = LoopSettings(batch_size=8, handover_steps=3)
    out = run_episodes(
        worker.policy("base"), worker.estimator("base", "random"), SEEDS, 0.9, settings
    )
    steps = out.steps
    expert = steps["expert_acting"]
    assert expert.sum() > steps["queried"].sum() > 0
    np.testing.assert_array_equal(steps["executed_action"][expert], steps["oracle_action"][expert])
    np.testing.assert_array_equal(steps["executed_action"][~expert], steps["agent_action"][~expert])
    # a query hands over for 3 steps (or until the episode ends): no query inside a handover
    by_episode = collections.defaultdict(list)
    for e, q, x in zip(steps["episode_id"], steps["queried"], expert, strict=True):
        by_episode[e].append((q, x))
    for rows in by_episode.values():
        for i, (q, _) in enumerate(rows):
            if q:
                assert all(x for _, x in rows[i : i + 3])
                assert not any(q2 for q2, _ in rows[i + 1 : i + 3])


def test_rows_do_not_depend_on_the_batch_size(worker):
    policy, est = worker.policy("base"), worker.estimator("base", "random")
    a = run_episodes(policy, est, SEEDS, 0.95, LoopSettings(batch_size=4))
    b = run_episodes(policy, est, SEEDS, 0.95, LoopSettings(batch_size=30))
    order_a = np.lexsort((a.episodes["episode_id"],))
    order_b = np.lexsort((b.episodes["episode_id"],))
    # the random estimator draws per batch, so only the agent-alone columns must agree
    np.testing.assert_array_equal(a.episodes["seed"][order_a], b.episodes["seed"][order_b])
    alone_a = run_episodes(policy, None, SEEDS, math.inf, LoopSettings(batch_size=4))
    alone_b = run_episodes(policy, None, SEEDS, math.inf, LoopSettings(batch_size=30))
    ia, ib = np.argsort(alone_a.episodes["episode_id"]), np.argsort(alone_b.episodes["episode_id"])
    np.testing.assert_array_equal(alone_a.episodes["length"][ia], alone_b.episodes["length"][ib])


def test_shards_are_byte_identical_on_a_rerun(worker, tmp_path):
    shard = make_shards([Arm("epinet", "base", "epinet", 0.05)], "test", 12, SEEDS[0], 12)[0]
    write_result(tmp_path / "a", "unit", shard, worker.run(shard))
    write_result(tmp_path / "b", "unit", shard, worker.run(shard))
    for kind in ("steps", "episodes"):
        (fa,) = results.list_shards(tmp_path / "a", kind)
        (fb,) = results.list_shards(tmp_path / "b", kind)
        assert fa.read_bytes() == fb.read_bytes()
    steps = results.read_dataset(tmp_path / "a", "steps")
    episodes = results.read_dataset(tmp_path / "a", "episodes")
    results.check_episodes_match_steps(steps, episodes)


def test_ray_actors_survive_a_kill_without_duplicates(ray_local, artifacts, tmp_path):
    import os
    import signal

    arms = [Arm("ensemble", "base", "ensemble", 0.001), Arm("agent", "base", None, math.inf)]
    shards = make_shards(arms, "test", 24, SEEDS[0], 6)
    killed: list[int] = []

    def kill_the_first_worker(summary):
        if not killed:  # SIGKILL the actor process that just finished a shard, mid-run
            killed.append(summary["pid"])
            os.kill(summary["pid"], signal.SIGKILL)

    settings = LoopSettings(batch_size=6)
    summary = evaluate(
        shards,
        artifacts,
        settings,
        "unit",
        tmp_path,
        progress=lambda _: None,
        on_shard=kill_the_first_worker,
    )
    assert killed and summary["episodes"] == 48
    for arm in arms:
        eps = results.read_dataset(tmp_path, "episodes", method=arm.name, split="test")
        assert sorted(eps.column("episode_id").to_pylist()) == list(range(24))
        steps = results.read_dataset(tmp_path, "steps", method=arm.name, split="test")
        results.check_episodes_match_steps(steps, eps)
    # a rerun finds every shard on disk and runs nothing
    again = evaluate(shards, artifacts, settings, "unit", tmp_path, progress=lambda _: None)
    assert again["shards"] == 0 and again["skipped"] == len(shards)


def test_a_truncated_shard_is_rerun_not_trusted(worker, tmp_path):
    shard = make_shards([Arm("agent", "base", None, math.inf)], "test", 6, SEEDS[0], 6)[0]
    write_result(tmp_path, "unit", shard, worker.run(shard))
    assert shard_done(tmp_path, shard)
    (path,) = results.list_shards(tmp_path, "steps")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert not shard_done(tmp_path, shard)
    with pytest.raises(results.ResultsError, match=path.name):
        results.read_dataset(tmp_path, "steps")


def test_a_missing_agent_is_a_clear_error(artifacts, tmp_path):
    w = EvalWorker(artifacts, LoopSettings(), "unit", str(tmp_path))
    with pytest.raises(EvaluationError, match="no checkpoint for agent 'nobody'"):
        w.policy("nobody")
    with pytest.raises(ValueError, match="nan"):
        Arm("x", tau=math.nan)
    assert Policy is not None
