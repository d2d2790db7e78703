"""Epinet fit: the loss falls, the prior stays put, the epistemic property, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from estimators import EstimatorError
from estimators.epinet import (
    EpinetConfig,
    EpinetEstimator,
    EpinetNetworkConfig,
    EpinetTrainConfig,
    evaluate_loss,
    fit,
    initial_params,
)
from tests.estimators.helpers import TINY_NETWORK, entropy_regression, manifold

FEATURES = TINY_NETWORK.gru_hidden  # 32: the tiny policy's GRU size, used throughout
NETWORK = EpinetNetworkConfig(feature_dim=FEATURES)
N, BATCH = 2048, 128  # one compiled epoch shape, shared by the synthetic and the rollout fits
TRAIN = EpinetTrainConfig(batch_size=BATCH, epochs=200, seed=0)


@pytest.fixture(scope="module")
def synthetic():
    """A regression from a low-dimensional manifold: y = ln 3 * sigmoid(u_0), like an entropy."""
    rng = np.random.default_rng(0)
    h, y, directions = entropy_regression(rng, N, FEATURES)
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
    short = TRAIN.replace(epochs=2)
    a, b = fit(h, y, NETWORK, short), fit(h, y, NETWORK, short)
    c = fit(h, y, NETWORK, short.replace(seed=1))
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
