"""The epinet as ENN's reference library trains it, beside the paper's (unchanged) default."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.atomic import atomic_write
from estimators import ArtifactError, StageOutputs
from estimators.epinet import (
    EpinetConfig,
    EpinetEstimator,
    EpinetMeanConfig,
    EpinetNetworkConfig,
    EpinetRefConfig,
    EpinetRefStageConfig,
    EpinetStageConfig,
    EpinetTrainConfig,
    ParamsFileError,
    draw_index_bank,
    draw_train_indices,
    encode_params,
    evaluate_loss,
    fit,
    initial_params,
    load_params,
    make_epinet,
)
from estimators.epinet.loss import mse_loss
from tests.estimators.helpers import (
    context,
    entropy_regression,
    fake_step_out,
    manifold,
    np_forward,
)

FEATURES = 32  # the tiny policy's GRU size, as in test_epinet_fit.py
N, BATCH = 2048, 128
REF_STAGE = EpinetRefStageConfig.from_dict(
    {"data_steps": N, "batch_size": BATCH, "epochs": 200, "network": {"feature_dim": FEATURES}}
)
SMALL = EpinetNetworkConfig(feature_dim=12, torso_hiddens=(8, 8), index_dim=4)


@pytest.fixture(scope="module")
def reference():
    """The reference fit of y = ln 3 * sigmoid(u_0) on a manifold, and points off it."""
    h, y, directions = entropy_regression(np.random.default_rng(0), N, FEATURES)
    result = fit(h, y, REF_STAGE.network, REF_STAGE.fit_config())
    other_rng = np.random.default_rng(1)
    nearby, _ = manifold(other_rng, 256, directions)
    other, _ = manifold(other_rng, 256, other_rng.normal(size=(3, FEATURES)))
    cube = other_rng.uniform(-1, 1, size=(256, FEATURES)).astype(np.float32)
    return {"h": h, "y": y, "result": result, "nearby": nearby, "other": other, "cube": cube}


def test_reference_configs_keep_their_defaults_under_partial_overrides():
    paper, ref = EpinetStageConfig(), EpinetRefStageConfig()
    assert ref.network.shared_input and not paper.network.shared_input
    assert (ref.index_sharing, ref.index_samples, ref.prior_scale_mode) == (
        "per_batch",
        8,
        "match_target",
    )
    assert (paper.index_sharing, paper.index_samples, paper.prior_scale_mode) == (
        "per_example",
        1,
        "fixed",
    )
    for key in ("data_steps", "epochs", "batch_size", "learning_rate", "seed"):
        assert getattr(ref, key) == getattr(paper, key), key
    assert ref.network == paper.network.replace(shared_input=True)
    # A YAML section overriding a few keys (the network's too) keeps the other reference defaults.
    assert REF_STAGE.network.shared_input and REF_STAGE.network.feature_dim == FEATURES
    fit_cfg = REF_STAGE.fit_config()
    assert type(fit_cfg) is EpinetTrainConfig
    assert (fit_cfg.index_sharing, fit_cfg.index_samples, fit_cfg.prior_scale_mode) == (
        "per_batch",
        8,
        "match_target",
    )
    assert fit_cfg.epochs == 200 and fit_cfg.batch_size == BATCH
    paper_yaml = EpinetStageConfig.from_dict({"network": {"feature_dim": FEATURES}})
    assert not paper_yaml.network.shared_input
    assert paper_yaml.fit_config() == EpinetTrainConfig()
    # Scoring configs.
    assert (EpinetConfig().statistic, EpinetConfig().n_index_samples) == ("std", 10)
    assert (EpinetRefConfig().statistic, EpinetRefConfig().n_index_samples) == ("std", 32)
    mean = EpinetMeanConfig.from_dict({"seed": 3})
    assert (mean.statistic, mean.n_index_samples, mean.seed) == ("mean", 32, 3)


def test_shared_input_feeds_h_to_the_trainable_epinet():
    paper = initial_params(REF_STAGE.network.replace(shared_input=False), seed=0)
    shared = initial_params(REF_STAGE.network, seed=0)
    for params in (paper, shared):  # the prior reads the F raw features either way
        assert params.prior["prior_epinet/x_in"]["w"].shape == (FEATURES, 64)
    assert paper.train["train_epinet/x_in"]["w"].shape == (64, 64)  # the torso's width
    assert shared.train["train_epinet/x_in"]["w"].shape == (FEATURES, 64)
    # The forward matches a plain numpy one that feeds h to both epinets.
    cfg = SMALL.replace(shared_input=True, train_hiddens=(6, 5), prior_scale=0.7)
    params = initial_params(cfg, seed=1)
    rng = np.random.default_rng(0)
    h = rng.normal(size=(5, 12)).astype(np.float32)
    z = rng.normal(size=(3, 4)).astype(np.float32)
    est = EpinetEstimator(params, EpinetConfig(n_index_samples=3))
    expected = np_forward(cfg, params, h.astype(np.float64), z.astype(np.float64))
    np.testing.assert_allclose(est.predict(h, z), expected, rtol=1e-4, atol=1e-5)


def test_per_batch_indices_are_shared_and_the_loss_averages_over_them():
    key = jax.random.PRNGKey(3)
    assert draw_train_indices(key, 3, 16, 4, "per_batch").shape == (3, 1, 4)
    assert draw_train_indices(key, 3, 16, 4, "per_example").shape == (3, 16, 4)
    params = initial_params(SMALL, seed=2)
    rng = np.random.default_rng(4)
    h = rng.normal(size=(16, 12)).astype(np.float32)
    y = rng.normal(size=16).astype(np.float32)
    z = np.asarray(draw_train_indices(key, 3, 16, 4, "per_batch"))
    by_hand = np.mean((np_forward(SMALL, params, h, z[:, 0]) - y) ** 2)  # mean over S and B
    loss = mse_loss(make_epinet(SMALL))
    got = float(jax.jit(loss)(params.train, params.prior, h, y, jnp.asarray(z)))
    assert got == pytest.approx(by_hand, rel=1e-5)
    # Fitting one batch of N = 16: the first step's loss is that of the shared indices drawn
    # from the epoch's key (the loss is taken before the step's update).
    train = EpinetTrainConfig(batch_size=16, epochs=1, index_samples=3, seed=5)
    epoch_key = jax.random.fold_in(jax.random.PRNGKey(5), 0)
    step_key = jax.random.split(jax.random.split(epoch_key)[1], 1)[0]
    for sharing in ("per_batch", "per_example"):
        result = fit(h, y, SMALL, train.replace(index_sharing=sharing), init=params)
        z_fit = np.asarray(draw_train_indices(step_key, 3, 16, 4, sharing))
        order = np.asarray(jax.random.permutation(jax.random.split(epoch_key)[0], 16))
        if sharing == "per_batch":
            expected = np.mean((np_forward(SMALL, params, h, z_fit[:, 0]) - y) ** 2)
        else:  # row b of the permuted batch has its own index z_fit[s, b]
            rows = [
                np_forward(SMALL, params, h[order][b : b + 1], z_fit[:, b])[:, 0] for b in range(16)
            ]
            expected = np.mean((np.stack(rows, 1) - y[order]) ** 2)
        assert result.loss_history[0] == pytest.approx(expected, rel=1e-5), sharing
        assert result.params.meta["train_config"]["index_sharing"] == sharing


def test_match_target_scales_the_prior_to_the_target_std_and_saves_it(reference, tmp_path):
    params, h, y = reference["result"].params, reference["h"], reference["y"]
    scale = params.config.prior_scale
    assert params.meta["prior_scale"] == scale and abs(scale - 1.0) > 0.5
    assert params.meta["target_std"] == pytest.approx(float(y.std()), rel=1e-6)
    # The scaled prior's std over the data and fresh index draws matches the targets' std.
    z = np.random.default_rng(7).standard_normal((4, N, 16)).astype(np.float32)
    merged = {**params.train, **params.prior}
    prior = np.asarray(jax.jit(make_epinet(params.config).apply)(merged, h, z).prior)
    assert scale * prior.std() == pytest.approx(float(y.std()), rel=0.1)
    assert prior.std() == pytest.approx(params.meta["unscaled_prior_std"], rel=0.1)
    # The saved file carries the scale, so the loaded parameters score the same.
    path = atomic_write(tmp_path / "ref.npz", encode_params(params))
    loaded = load_params(path)
    assert loaded.config.prior_scale == scale and loaded.config.shared_input
    assert loaded.meta["prior_scale"] == scale
    np.testing.assert_array_equal(
        EpinetEstimator(loaded, EpinetRefConfig()).score_features(reference["nearby"]),
        EpinetEstimator(params, EpinetRefConfig()).score_features(reference["nearby"]),
    )
    # "fixed" keeps the network's scale.
    fixed = fit(h, y, REF_STAGE.network.replace(prior_scale=2.5), EpinetTrainConfig(epochs=1))
    assert fixed.params.config.prior_scale == 2.5 == fixed.params.meta["prior_scale"]


def test_mean_statistic_is_the_mean_of_the_outputs_over_the_step_index_set():
    params = initial_params(SMALL, seed=2)
    cfg = EpinetMeanConfig(n_index_samples=5, index_bank_size=3, seed=9)
    est = EpinetEstimator(params, cfg)
    std = EpinetEstimator(params, EpinetConfig(n_index_samples=5, index_bank_size=3, seed=9))
    assert (est.name, std.name) == ("epinet_mean", "epinet")
    bank = draw_index_bank(cfg, SMALL.index_dim)
    h = np.random.default_rng(3).normal(size=(7, 12)).astype(np.float32)
    for k in range(3):
        outputs = est.predict(h, bank[k]).astype(np.float64)  # [M, B]
        got = est.score_features(h, np.full(7, k))
        assert got.dtype == np.float64
        np.testing.assert_allclose(got, outputs.mean(axis=0), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(
            std.score_features(h, np.full(7, k)), outputs.std(axis=0), rtol=1e-4
        )
        assert not np.allclose(got, outputs.std(axis=0))
    # Through score(): each env's step uses its own set.
    est.reset(7)
    ctx = context(7, t=4)
    scores = est.score(np.zeros((7, 5, 5, 3), np.uint8), fake_step_out(np.zeros((7, 3)), h), ctx)
    sets = est.index_sets(ctx)
    expected = [est.predict(h[b : b + 1], bank[sets[b]])[:, 0].mean() for b in range(7)]
    np.testing.assert_allclose(scores, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("config_type", [EpinetRefConfig, EpinetMeanConfig])
def test_more_indices_make_scores_agree_across_index_banks(reference, config_type):
    params, h = reference["result"].params, reference["nearby"]
    rows = np.arange(h.shape[0])  # an independent index set per row

    def bank_gap(m: int) -> float:
        a, b = (
            EpinetEstimator(params, config_type(n_index_samples=m, seed=s)).score_features(h, rows)
            for s in (0, 1)
        )
        return float(np.abs(a - b).mean())

    few, many = bank_gap(4), bank_gap(32)
    print(f"{config_type.__name__}: mean |seed 0 - seed 1| M=4 {few:.4f}, M=32 {many:.4f}")
    assert many < 0.6 * few


def test_reference_fit_learns_and_spreads_more_off_the_data(reference):
    result, h, y = reference["result"], reference["h"], reference["y"]
    init = initial_params(result.params.config, REF_STAGE.seed)  # the same start, scaled prior
    before, after = evaluate_loss(init, h, y), evaluate_loss(result.params, h, y)
    history = result.loss_history
    assert after < 0.2 * before and history[-5:].mean() < 0.5 * history[:5].mean()
    assert after < 0.5 * float(y.var())  # better than the constant mean
    est = EpinetEstimator(result.params, EpinetRefConfig())
    spread = {k: est.score_features(reference[k]).mean() for k in ("nearby", "other", "cube")}
    spread["on"] = est.score_features(h[:256]).mean()
    print("reference spread:", {k: round(float(v), 3) for k, v in spread.items()})
    in_dist = max(spread["on"], spread["nearby"])
    assert spread["other"] > 2.0 * in_dist and spread["cube"] > 2.0 * in_dist


def test_defaults_reproduce_the_papers_fit():
    """Golden values of the code before the reference options were added (CPU)."""
    rng = np.random.default_rng(123)
    h = np.tanh(rng.normal(size=(512, 3)) @ rng.normal(size=(3, 32))).astype(np.float32)
    y = (math.log(3) / (1 + np.exp(-h[:, 0] * 3))).astype(np.float32)
    golden = {
        1: ([4.258147239685059, 2.96114182472229], -9.17055390974383, -1.076932429074077),
        3: ([4.209377765655518, 2.888556718826294], -10.313966834567054, -1.03244208189426),
    }
    network = EpinetNetworkConfig(feature_dim=32)
    for samples, (losses, epinet_sum, head_sum) in golden.items():
        train = EpinetTrainConfig(batch_size=64, epochs=2, index_samples=samples, seed=5)
        result = fit(h, y, network, train)
        np.testing.assert_allclose(result.loss_history, losses, rtol=1e-5)
        got = result.params.train
        assert float(got["train_epinet/x_in"]["w"].astype(np.float64).sum()) == pytest.approx(
            epinet_sum, rel=1e-4
        )
        assert float(got["mean_head"]["w"].astype(np.float64).sum()) == pytest.approx(
            head_sum, rel=1e-4
        )
        assert result.params.config == network and result.params.meta["prior_scale"] == 1.0


def rewrite_config(src, dst, config: dict):
    """Copy an .npz file with another `__config__`."""
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["__config__"] = np.asarray(json.dumps(config))
    np.savez(dst, **arrays)
    return dst


def test_old_parameter_files_load_with_the_papers_wiring(tmp_path):
    params = initial_params(SMALL, seed=4)
    good = atomic_write(tmp_path / "new.npz", encode_params(params))
    old_config = {k: v for k, v in SMALL.to_dict().items() if k != "shared_input"}
    old = load_params(rewrite_config(good, tmp_path / "old.npz", old_config))
    assert old.config == SMALL and not old.config.shared_input
    h = np.random.default_rng(0).normal(size=(7, 12)).astype(np.float32)
    np.testing.assert_array_equal(
        EpinetEstimator(old).score_features(h), EpinetEstimator(params).score_features(h)
    )
    # A file whose config claims the other wiring does not fit its parameters.
    flipped = {**SMALL.to_dict(), "shared_input": True}
    with pytest.raises(ParamsFileError, match=r"train parameter train_epinet/x_in/w has shape"):
        load_params(rewrite_config(good, tmp_path / "flipped.npz", flipped))


def test_reference_builder_loads_epinet_ref_params(reference, tmp_path):
    with pytest.raises(ArtifactError, match="epinet_ref_params"):
        EpinetEstimator.from_reference_outputs(EpinetRefConfig(), StageOutputs())
    with pytest.raises(ArtifactError, match=r"'epinet_mean' needs StageOutputs\.epinet_ref_params"):
        EpinetEstimator.from_reference_outputs(
            EpinetMeanConfig(), SimpleNamespace(epinet_ref_params=None)
        )
    path = atomic_write(tmp_path / "ref.npz", encode_params(reference["result"].params))
    outputs = SimpleNamespace(epinet_ref_params=path)
    ref = EpinetEstimator.from_reference_outputs(None, outputs)
    assert ref.name == "epinet_ref" and ref.config == EpinetRefConfig()
    assert ref.params.config.shared_input
    mean = EpinetEstimator.from_reference_outputs(EpinetMeanConfig(), outputs)
    assert mean.name == "epinet_mean" and mean.config.statistic == "mean"
    named = EpinetEstimator.from_reference_outputs(EpinetRefConfig(), outputs, name="custom")
    assert named.name == "custom"
    paper = EpinetEstimator.from_stage_outputs(None, StageOutputs(epinet_params=path))
    assert paper.name == "epinet"
