"""The risk network in Haiku: a classifier of the agent's mistakes with an epinet on top.

The classifier reads x = [features, log_softmax(logits), one_hot(intended)] through a ReLU MLP
(u) and a linear head: one logit per target (`TARGETS`). The epinet follows ENN's "epinet on a
base network": its input e = stop_gradient([x, u]) feeds a trainable epinet and a frozen prior of
the same architecture, each an MLP on concat(e, z) with `index_dim` outputs per target dotted
with the index z, and logit(x, z) = head(u) + train(e, z) + prior_scale * stop_gradient(prior).
The classifier and the epinet are two transforms, so the epinet's phase of the fit can compute
(head(u), e) once per example and reuse it for every index.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import haiku as hk
import jax
import jax.numpy as jnp
import numpy as np

from estimators.base import ArtifactError
from estimators.epinet.network import hidden_layers, split_first_layer
from estimators.host_init import host_init
from estimators.params_npz import NpzFormat
from estimators.risk.config import RiskNetworkConfig

CLASSIFIER_MODULES = ("classifier_torso", "classifier_head")
TRAIN_MODULE = "train_epinet"
PRIOR_MODULE = "prior_epinet"  # parameters under this module are frozen


class ClassifierOutput(NamedTuple):
    """The classifier's logits [B, T] and the epinet's (gradient-stopped) input e [B, E]."""

    logits: jax.Array
    epinet_input: jax.Array


class EpinetOutput(NamedTuple):
    """The trainable part and the (unscaled) prior part of the epinet, both [..., B, T]."""

    train: jax.Array
    prior: jax.Array


class RiskNetwork(NamedTuple):
    """The two transforms: `classifier(features, logits, intended)` and `epinet(e, z)`."""

    classifier: hk.Transformed
    epinet: hk.Transformed
    config: RiskNetworkConfig


@dataclass(frozen=True, eq=False)
class RiskParams:
    """A fitted risk network: its config, the three parameter parts and fit metadata."""

    config: RiskNetworkConfig
    classifier: hk.Params
    epinet: hk.Params  # the trainable epinet
    prior: hk.Params  # the frozen prior epinet
    meta: dict[str, Any] = field(default_factory=dict)  # JSON-able: how it was fitted

    def with_meta(self, **entries: Any) -> RiskParams:
        """The same parameters with more (JSON-able) metadata."""
        return RiskParams(
            self.config, self.classifier, self.epinet, self.prior, {**self.meta, **entries}
        )


class IndexedHeads(hk.Module):
    """ENN's `ProjectedMLP` with one output per head: an MLP on concat(e, z) whose
    `n_heads * index_dim` outputs are dotted, head by head, with z.

    As in `estimators.epinet.network.IndexedMLP`, the first layer is split into e @ W_e (once
    per example) + z @ W_z (once per index); an index shared by the batch folds the output
    layer into z, (u @ W + b) . z = u @ (W z) + b . z, so the [..., B, T, D] outputs are never
    materialised.
    """

    def __init__(
        self, hiddens: Sequence[int], index_dim: int, n_heads: int, name: str | None = None
    ):
        super().__init__(name=name)
        self.hiddens = tuple(hiddens)
        self.index_dim = index_dim
        self.n_heads = n_heads

    def __call__(self, e: jax.Array, z: jax.Array) -> jax.Array:
        """e [B, E], z [..., B | 1, D] -> [..., B, n_heads]."""
        if z.ndim < 2 or z.shape[-1] != self.index_dim:
            raise ValueError(f"index z must be [..., B | 1, {self.index_dim}], got {z.shape}")
        heads, dim = self.n_heads, self.index_dim
        first = self.hiddens[0] if self.hiddens else heads * dim
        out = split_first_layer(e, z, first)
        if not self.hiddens:
            out = out.reshape(*out.shape[:-1], heads, dim)
            return jnp.sum(out * z[..., None, :], axis=-1)
        out = hidden_layers(out, self.hiddens)
        last = self.hiddens[-1]
        w_out = hk.get_parameter(
            "w_out",
            [last, heads, dim],
            out.dtype,
            init=hk.initializers.TruncatedNormal(1.0 / np.sqrt(last)),
        )
        b_out = hk.get_parameter("b_out", [heads, dim], out.dtype, init=jnp.zeros)
        bias = z @ b_out.T  # [..., B | 1, T]
        if z.shape[-2] == 1 and out.shape[-2] != 1:
            w_z = jnp.einsum("lhd,...d->...lh", w_out, z[..., 0, :])  # [..., L, T]
            return out @ w_z + bias
        full = (out @ w_out.reshape(last, heads * dim)).reshape(*out.shape[:-1], heads, dim)
        return jnp.sum(full * z[..., None, :], axis=-1) + bias


def network_inputs(
    features: jax.Array, logits: jax.Array, intended: jax.Array, n_actions: int
) -> jax.Array:
    """x = [features, log_softmax(logits), one_hot(intended)] [B, F + 2A]."""
    one_hot = jax.nn.one_hot(intended, n_actions, dtype=features.dtype)
    return jnp.concatenate([features, jax.nn.log_softmax(logits), one_hot], axis=-1)


def epinet_input_dim(config: RiskNetworkConfig) -> int:
    """E = F + 2A + the classifier's last hidden size."""
    return config.feature_dim + 2 * config.n_actions + config.hiddens[-1]


def make_risk_network(config: RiskNetworkConfig | None = None) -> RiskNetwork:
    """The classifier and epinet transforms for `config`."""
    config = config or RiskNetworkConfig()
    n_targets = len(config.targets)

    def classify(features: jax.Array, logits: jax.Array, intended: jax.Array) -> ClassifierOutput:
        """features [B, F], logits [B, A], intended [B] -> logits [B, T], e [B, E]."""
        x = network_inputs(features, logits, intended, config.n_actions)
        u = hk.nets.MLP(config.hiddens, activate_final=True, name=CLASSIFIER_MODULES[0])(x)
        out = hk.Linear(n_targets, name=CLASSIFIER_MODULES[1])(u)
        return ClassifierOutput(out, jax.lax.stop_gradient(jnp.concatenate([x, u], axis=-1)))

    def epinet(e: jax.Array, z: jax.Array) -> EpinetOutput:
        """e [B, E], z [..., B | 1, D] -> outputs [..., B, T]."""
        heads = functools.partial(IndexedHeads, config.epinet_hiddens, config.index_dim, n_targets)
        return EpinetOutput(heads(name=TRAIN_MODULE)(e, z), heads(name=PRIOR_MODULE)(e, z))

    return RiskNetwork(
        classifier=hk.without_apply_rng(hk.transform(classify)),
        epinet=hk.without_apply_rng(hk.transform(epinet)),
        config=config,
    )


def classify(
    net: RiskNetwork,
    classifier: hk.Params,
    features: jax.Array,
    logits: jax.Array,
    intended: jax.Array,
) -> ClassifierOutput:
    """The classifier's logits [B, T] and the epinet's input [B, E]."""
    return net.classifier.apply(classifier, features, logits, intended)


def epinet_logits(
    net: RiskNetwork,
    epinet: hk.Params,
    prior: hk.Params,
    base_logits: jax.Array,
    e: jax.Array,
    z: jax.Array,
) -> jax.Array:
    """`base + train(e, z) + prior_scale * stop_gradient(prior(e, z))` [..., B, T]."""
    out = net.epinet.apply(hk.data_structures.merge(epinet, prior), e, z)
    return base_logits + out.train + net.config.prior_scale * jax.lax.stop_gradient(out.prior)


def predict(
    net: RiskNetwork,
    params: tuple[hk.Params, hk.Params, hk.Params],
    features: jax.Array,
    logits: jax.Array,
    intended: jax.Array,
    z: jax.Array,
) -> jax.Array:
    """logit(x, z) [..., B, T] for (classifier, epinet, prior) parameters and z [..., B | 1, D]."""
    classifier, epinet, prior = params
    base = classify(net, classifier, features, logits, intended)
    return epinet_logits(net, epinet, prior, base.logits, base.epinet_input, z)


def split_epinet_params(params: hk.Params) -> tuple[hk.Params, hk.Params]:
    """(trainable, frozen prior) parameters of the epinet transform."""
    prior, train = hk.data_structures.partition(
        lambda module, name, value: module.split("/")[0] == PRIOR_MODULE, params
    )
    return train, prior


@functools.lru_cache(maxsize=32)
def param_shapes(config: RiskNetworkConfig) -> tuple[hk.Params, hk.Params, hk.Params]:
    """(classifier, epinet, prior) parameter `ShapeDtypeStruct`s (traced, never compiled)."""
    net = make_risk_network(config)
    key = jax.random.PRNGKey(0)
    f = jax.ShapeDtypeStruct((1, config.feature_dim), jnp.float32)
    a = jax.ShapeDtypeStruct((1, config.n_actions), jnp.float32)
    i = jax.ShapeDtypeStruct((1,), jnp.int32)
    e = jax.ShapeDtypeStruct((1, epinet_input_dim(config)), jnp.float32)
    z = jax.ShapeDtypeStruct((1, 1, config.index_dim), jnp.float32)
    classifier = jax.eval_shape(net.classifier.init, key, f, a, i)
    return (classifier, *split_epinet_params(jax.eval_shape(net.epinet.init, key, e, z)))


def init_params(config: RiskNetworkConfig, seed: int = 0) -> tuple[hk.Params, hk.Params, hk.Params]:
    """Fresh (classifier, epinet, prior) numpy parameters: Haiku's defaults drawn on the host
    from numpy's `default_rng(seed)` (`estimators.host_init`)."""
    parts = param_shapes(config)
    values = host_init({m: d for part in parts for m, d in part.items()}, seed)
    classifier, epinet, prior = ({m: values[m] for m in part} for part in parts)
    return classifier, epinet, prior


def initial_params(config: RiskNetworkConfig, seed: int = 0) -> RiskParams:
    """Freshly initialised parameters (see `init_params`)."""
    return RiskParams(config, *init_params(config, seed))


class RiskParamsFileError(ArtifactError):
    """A risk parameter file is missing, of another format or version, or does not fit."""


# Every parameter lies under `classifier|<module>|<name>`, `epinet|...` or `prior|...`.
RISK_NPZ: NpzFormat[RiskNetworkConfig, RiskParams] = NpzFormat(
    name="hilq-risk",
    version=1,
    parts=("classifier", "epinet", "prior"),
    config_type=RiskNetworkConfig,
    expected_shapes=lambda config: dict(
        zip(("classifier", "epinet", "prior"), param_shapes(config), strict=True)
    ),
    label="risk",
    params_type=RiskParams,
    error=RiskParamsFileError,
)
