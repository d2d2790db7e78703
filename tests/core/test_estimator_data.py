"""Estimators' training data through the one rollout loop, and the epinet stage's fit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import Policy
from core.estimator_data import collect_features, fit_epinet
from core.rollout import LoopConfig
from envs.spec import EnvSpec
from estimators import EstimatorError, StageOutputs, StepContext, build_estimator
from estimators.epinet import EpinetNetworkConfig, EpinetStageConfig, load_params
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
