"""Fit the risk network: the classifier, then the epinet on top of it, and offline ranking.

The episodes are split first (`RiskTrainConfig.holdout` of them held out whole). Phase 1 fits
the classifier with AdamW on the positive-weighted BCE (`pos_weight` from the training labels).
Phase 2 freezes it, computes (classifier logits, epinet input) once per training example, and
fits the trainable epinet on the BCE of logit(x, z) with `index_samples` indices per batch,
shared by the batch; the prior's parameters are passed through unchanged, so they stay
bit-identical. Each epoch of either phase is one jitted `lax.scan` over a fresh permutation in
`N // batch_size` full batches. Keys derive from `jax.random.PRNGKey(seed)`, so a fit is
deterministic per seed. The held-out episodes give each target's AUROC and average precision.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np
import optax

from estimators.base import EstimatorError
from estimators.ranking import ranking_metrics
from estimators.risk.config import RiskNetworkConfig, RiskTrainConfig
from estimators.risk.data import RiskData
from estimators.risk.loss import classifier_loss, epinet_loss, positive_weights
from estimators.risk.network import (
    RiskParams,
    classify,
    epinet_logits,
    initial_params,
    make_risk_network,
)

EVAL_INDEX_SAMPLES = 32  # indices averaged for the epinet variant's held-out probabilities
PHASES = ("classifier", "epinet")


@dataclass(frozen=True, eq=False)
class RiskFitResult:
    """The fitted parameters, the mean loss per epoch of each phase, the held-out ranking
    metrics and the wall time."""

    params: RiskParams
    loss_history: dict[str, np.ndarray]  # per phase: float64 [epochs]
    holdout: dict[str, float]  # "auroc_<target>[_epinet]", "auprc_..."; NaN: one class or NaN p
    wall_s: float


def _optimizer(learning_rate: float, weight_decay: float) -> optax.GradientTransformation:
    """AdamW, the same for both phases."""
    return optax.adamw(learning_rate, weight_decay=weight_decay)


def _batches(key: jax.Array, n: int, batch_size: int, n_batches: int) -> jax.Array:
    """int [n_batches, batch_size]: a fresh permutation's first full batches."""
    order = jax.random.permutation(key, n)[: n_batches * batch_size]
    return order.reshape(n_batches, batch_size)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4))
def _classifier_epoch(
    config: RiskNetworkConfig,
    learning_rate: float,
    weight_decay: float,
    batch_size: int,
    n_batches: int,
    params: hk.Params,
    opt_state: optax.OptState,
    data: tuple[jax.Array, jax.Array, jax.Array, jax.Array],
    pos_weight: jax.Array,
    key: jax.Array,
):
    """One pass of the classifier over a fresh permutation: (params, opt_state, mean loss)."""
    loss_fn = classifier_loss(make_risk_network(config))
    optimizer = _optimizer(learning_rate, weight_decay)
    features, logits, intended, labels = data

    def sgd_step(carry, idx):
        """One AdamW step on one batch."""
        params, opt_state = carry
        batch = (features[idx], logits[idx], intended[idx], labels[idx])
        loss, grads = jax.value_and_grad(loss_fn)(params, *batch, pos_weight)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    order = _batches(key, features.shape[0], batch_size, n_batches)
    (params, opt_state), losses = jax.lax.scan(sgd_step, (params, opt_state), order)
    return params, opt_state, jnp.mean(losses)


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _epinet_epoch(
    config: RiskNetworkConfig,
    learning_rate: float,
    weight_decay: float,
    batch_size: int,
    index_samples: int,
    n_batches: int,
    params: hk.Params,
    opt_state: optax.OptState,
    prior: hk.Params,
    data: tuple[jax.Array, jax.Array, jax.Array],
    pos_weight: jax.Array,
    key: jax.Array,
):
    """One pass of the epinet over a fresh permutation: (params, opt_state, mean loss)."""
    loss_fn = epinet_loss(make_risk_network(config))
    optimizer = _optimizer(learning_rate, weight_decay)
    base, e, labels = data
    perm_key, z_key = jax.random.split(key)

    def sgd_step(carry, xs):
        """One AdamW step on one batch, with fresh indices shared by the batch."""
        params, opt_state = carry
        idx, step_key = xs
        z = jax.random.normal(step_key, (index_samples, 1, config.index_dim))
        loss, grads = jax.value_and_grad(loss_fn)(
            params, prior, base[idx], e[idx], labels[idx], pos_weight, z
        )
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), loss

    order = _batches(perm_key, base.shape[0], batch_size, n_batches)
    keys = jax.random.split(z_key, n_batches)
    (params, opt_state), losses = jax.lax.scan(sgd_step, (params, opt_state), (order, keys))
    return params, opt_state, jnp.mean(losses)


@functools.partial(jax.jit, static_argnums=0)
def _classify(config, classifier, features, logits, intended):
    """(classifier logits [N, T], epinet input [N, E]) of a whole dataset."""
    return classify(make_risk_network(config), classifier, features, logits, intended)


@functools.partial(jax.jit, static_argnums=0)
def _probabilities(config, params, features, logits, intended, z):
    """(classifier probabilities [N, T], epinet probabilities averaged over z [M, 1, D])."""
    net = make_risk_network(config)
    classifier, epinet, prior = params
    base = classify(net, classifier, features, logits, intended)
    out = epinet_logits(net, epinet, prior, base.logits, base.epinet_input, z)
    return jax.nn.sigmoid(base.logits), jnp.mean(jax.nn.sigmoid(out), axis=0)


def holdout_metrics(params: RiskParams, data: RiskData, seed: int = 0) -> dict[str, float]:
    """Per target, AUROC and average precision on `data` of the classifier's probability and
    of the epinet variant's mean probability over 32 seeded indices."""
    keys = [
        f"{metric}_{target}{suffix}"
        for target in params.config.targets
        for suffix in ("", "_epinet")
        for metric in ("auroc", "auprc")
    ]
    if len(data) == 0:
        return dict.fromkeys(keys, float("nan"))
    cfg = params.config
    _check_fits(data, cfg)
    z = jax.random.normal(jax.random.PRNGKey(seed), (EVAL_INDEX_SAMPLES, 1, cfg.index_dim))
    parts = (params.classifier, params.epinet, params.prior)
    inputs = (data.features, data.logits, data.intended.astype(np.int32))
    probs = [np.asarray(p, np.float64) for p in _probabilities(cfg, parts, *inputs, z)]
    out: dict[str, float] = {}
    for t, target in enumerate(cfg.targets):
        for suffix, p in zip(("", "_epinet"), probs, strict=True):
            scores, labels = p[:, t], data.labels[:, t]
            # The ranking rejects NaN scores: a diverged fit's probabilities get no figures.
            nan = np.isnan(scores).any()
            auc, ap = (np.nan, np.nan) if nan else ranking_metrics(scores, labels)
            out[f"auroc_{target}{suffix}"], out[f"auprc_{target}{suffix}"] = auc, ap
    return {k: out[k] for k in keys}


def _check_fits(data: RiskData, config: RiskNetworkConfig) -> None:
    """Raise unless the data's feature and action sizes are the network's."""
    if data.features.shape[1] != config.feature_dim:
        raise EstimatorError(
            f"features must have shape (N, {config.feature_dim}) (the network's feature_dim), "
            f"got {data.features.shape}"
        )
    if data.targets != config.targets:
        raise EstimatorError(
            f"the data's targets {data.targets} are not the network's {config.targets}"
        )
    if data.logits.shape[1] != config.n_actions:
        raise EstimatorError(
            f"logits must have shape (N, {config.n_actions}) (the network's n_actions), "
            f"got {data.logits.shape}"
        )


def _train(
    network: RiskNetworkConfig,
    tc: RiskTrainConfig,
    init: tuple[hk.Params, hk.Params, hk.Params],
    arrays: tuple[jax.Array, jax.Array, jax.Array, jax.Array],
    pos_weight: jax.Array,
    record: Callable[[str, int, jax.Array], None],
) -> tuple[hk.Params, hk.Params]:
    """Both phases from `init` (classifier, epinet, prior): the fitted (classifier, epinet)."""
    classifier, epinet, prior = init
    n = arrays[0].shape[0]
    root = jax.random.PRNGKey(tc.seed)
    # Only what the compiled epochs depend on is static: another epoch count reuses them, and
    # so does another seed whose split keeps the training set's size.
    optim = (float(tc.learning_rate), float(tc.weight_decay))
    n_batches = n // tc.batch_size
    opt_state = _optimizer(*optim).init(classifier)
    static = (network, *optim, tc.batch_size, n_batches)
    phase_key = jax.random.fold_in(root, 0)
    for epoch in range(tc.epochs):
        key = jax.random.fold_in(phase_key, epoch)
        classifier, opt_state, loss = _classifier_epoch(
            *static, classifier, opt_state, arrays, pos_weight, key
        )
        record("classifier", epoch, loss)
    if tc.epinet_epochs:
        base = _classify(network, classifier, *arrays[:3])
        epinet_data = (base.logits, base.epinet_input, arrays[3])
        opt_state = _optimizer(*optim).init(epinet)
        static = (network, *optim, tc.batch_size, tc.index_samples, n_batches)
        phase_key = jax.random.fold_in(root, 1)
        for epoch in range(tc.epinet_epochs):
            key = jax.random.fold_in(phase_key, epoch)
            epinet, opt_state, loss = _epinet_epoch(
                *static, epinet, opt_state, prior, epinet_data, pos_weight, key
            )
            record("epinet", epoch, loss)
    return classifier, epinet


def fit_risk(
    data: RiskData,
    network: RiskNetworkConfig,
    train: RiskTrainConfig | None = None,
    *,
    on_epoch: Callable[[str, int, float], None] | None = None,
) -> RiskFitResult:
    """Fit the risk network to `data` (see the module docstring).

    `on_epoch(phase, epoch, mean_loss)` is called after every epoch of either phase
    (`"classifier"`, `"epinet"`).
    """
    tc = train or RiskTrainConfig()
    if not isinstance(data, RiskData):
        raise EstimatorError(f"data must be a RiskData, got {type(data).__name__}")
    _check_fits(data, network)
    start = time.perf_counter()
    fit_data, held = data.split_by_episode(tc.holdout, tc.seed)
    n = len(fit_data)
    if n < tc.batch_size:
        raise EstimatorError(
            f"need at least batch_size={tc.batch_size} training examples after holding out "
            f"{len(held)} steps, got {n}"
        )
    pos_weight = positive_weights(fit_data.labels)
    init = initial_params(network, tc.seed)
    classifier, epinet, prior = jax.tree.map(
        jnp.asarray, (init.classifier, init.epinet, init.prior)
    )
    arrays = (
        jnp.asarray(fit_data.features),
        jnp.asarray(fit_data.logits),
        jnp.asarray(fit_data.intended.astype(np.int32)),
        jnp.asarray(fit_data.labels.astype(np.float32)),
    )
    epochs = dict(zip(PHASES, (tc.epochs, tc.epinet_epochs), strict=True))
    history = {phase: np.empty(count, np.float64) for phase, count in epochs.items()}

    def record(phase: str, epoch: int, loss: jax.Array) -> None:
        """Keep an epoch's mean loss; a non-finite one stops the fit."""
        history[phase][epoch] = float(loss)
        if not np.isfinite(history[phase][epoch]):
            raise EstimatorError(f"risk {phase} loss became non-finite at epoch {epoch}")
        if on_epoch is not None:
            on_epoch(phase, epoch, history[phase][epoch])

    classifier, epinet = _train(
        network, tc, (classifier, epinet, prior), arrays, pos_weight, record
    )
    params = RiskParams(network, *(_to_numpy(p) for p in (classifier, epinet, prior)))
    holdout = holdout_metrics(params, held, tc.seed)
    params = params.with_meta(
        train_config=tc.to_dict(),
        targets=list(network.targets),
        n_examples=len(data),
        n_train=n,
        n_holdout=len(held),
        n_holdout_episodes=held.n_episodes,
        pos_weight=[float(w) for w in pos_weight],
        final_loss={phase: float(h[-1]) if h.size else None for phase, h in history.items()},
        holdout={k: None if np.isnan(v) else v for k, v in holdout.items()},
    )
    return RiskFitResult(params, history, holdout, wall_s=time.perf_counter() - start)


def _to_numpy(params: hk.Params) -> hk.Params:
    """A plain nested dict of numpy arrays (host copies)."""
    return {m: {k: np.asarray(v) for k, v in d.items()} for m, d in params.items()}
