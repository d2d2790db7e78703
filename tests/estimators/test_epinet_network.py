"""Epinet network against a plain numpy forward, the stopped prior, and the parameter file."""

from __future__ import annotations

import functools
import io
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.atomic import atomic_write
from estimators import EstimatorError
from estimators.epinet import (
    EpinetConfig,
    EpinetEstimator,
    EpinetNetworkConfig,
    ParamsFileError,
    draw_index_bank,
    encode_params,
    initial_params,
    load_params,
    make_epinet,
    predict,
)
from estimators.epinet.loss import mse_loss
from tests.estimators.helpers import context, fake_step_out, np_forward

SMALL = EpinetNetworkConfig(feature_dim=12, torso_hiddens=(8, 8), index_dim=4)
ODD = SMALL.replace(train_hiddens=(6, 5), prior_hiddens=(), prior_scale=2.5)


@pytest.mark.parametrize("cfg", [SMALL, ODD], ids=["default-shape", "deeper-train-linear-prior"])
def test_forward_matches_a_numpy_reference(cfg):
    params = initial_params(cfg, seed=1)
    rng = np.random.default_rng(0)
    h = rng.normal(size=(5, cfg.feature_dim)).astype(np.float32)
    z = rng.normal(size=(3, cfg.index_dim)).astype(np.float32)
    expected = np_forward(cfg, params, h.astype(np.float64), z.astype(np.float64))
    forward = jax.jit(functools.partial(predict, make_epinet(cfg)))
    # Scoring shares one index set across the batch: z [M, 1, D].
    shared = forward(params.train, params.prior, h, z[:, None, :])
    assert shared.shape == (3, 5)
    np.testing.assert_allclose(shared, expected, rtol=1e-4, atol=1e-5)
    if cfg == SMALL:  # training draws one index per example: z [S, B, D] (another code path)
        per_example = forward(params.train, params.prior, h, np.repeat(z[:, None], 5, axis=1))
        np.testing.assert_allclose(per_example, expected, rtol=1e-4, atol=1e-5)


def test_initial_parameters_follow_haikus_default_scales():
    params = initial_params(EpinetNetworkConfig(), seed=0)
    w = params.train["torso/~/linear_0"]["w"]
    assert w.shape == (512, 64) and w.dtype == np.float32
    # Truncated at 2 std of 1/sqrt(512): std of a standard normal truncated at 2 is 0.880.
    assert np.abs(w).max() <= 2 / np.sqrt(512) + 1e-7
    assert w.std() == pytest.approx(0.880 / np.sqrt(512), rel=0.03)
    x_in = params.prior["prior_epinet/x_in"]["w"]  # one layer on [h, z]: fan-in 512 + 16
    assert x_in.std() == pytest.approx(0.880 / np.sqrt(528), rel=0.05)
    assert not np.any(params.train["mean_head"]["b"])
    again = initial_params(EpinetNetworkConfig(), seed=0)
    np.testing.assert_array_equal(again.prior["prior_epinet/x_in"]["w"], x_in)
    other = initial_params(EpinetNetworkConfig(), seed=1)
    assert not np.array_equal(other.prior["prior_epinet/x_in"]["w"], x_in)


def test_prior_is_separate_and_stopped_in_gradients():
    params = initial_params(SMALL, seed=0)
    assert set(params.prior) == {"prior_epinet/x_in", "prior_epinet/z_in", "prior_epinet"}
    assert not any(m.startswith("prior") for m in params.train)
    rng = np.random.default_rng(1)
    h = jnp.asarray(rng.normal(size=(6, 12)), jnp.float32)
    y = jnp.asarray(rng.normal(size=6), jnp.float32)
    z = jnp.asarray(rng.normal(size=(2, 6, 4)), jnp.float32)
    grads_train, grads_prior = jax.jit(jax.grad(mse_loss(make_epinet(SMALL)), argnums=(0, 1)))(
        params.train, params.prior, h, y, z
    )
    assert all(not np.any(g) for g in jax.tree.leaves(grads_prior))
    assert all(np.any(g) for g in jax.tree.leaves(grads_train))
    # ... although the prior does shape the output (scaled by prior_scale).
    zs = np.asarray(z[:, 0])
    without = np_forward(SMALL.replace(prior_scale=0.0), params, np.asarray(h), zs)
    assert not np.allclose(np_forward(SMALL, params, np.asarray(h), zs), without)


def test_loss_checks_shapes_at_its_boundary():
    params = initial_params(SMALL)
    loss = mse_loss(make_epinet(SMALL))
    h, y, z = jnp.zeros((4, 12)), jnp.zeros(4), jnp.zeros((1, 4, 4))
    assert jax.eval_shape(loss, params.train, params.prior, h, y, z).shape == ()
    with pytest.raises(ValueError, match=r"features h must have shape \(4, 12\)"):
        jax.eval_shape(loss, params.train, params.prior, jnp.zeros((4, 11)), y, z)
    with pytest.raises(ValueError, match=r"targets y must have shape \(4,\)"):
        jax.eval_shape(loss, params.train, params.prior, h, jnp.zeros((4, 1)), z)
    with pytest.raises(ValueError, match=r"indices z must have shape \(\*, 4, 4\)"):
        jax.eval_shape(loss, params.train, params.prior, h, y, jnp.zeros((4, 4)))


SCORING = EpinetConfig(n_index_samples=5, index_bank_size=3, seed=9)


def test_score_is_the_std_over_the_step_index_set():
    params = initial_params(SMALL, seed=2)
    est = EpinetEstimator(params, SCORING)
    bank = draw_index_bank(SCORING, SMALL.index_dim)
    assert bank.shape == (3, 5, 4) and bank.dtype == np.float32
    h = np.random.default_rng(3).normal(size=(7, 12)).astype(np.float32)
    for k in range(3):
        outputs = np_forward(SMALL, params, h.astype(np.float64), bank[k].astype(float))
        expected = outputs.std(axis=0)  # ddof 0, over the M = 5 indices
        got = est.score_features(h, np.full(7, k))
        assert got.shape == (7,) and got.dtype == np.float64
        np.testing.assert_allclose(got, expected, rtol=1e-4)
    # each row may use its own index set
    sets = np.array([0, 1, 2, 0, 1, 2, 2])
    mixed = est.score_features(h, sets)
    for b, k in enumerate(sets):
        assert mixed[b] == pytest.approx(est.score_features(h[b : b + 1], np.array([k]))[0], 1e-5)
    np.testing.assert_allclose(
        est.predict(h, bank[1]), np_forward(SMALL, params, h, bank[1]), rtol=1e-4, atol=1e-5
    )
    with pytest.raises(EstimatorError, match=r"z must be \[M, 4\]"):
        est.predict(h, bank[1][:, :3])


def test_scores_are_deterministic_per_seed_episode_and_step():
    params = initial_params(SMALL, seed=2)
    h = np.random.default_rng(3).normal(size=(7, 12)).astype(np.float32)
    obs = np.zeros((7, 5, 5, 3), np.uint8)
    step = fake_step_out(np.zeros((7, 3)), h)

    def run(cfg):
        est = EpinetEstimator(params, cfg)
        est.reset(7)
        return np.stack([est.score(obs, step, context(7, t)) for t in range(6)])

    a = run(SCORING)
    np.testing.assert_array_equal(a, run(SCORING))
    assert not np.array_equal(a, run(SCORING.replace(seed=10)))
    assert not np.array_equal(a[0], a[1])  # the index set changes with t ...
    est = EpinetEstimator(params, SCORING)
    sets = np.stack([est.index_sets(context(7, t)) for t in range(6)])
    assert set(np.unique(sets)) == {0, 1, 2}  # ... drawn from the bank of 3
    for t in range(6):  # ... and each row's score is that of its own set
        np.testing.assert_allclose(a[t], est.score_features(h, sets[t]), rtol=1e-6)


def test_parameters_round_trip(tmp_path):
    params = initial_params(SMALL, seed=4).with_meta(note="x", n=3)
    path = atomic_write(tmp_path / "sub" / "epinet.npz", encode_params(params))
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    loaded = load_params(path)
    assert loaded.config == SMALL and loaded.meta == {"note": "x", "n": 3}
    for ours, theirs in ((params.train, loaded.train), (params.prior, loaded.prior)):
        assert ours.keys() == theirs.keys()
        for m in ours:
            assert ours[m].keys() == theirs[m].keys()
            for k in ours[m]:
                np.testing.assert_array_equal(ours[m][k], theirs[m][k])
    h = np.random.default_rng(0).normal(size=(7, 12)).astype(np.float32)
    np.testing.assert_array_equal(
        EpinetEstimator(params, SCORING).score_features(h),
        EpinetEstimator(loaded, SCORING).score_features(h),
    )


V1_FILE = Path(__file__).resolve().parents[1] / "data" / "epinet_params_v1.npz"
V1_CONFIG = EpinetNetworkConfig(
    feature_dim=3,
    torso_hiddens=(4,),
    index_dim=2,
    train_hiddens=(3,),
    prior_hiddens=(2,),
    prior_scale=2.5,
)


def test_a_file_of_the_writer_before_npzformat_loads_and_encodes_back_alike():
    # tests/data/epinet_params_v1.npz: initial_params(V1_CONFIG, seed=5), written by params_io's
    # own encoder before it moved onto estimators.params_npz (studies on disk hold such files).
    loaded = load_params(V1_FILE)
    assert loaded.config == V1_CONFIG
    assert loaded.meta == {"writer": "params_io before NpzFormat", "epochs": 1}
    with np.load(V1_FILE) as data:
        stored = {k: data[k] for k in data.files}
    with np.load(io.BytesIO(encode_params(loaded))) as again:
        assert again.files == list(stored)
        for key, value in stored.items():
            assert again[key].dtype == value.dtype, key
            np.testing.assert_array_equal(again[key], value)
    h = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    assert np.isfinite(EpinetEstimator(loaded, SCORING).score_features(h)).all()


def rewrite(src, dst, **changes):
    """Copy an .npz file, replacing or dropping (value None) some entries."""
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = np.asarray(value)
    np.savez(dst, **arrays)
    return dst


def test_loading_a_mismatched_file_names_it(tmp_path):
    good = atomic_write(tmp_path / "good.npz", encode_params(initial_params(SMALL)))
    with pytest.raises(ParamsFileError, match=r"not found: .*missing\.npz"):
        load_params(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(ParamsFileError, match=r"junk\.npz is not a readable"):
        load_params(tmp_path / "junk.npz")
    bad = rewrite(good, tmp_path / "v2.npz", __version__=np.int64(2))
    with pytest.raises(ParamsFileError, match=r"v2\.npz has format version 2; .* reads version 1"):
        load_params(bad)
    bad = rewrite(good, tmp_path / "other.npz", __format__="something-else")
    with pytest.raises(ParamsFileError, match=r"other\.npz is not an epinet parameter file"):
        load_params(bad)
    wider = json.dumps({**SMALL.to_dict(), "torso_hiddens": [16, 8]})
    bad = rewrite(good, tmp_path / "shape.npz", __config__=wider)
    with pytest.raises(
        ParamsFileError, match=r"shape\.npz: train parameter torso/~/linear_0/. has shape"
    ):
        load_params(bad)
    deeper = json.dumps({**SMALL.to_dict(), "prior_hiddens": []})
    bad = rewrite(good, tmp_path / "names.npz", __config__=deeper)
    with pytest.raises(ParamsFileError, match=r"names\.npz: prior parameters do not match"):
        load_params(bad)
    bad = rewrite(good, tmp_path / "noconfig.npz", __config__=None)
    with pytest.raises(ParamsFileError, match=r"noconfig\.npz lacks the __config__"):
        load_params(bad)
    typo = json.dumps({**SMALL.to_dict(), "index_dimm": 4})
    bad = rewrite(good, tmp_path / "keys.npz", __config__=typo)
    with pytest.raises(ParamsFileError, match=r"keys\.npz holds an invalid epinet config"):
        load_params(bad)
