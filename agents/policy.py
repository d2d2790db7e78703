"""Batched, stateful inference with trained PPO-GRU networks: one agent, or K as one forward.

Evaluation does not need an RLlib Algorithm: `Policy.from_checkpoint(path)` restores the
RLModule from a checkpoint and keeps only its torch network. `Policy` steps one agent (state
[B, L, H], a full `StepOut`); `MemberBatch` steps K agents of one config as one K-member
forward (`forward_actor`) on the same observations (state [K, B, L, H], logits [K, B, A]), as a
deep ensemble does. Both run in the compute dtype stored with the checkpoint.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents.network import NetworkConfig, PPOGRUNet, forward_actor, stack_members

MODULE_SUBDIR = Path("learner_group") / "learner" / "rl_module" / "default_policy"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete or not a PPO-GRU checkpoint."""


@dataclass(frozen=True)
class StepOut:
    """One batched policy step: everything estimators and the HIL loop read."""

    logits: np.ndarray  # float32 [B, A]
    value: np.ndarray  # float32 [B]
    features: np.ndarray  # float32 [B, H]: the top GRU layer's output (the epinet's input)
    state: torch.Tensor  # [B, layers, H]: the recurrent state after this step

    @property
    def probs(self) -> np.ndarray:
        """Softmax of the logits, float64 [B, A]."""
        z = self.logits.astype(np.float64)
        z = np.exp(z - z.max(axis=-1, keepdims=True))
        return z / z.sum(axis=-1, keepdims=True)

    @property
    def entropy(self) -> np.ndarray:
        """Action entropy H(pi) in nats, float64 [B]."""
        p = self.probs
        return -(p * np.log(np.clip(p, 1e-300, None))).sum(axis=-1)


def sample_actions(probs: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Inverse-CDF sampling of one action per row of `probs` [B, A] from uniforms [B] in [0, 1)."""
    cdf = np.cumsum(probs, axis=1)
    cdf[:, -1] = 1.0  # guard against rounding: the last action absorbs the remainder
    return (uniforms[:, None] >= cdf).sum(axis=1).astype(np.int64)


def resolve_module_dir(path: str | Path) -> Path:
    """The RLModule folder inside an algorithm checkpoint (or the folder itself)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint not found: {path}")
    for candidate in (path / MODULE_SUBDIR, path / "default_policy", path):
        if (candidate / "module_state.pt").exists() or (candidate / "module_state.pkl").exists():
            return candidate
    raise CheckpointError(
        f"{path} holds no RLModule state (looked for module_state.pkl in "
        f"{path / MODULE_SUBDIR}, {path / 'default_policy'} and {path})"
    )


def load_network(path: str | Path) -> PPOGRUNet:
    """The trained network of an RLlib checkpoint, without building an Algorithm."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    # RLlib reads checkpoints through pyarrow, which refuses relative paths ("empty scheme").
    module_dir = resolve_module_dir(Path(path).resolve())
    try:
        module = RLModule.from_checkpoint(module_dir)
    except Exception as err:  # RLlib raises many types for a corrupt checkpoint
        raise CheckpointError(f"cannot load the RLModule at {module_dir}: {err}") from err
    net = getattr(module, "net", None)
    if not isinstance(net, PPOGRUNet):
        raise CheckpointError(f"{module_dir} is not a PPO-GRU module ({type(module).__name__})")
    return net


def _frozen(net: PPOGRUNet) -> PPOGRUNet:
    """`net` in eval mode without gradients (inference only)."""
    for p in net.parameters():
        p.requires_grad_(False)
    return net.eval()


def _check_obs(obs: np.ndarray, batch_size: int, config: NetworkConfig) -> np.ndarray:
    """`obs` as an array of shape [B, *obs_shape], or a clear error."""
    obs = np.asarray(obs)
    expected = (batch_size, *config.obs_shape)
    if obs.shape != expected:
        raise ValueError(f"obs must have shape {expected}, got {obs.shape}")
    return obs


def _zero_rows(state: torch.Tensor, mask: np.ndarray, batch_dim: int) -> torch.Tensor:
    """A copy of `state` with index `i` of `batch_dim` zeroed where the bool `mask` [B] is true."""
    mask_t = torch.as_tensor(np.asarray(mask, dtype=bool))
    if mask_t.shape != state.shape[batch_dim : batch_dim + 1]:
        raise ValueError(
            f"mask {tuple(mask_t.shape)} does not match batch {state.shape[batch_dim]}"
        )
    rows = mask_t.reshape(-1, *([1] * (state.dim() - batch_dim - 1)))
    return torch.where(rows, torch.zeros_like(state), state)


class Policy:
    """One agent's batched stateful inference: `initial_state(B)`, `step(obs[B,5,5,3], state)`."""

    def __init__(self, net: PPOGRUNet):
        self.net = _frozen(net)

    @property
    def config(self) -> NetworkConfig:
        """The network's layer sizes and compute dtype."""
        return self.net.config

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> Policy:
        """Load the trained module from an RLlib checkpoint, without building an Algorithm."""
        return cls(load_network(path))

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """The GRU's initial state [B, L, H] for `batch_size` environments."""
        return self.net.initial_state(batch_size)

    def reset_state(self, state: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
        """A copy of `state` with the rows where `mask` is true put back to the initial state."""
        return _zero_rows(state, mask, batch_dim=0)

    def row(self, state: torch.Tensor, b: int) -> np.ndarray:
        """Env `b`'s recurrent state [L, H] (a copy)."""
        return state[b].numpy().copy()

    def put_rows(self, state: torch.Tensor, rows: dict[int, np.ndarray]) -> torch.Tensor:
        """A copy of `state` with env `b`'s state set to `rows[b]` (from `row`)."""
        state = state.clone()
        for b, value in rows.items():
            state[b] = torch.from_numpy(value)
        return state

    @torch.no_grad()
    def step(self, obs: np.ndarray, state: torch.Tensor) -> StepOut:
        """One step for a batch of environments: obs uint8 [B, 5, 5, 3]."""
        obs = _check_obs(obs, state.shape[0], self.config)
        logits, value, features, state_out = self.net(torch.from_numpy(obs)[:, None], state)
        return StepOut(
            logits=logits[:, 0].numpy(),
            value=value[:, 0].numpy(),
            features=features[:, 0].numpy(),
            state=state_out,
        )


class MemberBatch:
    """K agents of one config stepped as one forward on the same observations (an ensemble)."""

    def __init__(self, nets: Sequence[PPOGRUNet]):
        # A stacked copy: the members' own modules stay usable one by one (e.g. in a `Policy`).
        self.params = stack_members(nets)  # checks that the configs (and dtypes) agree

    @classmethod
    def from_checkpoints(cls, paths: Sequence[str | Path]) -> MemberBatch:
        """Load and stack the trained networks of K RLlib checkpoints."""
        return cls([load_network(p) for p in paths])

    @property
    def config(self) -> NetworkConfig:
        """The members' shared layer sizes and compute dtype."""
        return self.params.config

    @property
    def members(self) -> int:
        """K, the number of members."""
        return self.params.members

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """Every member's initial GRU state: zeros [K, B, L, H]."""
        cfg = self.config
        return torch.zeros(self.members, batch_size, cfg.gru_layers, cfg.gru_hidden)

    def reset_state(self, state: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
        """A copy of `state` [K, B, L, H] with every member's masked environments reset."""
        return _zero_rows(state, mask, batch_dim=1)

    @torch.no_grad()
    def step(self, obs: np.ndarray, state: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        """obs uint8 [B, 5, 5, 3], state [K, B, L, H] -> (float32 logits [K, B, A], new state)."""
        obs = _check_obs(obs, state.shape[1], self.config)
        logits, state_out = forward_actor(self.params, torch.from_numpy(obs)[:, None], state)
        return logits[:, :, 0].numpy(), state_out
