"""Risk estimator: data checks, the fit on a known answer, the epinet's spread, the parameter
file, and both methods built by name against a numpy forward."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from core.atomic import atomic_write
from estimators import (
    ArtifactError,
    EstimatorError,
    StageOutputs,
    StepContext,
    build_estimator,
    make_config,
)
from estimators.risk import (
    TARGETS,
    RiskConfig,
    RiskData,
    RiskEpinetEstimator,
    RiskNetworkConfig,
    RiskParamsFileError,
    RiskStageConfig,
    RiskTrainConfig,
    auroc,
    average_precision,
    draw_index_bank,
    encode_risk_params,
    fit_risk,
    initial_params,
    load_risk_params,
)
from estimators.risk.loss import bce_loss, classifier_loss, epinet_loss, positive_weights
from estimators.risk.network import RiskParams, classify, make_risk_network
from estimators.risk.train import holdout_metrics
from tests.estimators.helpers import TINY_NETWORK, fake_step_out

FEATURES = TINY_NETWORK.gru_hidden  # 32: the tiny policy's GRU size
NETWORK = RiskNetworkConfig(
    feature_dim=FEATURES, hiddens=(64, 64), epinet_hiddens=(16,), index_dim=4
)
# 200 episodes of 20 steps: every seed holds out 40 of them, so all fits share compiled shapes.
N, EPISODE_LEN = 4000, 20
SMALL = RiskNetworkConfig(feature_dim=12, hiddens=(8, 6), epinet_hiddens=(5, 4), index_dim=3)
TRAIN = RiskTrainConfig(batch_size=128, epochs=30, epinet_epochs=10, learning_rate=3e-3)


def manifold(rng: np.random.Generator, n: int, directions: np.ndarray) -> np.ndarray:
    """Features tanh(u @ A) on a 3-d manifold of the 32-d cube."""
    return np.tanh(rng.normal(size=(n, directions.shape[0])) @ directions).astype(np.float32)


@pytest.fixture(scope="module")
def synthetic():
    """A dataset with known answers: not_optimal = the intended action is not the argmax of a
    fixed linear map of the features; terminate = a projection above its 95% quantile; hazard =
    terminate or another projection above its 92% quantile."""
    rng = np.random.default_rng(0)
    directions = rng.normal(size=(3, FEATURES))
    h = manifold(rng, N, directions)
    best = np.argmax(h @ rng.normal(size=(FEATURES, 3)), axis=1)
    logits = (h @ rng.normal(size=(FEATURES, 3))).astype(np.float32)
    intended = np.where(rng.random(N) < 0.85, best, rng.integers(0, 3, N)).astype(np.int64)
    p1, p2 = h @ rng.normal(size=FEATURES), h @ rng.normal(size=FEATURES)
    terminate = p1 > np.quantile(p1, 0.95)
    hazard = terminate | (p2 > np.quantile(p2, 0.92))
    labels = np.stack([intended != best, terminate, hazard], axis=1)
    episodes = (np.arange(N) // EPISODE_LEN).astype(np.int64)
    data = RiskData(h, logits, intended, labels, episodes)
    return {"data": data, "dirs": directions, "result": fit_risk(data, NETWORK, TRAIN)}


def leaves(tree):
    return [(m, k, v) for m in sorted(tree) for k, v in sorted(tree[m].items())]


def assert_trees_equal(a, b):
    assert [(m, k) for m, k, _ in leaves(a)] == [(m, k) for m, k, _ in leaves(b)]
    for (m, k, x), (_, _, y) in zip(leaves(a), leaves(b), strict=True):
        assert x.dtype == y.dtype and np.array_equal(x, y), f"{m}/{k} differs"


# --- numpy reference forward --------------------------------------------------------------------


def relu(x):
    return np.maximum(x, 0.0)


def np_classifier(cfg: RiskNetworkConfig, p, f, logits, intended):
    """(logits [B, T], epinet input e [B, E]) written plainly."""
    shifted = logits - logits.max(axis=1, keepdims=True)
    log_softmax = shifted - np.log(np.exp(shifted).sum(axis=1, keepdims=True))
    x = np.concatenate([f, log_softmax, np.eye(cfg.n_actions)[intended]], axis=1)
    u = x
    for k in range(len(cfg.hiddens)):
        layer = p[f"classifier_torso/~/linear_{k}"]
        u = relu(u @ layer["w"] + layer["b"])
    out = u @ p["classifier_head"]["w"] + p["classifier_head"]["b"]
    return out, np.concatenate([x, u], axis=1)


def np_heads(p, name: str, e, z, hiddens, n_heads: int):
    """ENN's ProjectedMLP with T heads for one index z [D]: [B, T]."""
    ez = np.concatenate([e, np.broadcast_to(z, (e.shape[0], z.size))], axis=1)
    out = (
        ez @ np.concatenate([p[f"{name}/x_in"]["w"], p[f"{name}/z_in"]["w"]])
        + p[f"{name}/x_in"]["b"]
    )
    if not hiddens:
        return out.reshape(-1, n_heads, z.size) @ z
    for k in range(1, len(hiddens)):
        out = relu(out) @ p[f"{name}/linear_{k}"]["w"] + p[f"{name}/linear_{k}"]["b"]
    full = np.einsum("bl,ltd->btd", relu(out), p[name]["w_out"]) + p[name]["b_out"]
    return full @ z


def np_index_logits(cfg: RiskNetworkConfig, params, f, logits, intended, z):
    """logit(x, z) [M, B, T] for indices z [M, D]."""
    base, e = np_classifier(cfg, params.classifier, f, logits, intended)
    p = {**params.epinet, **params.prior}
    t = len(TARGETS)
    return np.stack(
        [
            base
            + np_heads(p, "train_epinet", e, zm, cfg.epinet_hiddens, t)
            + cfg.prior_scale * np_heads(p, "prior_epinet", e, zm, cfg.epinet_hiddens, t)
            for zm in z
        ]
    )


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def inputs(rng, b, cfg=NETWORK):
    f = rng.normal(size=(b, cfg.feature_dim)).astype(np.float32)
    logits = rng.normal(size=(b, cfg.n_actions)).astype(np.float32)
    return f, logits, rng.integers(0, cfg.n_actions, b).astype(np.int64)


# --- data ----------------------------------------------------------------------------------------


def test_risk_data_rejects_bad_shapes_dtypes_and_values(synthetic):
    d = synthetic["data"]
    good = (d.features, d.logits, d.intended, d.labels, d.episode_seed)

    def make(**changes):
        names = ("features", "logits", "intended", "labels", "episode_seed")
        return RiskData(**{**dict(zip(names, good, strict=True)), **changes})

    assert len(make()) == N and make().n_episodes == N // EPISODE_LEN
    cases = [
        ({"features": d.features.astype(np.float64)}, "features must be a float32"),
        ({"features": d.features.tolist()}, "features must be a float32 numpy array, got list"),
        ({"logits": d.logits[:, :, None]}, "logits must have 2 dimensions"),
        ({"intended": d.intended.astype(np.int32)}, "intended must be a int64"),
        ({"labels": d.labels.astype(np.int64)}, "labels must be a bool"),
        ({"labels": d.labels[:, :2]}, r"labels must have shape \(4000, 3\)"),
        ({"episode_seed": d.episode_seed[:10]}, "episode_seed must have 4000 rows"),
        ({"logits": d.logits[:-1]}, "logits must have 4000 rows"),
        ({"intended": np.full(N, 3, np.int64)}, r"intended actions must lie in \[0, 3\)"),
        ({"intended": np.full(N, -1, np.int64)}, r"intended actions must lie in \[0, 3\)"),
    ]
    bad_features = d.features.copy()
    bad_features[5, 2] = np.nan
    bad_logits = d.logits.copy()
    bad_logits[1, 0] = -np.inf
    cases += [({"features": bad_features}, "finite"), ({"logits": bad_logits}, "finite")]
    for changes, message in cases:
        with pytest.raises(EstimatorError, match=message):
            make(**changes)


def test_split_by_episode_keeps_episodes_whole_and_is_deterministic(synthetic):
    d = synthetic["data"]
    train, held = d.split_by_episode(0.2, seed=3)
    assert len(train) + len(held) == N and held.n_episodes == 40 and len(held) == 800
    assert not set(train.episode_seed) & set(held.episode_seed)
    again, _ = d.split_by_episode(0.2, seed=3)
    np.testing.assert_array_equal(train.episode_seed, again.episode_seed)
    np.testing.assert_array_equal(
        train.features, d.features[np.isin(d.episode_seed, train.episode_seed)]
    )
    other, _ = d.split_by_episode(0.2, seed=4)
    assert not np.array_equal(train.episode_seed, other.episode_seed)
    everything, nothing = d.split_by_episode(0.0)
    assert len(everything) == N and len(nothing) == 0
    tiny = d.subset(d.episode_seed < 2)
    assert tiny.split_by_episode(0.01)[1].n_episodes == 1  # at least one episode held out ...
    one = d.subset(d.episode_seed == 0)
    assert len(one.split_by_episode(0.9)[0]) == EPISODE_LEN  # ... and at least one kept
    with pytest.raises(EstimatorError, match=r"holdout must lie in \[0, 1\)"):
        d.split_by_episode(1.0)


def test_ranking_metrics_match_their_definitions():
    rng = np.random.default_rng(0)
    scores = rng.integers(0, 5, 300).astype(float)  # many ties
    labels = rng.random(300) < 0.3
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert auroc(scores, labels) == pytest.approx(pairs, abs=1e-12)
    # AP by hand: thresholds 0.9 (1 of 1 positive), 0.5 tied (2 rows, 1 positive), 0.1.
    s, y = np.array([0.9, 0.5, 0.5, 0.1]), np.array([True, False, True, False])
    assert average_precision(s, y) == pytest.approx(0.5 * 1.0 + 0.5 * (2 / 3))
    assert auroc(s, y) == pytest.approx((1 + 1 + 1 + 0.5) / 4)
    assert np.isnan(auroc(s, np.zeros(4, bool))) and np.isnan(
        average_precision(s, np.ones(4, bool))
    )


def risk_fit_ranking_before_issue_23(scores, labels) -> tuple[float, float]:
    """(AUROC, AP) as `estimators.risk.train` computed them before it used `estimators.ranking`."""
    labels, scores = np.asarray(labels, bool), np.asarray(scores, np.float64)
    n_pos = int(labels.sum())
    n_neg = labels.size - n_pos
    if n_pos == 0 or n_neg == 0:
        return float("nan"), float("nan")
    order = np.argsort(scores, kind="stable")  # average ranks, ties sharing their mean rank
    s = scores[order]
    starts = np.flatnonzero(np.r_[True, s[1:] != s[:-1]])
    ends = np.r_[starts[1:], s.size]
    ranks = np.empty(scores.size, np.float64)
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    auc = float((ranks[labels].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
    order = np.argsort(-scores, kind="stable")
    s, y = scores[order], labels[order]
    last = np.r_[s[1:] != s[:-1], True]
    tp = np.cumsum(y)[last]
    seen = np.flatnonzero(last) + 1
    return auc, float(np.sum(np.diff(np.r_[0, tp]) / n_pos * tp / seen))


def test_the_shared_ranking_gives_the_risk_fit_s_figures_of_before():
    rng = np.random.default_rng(1)
    for k in range(60):
        n = int(rng.integers(2, 2000))
        if k % 2:  # heavy ties
            scores = rng.integers(0, 8, n) / 8
        else:  # float32 sigmoid probabilities, as the fit's
            scores = np.asarray(jax.nn.sigmoid(rng.normal(size=n).astype(np.float32)), np.float64)
        labels = rng.random(n) < rng.uniform(0.05, 0.95)
        old_auc, old_ap = risk_fit_ranking_before_issue_23(scores, labels)
        np.testing.assert_equal(auroc(scores, labels), old_auc)  # the same, bit for bit
        # AP adds the same terms in another order: equal but for the last bits.
        assert average_precision(scores, labels) == pytest.approx(old_ap, rel=1e-14, nan_ok=True)


def test_held_out_figures_of_nan_probabilities_are_nan():
    params = initial_params(SMALL, seed=0)
    broken = RiskParams(
        SMALL,
        jax.tree.map(lambda w: np.full_like(w, np.nan), params.classifier),
        params.epinet,
        params.prior,
    )
    rng = np.random.default_rng(0)
    data = RiskData(
        rng.normal(size=(8, 12)).astype(np.float32),
        np.zeros((8, 3), np.float32),
        np.zeros(8, np.int64),
        rng.random((8, len(TARGETS))) < 0.5,
        np.arange(8, dtype=np.int64),
    )
    figures = holdout_metrics(broken, data)
    assert figures and all(np.isnan(v) for v in figures.values())


def test_losses_weight_positives_stop_the_prior_and_check_shapes():
    labels = np.zeros((1000, 3), bool)
    labels[:5, 0] = True  # 0.5%: n_neg / n_pos = 199, capped at 50
    labels[:200, 1] = True  # 20%: 4
    np.testing.assert_array_equal(positive_weights(labels), np.array([50, 4, 1], np.float32))
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(2, 4, 3))
    y = rng.random((4, 3)) < 0.5
    w = np.array([3.0, 1.0, 0.5])
    by_hand = np.where(y, w * np.log1p(np.exp(-logits)), np.log1p(np.exp(logits))).mean()
    got = bce_loss(jnp.asarray(logits, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(w))
    assert float(got) == pytest.approx(by_hand, rel=1e-5)

    cfg = SMALL
    net = make_risk_network(cfg)
    params = initial_params(cfg, seed=1)
    f, lg, a = inputs(rng, 6, cfg)
    base = classify(net, params.classifier, f, lg, a)
    y6, pw = jnp.asarray(rng.random((6, 3)) < 0.3, jnp.float32), jnp.ones(3)
    z = jnp.asarray(rng.normal(size=(2, 1, cfg.index_dim)), jnp.float32)
    loss = epinet_loss(net)
    grads = jax.grad(loss, argnums=(0, 1))(
        params.epinet, params.prior, base.logits, base.epinet_input, y6, pw, z
    )
    assert all(not np.any(g) for g in jax.tree.leaves(grads[1]))  # the prior is stopped
    assert all(np.any(g) for g in jax.tree.leaves(grads[0]))
    e = base.epinet_input
    with pytest.raises(ValueError, match=r"epinet input e must have shape \(6, 24\)"):
        loss(params.epinet, params.prior, base.logits, e[:, :-1], y6, pw, z)
    with pytest.raises(ValueError, match=r"indices z must have shape \(\*, 1, 3\)"):
        loss(params.epinet, params.prior, base.logits, e, y6, pw, z[:, :, :2])
    with pytest.raises(ValueError, match=r"indices z must have shape \(\*, 6, 3\)"):
        loss(params.epinet, params.prior, base.logits, e, y6, pw, jnp.zeros((2, 4, 3)))
    per_example = jnp.repeat(z, 6, axis=1)  # [S, B, D]: the same indices, another code path
    assert float(loss(params.epinet, params.prior, base.logits, e, y6, pw, per_example)) == (
        pytest.approx(float(loss(params.epinet, params.prior, base.logits, e, y6, pw, z)), 1e-5)
    )
    with pytest.raises(ValueError, match=r"pos_weight must have shape \(3,\)"):
        loss(params.epinet, params.prior, base.logits, e, y6, jnp.ones(2), z)
    with pytest.raises(ValueError, match=r"intended must have shape \(6,\)"):
        classifier_loss(net)(params.classifier, f, lg, a[:, None], y6, pw)


# --- configs -------------------------------------------------------------------------------------


def test_configs_validate():
    assert RiskConfig().target == "not_optimal" and RiskConfig().n_index_samples == 32
    assert make_config("risk", {"target": "hazard"}).target == "hazard"
    with pytest.raises(EstimatorError, match="target: Input should be 'not_optimal'"):
        make_config("risk", {"target": "lava"})
    with pytest.raises(EstimatorError, match="n_index_samples"):
        make_config("risk_epinet", {"n_index_samples": 1})
    stage = RiskStageConfig.from_dict({"network": {"feature_dim": 32}, "epochs": 3})
    assert stage.network == RiskNetworkConfig(feature_dim=32) and stage.hazard_k == 5
    assert stage.fit_config() == RiskTrainConfig(epochs=3)
    for bad, message in (
        ({"query_prob": 1.0}, "query_prob"),
        ({"data_steps": 100}, "data_steps"),
        ({"hazard_k": 0}, "hazard_k"),
        ({"network": {"hiddens": []}}, "hiddens"),
        ({"network": {"epinet_hiddens": [0]}}, "layer sizes"),
        ({"holdout": 1.0}, "holdout"),
    ):
        with pytest.raises(EstimatorError, match=message):
            RiskStageConfig.from_dict(bad)


# --- the fit -------------------------------------------------------------------------------------


def test_the_classifier_and_epinet_rank_held_out_mistakes(synthetic):
    result = synthetic["result"]
    print({k: round(v, 4) for k, v in result.holdout.items()})
    for target in TARGETS:
        for suffix in ("", "_epinet"):
            assert result.holdout[f"auroc_{target}{suffix}"] > 0.95, (target, suffix)
            # A ranking above chance in precision too (the base rates are 5% to 14%).
            assert result.holdout[f"auprc_{target}{suffix}"] > 0.6, (target, suffix)
    assert len(result.holdout) == 4 * len(TARGETS)
    classifier, epinet = result.loss_history["classifier"], result.loss_history["epinet"]
    assert classifier.shape == (TRAIN.epochs,) and epinet.shape == (TRAIN.epinet_epochs,)
    assert classifier[-3:].mean() < 0.3 * classifier[:3].mean()
    assert epinet[-1] < 0.7 * epinet[0]
    meta = result.params.meta
    assert meta["n_train"] == 3200 and meta["n_holdout"] == 800 and meta["targets"] == list(TARGETS)
    pos_rate = synthetic["data"].labels.mean(axis=0)
    np.testing.assert_allclose(meta["pos_weight"], (1 - pos_rate) / pos_rate, rtol=0.15)
    json.dumps(meta)  # the parameter file stores it as JSON


def test_prior_stays_bit_identical_and_phase_two_leaves_the_classifier(synthetic):
    data, params = synthetic["data"], synthetic["result"].params
    init = initial_params(NETWORK, TRAIN.seed)
    assert_trees_equal(params.prior, init.prior)
    for part, start in ((params.classifier, init.classifier), (params.epinet, init.epinet)):
        for (m, k, got), (_, _, want) in zip(leaves(part), leaves(start), strict=True):
            assert not np.array_equal(got, want), f"{m}/{k} did not train"
    classifier_only = fit_risk(data, NETWORK, TRAIN.replace(epinet_epochs=0))
    assert_trees_equal(classifier_only.params.classifier, params.classifier)
    assert_trees_equal(classifier_only.params.epinet, init.epinet)
    assert classifier_only.loss_history["epinet"].shape == (0,)


def test_the_epinet_spread_is_larger_far_from_the_data(synthetic):
    data, result = synthetic["data"], synthetic["result"]
    rng = np.random.default_rng(1)
    cfg = RiskConfig(n_index_samples=32, index_bank_size=1)
    rows = slice(0, 512)
    inputs = (data.logits[rows], data.intended[rows])

    def spread(params, features):
        """Per target, the mean over rows of the std over indices of the probability."""
        out = RiskEpinetEstimator(params, cfg).index_logits(features, *inputs)
        return sigmoid(out.astype(np.float64)).std(axis=0).mean(axis=0)

    trained = result.params
    on_data = spread(trained, data.features[rows])
    other = manifold(rng, 512, rng.normal(size=(3, FEATURES)))  # another manifold
    cube = rng.uniform(-1, 1, size=(512, FEATURES)).astype(np.float32)  # anywhere in the cube
    print(
        f"spread on the data {on_data}, another manifold {spread(trained, other)}, "
        f"the cube {spread(trained, cube)}"
    )
    for far in (other, cube):
        assert (spread(trained, far) > 1.5 * on_data).all()
    # Training made the difference: untrained, the spread is as large on the data as off it.
    untrained = initial_params(NETWORK, TRAIN.seed)
    assert (spread(untrained, cube) < 1.2 * spread(untrained, data.features[rows])).all()


def test_fit_is_deterministic_per_seed(synthetic):
    data = synthetic["data"]
    short = TRAIN.replace(epochs=2, epinet_epochs=2)
    a, b = fit_risk(data, NETWORK, short), fit_risk(data, NETWORK, short)
    for part in ("classifier", "epinet", "prior"):
        assert_trees_equal(getattr(a.params, part), getattr(b.params, part))
    for phase in ("classifier", "epinet"):
        np.testing.assert_array_equal(a.loss_history[phase], b.loss_history[phase])
    assert a.holdout == b.holdout
    c = fit_risk(data, NETWORK, short.replace(seed=1))
    key = "classifier_torso/~/linear_0"
    assert not np.array_equal(a.params.classifier[key]["w"], c.params.classifier[key]["w"])
    assert a.holdout != c.holdout  # another split of the episodes


def test_fit_rejects_data_that_does_not_fit_the_network(synthetic):
    data = synthetic["data"]
    with pytest.raises(EstimatorError, match=r"features must have shape \(N, 16\)"):
        fit_risk(data, NETWORK.replace(feature_dim=16), TRAIN)
    with pytest.raises(EstimatorError, match=r"logits must have shape \(N, 4\)"):
        fit_risk(data, NETWORK.replace(n_actions=4), TRAIN)
    with pytest.raises(EstimatorError, match="need at least batch_size=128 training examples"):
        fit_risk(data.subset(np.arange(100)), NETWORK, TRAIN)
    with pytest.raises(EstimatorError, match="data must be a RiskData"):
        fit_risk(data.features, NETWORK, TRAIN)


# --- parameter file ------------------------------------------------------------------------------


def rewrite(src, dst, **changes):
    """Copy an .npz file, replacing some entries."""
    with np.load(src) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update({k: np.asarray(v) for k, v in changes.items()})
    np.savez(dst, **arrays)
    return dst


def test_parameters_round_trip(tmp_path):
    params = initial_params(SMALL, seed=4).with_meta(note="x", n=3)
    path = atomic_write(tmp_path / "sub" / "risk.npz", encode_risk_params(params))
    loaded = load_risk_params(path)
    assert loaded.config == SMALL and loaded.meta == {"note": "x", "n": 3}
    for part in ("classifier", "epinet", "prior"):
        assert_trees_equal(getattr(params, part), getattr(loaded, part))
    with np.load(path) as data:
        assert "prior|prior_epinet/x_in|w" in data.files and data["__format__"] == "hilq-risk"


def test_loading_a_mismatched_file_names_it(tmp_path):
    good = atomic_write(tmp_path / "good.npz", encode_risk_params(initial_params(SMALL)))
    with pytest.raises(RiskParamsFileError, match=r"risk parameter file not found: .*missing"):
        load_risk_params(tmp_path / "missing.npz")
    assert issubclass(RiskParamsFileError, ArtifactError)
    bad = rewrite(good, tmp_path / "other.npz", __format__="hilq-epinet")
    with pytest.raises(RiskParamsFileError, match=r"other\.npz is not a risk parameter file"):
        load_risk_params(bad)
    bad = rewrite(good, tmp_path / "v2.npz", __version__=np.int64(2))
    with pytest.raises(RiskParamsFileError, match=r"v2\.npz has format version 2; .* version 1"):
        load_risk_params(bad)
    wider = json.dumps({**SMALL.to_dict(), "hiddens": [8, 7]})
    bad = rewrite(good, tmp_path / "shape.npz", __config__=wider)
    with pytest.raises(
        RiskParamsFileError,
        match=r"shape\.npz: classifier parameter classifier_head/w has shape \(6, 3\), "
        r"its config implies \(7, 3\)",
    ):
        load_risk_params(bad)
    shallower = json.dumps({**SMALL.to_dict(), "epinet_hiddens": [5]})
    bad = rewrite(good, tmp_path / "names.npz", __config__=shallower)
    with pytest.raises(RiskParamsFileError, match=r"names\.npz: epinet parameters do not match"):
        load_risk_params(bad)
    bad = rewrite(good, tmp_path / "extra.npz", **{"other|m|w": np.zeros(2, np.float32)})
    with pytest.raises(RiskParamsFileError, match=r"extra\.npz holds an unexpected entry"):
        load_risk_params(bad)


# --- the estimators ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def risk_file(tmp_path_factory):
    """An untrained parameter file for 32-d features (random functions are enough here)."""
    params = initial_params(NETWORK.replace(epinet_hiddens=(16, 8)), seed=5)
    path = tmp_path_factory.mktemp("risk") / "risk.npz"
    return params, atomic_write(path, encode_risk_params(params))


def test_risk_scores_the_classifier_probability_of_its_target(risk_file):
    params, path = risk_file
    est = build_estimator("risk", {"target": "terminate"}, StageOutputs(risk_params=str(path)))
    assert est.name == "risk"
    f, logits, intended = inputs(np.random.default_rng(0), 6)
    ctx_seeds = np.arange(6, dtype=np.int64)
    ctx = StepContext(ctx_seeds, np.zeros(6, np.int64), intended)
    est.reset(6)
    scores = est.score(np.zeros((6, 5, 5, 3), np.uint8), fake_step_out(logits, f), ctx)
    assert scores.shape == (6,) and scores.dtype == np.float64
    assert ((scores >= 0) & (scores <= 1)).all()
    base, _ = np_classifier(params.config, params.classifier, f.astype(float), logits, intended)
    expected = sigmoid(base[:, TARGETS.index("terminate")])
    np.testing.assert_allclose(scores, expected, rtol=1e-5)
    # The intended action matters (it is an input), and another target is another column.
    flipped = StepContext(ctx_seeds, ctx.t, (intended + 1) % 3)
    assert not np.allclose(
        est.score(np.zeros((6, 5, 5, 3), np.uint8), fake_step_out(logits, f), flipped), scores
    )
    hazard = build_estimator("risk", {"target": "hazard"}, StageOutputs(risk_params=path))
    hazard.reset(6)
    np.testing.assert_allclose(
        hazard.score(np.zeros((6, 5, 5, 3), np.uint8), fake_step_out(logits, f), ctx),
        sigmoid(base[:, TARGETS.index("hazard")]),
        rtol=1e-5,
    )


def test_risk_epinet_is_the_mean_over_the_step_index_set_and_ignores_batching(risk_file):
    params, path = risk_file
    config = {"target": "not_optimal", "n_index_samples": 5, "index_bank_size": 7, "seed": 3}
    est = build_estimator("risk_epinet", config, StageOutputs(risk_params=path))
    assert est.name == "risk_epinet"
    rng = np.random.default_rng(1)
    b = 9
    f, logits, intended = inputs(rng, b)
    ctx = StepContext(rng.integers(0, 1000, b), rng.integers(0, 50, b), intended)
    obs = np.zeros((b, 5, 5, 3), np.uint8)
    est.reset(b)
    scores = est.score(obs, fake_step_out(logits, f), ctx)
    assert scores.shape == (b,) and scores.dtype == np.float64
    assert ((scores >= 0) & (scores <= 1)).all()
    bank = draw_index_bank(RiskConfig(**config), params.config.index_dim)
    sets = est.index_sets(ctx)
    assert len(set(sets)) > 1  # the rows use different index sets of the bank
    for row in range(b):
        out = np_index_logits(
            params.config,
            params,
            f[row : row + 1].astype(float),
            logits[row : row + 1],
            intended[row : row + 1],
            bank[sets[row]].astype(float),
        )
        assert scores[row] == pytest.approx(sigmoid(out[:, 0, 0]).mean(), rel=1e-5)
    # The same contexts in another order, and in smaller batches: the same per-row scores.
    order = rng.permutation(b)
    shuffled = StepContext(ctx.episode_seed[order], ctx.t[order], ctx.intended[order])
    est.reset(b)
    again = est.score(obs, fake_step_out(logits[order], f[order]), shuffled)
    np.testing.assert_allclose(again, scores[order], rtol=1e-6)
    small = build_estimator("risk_epinet", config, StageOutputs(risk_params=path))
    small.reset(2)
    for start in range(0, b - 1, 2):
        rows = slice(start, start + 2)
        part = StepContext(ctx.episode_seed[rows], ctx.t[rows], ctx.intended[rows])
        got = small.score(obs[:2], fake_step_out(logits[rows], f[rows]), part)
        np.testing.assert_allclose(got, scores[rows], rtol=1e-6)


def test_a_shared_index_set_matches_the_numpy_forward():
    cfg = RiskNetworkConfig(
        feature_dim=12, hiddens=(8,), epinet_hiddens=(), index_dim=3, prior_scale=2.5
    )
    params = initial_params(cfg, seed=2)
    est = RiskEpinetEstimator(params, RiskConfig(n_index_samples=4, index_bank_size=1))
    f, logits, intended = inputs(np.random.default_rng(2), 5, cfg)
    bank = draw_index_bank(est.config, cfg.index_dim)
    expected = np_index_logits(
        cfg, params, f.astype(float), logits, intended, bank[0].astype(float)
    )
    np.testing.assert_allclose(
        est.index_logits(f, logits, intended), expected, rtol=1e-4, atol=1e-5
    )


def test_missing_or_mismatched_inputs_are_clear(risk_file):
    _, path = risk_file
    for name in ("risk", "risk_epinet"):
        with pytest.raises(ArtifactError, match="risk_params"):
            build_estimator(name, None, StageOutputs())
        with pytest.raises(ArtifactError, match="risk_params"):
            type(build_estimator(name, None, StageOutputs(risk_params=path))).from_stage_outputs(
                None, StageOutputs()
            )
        est = build_estimator(name, None, StageOutputs(risk_params=path))
        est.reset(2)
        obs = np.zeros((2, 5, 5, 3), np.uint8)
        ctx = StepContext(np.arange(2), np.zeros(2, np.int64), np.zeros(2, np.int64))
        with pytest.raises(EstimatorError, match=r"step_out.features must have shape \(2, 32\)"):
            est.score(obs, fake_step_out(np.zeros((2, 3)), np.zeros((2, 8))), ctx)
        with pytest.raises(EstimatorError, match=r"logits must have shape \(B, 3\)"):
            est.score(obs, fake_step_out(np.zeros((2, 4)), np.zeros((2, 32))), ctx)
        bad = StepContext(ctx.episode_seed, ctx.t, np.array([0, 3]))
        with pytest.raises(EstimatorError, match=r"intended actions must lie in \[0, 3\)"):
            est.score(obs, fake_step_out(np.zeros((2, 3)), np.zeros((2, 32))), bad)
    assert (
        StageOutputs(risk_params="a.npz", epinet_ref_params="b.npz").epinet_ref_params.name
        == "b.npz"
    )
