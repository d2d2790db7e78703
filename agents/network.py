"""The paper's PPO-GRU network (section 3.2), written once for one agent or K stacked members.

CNN(3->32->64, 3x3, pad 1) -> AdaptiveAvgPool(4x4) -> 1024 -> GRU(2 x 512) -> actor 512->256->3
and critic 512->256->1. `forward_members` is the network's one forward pass (`forward_actor`
the same without the critic), over the tensors of `NetParams` with a leading member dimension
K: an agent in training or evaluation is K = 1 (`PPOGRUNet`, the torch module that RLlib trains
and checkpoints, passes views of its own parameters), a deep ensemble is K > 1
(`stack_members`). The GRU is unrolled by hand
(`gru_unroll`, with `nn.GRU`'s parameters) so that a per-step reset flag can put the hidden state
back to its initial value mid-sequence, exactly as it happened at rollout time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from agents.gru_autograd import gru_layer_packed
from agents.packing import Packing

CONCRETE_DTYPES = ("float32", "bfloat16")
# The widest egocentric view the network reads: 31 covers the largest registered room (16x16,
# walls included) from any cell of it. The CNN's activations and the pooling matrix grow with
# the view's area (38x the paper's 5x5 at 31; a 1001-wide view would need ~200 GB of
# activations per 512-step minibatch), so a wider view fails in training, not here.
MAX_VIEW = 31
COMPUTE_DTYPES = (*CONCRETE_DTYPES, "auto")

# Per GRU layer (w_ih [K, 3H, I], w_hh [K, 3H, H], b_ih [K, 3H], b_hh [K, 3H]); per linear layer
# (weight [K, out, in], bias [K, out]). The K = 1 views in `gru_unroll` drop the member dim.
GRULayer = tuple[Tensor, Tensor, Tensor, Tensor]
LinearLayer = tuple[Tensor, Tensor]


def cpu_has_bf16() -> bool:
    """Whether this CPU runs bf16 matrix products natively (AVX512-BF16 or AMX)."""
    cpu = torch.cpu
    checks = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(cpu, name, lambda: False)() for name in checks)


def resolve_compute_dtype(name: str) -> str:
    """`auto` -> bfloat16 where the CPU has bf16 instructions, else float32; others as given."""
    if name not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}, got {name!r}")
    if name == "auto":
        return "bfloat16" if cpu_has_bf16() else "float32"
    return name


@dataclass(frozen=True)
class NetworkConfig:
    """Layer sizes and input scaling of the PPO-GRU network (defaults: the paper's)."""

    obs_shape: tuple[int, int, int] = (5, 5, 3)
    conv_channels: tuple[int, int] = (32, 64)
    pool_size: int = 4
    gru_hidden: int = 512
    gru_layers: int = 2
    head_hidden: int = 256
    n_actions: int = 3
    # MiniGrid's (object, colour, state) codes divided by their largest values (10, 5, 2).
    obs_scale: tuple[float, float, float] = (0.1, 0.2, 0.5)
    # "bfloat16" runs the CNN and the GRU's matrix products in bf16 (AMX/AVX512-BF16 CPUs:
    # faster training); gates, recurrent state, heads and outputs stay float32. "auto" picks
    # bf16 only where the CPU has bf16 instructions: emulated, bf16 is ~2.4x slower
    # (benchmarks/bench_dtype.py). A network runs only a concrete dtype: the RLlib module
    # resolves "auto" once, where the agent trains, and checkpoints the result (`resolved`).
    compute_dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"compute_dtype must be one of {COMPUTE_DTYPES}, got {self.compute_dtype!r}"
            )
        for f in fields(self):
            if f.name == "compute_dtype":
                continue
            value = getattr(self, f.name)
            items = value if isinstance(value, tuple) else (value,)
            if any(v <= 0 for v in items):
                raise ValueError(f"NetworkConfig.{f.name} must be positive, got {value!r}")
        if len(self.obs_scale) != self.obs_shape[-1]:
            raise ValueError("NetworkConfig.obs_scale needs one factor per observation channel")
        if max(self.obs_shape[:-1]) > MAX_VIEW:
            raise ValueError(
                f"the network reads views of at most {MAX_VIEW}x{MAX_VIEW} cells (its CNN's "
                f"activations grow with the view's area), got {self.obs_shape[:-1]}"
            )

    @property
    def cnn_features(self) -> int:
        """Size of the flattened CNN output that feeds the GRU (64 * 4 * 4 = 1024)."""
        return self.conv_channels[-1] * self.pool_size**2

    def resolved(self) -> NetworkConfig:
        """This config with `compute_dtype="auto"` replaced by this CPU's choice."""
        return replace(self, compute_dtype=resolve_compute_dtype(self.compute_dtype))

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> NetworkConfig:
        """Build from a plain dict (e.g. RLlib's `model_config`), ignoring unrelated keys."""
        data = data or {}
        known = {f.name for f in fields(cls)}
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items() if k in known}
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/YAML-friendly copy."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def check_concrete(config: NetworkConfig) -> None:
    """Raise unless `config.compute_dtype` is one a network can run ("auto" is resolved first)."""
    if config.compute_dtype not in CONCRETE_DTYPES:
        raise ValueError(
            f"a network runs compute_dtype {CONCRETE_DTYPES}, got {config.compute_dtype!r}: "
            "resolve it first (NetworkConfig.resolved(), done by PPOGRUModule.setup)"
        )


def adaptive_pool_matrix(in_hw: tuple[int, int], out: int) -> Tensor:
    """[H*W, out*out] averaging matrix with AdaptiveAvgPool2d's windows (floor/ceil bounds)."""
    h, w = in_hw
    m = torch.zeros(h * w, out * out)
    for i in range(out):
        r0, r1 = (i * h) // out, -((-(i + 1) * h) // out)
        for j in range(out):
            c0, c1 = (j * w) // out, -((-(j + 1) * w) // out)
            for r in range(r0, r1):
                for c in range(c0, c1):
                    m[r * w + c, i * out + j] = 1.0 / ((r1 - r0) * (c1 - c0))
    return m


def gru_unroll(
    inputs: Tensor,
    h0: Tensor,
    weights: Sequence[GRULayer],
    keep: Tensor | None = None,
    matmul_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor]:
    """Run a multi-layer GRU over time with optional per-step resets to zero.

    inputs: [..., B, T, I]; h0: [..., B, L, H]; weights: per layer (w_ih [..., 3H, I_l],
    w_hh [..., 3H, H], b_ih [..., 3H], b_hh [..., 3H]) in `nn.GRU`'s (r, z, n) gate order;
    keep: [..., B, T], 0 where the hidden state is reset *before* step t (else 1).
    Leading `...` dims (e.g. ensemble members) broadcast through `matmul`.
    `matmul_dtype` (e.g. bfloat16) runs only the matrix products in that precision; the gates
    and the hidden state stay in the inputs' dtype, so the recurrence does not lose memory.
    Returns the top layer's outputs [..., B, T, H] and the final state [..., B, L, H].
    """
    if inputs.dim() != h0.dim():
        raise ValueError(f"inputs {tuple(inputs.shape)} and h0 {tuple(h0.shape)} ranks differ")
    dtype = inputs.dtype
    low = matmul_dtype if matmul_dtype not in (None, dtype) else None

    def mm(a: Tensor, b: Tensor) -> Tensor:
        # Stacked [K, rows, in] @ [K, in, out] straight to bmm: the kernel matmul would pick,
        # without its broadcasting bookkeeping (a K-member step at batch 1 is op-bound).
        prod = torch.bmm if a.dim() == b.dim() == 3 else torch.matmul
        return prod(a, b) if low is None else prod(a.to(low), b).to(dtype)

    n_steps = inputs.shape[-2]

    layer_input = inputs
    finals = []
    for layer, (w_ih, w_hh, b_ih, b_hh) in enumerate(weights):
        # Input projections for all steps at once; only the recurrent part is sequential.
        w_ih_t, w_hh_t = w_ih.transpose(-1, -2), w_hh.transpose(-1, -2)
        if low is not None:  # cast the weights once per call, not once per step
            w_ih_t, w_hh_t = w_ih_t.to(low), w_hh_t.to(low)
        if w_ih_t.dim() > 2:
            # Stacked members [..., K, I, 3H]: fold (B, T) into rows so this is one bmm per
            # member; broadcasting [..., K, B, T, I] against the weights would copy them B times.
            lead = layer_input.shape[:-2]
            rows = layer_input.reshape(*lead[:-1], -1, layer_input.shape[-1])
            gi = mm(rows, w_ih_t).reshape(*lead, n_steps, -1)
        else:
            gi = mm(layer_input, w_ih_t)
        gi = gi + b_ih.unsqueeze(-2).unsqueeze(-2)
        gi_r, gi_z, gi_n = gi.chunk(3, dim=-1)
        h = h0[..., layer, :]
        outs = []
        for t in range(n_steps):
            if keep is not None:
                h = h * keep[..., t : t + 1]
            gh = mm(h, w_hh_t) + b_hh.unsqueeze(-2)
            gh_r, gh_z, gh_n = gh.chunk(3, dim=-1)
            r = torch.sigmoid(gi_r[..., t, :] + gh_r)
            z = torch.sigmoid(gi_z[..., t, :] + gh_z)
            n = torch.tanh(gi_n[..., t, :] + r * gh_n)
            h = n + z * (h - n)  # (1 - z) * n + z * h
            outs.append(h)
        layer_input = torch.stack(outs, dim=-2)
        finals.append(h)
    return layer_input, torch.stack(finals, dim=-2)


@dataclass(frozen=True)
class NetParams:
    """The tensors of K networks of one config, K along the first dimension of each weight."""

    config: NetworkConfig  # with a concrete compute_dtype
    # Members concatenated along output channels: conv1 [K*C1, 3, 3, 3] runs the K first layers
    # as one conv; conv2 [K*C2, C1, 3, 3] runs as a grouped conv (groups = K), so member k's
    # second layer reads only member k's first-layer channels.
    conv1_weight: Tensor
    conv1_bias: Tensor  # [K*C1]
    conv2_weight: Tensor
    conv2_bias: Tensor  # [K*C2]
    gru: tuple[GRULayer, ...]  # per layer, [K, ...] as `GRULayer`
    actor: tuple[LinearLayer, LinearLayer]  # 512 -> 256 (ReLU) -> n_actions
    critic: tuple[LinearLayer, LinearLayer]  # 512 -> 256 (ReLU) -> 1
    obs_scale: Tensor  # [C]: shared, fixed by the config
    pool_matrix: Tensor  # [H*W, pool*pool]: shared, fixed by the config

    def __post_init__(self) -> None:
        check_concrete(self.config)

    @property
    def members(self) -> int:
        """K, the number of stacked networks."""
        return self.gru[0][0].shape[0]


def _encode(params: NetParams, obs: Tensor) -> Tensor:
    """[B, T, 5, 5, 3] uint8 -> CNN features [B, T, 1024] (K = 1) or [K, B, T, 1024]."""
    cfg, k = params.config, params.members
    if obs.shape[-3:] != cfg.obs_shape:
        raise ValueError(f"expected observations [..., {cfg.obs_shape}], got {tuple(obs.shape)}")
    lead = obs.shape[:-3]
    x = obs.reshape(-1, *cfg.obs_shape).float() * params.obs_scale
    x = F.relu(F.conv2d(x.permute(0, 3, 1, 2), params.conv1_weight, params.conv1_bias, padding=1))
    x = F.relu(F.conv2d(x, params.conv2_weight, params.conv2_bias, padding=1, groups=k))
    # AdaptiveAvgPool2d(pool_size) as a fixed linear map: identical values, and its backward
    # is a matmul (AdaptiveAvgPool2d's CPU backward measured ~9% of a train step).
    x = torch.matmul(x.flatten(2), params.pool_matrix.to(x.dtype))  # [N, K*C, pool * pool]
    if k == 1:
        return x.reshape(*lead, -1)
    return x.reshape(*lead, k, -1).movedim(-2, 0)  # member k's channels are block k


def _linear(x: Tensor, layer: LinearLayer) -> Tensor:
    """x [B, T, in] through one member's layer (K = 1), or [K, B, T, in] through K members'."""
    weight, bias = layer
    k = weight.shape[0]
    if k == 1:  # nn.Linear's own op, so that one agent computes what a plain module would
        return F.linear(x, weight.squeeze(0), bias.squeeze(0))
    rows = x.reshape(k, -1, x.shape[-1])
    out = torch.baddbmm(bias.unsqueeze(1), rows, weight.transpose(1, 2))
    return out.reshape(*x.shape[:-1], -1)


def _head(layers: tuple[LinearLayer, LinearLayer], features: Tensor) -> Tensor:
    """Linear -> ReLU -> Linear on the GRU features (actor or critic)."""
    hidden, out = layers
    return _linear(F.relu(_linear(features, hidden)), out)


def _trunk(
    params: NetParams, obs: Tensor, state: Tensor, keep: Tensor | None
) -> tuple[Tensor, Tensor]:
    """CNN and GRU: (features, final state), without the member dim when K = 1 (see below)."""
    cfg, k = params.config, params.members
    expected = (k, obs.shape[0], cfg.gru_layers, cfg.gru_hidden)
    if tuple(state.shape) != expected:
        raise ValueError(f"state must have shape {expected}, got {tuple(state.shape)}")
    bf16 = cfg.compute_dtype == "bfloat16"
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        x = _encode(params, obs)
    # One member runs on [B, ...] tensors and 2-D weights (gru_unroll's plain branch, F.linear):
    # the ops of the reference torch module, so an agent trains and evaluates exactly as before
    # the member dimension existed. K members take the batched branches (bmm per member).
    single = k == 1
    gru = [tuple(w.squeeze(0) for w in layer) for layer in params.gru] if single else params.gru
    h0 = state.squeeze(0) if single else state
    return gru_unroll(x.float(), h0, gru, keep, torch.bfloat16 if bf16 else None)


def forward_members(
    params: NetParams, obs: Tensor, state: Tensor, keep: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The network's forward pass for K members on the same observations.

    obs [B, T, 5, 5, 3] uint8, state [K, B, L, H], keep [B, T] (0 where a member's state is
    reset to zero before step t, else 1; None: no resets), in `params.config.compute_dtype`.
    Returns (logits [K, B, T, A], values [K, B, T], features [K, B, T, H] (the top GRU layer's
    output), final state [K, B, L, H]), all float32.
    """
    features, state_out = _trunk(params, obs, state, keep)
    logits = _head(params.actor, features)
    values = _head(params.critic, features).squeeze(-1)
    if params.members == 1:
        return logits[None], values[None], features[None], state_out[None]
    return logits, values, features, state_out


def forward_actor(
    params: NetParams, obs: Tensor, state: Tensor, keep: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """`forward_members` without the critic (an ensemble reads only the logits).

    Returns (logits [K, B, T, A], final state [K, B, L, H]); skipping the critic saved ~0.2 ms
    (~8%) of a 3-member step at batch 1.
    """
    features, state_out = _trunk(params, obs, state, keep)
    logits = _head(params.actor, features)
    if params.members == 1:
        return logits[None], state_out[None]
    return logits, state_out


def features_packed(
    params: NetParams, obs: Tensor, state: Tensor, keep: Tensor | None, packing: Packing
) -> Tensor:
    """The learner's trunk on the real steps of a padded batch: GRU features [N, H], packed.

    obs [B, T, 5, 5, 3], state [B, L, H] (each chunk's stored state), keep [B, T] as in
    `forward_members`; one member. Every layer runs on the N real steps only (`Packing`), the
    recurrence with `GRULayerFunction`'s hand-written backward. The same arithmetic as `_trunk`
    on those steps, summed in another order: equal up to float rounding.
    """
    cfg = params.config
    if params.members != 1:
        raise ValueError("features_packed runs one member (an agent in training)")
    bf16 = cfg.compute_dtype == "bfloat16"
    low = torch.bfloat16 if bf16 else None
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        x = _encode(params, packing.pack(obs)).float()  # [N, 1024]
    keep_p = None if keep is None else packing.pack(keep)
    h0 = state.index_select(0, packing.order)  # [C, L, H], longest chunk first
    for layer, weights in enumerate(params.gru):
        w_ih, w_hh, b_ih, b_hh = (w.squeeze(0) for w in weights)
        gi = _project(x, w_ih, b_ih, low)
        x = gru_layer_packed(gi, h0[:, layer], w_hh, b_hh, keep_p, packing.batch_sizes, low)
    return x


def _project(x: Tensor, weight: Tensor, bias: Tensor, low: torch.dtype | None) -> Tensor:
    """x @ weight^T + bias, the product in `low` where given (as `gru_unroll`'s input part)."""
    if low is None:
        return F.linear(x, weight, bias)
    return torch.matmul(x.to(low), weight.t().to(low)).to(x.dtype) + bias


class PPOGRUNet(nn.Module):
    """One agent's network as a torch module: RLlib trains it, checkpoints hold its state."""

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = config = config or NetworkConfig()
        check_concrete(config)
        c1, c2 = config.conv_channels
        self.encoder = nn.Sequential(
            nn.Conv2d(config.obs_shape[-1], c1, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, padding=1),
            nn.ReLU(),
        )
        self.register_buffer(
            "pool_matrix",
            adaptive_pool_matrix(config.obs_shape[:2], config.pool_size),
            persistent=False,
        )
        self.gru = nn.GRU(
            config.cnn_features, config.gru_hidden, config.gru_layers, batch_first=True
        )
        self.actor = nn.Sequential(
            nn.Linear(config.gru_hidden, config.head_hidden),
            nn.ReLU(),
            nn.Linear(config.head_hidden, config.n_actions),
        )
        self.critic = nn.Sequential(
            nn.Linear(config.gru_hidden, config.head_hidden),
            nn.ReLU(),
            nn.Linear(config.head_hidden, 1),
        )
        self.register_buffer(
            "obs_scale", torch.tensor(config.obs_scale, dtype=torch.float32), persistent=False
        )

    def initial_state(self, batch_size: int) -> Tensor:
        """Zeros of shape [B, layers, hidden] (the state the paper's resets return to)."""
        return torch.zeros(batch_size, self.config.gru_layers, self.config.gru_hidden)

    def gru_weights(self) -> list[GRULayer]:
        """`nn.GRU`'s parameters per layer, for `gru_unroll`."""
        g = self.gru
        return [
            (
                getattr(g, f"weight_ih_l{k}"),
                getattr(g, f"weight_hh_l{k}"),
                getattr(g, f"bias_ih_l{k}"),
                getattr(g, f"bias_hh_l{k}"),
            )
            for k in range(self.config.gru_layers)
        ]

    def params(self) -> NetParams:
        """This network as a one-member `NetParams` of views: gradients reach the parameters."""

        def head(seq: nn.Sequential) -> tuple[LinearLayer, LinearLayer]:
            hidden, out = (m for m in seq if isinstance(m, nn.Linear))
            return (hidden.weight[None], hidden.bias[None]), (out.weight[None], out.bias[None])

        conv1, conv2 = self.encoder[0], self.encoder[2]
        return NetParams(
            config=self.config,
            conv1_weight=conv1.weight,
            conv1_bias=conv1.bias,
            conv2_weight=conv2.weight,
            conv2_bias=conv2.bias,
            gru=tuple(tuple(w[None] for w in layer) for layer in self.gru_weights()),
            actor=head(self.actor),
            critic=head(self.critic),
            obs_scale=self.obs_scale,
            pool_matrix=self.pool_matrix,
        )

    def forward(
        self, obs: Tensor, state: Tensor, reset: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """obs [B, T, 5, 5, 3], state [B, L, H], reset [B, T] (bool/0-1: reset before step t).

        Returns (logits [B, T, A], values [B, T], features [B, T, H], final state [B, L, H]).
        """
        keep = None if reset is None else 1.0 - reset.float()
        outs = forward_members(self.params(), obs, state[None], keep)
        logits, values, features, state_out = (o.squeeze(0) for o in outs)
        return logits, values, features, state_out

    def packed_features(
        self, obs: Tensor, state: Tensor, reset: Tensor | None, packing: Packing
    ) -> Tensor:
        """GRU features [N, H] of the real steps (`features_packed`); reset as in `forward`."""
        keep = None if reset is None else 1.0 - reset.float()
        return features_packed(self.params(), obs, state, keep, packing)

    def logits(self, features: Tensor) -> Tensor:
        """The actor on GRU features [..., H] -> logits [..., A]."""
        return _head(self.params().actor, features)

    def value(self, features: Tensor) -> Tensor:
        """The critic on GRU features [..., H] -> values [...] (RLlib's value from embeddings)."""
        return _head(self.params().critic, features).squeeze(-1)


def stack_members(nets: Sequence[PPOGRUNet]) -> NetParams:
    """K networks of one config as one K-member `NetParams` (a detached copy, for inference)."""
    if not nets:
        raise ValueError("stack_members needs at least one network")
    config = nets[0].config
    for k, net in enumerate(nets):
        if net.config != config:
            raise ValueError(f"member {k} has config {net.config}, member 0 {config}")
    parts = [net.params() for net in nets]

    def cat(tensors: Sequence[Tensor], matrix: bool = False) -> Tensor:
        stacked = torch.cat(list(tensors))
        if not matrix or len(parts) == 1:  # one member keeps the module's layout (same kernels)
            return stacked
        # Same [K, out, in] values, stored in-major: the products multiply by the transpose,
        # and bmm on its contiguous [K, in, out] layout measured faster than on a strided view.
        return stacked.transpose(1, 2).contiguous().transpose(1, 2)

    def linear(layers: Sequence[LinearLayer]) -> LinearLayer:
        weights, biases = zip(*layers, strict=True)
        return cat(weights, matrix=True), cat(biases)

    gru_layers = (zip(*layer, strict=True) for layer in zip(*(p.gru for p in parts), strict=True))
    with torch.no_grad():
        return NetParams(
            config=config,
            conv1_weight=cat([p.conv1_weight for p in parts]),
            conv1_bias=cat([p.conv1_bias for p in parts]),
            conv2_weight=cat([p.conv2_weight for p in parts]),
            conv2_bias=cat([p.conv2_bias for p in parts]),
            gru=tuple(
                (cat(w_ih, matrix=True), cat(w_hh, matrix=True), cat(b_ih), cat(b_hh))
                for w_ih, w_hh, b_ih, b_hh in gru_layers
            ),
            actor=tuple(linear(layer) for layer in zip(*(p.actor for p in parts), strict=True)),
            critic=tuple(linear(layer) for layer in zip(*(p.critic for p in parts), strict=True)),
            obs_scale=parts[0].obs_scale.clone(),
            pool_matrix=parts[0].pool_matrix.clone(),
        )
