"""A plain batched, stateful inference wrapper around a trained PPO-GRU network.

Evaluation does not need an RLlib Algorithm: `Policy.from_checkpoint(path)` restores the
RLModule from a checkpoint and keeps only its torch network.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from agents.network import NetworkConfig, PPOGRUNet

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


class Policy:
    """Batched stateful inference: `initial_state(B)`, `step(obs[B,5,5,3], state)`."""

    def __init__(self, net: PPOGRUNet):
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)

    @property
    def config(self) -> NetworkConfig:
        """The network's layer sizes."""
        return self.net.config

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> Policy:
        """Load the trained module from an RLlib checkpoint, without building an Algorithm."""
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
        return cls(net)

    def initial_state(self, batch_size: int) -> torch.Tensor:
        """The GRU's initial state for `batch_size` environments."""
        return self.net.initial_state(batch_size)

    def reset_state(self, state: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
        """A copy of `state` with the rows where `mask` is true put back to the initial state."""
        mask_t = torch.as_tensor(np.asarray(mask, dtype=bool))
        if mask_t.shape != state.shape[:1]:
            raise ValueError(f"mask {tuple(mask_t.shape)} does not match batch {state.shape[0]}")
        return torch.where(mask_t[:, None, None], torch.zeros_like(state), state)

    @torch.no_grad()
    def step(self, obs: np.ndarray, state: torch.Tensor) -> StepOut:
        """One step for a batch of environments: obs uint8 [B, 5, 5, 3]."""
        obs = np.asarray(obs)
        expected = (state.shape[0], *self.config.obs_shape)
        if obs.shape != expected:
            raise ValueError(f"obs must have shape {expected}, got {obs.shape}")
        logits, value, features, state_out = self.net(torch.from_numpy(obs)[:, None], state)
        return StepOut(
            logits=logits[:, 0].numpy(),
            value=value[:, 0].numpy(),
            features=features[:, 0].numpy(),
            state=state_out,
        )
