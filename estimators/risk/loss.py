"""The risk network's losses: positive-weighted sigmoid cross-entropy, one column per target."""

from __future__ import annotations

from collections.abc import Callable

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np
import optax

from estimators.epinet.loss import check_shape
from estimators.risk.network import RiskNetwork, classify, epinet_input_dim, epinet_logits

MAX_POS_WEIGHT = 50.0  # caps the weight of a very rare target's positives

ClassifierLoss = Callable[
    [hk.Params, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array
]
EpinetLoss = Callable[
    [hk.Params, hk.Params, jax.Array, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array
]


def positive_weights(labels: np.ndarray) -> np.ndarray:
    """float32 [T]: min(n_neg / n_pos, 50) per target column of bool labels [N, T].

    A column with a single class in `labels` has nothing to balance and gets 1.
    """
    n_pos = labels.sum(axis=0)
    n_neg = labels.shape[0] - n_pos
    ratio = np.divide(n_neg, n_pos, out=np.ones(labels.shape[1]), where=(n_pos > 0) & (n_neg > 0))
    return np.minimum(ratio, MAX_POS_WEIGHT).astype(np.float32)


def bce_loss(logits: jax.Array, labels: jax.Array, pos_weight: jax.Array) -> jax.Array:
    """Mean over all entries of the sigmoid cross-entropy of logits [..., B, T] against labels
    [B, T] in {0, 1}, each positive weighted by its target's `pos_weight` [T]."""
    n_targets = labels.shape[-1]
    check_shape("labels", labels, (None, n_targets))
    check_shape("pos_weight", pos_weight, (n_targets,))
    check_shape("logits", logits, (*[None] * (logits.ndim - 2), labels.shape[0], n_targets))
    weights = jnp.where(labels > 0.5, pos_weight, 1.0)
    return jnp.mean(weights * optax.sigmoid_binary_cross_entropy(logits, labels))


def classifier_loss(net: RiskNetwork) -> ClassifierLoss:
    """loss(classifier, features [B, F], logits [B, A], intended [B], labels [B, T],
    pos_weight [T]): the classifier's weighted BCE."""
    cfg = net.config

    def loss_fn(
        classifier: hk.Params,
        features: jax.Array,
        logits: jax.Array,
        intended: jax.Array,
        labels: jax.Array,
        pos_weight: jax.Array,
    ) -> jax.Array:
        """The scalar loss."""
        batch = features.shape[0]
        check_shape("features", features, (batch, cfg.feature_dim))
        check_shape("logits", logits, (batch, cfg.n_actions))
        check_shape("intended", intended, (batch,))
        check_shape("labels", labels, (batch, len(cfg.targets)))
        out = classify(net, classifier, features, logits, intended).logits
        return bce_loss(out, labels, pos_weight)

    return loss_fn


def epinet_loss(net: RiskNetwork) -> EpinetLoss:
    """loss(epinet, prior, base_logits [B, T], e [B, E], labels [B, T], pos_weight [T],
    z [S, B | 1, D]): the weighted BCE of logit(x, z), averaged over the S indices."""
    cfg = net.config

    def loss_fn(
        epinet: hk.Params,
        prior: hk.Params,
        base_logits: jax.Array,
        e: jax.Array,
        labels: jax.Array,
        pos_weight: jax.Array,
        z: jax.Array,
    ) -> jax.Array:
        """The scalar loss; only `epinet` receives gradients (the classifier's part is an
        input, the prior is stopped)."""
        batch = e.shape[0]
        check_shape("base logits", base_logits, (batch, len(cfg.targets)))
        check_shape("epinet input e", e, (batch, epinet_input_dim(cfg)))
        check_shape("labels", labels, (batch, len(cfg.targets)))
        shared = z.ndim == 3 and z.shape[1] == 1
        check_shape("indices z", z, (None, 1 if shared else batch, cfg.index_dim))
        out = epinet_logits(net, epinet, prior, base_logits, e, z)
        check_shape("epinet logits", out, (z.shape[0], batch, len(cfg.targets)))
        return bce_loss(out, labels, pos_weight)

    return loss_fn
