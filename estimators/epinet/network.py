"""The epinet in Haiku (Osband et al., "Epistemic Neural Networks"; paper 3.5).

Follows google-deepmind/enn's `networks/epinet/mlp.py`: a shared torso with a base (mean) head,
a trainable epinet and a frozen prior epinet, each an MLP on concat(input, z) whose last layer's
`index_dim` outputs are dotted with the index z (`ProjectedMLP`). The first layer on
concat(x, z) is split into x @ W_x + z @ W_z, so that M index samples cost one pass over the
batch plus M small ones: z may be [..., B, D] (one index per example) or [..., 1, D] (shared).

Unlike ENN, where both epinets read the same (exposed) features, the paper's trainable epinet
reads torso(h) while the prior reads h; `EpinetNetworkConfig.shared_input` gives ENN's wiring
(both on h), under which the trainable epinet can cancel the fixed prior where the data is.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from estimators.base import ArtifactError
from estimators.epinet.config import EpinetNetworkConfig
from estimators.host_init import host_init
from estimators.params_npz import NpzFormat

PRIOR_MODULE = "prior_epinet"  # parameters under this module are frozen


class EpinetOutput(NamedTuple):
    """The trainable part and the (unscaled) prior part of the output, both [..., B]."""

    train: jax.Array
    prior: jax.Array


class Epinet(NamedTuple):
    """A transformed epinet: pure `init(key, h, z)` and `apply(params, h, z)`."""

    init: Callable[..., hk.Params]
    apply: Callable[..., EpinetOutput]
    config: EpinetNetworkConfig


@dataclass(frozen=True, eq=False)
class EpinetParams:
    """A fitted epinet: its config, trainable and frozen prior parameters, and fit metadata."""

    config: EpinetNetworkConfig
    train: hk.Params
    prior: hk.Params
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-able: how it was fitted

    def with_meta(self, **entries: Any) -> EpinetParams:
        """The same parameters with more (JSON-able) metadata."""
        return EpinetParams(self.config, self.train, self.prior, {**self.meta, **entries})


class IndexedMLP(hk.Module):
    """ENN's `ProjectedMLP`: an MLP on concat(x, z) whose `index_dim` outputs are dotted with z.

    Computed without materialising the [..., B, index_dim] outputs: with u the last hidden layer,
    (u @ W + b) . z = u . (W @ z) + b . z, and the first layer on concat(x, z) is split into
    x @ W_x (once per example) + z @ W_z (once per index).
    """

    def __init__(self, hiddens: Sequence[int], index_dim: int, name: str | None = None):
        super().__init__(name=name)
        self.hiddens = tuple(hiddens)
        self.index_dim = index_dim

    def __call__(self, x: jax.Array, z: jax.Array) -> jax.Array:
        """x [B, I], z [..., B | 1, D] -> [..., B]."""
        if z.shape[-1] != self.index_dim:
            raise ValueError(f"index z must end in {self.index_dim}, got {z.shape}")
        first = self.hiddens[0] if self.hiddens else self.index_dim
        out = split_first_layer(x, z, first)
        if not self.hiddens:
            return _dot_last(out, z)
        out = hidden_layers(out, self.hiddens)
        last = self.hiddens[-1]
        w_out = hk.get_parameter(
            "w_out",
            [last, self.index_dim],
            out.dtype,
            init=hk.initializers.TruncatedNormal(1.0 / np.sqrt(last)),
        )
        b_out = hk.get_parameter("b_out", [self.index_dim], out.dtype, init=jnp.zeros)
        # [..., B] + [..., B | 1]: the output layer folded into the index.
        return _dot_last(out, z @ w_out.T) + z @ b_out


def split_first_layer(x: jax.Array, z: jax.Array, size: int) -> jax.Array:
    """The first layer on concat(x, z), split into x @ W_x + z @ W_z and initialised as one
    layer of fan-in I + D would be (inside an `hk.Module`: its parameters `x_in`, `z_in`)."""
    w_init = hk.initializers.TruncatedNormal(1.0 / np.sqrt(x.shape[-1] + z.shape[-1]))
    out = hk.Linear(size, w_init=w_init, name="x_in")(x)
    return out + hk.Linear(size, with_bias=False, w_init=w_init, name="z_in")(z)


def hidden_layers(out: jax.Array, hiddens: Sequence[int]) -> jax.Array:
    """The layers after the first (`linear_<k>`), each on the ReLU of the last; ReLU'd."""
    for k, size in enumerate(hiddens[1:], start=1):
        out = hk.Linear(size, name=f"linear_{k}")(jax.nn.relu(out))
    return jax.nn.relu(out)


def _dot_last(u: jax.Array, v: jax.Array) -> jax.Array:
    """sum(u * v, -1) for u [..., B, K] and v [..., B | 1, K].

    A shared v (scoring: one index set for the batch) becomes a matrix product, which XLA's CPU
    backend runs about twice as fast as a fused multiply-reduce; a per-example v (training)
    stays a multiply-reduce, which is faster there than a dot with B batch dimensions.
    """
    if v.shape[-2] == 1 and u.shape[-2] != 1:
        return jnp.einsum("...bk,...k->...b", u, v[..., 0, :])
    return jnp.sum(u * v, axis=-1)


def make_epinet(config: EpinetNetworkConfig | None = None) -> Epinet:
    """The epinet for `config`: torso + mean head + train epinet, and a prior epinet on h."""
    config = config or EpinetNetworkConfig()

    def forward(h: jax.Array, z: jax.Array) -> EpinetOutput:
        """h [B, F] features, z [..., B | 1, D] indices -> outputs [..., B]."""
        phi = hk.nets.MLP(config.torso_hiddens, activate_final=True, name="torso")(h)
        mean = hk.Linear(1, name="mean_head")(phi)[..., 0]
        epi_in = h if config.shared_input else phi  # ENN: the same input as the prior
        train = mean + IndexedMLP(config.train_hiddens, config.index_dim, "train_epinet")(epi_in, z)
        prior = IndexedMLP(config.prior_hiddens, config.index_dim, PRIOR_MODULE)(h, z)
        return EpinetOutput(train=train, prior=prior)

    transformed = hk.without_apply_rng(hk.transform(forward))
    return Epinet(init=transformed.init, apply=transformed.apply, config=config)


def split_params(params: hk.Params) -> tuple[hk.Params, hk.Params]:
    """(trainable, frozen prior) parameters."""
    prior, train = hk.data_structures.partition(
        lambda module, name, value: module.split("/")[0] == PRIOR_MODULE, params
    )
    return train, prior


@functools.lru_cache(maxsize=32)
def param_shapes(config: EpinetNetworkConfig) -> hk.Params:
    """Every parameter's `ShapeDtypeStruct` for `config` (traced, never compiled)."""
    h = jax.ShapeDtypeStruct((1, config.feature_dim), jnp.float32)
    z = jax.ShapeDtypeStruct((1, 1, config.index_dim), jnp.float32)
    return jax.eval_shape(make_epinet(config).init, jax.random.PRNGKey(0), h, z)


def init_params(config: EpinetNetworkConfig, seed: int = 0) -> tuple[hk.Params, hk.Params]:
    """Fresh (trainable, prior) numpy parameters: Haiku's defaults drawn on the host from
    numpy's `default_rng(seed)` (`estimators.host_init`)."""
    return split_params(host_init(param_shapes(config), seed))


def initial_params(config: EpinetNetworkConfig, seed: int = 0) -> EpinetParams:
    """Freshly initialised parameters (see `init_params`)."""
    train, prior = init_params(config, seed)
    return EpinetParams(config=config, train=train, prior=prior)


def predict(
    net: Epinet, train_params: hk.Params, prior_params: hk.Params, h: jax.Array, z: jax.Array
) -> jax.Array:
    """`train + prior_scale * stop_gradient(prior)` [..., B]."""
    out = net.apply(hk.data_structures.merge(train_params, prior_params), h, z)
    return out.train + net.config.prior_scale * jax.lax.stop_gradient(out.prior)


def index_std(outputs: jax.Array) -> jax.Array:
    """Standard deviation over the index axis 0 (ddof 0) of outputs [M, B] -> [B]."""
    return jnp.std(outputs, axis=0)


def index_mean(outputs: jax.Array) -> jax.Array:
    """Mean over the index axis 0 of outputs [M, B] -> [B]."""
    return jnp.mean(outputs, axis=0)


class ParamsFileError(ArtifactError):
    """An epinet parameter file is missing, of another format or version, or does not fit."""


# Every parameter lies under `train|<module>|<name>` or `prior|<module>|<name>`.
EPINET_NPZ: NpzFormat[EpinetNetworkConfig, EpinetParams] = NpzFormat(
    name="hilq-epinet",
    version=1,
    parts=("train", "prior"),
    config_type=EpinetNetworkConfig,
    expected_shapes=lambda config: dict(
        zip(("train", "prior"), split_params(param_shapes(config)), strict=True)
    ),
    label="epinet",
    params_type=EpinetParams,
    error=ParamsFileError,
)
