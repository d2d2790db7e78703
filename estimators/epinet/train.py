"""Fit the epinet: MSE regression with Adam, one jitted `lax.scan` per epoch, seeded keys.

Each step draws `index_samples` indices z and averages the loss over them: by default (the
paper's fit) independent indices per example, z [S, B, D], so that every example sees fresh
ones; with `index_sharing="per_batch"` (ENN's reference training) S indices shared by the
batch, z [S, 1, D], so that each index is fitted as one function over the batch, as an
ensemble member would be. With `prior_scale_mode="match_target"` the prior's scale is chosen
before training so that the scaled prior's output std equals the targets' std (ENN tunes
`prior_scale` per problem; the paper's fixed 1 lets the prior dominate the spread).
Only the trainable parameters are given to the optimiser; the prior's are passed through
unchanged, so they stay bit-identical. Each epoch visits a fresh permutation, in
`N // batch_size` full batches (the last `N % batch_size` examples of the permutation are
skipped that epoch).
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
from estimators.epinet.config import EpinetNetworkConfig, EpinetTrainConfig, IndexSharing
from estimators.epinet.loss import mse_loss
from estimators.epinet.network import EpinetParams, initial_params, make_epinet

SCALE_MAX_EXAMPLES = 16_384  # examples (a seeded subset) that `match_prior_scale` reads
SCALE_INDEX_DRAWS = 4  # index draws per example there


@dataclass(frozen=True, eq=False)
class FitResult:
    """The fitted parameters, the mean training loss per epoch and the wall time."""

    params: EpinetParams
    loss_history: np.ndarray  # float64 [epochs]
    wall_s: float


def check_dataset(features: np.ndarray, targets: np.ndarray, feature_dim: int) -> None:
    """Raise a clear error unless features float32 [N, F] and targets float32 [N] are finite."""
    for name, arr in (("features", features), ("targets", targets)):
        if not isinstance(arr, np.ndarray) or arr.dtype != np.float32:
            got = arr.dtype if isinstance(arr, np.ndarray) else type(arr).__name__
            raise EstimatorError(f"{name} must be a float32 numpy array, got {got}")
    if features.ndim != 2 or features.shape[1] != feature_dim:
        raise EstimatorError(f"features must have shape (N, {feature_dim}), got {features.shape}")
    if targets.shape != (features.shape[0],):
        raise EstimatorError(f"targets must have shape ({features.shape[0]},), got {targets.shape}")
    if not (np.isfinite(features).all() and np.isfinite(targets).all()):
        raise EstimatorError("features and targets must be finite")


@functools.partial(jax.jit, static_argnums=0)
def _dataset_loss(config, train, prior, h, y, key):
    """MSE over a whole dataset with one index sample per example (cached per config)."""
    z = jax.random.normal(key, (1, h.shape[0], config.index_dim))
    return mse_loss(make_epinet(config))(train, prior, h, y, z)


def evaluate_loss(
    params: EpinetParams, features: np.ndarray, targets: np.ndarray, seed: int = 0
) -> float:
    """The MSE over a whole dataset, with one seeded index sample per example."""
    check_dataset(features, targets, params.config.feature_dim)
    key = jax.random.PRNGKey(seed)
    return float(_dataset_loss(params.config, params.train, params.prior, features, targets, key))


def draw_train_indices(
    key: jax.Array, index_samples: int, batch_size: int, index_dim: int, sharing: IndexSharing
) -> jax.Array:
    """One SGD step's indices: [S, B, D] per example, or [S, 1, D] shared by the batch."""
    rows = batch_size if sharing == "per_example" else 1
    return jax.random.normal(key, (index_samples, rows, index_dim))


@functools.partial(jax.jit, static_argnums=0)
def _prior_outputs(config, train, prior, h, z):
    """The unscaled prior's outputs [S, B] for h [B, F] and z [S, B, D]."""
    return make_epinet(config).apply(hk.data_structures.merge(train, prior), h, z).prior


def match_prior_scale(
    params: EpinetParams, features: np.ndarray, targets: np.ndarray, seed: int = 0
) -> tuple[float, float]:
    """(prior_scale, unscaled prior std): the scale making the prior's output std = std(targets).

    The std is over (example, index) pairs: up to `SCALE_MAX_EXAMPLES` examples (a subset drawn
    from `seed`), each with `SCALE_INDEX_DRAWS` standard normal indices.
    """
    check_dataset(features, targets, params.config.feature_dim)
    rng = np.random.default_rng([seed, 0x5CA1E])
    n = features.shape[0]
    rows = np.sort(rng.permutation(n)[:SCALE_MAX_EXAMPLES]) if n > SCALE_MAX_EXAMPLES else None
    h = features if rows is None else features[rows]
    z = rng.standard_normal((SCALE_INDEX_DRAWS, h.shape[0], params.config.index_dim))
    prior = _prior_outputs(params.config, params.train, params.prior, h, z.astype(np.float32))
    prior_std = float(np.std(np.asarray(prior, np.float64)))
    target_std = float(np.std(targets.astype(np.float64)))
    if not (np.isfinite(prior_std) and prior_std > 0):
        raise EstimatorError(f"cannot match the prior's scale: its output std is {prior_std}")
    return target_std / prior_std, prior_std


@functools.partial(jax.jit, static_argnums=(0, 1, 2, 3, 4, 5))
def _run_epoch(
    config: EpinetNetworkConfig,
    learning_rate: float,
    batch_size: int,
    index_samples: int,
    index_sharing: IndexSharing,
    n_batches: int,
    train: hk.Params,
    opt_state: optax.OptState,
    prior: hk.Params,
    h_all: jax.Array,
    y_all: jax.Array,
    key: jax.Array,
):
    """One pass over a fresh permutation: (train, opt_state, mean loss); cached per shape."""
    loss_fn = mse_loss(make_epinet(config))
    optimizer = optax.adam(learning_rate)
    perm_key, z_key = jax.random.split(key)
    order = jax.random.permutation(perm_key, h_all.shape[0])[: n_batches * batch_size]
    order = order.reshape(n_batches, batch_size)

    def sgd_step(carry, xs):
        """One Adam step on one batch, with fresh indices."""
        train, opt_state = carry
        idx, step_key = xs
        z = draw_train_indices(step_key, index_samples, batch_size, config.index_dim, index_sharing)
        loss, grads = jax.value_and_grad(loss_fn)(train, prior, h_all[idx], y_all[idx], z)
        updates, opt_state = optimizer.update(grads, opt_state, train)
        return (optax.apply_updates(train, updates), opt_state), loss

    keys = jax.random.split(z_key, n_batches)
    (train, opt_state), losses = jax.lax.scan(sgd_step, (train, opt_state), (order, keys))
    return train, opt_state, jnp.mean(losses)


def fit(
    features: np.ndarray,
    targets: np.ndarray,
    network_config: EpinetNetworkConfig | None = None,
    train_config: EpinetTrainConfig | None = None,
    *,
    init: EpinetParams | None = None,
    on_epoch: Callable[[int, float], None] | None = None,
) -> FitResult:
    """Fit an epinet to regress `targets` [N] from `features` [N, F].

    It starts from `init` (whose config then wins) or from `initial_params(config, seed)`;
    batches and indices come from `jax.random.PRNGKey(seed)`, folded in per epoch. Under
    `prior_scale_mode="match_target"` the config's `prior_scale` is replaced, before training,
    by `match_prior_scale`'s; the result's config (saved with it) and metadata carry it.
    `on_epoch(epoch, mean_loss)` is called after every epoch.
    """
    if init is not None:
        network_config = init.config
    cfg = network_config or EpinetNetworkConfig(feature_dim=int(np.shape(features)[-1]))
    tc = train_config or EpinetTrainConfig()
    check_dataset(features, targets, cfg.feature_dim)
    n = features.shape[0]
    if n < tc.batch_size:
        raise EstimatorError(f"need at least batch_size={tc.batch_size} examples, got {n}")
    start = time.perf_counter()
    data_key = jax.random.PRNGKey(tc.seed)
    init = init or initial_params(cfg, tc.seed)
    scale_meta: dict[str, float] = {}
    if tc.prior_scale_mode == "match_target":
        scale, prior_std = match_prior_scale(init, features, targets, tc.seed)
        cfg = cfg.replace(prior_scale=scale)
        scale_meta = {
            "unscaled_prior_std": prior_std,
            "target_std": float(np.std(targets.astype(np.float64))),
        }
    train, prior = jax.tree.map(jnp.asarray, (init.train, init.prior))
    opt_state = optax.adam(tc.learning_rate).init(train)
    static = (
        cfg,
        float(tc.learning_rate),
        tc.batch_size,
        tc.index_samples,
        tc.index_sharing,
        n // tc.batch_size,
    )
    h_all, y_all = jnp.asarray(features), jnp.asarray(targets)
    history = np.empty(tc.epochs, dtype=np.float64)
    for epoch in range(tc.epochs):
        key = jax.random.fold_in(data_key, epoch)
        train, opt_state, loss = _run_epoch(*static, train, opt_state, prior, h_all, y_all, key)
        history[epoch] = float(loss)
        if not np.isfinite(history[epoch]):
            raise EstimatorError(f"epinet loss became non-finite at epoch {epoch}")
        if on_epoch is not None:
            on_epoch(epoch, history[epoch])
    params = EpinetParams(
        config=cfg,
        train=_to_numpy(train),
        prior=_to_numpy(prior),
        meta={
            "train_config": tc.to_dict(),
            "n_examples": n,
            "final_loss": float(history[-1]),
            "prior_scale": float(cfg.prior_scale),
            **scale_meta,
        },
    )
    return FitResult(params=params, loss_history=history, wall_s=time.perf_counter() - start)


def _to_numpy(params: hk.Params) -> hk.Params:
    """A plain nested dict of numpy arrays (host copies)."""
    return {m: {k: np.asarray(v) for k, v in d.items()} for m, d in params.items()}
