"""HIL evaluation: the rollout loop's limits, determinism, Ray actors with a kill, shard reuse."""

from __future__ import annotations

import collections
import math

import numpy as np
import pandas as pd
import pytest

from agents.policy import sample_actions
from core import metrics, results
from core.arms import Arm
from core.rollout import ExpertAnswer, ExpertRequest, Handover, LoopConfig, run_episodes
from envs import HazardGridEnv
from envs.oracle import query
from envs.spec import EnvSpec
from orchestrator.evaluation import (
    EvaluationError,
    EvalWorker,
    evaluate,
    make_shards,
    shard_done,
    write_result,
)

SEEDS = list(range(1_000_000, 1_000_030))


@pytest.fixture(scope="module")
def worker(artifacts, tmp_path_factory):
    root = str(tmp_path_factory.mktemp("w"))
    return EvalWorker(artifacts, LoopConfig(batch_size=8), EnvSpec(), "unit", root)


def est(worker, method: str, agent: str = "base"):
    return worker.estimator(Arm(method, method, agent))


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
    policy, estimator = worker.policy("base"), est(worker, "ensemble")
    settings = LoopConfig(batch_size=8)
    alone = run_episodes(policy, None, SEEDS, math.inf, settings)
    scored = run_episodes(policy, estimator, SEEDS, math.inf, settings)
    assert not scored.steps["queried"].any() and not scored.steps["expert_acting"].any()
    for key in ("success", "length", "termination"):
        np.testing.assert_array_equal(alone.episodes[key], scored.episodes[key])
    assert np.all(scored.steps["score"] >= 0) and np.unique(scored.steps["score"]).size > 10


def test_tau_minus_inf_is_the_oracle_alone(worker):
    out = run_episodes(worker.policy("base"), None, SEEDS, -math.inf, LoopConfig(batch_size=8))
    assert out.steps["queried"].all()
    np.testing.assert_array_equal(out.steps["executed_action"], out.steps["oracle_action"])
    assert out.episodes["success"].mean() == pytest.approx(oracle_alone_success(SEEDS))
    # querying accuracy is then the agent-oracle disagreement rate over all steps
    disagree = np.mean(out.steps["agent_action"] != out.steps["oracle_action"])
    frame = pd.DataFrame(out.steps).assign(arm="x", method="none", split="test", tau=-math.inf)
    table = metrics.threshold_table(frame)
    assert table["querying_accuracy"].iloc[0] == pytest.approx(disagree)


def test_handover_steps_keep_the_expert_in_control(worker):
    settings = LoopConfig(batch_size=8, handover_steps=3)
    out = run_episodes(worker.policy("base"), est(worker, "random"), SEEDS, 0.9, settings)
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


def _episodes_rows(steps):
    """Per episode, its rows in step order (dicts of the columns the hand-over rule reads)."""
    by_episode = collections.defaultdict(list)
    keys = ("score", "queried", "expert_acting", "agent_action", "executed_action")
    for i in np.argsort(steps["t"], kind="stable"):
        by_episode[steps["episode_id"][i]].append({k: steps[k][i] for k in keys})
    return by_episode.values()


@pytest.mark.parametrize(
    "rule",
    [
        Handover(rule="until_safe", release_fraction=0.5, agree_steps=2, max_steps=4),
        Handover(rule="until_safe", release_fraction=0.0, agree_steps=1, max_steps=3),
    ],
)
def test_until_safe_hands_back_exactly_when_its_rule_says(worker, rule):
    tau = 0.8
    settings = LoopConfig(batch_size=8).with_handover(rule)
    out = run_episodes(worker.policy("base"), est(worker, "random"), SEEDS, tau, settings)
    release = rule.release_level(tau)
    assert release == pytest.approx(rule.release_fraction * tau)
    runs, longer_than_one, released_by = 0, 0, collections.Counter()
    for rows in _episodes_rows(out.steps):
        control, length, agreed = False, 0, 0
        for k, row in enumerate(rows):
            if control:  # in control since an earlier step: stays unless the rule releases
                hands_back = row["score"] <= release or agreed >= rule.agree_steps
                if hands_back:
                    released_by["score" if row["score"] <= release else "agreement"] += 1
                assert row["expert_acting"] == (not hands_back or row["score"] > tau), (k, row)
                assert not row["queried"] or hands_back
                control = not hands_back
            if row["queried"]:
                assert row["score"] > tau
                control, length, agreed = True, 0, 0
                runs += 1
            elif not control:
                assert not row["expert_acting"] and row["score"] <= tau
            if control:
                assert row["expert_acting"]
                length += 1
                longer_than_one += length == 2
                agreed = agreed + 1 if row["agent_action"] == row["executed_action"] else 0
                if length >= rule.max_steps:
                    control = False
                    released_by["cap"] += 1
            else:
                assert row["executed_action"] == row["agent_action"]
    assert runs == out.steps["queried"].sum() > 5
    assert longer_than_one > 0 and released_by["agreement"] > 0
    assert (released_by["score"] > 0) == (rule.release_fraction > 0)  # uniform scores never <= 0
    # switches and expert steps are counted apart: the burden exceeds the switch count
    assert out.steps["expert_acting"].sum() > runs


def test_the_steps_rule_is_the_default_handover():
    assert LoopConfig(handover_steps=3).handover_rule() == Handover(steps=3)
    loop = LoopConfig().with_handover({"rule": "until_safe", "max_steps": 5})
    assert loop.handover_rule().max_steps == 5 and loop.handover_rule().rule == "until_safe"
    assert LoopConfig().with_handover({}) == LoopConfig()
    with pytest.raises(ValueError):
        Handover(rule="until_safe", release_fraction=1.5)
    assert Handover().release_level(-2.0) == pytest.approx(-3.0)  # below tau when tau < 0


class TurningExpert:
    """An expert that always turns right and remembers what it was shown (a person's stand-in
    for the loop: the console's own tests drive the real page)."""

    def __init__(self):
        self.requests: list[ExpertRequest] = []

    def act(self, request: ExpertRequest) -> ExpertAnswer:
        self.requests.append(request)
        return ExpertAnswer(action=1, latency_s=0.25 + request.t)


def test_an_expert_in_the_oracle_s_place_acts_and_the_oracle_stays_a_shadow(worker):
    settings = LoopConfig(batch_size=8, handover_steps=2)
    policy, estimator = worker.policy("base"), est(worker, "random")
    expert = TurningExpert()
    out = run_episodes(policy, estimator, SEEDS[:10], 0.9, settings, expert=expert)
    steps = out.steps
    acting = steps["expert_acting"]
    assert acting.sum() == len(expert.requests) > steps["queried"].sum() > 0
    assert (steps["executed_action"][acting] == 1).all()
    np.testing.assert_array_equal(steps["answer_latency_s"][acting], 0.25 + steps["t"][acting])
    assert np.isnan(steps["answer_latency_s"][~acting]).all()
    # Each request is the step the rows record: new_query marks a hand-over's first step, and
    # `queries` counts the episode's queries so far.
    so_far = np.zeros(len(steps["t"]), dtype=int)
    for e in np.unique(steps["episode_id"]):
        rows_e = steps["episode_id"] == e
        so_far[rows_e] = np.cumsum(steps["queried"][rows_e])
    recorded = zip(
        steps["episode_id"][acting],
        steps["t"][acting],
        steps["queried"][acting],
        so_far[acting],
        strict=True,
    )
    asked = sorted((r.episode_id, r.t, r.new_query, r.queries) for r in expert.requests)
    assert asked == sorted((int(e), int(t), bool(q), int(n)) for e, t, q, n in recorded)
    # The oracle's labels are those of the states that the expert's actions led to.
    env = HazardGridEnv()
    for e in np.unique(steps["episode_id"]):
        rows_e = steps["episode_id"] == e
        env.reset(seed=int(steps["seed"][rows_e][0]))
        for oracle_action, executed in zip(
            steps["oracle_action"][rows_e], steps["executed_action"][rows_e], strict=True
        ):
            assert query(env).action == oracle_action
            env.step(int(executed))


def safe_tau(scores: np.ndarray, quantile: float) -> float:
    """A tau near `quantile` of `scores`, in the widest gap nearby: float rounding of the
    scores across batch sizes cannot move a step across it."""
    values = np.unique(scores)
    k = int(quantile * (len(values) - 1))
    window = values[max(k - 10, 0) : k + 11]
    gap = int(np.argmax(np.diff(window)))
    return float((window[gap] + window[gap + 1]) / 2)


def sorted_steps(out) -> pd.DataFrame:
    return pd.DataFrame(out.steps).sort_values(["episode_id", "t"]).reset_index(drop=True)


@pytest.mark.parametrize("method", ["random", "epinet", "ensemble", "entropy"])
def test_rows_do_not_depend_on_the_batch_size_or_the_shard(worker, method):
    policy, estimator = worker.policy("base"), est(worker, method)
    pilot = run_episodes(policy, estimator, SEEDS, math.inf, LoopConfig(batch_size=8))
    tau = safe_tau(pilot.steps["score"], 0.8)  # about one step in five queries
    whole = sorted_steps(run_episodes(policy, estimator, SEEDS, tau, LoopConfig(batch_size=4)))
    halves = [
        run_episodes(
            policy, estimator, SEEDS[a:b], tau, LoopConfig(batch_size=30), episode_ids=range(a, b)
        )
        for a, b in ((0, 13), (13, len(SEEDS)))
    ]
    split = pd.concat([sorted_steps(h) for h in halves]).reset_index(drop=True)
    assert whole["queried"].any() and not whole["queried"].all()
    # Every score (random draws and epinet index sets included) depends only on its episode
    # and step, bit for bit: the loop pads every network call to `COMPUTE_BLOCK` rows, at
    # which size the CPU kernels round a row the same wherever it sits in the batch.
    pd.testing.assert_frame_equal(whole, split, check_exact=True)


def test_shards_are_byte_identical_on_a_rerun(worker, tmp_path):
    shard = make_shards([Arm("epinet", "epinet", "base", 0.05)], "test", 12, SEEDS[0], 12)[0]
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

    arms = [Arm("ensemble", "ensemble", "base", 0.001), Arm("agent", None, "base", math.inf)]
    shards = make_shards(arms, "test", 24, SEEDS[0], 6)
    killed: list[int] = []

    def kill_the_first_worker(summary):
        if not killed:  # SIGKILL the actor process that just finished a shard, mid-run
            killed.append(summary["pid"])
            os.kill(summary["pid"], signal.SIGKILL)

    worker_args = (artifacts, LoopConfig(batch_size=6), EnvSpec(), "unit", str(tmp_path))
    summary = evaluate(shards, worker_args, progress=lambda _: None, on_shard=kill_the_first_worker)
    assert killed and summary["episodes"] == 48
    for arm in arms:
        eps = results.read_dataset(tmp_path, "episodes", arm=arm.id, split="test")
        assert sorted(eps.column("episode_id").to_pylist()) == list(range(24))
        steps = results.read_dataset(tmp_path, "steps", arm=arm.id, split="test")
        results.check_episodes_match_steps(steps, eps)
    # a rerun finds every shard on disk and runs nothing
    again = evaluate(shards, worker_args, progress=lambda _: None)
    assert again["shards"] == 0 and again["skipped"] == len(shards)


def test_a_truncated_shard_is_rerun_not_trusted(worker, tmp_path):
    shard = make_shards([Arm("agent", None, "base", math.inf)], "test", 6, SEEDS[0], 6)[0]
    write_result(tmp_path, "unit", shard, worker.run(shard))
    assert shard_done(tmp_path, shard)
    (path,) = results.list_shards(tmp_path, "steps")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert not shard_done(tmp_path, shard)
    with pytest.raises(results.ResultsError, match=path.name):
        results.read_dataset(tmp_path, "steps")


def test_a_missing_agent_is_a_clear_error(artifacts, tmp_path):
    w = EvalWorker(artifacts, LoopConfig(), EnvSpec(), "unit", str(tmp_path))
    with pytest.raises(EvaluationError, match="no checkpoint for agent 'nobody'"):
        w.policy("nobody")
    with pytest.raises(ValueError, match="nan"):
        Arm("x", tau=math.nan)
    with pytest.raises(ValueError, match="folder name"):
        Arm("a/b")
    with pytest.raises(ValueError, match="unique"):
        make_shards([Arm("a"), Arm("a", tau=1.0)], "test", 4, 0, 2)


def test_a_recorder_sees_every_step_and_can_stop_the_run(worker):
    seen = []

    class Stopper:
        def on_step(self, batch):
            seen.append(int(batch.active.sum()))
            return sum(seen) >= 25

    out = run_episodes(
        worker.policy("base"),
        None,
        SEEDS,
        math.inf,
        LoopConfig(batch_size=8),
        recorders=[Stopper()],
    )
    assert sum(seen) >= 25 and seen[0] == 8
    # episodes still running at the stop are left out: every episode in the result is whole
    steps = pd.DataFrame(out.steps)
    assert set(steps["episode_id"]) == set(out.episodes["episode_id"])
    assert len(steps) == out.episodes["length"].sum() < sum(seen)


class ObsRecorder:
    """Keeps every observation the policy read."""

    def __init__(self):
        self.obs = []

    def on_step(self, batch):
        self.obs.append(batch.obs[batch.active])
        return False


def test_the_env_spec_reaches_every_env(worker):
    ball_code = 6  # MiniGrid's OBJECT_TO_IDX["ball"]
    for spec, balls_seen in ((EnvSpec.of({"n_balls": 0}), False), (EnvSpec(), True)):
        rec = ObsRecorder()
        run_episodes(
            worker.policy("base"), None, SEEDS, -math.inf, LoopConfig(), spec, recorders=[rec]
        )
        assert (np.concatenate(rec.obs)[..., 0] == ball_code).any() == balls_seen
