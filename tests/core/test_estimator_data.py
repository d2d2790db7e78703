"""Estimators' training data through the one rollout loop, and the epinet stage's fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import Policy
from core.estimator_data import collect_features, collect_risk_data, fit_epinet, fit_risk_stage
from core.rollout import LoopConfig, run_episodes
from envs.spec import EnvSpec
from estimators import EstimatorError, StageOutputs, StepContext, build_estimator
from estimators.epinet import EpinetNetworkConfig, EpinetStageConfig, load_params
from estimators.risk import TARGETS, RiskNetworkConfig, RiskStageConfig, load_risk_params
from tests.estimators.helpers import TINY_NETWORK, env_observations, save_checkpoint

N = 2048
FEATURES = TINY_NETWORK.gru_hidden
LOOP = LoopConfig(batch_size=16, sample_seed=3)
SEEDS = range(50_000, 50_000 + N)
STAGE = EpinetStageConfig(
    data_steps=N, epochs=3, batch_size=128, network=EpinetNetworkConfig(feature_dim=FEATURES)
)


@pytest.fixture(scope="module")
def policy(tmp_path_factory) -> Policy:
    return Policy.from_checkpoint(save_checkpoint(tmp_path_factory.mktemp("base") / "b", seed=7))


def test_features_of_a_real_checkpoint_through_the_rollout_loop(policy):
    data = collect_features(policy, N, SEEDS, LOOP, EnvSpec())
    assert len(data) == N
    assert data.features.shape == (N, FEATURES) and data.features.dtype == np.float32
    assert data.entropy.shape == (N,) and data.entropy.dtype == np.float32
    assert data.obs.shape == (N, 5, 5, 3) and data.obs.dtype == np.uint8
    assert ((data.entropy > 0) & (data.entropy <= math.log(3) + 1e-6)).all()
    # Every env starts an episode at step 0, and (random-ish untrained play) many more follow.
    starts = np.flatnonzero(data.t == 0)
    assert len(starts) > 16 and (data.t[:16] == 0).all()
    assert set(data.episode_seed) == set(range(50_000, 50_000 + len(starts)))
    # An episode's first step runs from a fresh GRU state; later steps carry the state.
    fresh = policy.step(data.obs[starts], policy.initial_state(len(starts)))
    np.testing.assert_allclose(data.features[starts], fresh.features, atol=1e-5)
    np.testing.assert_allclose(data.entropy[starts], fresh.entropy, atol=1e-5)
    later = np.flatnonzero(data.t > 0)[:64]
    stateless = policy.step(data.obs[later], policy.initial_state(len(later)))
    assert not np.allclose(data.features[later], stateless.features, atol=1e-4)
    # The same settings give the same data; a prefix is the same prefix.
    again = collect_features(policy, 256, SEEDS, LOOP, EnvSpec())
    np.testing.assert_array_equal(again.features, data.features[:256])
    np.testing.assert_array_equal(again.obs, data.obs[:256])


def test_too_few_seeds_is_a_clear_error(policy):
    with pytest.raises(EstimatorError, match="more episode seeds"):
        collect_features(policy, 500, range(0, 3), LOOP, EnvSpec())


def test_the_epinet_data_honour_the_env_spec(policy):
    ball = 6  # MiniGrid's OBJECT_TO_IDX["ball"]: what the agent sees of the ball
    with_ball = collect_features(policy, 400, SEEDS, LOOP, EnvSpec())
    no_ball = collect_features(policy, 400, SEEDS, LOOP, EnvSpec.of({"n_balls": 0}))
    assert (with_ball.obs[..., 0] == ball).any()
    assert not (no_ball.obs[..., 0] == ball).any()


def test_the_fitted_epinet_serves_by_name(policy, tmp_path):
    path = tmp_path / "stage" / "epinet.npz"
    result = fit_epinet(policy, path, STAGE, 50_000, LOOP, EnvSpec.of({"n_balls": 0}))
    assert np.isfinite(result.loss_history).all()
    loaded = load_params(path)
    assert loaded.config == STAGE.network
    assert loaded.meta["episode_seeds"][0] == 50_000 and loaded.meta["data_steps"] == N
    assert loaded.meta["env"] == {"n_balls": 0}
    est = build_estimator("epinet", {"n_index_samples": 10}, StageOutputs(epinet_params=path))
    obs, starts = env_observations(n_envs=3, n_steps=5, seed=9)
    est.reset(3)
    state = policy.initial_state(3)
    seeds = np.array([7, 8, 9])
    for t in range(obs.shape[0]):
        state = policy.reset_state(state, starts[t])
        out = policy.step(obs[t], state)
        ctx = StepContext(seeds, np.full(3, t, np.int64), np.zeros(3, np.int64))
        scores = est.score(obs[t], out, ctx)
        assert scores.shape == (3,) and np.isfinite(scores).all() and (scores > 0).all()
        expected = est.score_features(out.features, est.index_sets(ctx))
        np.testing.assert_allclose(scores, expected, rtol=1e-6)
        state = out.state
    with pytest.raises(EstimatorError, match="feature_dim 512"):
        fit_epinet(policy, path, EpinetStageConfig(data_steps=N), 50_000, LOOP, EnvSpec())


RISK_STAGE = RiskStageConfig(
    data_steps=1500,
    query_prob=0.05,
    hazard_k=3,
    epochs=2,
    epinet_epochs=1,
    batch_size=128,
    network=RiskNetworkConfig(feature_dim=FEATURES, hiddens=(32,), epinet_hiddens=(8,)),
)
RISK_LOOP = LoopConfig(batch_size=16, sample_seed=3, handover_steps=2)


@pytest.fixture(scope="module")
def risk_data(policy):
    return collect_risk_data(policy, RISK_STAGE, 70_000, RISK_LOOP, EnvSpec())


def test_risk_labels_are_the_loop_s_shadow_columns_on_the_same_rows(policy, risk_data):
    data, result = risk_data
    steps, episodes = result.steps, result.episodes
    n = len(steps["t"])
    # whole episodes: at least data_steps rows, at most one more lock step of episode ends
    assert len(data) == n and RISK_STAGE.data_steps <= n < RISK_STAGE.data_steps + 16 * 100
    np.testing.assert_array_equal(data.episode_seed, steps["seed"])
    np.testing.assert_array_equal(data.intended, steps["agent_action"])
    col = {t: k for k, t in enumerate(TARGETS)}
    np.testing.assert_array_equal(
        data.labels[:, col["not_optimal"]], ~steps["agent_action_optimal"]
    )
    np.testing.assert_array_equal(data.labels[:, col["terminate"]], steps["agent_would_terminate"])
    # hazard: counted from the end of each episode, one episode at a time
    expected = np.zeros(n, dtype=bool)
    for e, length, cause in zip(
        episodes["episode_id"], episodes["length"], episodes["termination"], strict=True
    ):
        rows = np.flatnonzero(steps["episode_id"] == e)
        assert len(rows) == length
        if cause in ("lava", "ball"):
            last = rows[np.argsort(steps["t"][rows])][-RISK_STAGE.hazard_k :]
            expected[last] = True
    np.testing.assert_array_equal(data.labels[:, col["hazard"]], expected)
    assert expected.any() and data.labels[:, col["not_optimal"]].any()
    # in the loop: the expert took over at random, and its hand-overs are in the data
    assert steps["queried"].any() and steps["expert_acting"].sum() > steps["queried"].sum()
    # the recorded inputs are what the policy computed at those steps
    first = np.flatnonzero(steps["t"] == 0)[:8]
    assert np.isfinite(data.logits).all() and data.logits.shape == (n, 3)
    assert (np.unique(data.episode_seed[first]) == data.episode_seed[first]).all()


def test_the_risk_stage_fits_and_publishes_a_loadable_estimator(policy, tmp_path):
    path = tmp_path / "base.risk.npz"
    result = fit_risk_stage(policy, path, RISK_STAGE, 70_000, RISK_LOOP, EnvSpec())
    params = load_risk_params(path)
    assert params.meta["data_steps"] == result.params.meta["data_steps"] > 1000
    assert params.meta["hazard_k"] == 3 and 0 < params.meta["queries_per_episode"]
    assert set(params.meta["positive_share"]) == set(TARGETS)
    est = build_estimator("risk", {"target": "hazard"}, StageOutputs(risk_params=path))
    obs, _ = env_observations(4, 1)
    est.reset(4)
    out = policy.step(obs[0], policy.initial_state(4))
    scores = est.score(obs[0], out, StepContext.first_steps(np.arange(4)))
    assert scores.shape == (4,) and ((scores >= 0) & (scores <= 1)).all()
    with pytest.raises(EstimatorError, match="GRU size"):
        wrong = RISK_STAGE.replace(network={"feature_dim": FEATURES + 1, "hiddens": [8]})
        fit_risk_stage(policy, path, wrong, 70_000, RISK_LOOP, EnvSpec())


HELP_STAGE = {
    "data_steps": 300,
    "epochs": 2,
    "batch_size": 64,
    "network": {"feature_dim": FEATURES, "hiddens": [16]},
}


def test_help_data_are_the_agents_states_labelled_by_their_own_replays(policy, tmp_path):
    from core import help_data
    from core.estimator_data import StudyFitData
    from estimators.help_value import HELP_TARGETS, HelpStageConfig
    from estimators.help_value.stage import fit_stage

    stage = HelpStageConfig.from_dict(HELP_STAGE)
    loop = LoopConfig(batch_size=16, sample_seed=stage.seed, handover_steps=2)
    out = tmp_path / "agent.help.npz"
    data = StudyFitData(policy, loop, EnvSpec(), 60_000, out, "a", tmp_path / "rows")
    result = fit_stage(data, stage)
    assert out.exists() and set(result.holdout) >= {"auroc_rescue", "auroc_harm"}
    table = help_data.read_help(tmp_path / "rows")
    assert table is not None and set(table["split"]) == {"fit"} and set(table["agent"]) == {"a"}
    meta = result.params.meta
    assert meta["data_steps"] == len(table) >= 300
    # Whole episodes from the first seed on, every step of each replayed once.
    seeds = np.unique(table["seed"])
    np.testing.assert_array_equal(seeds, np.arange(60_000, 60_000 + len(seeds)))
    alone = run_episodes(policy, None, seeds.tolist(), float("inf"), loop, EnvSpec())
    np.testing.assert_array_equal(table.groupby("seed")["t"].count(), alone.episodes["length"])
    np.testing.assert_array_equal(
        table.groupby("seed")["alone_success"].first(), alone.episodes["success"]
    )
    # The labels, from the rows: rescues and harms, never both.
    rescue = table["help_success"] & ~table["alone_success"]
    harm = ~table["help_success"] & table["alone_success"]
    assert meta["positive_share"] == pytest.approx(
        dict(zip(HELP_TARGETS, (rescue.mean(), harm.mean()), strict=True))
    )
    assert meta["replay_env_steps"] > len(table)  # the replays ran beyond the agent alone
    # The score is P(rescue) - P(harm) of the fitted network.
    est = build_estimator("help_value", None, StageOutputs(params={"help": out}))
    env = EnvSpec().make()
    obs = np.stack([env.reset(seed=s)[0] for s in (1, 2)])
    est.reset(2)
    ctx = StepContext.first_steps(np.array([1, 2]), np.array([0, 1]))
    step = policy.step(obs, policy.initial_state(2))
    p = est.probabilities(step.features, step.logits, ctx.intended)
    np.testing.assert_allclose(est.score(obs, step, ctx), p[:, 0] - p[:, 1])
