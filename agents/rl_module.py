"""RLlib (new API stack) wrapper of the PPO-GRU network, with rollout-time GRU resets.

The paper resets the GRU to its initial state at 5% of training steps (section 3.2). The flag is
drawn in `_forward_exploration`, applied there, and returned as the extra model output
`GRU_RESET`; RLlib stores it with the episode and hands it back in the train batch, where
`_forward_train` applies the very same resets while unrolling the sequence. So the learner sees
exactly the hidden states the env runner used.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.apis.value_function_api import ValueFunctionAPI
from ray.rllib.core.rl_module.torch import TorchRLModule
from ray.rllib.utils.annotations import override

from agents.network import NetworkConfig, PPOGRUNet

GRU_RESET = "gru_reset"  # extra model output: 1.0 where the state was reset before this step


@dataclass(frozen=True)
class ModuleConfig:
    """Everything the module reads from RLlib's `model_config` dict, typed and checked."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    gru_reset_prob: float = 0.0  # share of rollout steps at which the GRU state is reset
    max_seq_len: int = 16  # RLlib's BPTT chunk length for the learner

    def __post_init__(self) -> None:
        if not 0.0 <= self.gru_reset_prob < 1.0:
            raise ValueError(f"gru_reset_prob must be in [0, 1), got {self.gru_reset_prob}")
        if self.max_seq_len < 1:
            raise ValueError(f"max_seq_len must be at least 1, got {self.max_seq_len}")

    def to_model_config(self) -> dict[str, Any]:
        """The flat dict RLlib carries (and checkpoints) as `model_config`."""
        return {
            **self.network.to_dict(),
            "gru_reset_prob": self.gru_reset_prob,
            "max_seq_len": self.max_seq_len,
        }

    @classmethod
    def from_model_config(cls, model_config: dict[str, Any] | None) -> ModuleConfig:
        """Inverse of `to_model_config`; missing keys take the defaults."""
        d = dict(model_config or {})
        return cls(
            network=NetworkConfig.from_dict(d),
            gru_reset_prob=float(d.get("gru_reset_prob", 0.0)),
            max_seq_len=int(d.get("max_seq_len", 16)),
        )


class PPOGRUModule(TorchRLModule, ValueFunctionAPI):
    """CNN -> 2x512 GRU -> actor / critic, stateful, with per-step reset flags."""

    @override(TorchRLModule)
    def setup(self) -> None:
        config = ModuleConfig.from_model_config(self.model_config)
        # Resolve compute_dtype "auto" once, in the process that builds the module (a trial's
        # learner), and keep the result in `model_config`: RLlib pickles that attribute as the
        # constructor kwargs of every checkpoint (`RLModule.get_ctor_args_and_kwargs`), so a
        # module or Policy loaded later runs in the dtype it trained in, whatever the CPU.
        self.module_config = replace(config, network=config.network.resolved())
        dtype = self.module_config.network.compute_dtype
        self.model_config = {**dict(self.model_config or {}), "compute_dtype": dtype}
        self.net = PPOGRUNet(self.module_config.network)

    @override(TorchRLModule)
    def get_initial_state(self) -> dict[str, np.ndarray]:
        cfg = self.module_config.network
        return {"h": np.zeros((cfg.gru_layers, cfg.gru_hidden), dtype=np.float32)}

    def _unroll(self, batch: dict[str, Any], reset: torch.Tensor | None):
        return self.net(batch[Columns.OBS], batch[Columns.STATE_IN]["h"], reset)

    @override(TorchRLModule)
    def _forward_inference(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        logits, _, _, state_out = self._unroll(batch, None)
        return {Columns.ACTION_DIST_INPUTS: logits, Columns.STATE_OUT: {"h": state_out}}

    @override(TorchRLModule)
    def _forward_exploration(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        obs = batch[Columns.OBS]
        reset = torch.rand(obs.shape[:2], device=obs.device) < self.module_config.gru_reset_prob
        logits, _, _, state_out = self._unroll(batch, reset)
        return {
            Columns.ACTION_DIST_INPUTS: logits,
            Columns.STATE_OUT: {"h": state_out},
            GRU_RESET: reset.float(),
        }

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        logits, _, features, state_out = self._unroll(batch, batch.get(GRU_RESET))
        return {
            Columns.ACTION_DIST_INPUTS: logits,
            Columns.STATE_OUT: {"h": state_out},
            Columns.EMBEDDINGS: features,
        }

    @override(ValueFunctionAPI)
    def compute_values(
        self, batch: dict[str, Any], embeddings: torch.Tensor | None = None
    ) -> torch.Tensor:
        if embeddings is None:
            _, values, _, _ = self._unroll(batch, batch.get(GRU_RESET))
            return values
        return self.net.value(embeddings)
