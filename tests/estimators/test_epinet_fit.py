"""Epinet fit: the loss falls, the prior stays put, the epistemic property, a real rollout."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agents import Policy
from estimators import EstimatorError, StageOutputs, build_estimator
from estimators.epinet import (
    EpinetConfig,
    EpinetEstimator,
    EpinetNetworkConfig,
    EpinetTrainConfig,
    RolloutConfig,
    collect_rollout,
    evaluate_loss,
    fit,
    initial_params,
    load_params,
    train_epinet,
)
from tests.estimators.helpers import TINY_NETWORK, env_observations

FEATURES = TINY_NETWORK.gru_hidden  # 32: the tiny policy's GRU size, used throughout
NETWORK = EpinetNetworkConfig(feature_dim=FEATURES)
N, BATCH = 2048, 128  # one compiled epoch shape, shared by the synthetic and the rollout fits
TRAIN = EpinetTrainConfig(batch_size=BATCH, epochs=200, seed=0)


def manifold(rng: np.random.Generator, n: int, directions: np.ndarray):
    """Features tanh(u @ A) on a 3-d manifold of the 32-d cube, and their latents u."""
    u = rng.normal(size=(n, directions.shape[0]))
    return np.tanh(u @ directions).astype(np.float32), u


@pytest.fixture(scope="module")
def synthetic():
    """A regression from a low-dimensional manifold: y = ln 3 * sigmoid(u_0), like an entropy."""
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(3, FEATURES))
    h, u = manifold(rng, N, directions)
    y = (math.log(3) / (1 + np.exp(-u[:, 0]))).astype(np.float32)
    init = initial_params(NETWORK, seed=0)
    result = fit(h, y, train_config=TRAIN, init=init)
    return {"h": h, "y": y, "init": init, "result": result, "rng": rng, "dirs": directions}


def leaves(tree):
    return [(m, k, v) for m in sorted(tree) for k, v in sorted(tree[m].items())]


def test_loss_falls_on_a_synthetic_regression(synthetic):
    result = synthetic["result"]
    before = evaluate_loss(synthetic["init"], synthetic["h"], synthetic["y"])
    after = evaluate_loss(result.params, synthetic["h"], synthetic["y"])
    assert after < 0.2 * before, (before, after)
    history = result.loss_history
    assert history.shape == (TRAIN.epochs,) and np.isfinite(history).all()
    assert history[-5:].mean() < 0.5 * history[:5].mean()
    assert result.params.meta["n_examples"] == N


def test_prior_parameters_stay_bit_identical_while_the_rest_trains(synthetic):
    init, params = synthetic["init"], synthetic["result"].params
    assert [(m, k) for m, k, _ in leaves(params.prior)] == [
        (m, k) for m, k, _ in leaves(init.prior)
    ]
    for (_, _, got), (_, _, want) in zip(leaves(params.prior), leaves(init.prior), strict=True):
        assert got.dtype == want.dtype and np.array_equal(got, want)
    for (m, k, got), (_, _, want) in zip(leaves(params.train), leaves(init.train), strict=True):
        assert not np.array_equal(got, want), f"{m}/{k} did not train"


def test_scores_far_from_the_training_data_are_clearly_higher(synthetic):
    rng = np.random.default_rng(1)
    est = EpinetEstimator(synthetic["result"].params, EpinetConfig(seed=0))
    on_data = est.score_features(synthetic["h"][:256])
    nearby, _ = manifold(rng, 256, synthetic["dirs"])  # fresh points of the same manifold
    other, _ = manifold(rng, 256, rng.normal(size=(3, FEATURES)))  # another manifold
    cube = rng.uniform(-1, 1, size=(256, FEATURES)).astype(np.float32)  # anywhere in the cube
    in_dist = max(on_data.mean(), est.score_features(nearby).mean())
    for far in (other, cube):
        assert est.score_features(far).mean() > 2.0 * in_dist
    # Training is what made the difference: untrained, the gap is much smaller.
    untrained = EpinetEstimator(synthetic["init"], EpinetConfig(seed=0))
    gap_before = untrained.score_features(cube).mean() / untrained.score_features(nearby).mean()
    gap_after = est.score_features(cube).mean() / est.score_features(nearby).mean()
    print(f"far/near score ratio: untrained {gap_before:.2f}, trained {gap_after:.2f}")
    assert gap_after > 1.5 * gap_before


def test_fit_is_deterministic_per_seed(synthetic):
    h, y = synthetic["h"], synthetic["y"]
    short = replace(TRAIN, epochs=2)
    a, b = fit(h, y, NETWORK, short), fit(h, y, NETWORK, short)
    c = fit(h, y, NETWORK, replace(short, seed=1))
    for (_, _, x), (_, _, w) in zip(leaves(a.params.train), leaves(b.params.train), strict=True):
        np.testing.assert_array_equal(x, w)
    np.testing.assert_array_equal(a.loss_history, b.loss_history)
    assert not np.array_equal(
        a.params.train["torso/~/linear_0"]["w"], c.params.train["torso/~/linear_0"]["w"]
    )


def test_fit_rejects_bad_data(synthetic):
    h, y = synthetic["h"], synthetic["y"]
    with pytest.raises(EstimatorError, match="features must be a float32"):
        fit(h.astype(np.float64), y, NETWORK, TRAIN)
    with pytest.raises(EstimatorError, match=r"features must have shape \(N, 32\)"):
        fit(h[:, :8], y, NETWORK, TRAIN)
    with pytest.raises(EstimatorError, match=r"targets must have shape \(2048,\)"):
        fit(h, y[:10], NETWORK, TRAIN)
    with pytest.raises(EstimatorError, match="need at least batch_size=128"):
        fit(h[:100], y[:100], NETWORK, TRAIN)
    bad = y.copy()
    bad[3] = np.nan
    with pytest.raises(EstimatorError, match="finite"):
        fit(h, bad, NETWORK, TRAIN)


ROLLOUT = RolloutConfig(n_steps=N, n_envs=16, first_episode_seed=50_000, action_seed=3)


@pytest.fixture(scope="module")
def policy(base_checkpoint) -> Policy:
    return Policy.from_checkpoint(base_checkpoint)


def test_rollout_of_a_real_checkpoint(policy):
    data = collect_rollout(policy, ROLLOUT)
    assert len(data) == N
    assert data.features.shape == (N, FEATURES) and data.features.dtype == np.float32
    assert data.entropy.shape == (N,) and data.entropy.dtype == np.float32
    assert data.obs.shape == (N, 5, 5, 3) and data.obs.dtype == np.uint8
    assert ((data.entropy > 0) & (data.entropy <= math.log(3) + 1e-6)).all()
    # Every env starts an episode at step 0, and (random-ish untrained play) many more follow.
    assert data.episode_start[:16].all()
    n_episodes = int(data.episode_start.sum())
    assert n_episodes > 16
    assert data.episode_seeds == range(50_000, 50_000 + n_episodes)
    assert data.episode_seeds.stop <= ROLLOUT.max_episode_seeds().stop
    # An episode's first step runs from a fresh GRU state; later steps carry the state.
    starts = np.flatnonzero(data.episode_start)
    fresh = policy.step(data.obs[starts], policy.initial_state(len(starts)))
    np.testing.assert_allclose(data.features[starts], fresh.features, atol=1e-5)
    np.testing.assert_allclose(data.entropy[starts], fresh.entropy, atol=1e-5)
    later = np.flatnonzero(~data.episode_start)[:64]
    stateless = policy.step(data.obs[later], policy.initial_state(len(later)))
    assert not np.allclose(data.features[later], stateless.features, atol=1e-4)
    # The same config gives the same data.
    again = collect_rollout(policy, replace(ROLLOUT, n_steps=256))
    np.testing.assert_array_equal(again.features, data.features[:256])
    np.testing.assert_array_equal(again.obs, data.obs[:256])


def test_rollout_seeds_must_be_disjoint_from_excluded_ranges(policy):
    with pytest.raises(EstimatorError, match="overlap excluded seeds"):
        collect_rollout(policy, ROLLOUT, exclude_seeds=[range(51_000, 52_000)])


def test_epinet_trained_from_a_real_rollout_serves_by_name(policy, tmp_path):
    path = tmp_path / "stage" / "epinet.npz"
    result = train_epinet(
        policy,
        path,
        ROLLOUT,
        train_config=replace(TRAIN, epochs=3),
        exclude_seeds=[range(0, 10_000)],  # e.g. validation and test seeds
    )
    assert np.isfinite(result.loss_history).all()
    loaded = load_params(path)
    assert loaded.config == NETWORK
    assert loaded.meta["rollout_config"] == ROLLOUT.to_dict()
    assert loaded.meta["episode_seeds"][0] == 50_000
    est = build_estimator("epinet", {"n_index_samples": 10}, StageOutputs(epinet_params=path))
    obs, starts = env_observations(n_envs=3, n_steps=5, seed=9)
    est.reset(3)
    state = policy.initial_state(3)
    for t in range(obs.shape[0]):
        state = policy.reset_state(state, starts[t])
        out = policy.step(obs[t], state)
        scores = est.score(obs[t], out)
        assert scores.shape == (3,) and np.isfinite(scores).all() and (scores > 0).all()
        np.testing.assert_allclose(scores, est.score_features(out.features, t), rtol=1e-6)
        state = out.state
    with pytest.raises(EstimatorError, match="feature_dim 512"):
        train_epinet(policy, path, ROLLOUT, EpinetNetworkConfig())
