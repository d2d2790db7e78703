"""The paper's PPO-GRU network (section 3.2) as a plain torch module, with explicit GRU resets.

CNN(3->32->64, 3x3, pad 1) -> AdaptiveAvgPool(4x4) -> 1024 -> GRU(2 x 512) -> actor 512->256->3
and critic 512->256->1. The GRU is unrolled by hand (with `nn.GRU`'s own parameters) so that a
per-step reset flag can put the hidden state back to its initial value mid-sequence, exactly as
it happened at rollout time; `gru_unroll` also batches K stacked ensemble members.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import Tensor, nn

COMPUTE_DTYPES = ("float32", "bfloat16", "auto")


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
    # (benchmarks/bench_dtype.py).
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

    @property
    def cnn_features(self) -> int:
        """Size of the flattened CNN output that feeds the GRU (64 * 4 * 4 = 1024)."""
        return self.conv_channels[-1] * self.pool_size**2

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


def gru_unroll(
    inputs: Tensor,
    h0: Tensor,
    weights: list[tuple[Tensor, Tensor, Tensor, Tensor]],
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
        return torch.matmul(a, b) if low is None else torch.matmul(a.to(low), b).to(dtype)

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


class PPOGRUNet(nn.Module):
    """Encoder, recurrent core and the two heads; inputs are raw uint8 observations."""

    def __init__(self, config: NetworkConfig | None = None):
        super().__init__()
        self.config = config = config or NetworkConfig()
        # Resolved where the module is built (a cluster's nodes may differ from the driver's).
        self.compute_dtype = resolve_compute_dtype(config.compute_dtype)
        c1, c2 = config.conv_channels
        self.encoder = nn.Sequential(
            nn.Conv2d(config.obs_shape[-1], c1, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(c1, c2, 3, padding=1),
            nn.ReLU(),
        )
        # AdaptiveAvgPool2d(pool_size) as a fixed linear map: identical values, and its
        # backward is a matmul (AdaptiveAvgPool2d's CPU backward measured ~9% of a train step).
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

    def gru_weights(self) -> list[tuple[Tensor, Tensor, Tensor, Tensor]]:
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

    def encode(self, obs: Tensor) -> Tensor:
        """[B, T, 5, 5, 3] uint8 (or float) -> [B, T, 1024] CNN features (channel-major)."""
        if obs.shape[-3:] != self.config.obs_shape:
            raise ValueError(
                f"expected observations [..., {self.config.obs_shape}], got {tuple(obs.shape)}"
            )
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *self.config.obs_shape).float() * self.obs_scale
        x = self.encoder(x.permute(0, 3, 1, 2))  # [N, C, 5, 5]
        x = torch.matmul(x.flatten(2), self.pool_matrix.to(x.dtype))  # [N, C, pool * pool]
        return x.reshape(*lead, -1)

    def forward(
        self, obs: Tensor, state: Tensor, reset: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """obs [B, T, 5, 5, 3], state [B, L, H], reset [B, T] (bool/0-1: reset before step t).

        Returns (logits [B, T, A], values [B, T], features [B, T, H], final state [B, L, H]).
        """
        bf16 = self.compute_dtype == "bfloat16"
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            x = self.encode(obs)
        keep = None if reset is None else 1.0 - reset.float()
        features, state_out = gru_unroll(
            x.float(), state, self.gru_weights(), keep, torch.bfloat16 if bf16 else None
        )
        return self.actor(features), self.critic(features).squeeze(-1), features, state_out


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
