"""The epinet's regression loss: mean squared error over examples and index samples.

The indices may be drawn per example (z [S, B, D], the paper's fit) or shared by the batch
(z [S, 1, D], ENN's `average_single_index_loss`); either way the loss is the mean over S and B.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import haiku as hk
import jax
import jax.numpy as jnp

from estimators.epinet.network import Epinet, predict

LossFn = Callable[[hk.Params, hk.Params, jax.Array, jax.Array, jax.Array], jax.Array]


def check_shape(name: str, x: jax.Array, shape: Sequence[int | None]) -> None:
    """Raise (at trace time) unless `x` has `shape`; `None` matches any size."""
    ok = x.ndim == len(shape) and all(
        s is None or s == d for s, d in zip(shape, x.shape, strict=False)
    )
    if not ok:
        want = ", ".join("*" if s is None else str(s) for s in shape)
        want = f"({want},)" if len(shape) == 1 else f"({want})"
        raise ValueError(f"{name} must have shape {want}, got {tuple(x.shape)}")


def mse_loss(net: Epinet) -> LossFn:
    """loss(train, prior, h [B, F], y [B], z [S, B | 1, D]) = mean over S, B of (f(h, z) - y)^2."""
    feature_dim, index_dim = net.config.feature_dim, net.config.index_dim

    def loss_fn(
        train: hk.Params, prior: hk.Params, h: jax.Array, y: jax.Array, z: jax.Array
    ) -> jax.Array:
        """The scalar loss; only `train` receives gradients (the prior is stopped)."""
        batch = h.shape[0]
        check_shape("features h", h, (batch, feature_dim))
        check_shape("targets y", y, (batch,))
        if z.ndim != 3 or z.shape[1] != 1:  # shared by the batch ([S, 1, D]) or per example
            check_shape("indices z", z, (None, batch, index_dim))
        check_shape("indices z", z, (None, z.shape[1], index_dim))
        pred = predict(net, train, prior, h, z)
        check_shape("predictions", pred, (z.shape[0], batch))
        return jnp.mean(jnp.square(pred - y))

    return loss_fn
