"""RLlib (new API stack) wrapper of the PPO-GRU network, with rollout-time GRU resets.

The paper resets the GRU to its initial state at 5% of training steps (section 3.2). The flag is
drawn in `_forward_exploration`, applied there, and returned as the extra model output
`GRU_RESET`; RLlib stores it with the episode and hands it back in the train batch, where
`_forward_train` applies the very same resets while unrolling the sequence. So the learner sees
exactly the hidden states the env runner used.

The learner's forward (`_forward_train`, and `compute_values` on the train batch) has two
implementations, chosen by `ModuleConfig.learner`: "fast" runs only the real steps of RLlib's
zero-padded chunks (`agents/packing.py`) through the network, with a hand-written GRU backward
(`agents/gru_autograd.py`); "reference" is the padded autograd unroll of `PPOGRUNet.forward`,
kept to measure against (`benchmarks/bench_train.py`). Rollouts run `PPOGRUNet.forward` in both.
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
from agents.packing import Packing, pack_chunks

GRU_RESET = "gru_reset"  # extra model output: 1.0 where the state was reset before this step
LEARNERS = ("fast", "reference")


@dataclass(frozen=True)
class ModuleConfig:
    """Everything the module reads from RLlib's `model_config` dict, typed and checked."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    gru_reset_prob: float = 0.0  # share of rollout steps at which the GRU state is reset
    max_seq_len: int = 16  # RLlib's BPTT chunk length for the learner
    learner: str = "fast"  # the learner's forward/backward implementation (see module doc)

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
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
            "learner": self.learner,
        }

    @classmethod
    def from_model_config(cls, model_config: dict[str, Any] | None) -> ModuleConfig:
        """Inverse of `to_model_config`; missing keys take the defaults."""
        d = dict(model_config or {})
        return cls(
            network=NetworkConfig.from_dict(d),
            gru_reset_prob=float(d.get("gru_reset_prob", 0.0)),
            max_seq_len=int(d.get("max_seq_len", 16)),
            learner=str(d.get("learner", "fast")),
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
        logits, values, _, state_out = self._unroll(batch, reset)
        out = {
            Columns.ACTION_DIST_INPUTS: logits,
            Columns.STATE_OUT: {"h": state_out},
            GRU_RESET: reset.float(),
        }
        if self.module_config.learner == "fast":  # the learner's GAE reads these back
            out[Columns.VF_PREDS] = values
        return out

    @override(TorchRLModule)
    def _forward_train(self, batch: dict[str, Any], **kwargs) -> dict[str, Any]:
        if self.module_config.learner == "fast" and Columns.SEQ_LENS in batch:
            packing, features = self._packed_features(batch)
            batch_size = batch[Columns.OBS].shape[0]
            return {
                Columns.ACTION_DIST_INPUTS: packing.unpack(self.net.logits(features), batch_size),
                Columns.EMBEDDINGS: packing.unpack(features, batch_size),
            }
        logits, _, features, state_out = self._unroll(batch, batch.get(GRU_RESET))
        return {
            Columns.ACTION_DIST_INPUTS: logits,
            Columns.STATE_OUT: {"h": state_out},
            Columns.EMBEDDINGS: features,
        }

    def _packed_features(self, batch: dict[str, Any]) -> tuple[Packing, torch.Tensor]:
        """The real steps' GRU features [N, H] of a padded train batch, and their layout."""
        obs = batch[Columns.OBS]
        packing = pack_chunks(batch[Columns.SEQ_LENS], obs.shape[1])
        features = self.net.packed_features(
            obs, batch[Columns.STATE_IN]["h"], batch.get(GRU_RESET), packing
        )
        return packing, features

    @override(ValueFunctionAPI)
    def compute_values(
        self, batch: dict[str, Any], embeddings: torch.Tensor | None = None
    ) -> torch.Tensor:
        if embeddings is not None:
            return self.net.value(embeddings)
        if self.module_config.learner == "fast" and Columns.SEQ_LENS in batch:
            return self._values_of_train_batch(batch)
        _, values, _, _ = self._unroll(batch, batch.get(GRU_RESET))
        return values

    def _values_of_train_batch(self, batch: dict[str, Any]) -> torch.Tensor:
        """Values [B, T] of a padded train batch (RLlib's GAE connector asks for these).

        The rollout computed them with these very weights (PPO syncs the env runners after
        each update) and the same resets: they come back as `VF_PREDS`. Only the bootstrap
        step that `AddOneTsToEpisodesAndTruncate` appends to each fragment (inside its chunk,
        outside the loss mask) has no rollout value: those chunks run through the network. (All
        of them, also after a terminal step: RLlib standardises the advantages over every step
        in the chunks, these included.)
        """
        steps = batch[Columns.OBS].shape[1]
        in_chunk = torch.arange(steps)[None, :] < batch[Columns.SEQ_LENS][:, None]
        if Columns.VF_PREDS not in batch or Columns.LOSS_MASK not in batch:
            rows = torch.ones(in_chunk.shape[0], dtype=torch.bool)
            values = torch.zeros(in_chunk.shape)
            missing = in_chunk
        else:
            values = batch[Columns.VF_PREDS].reshape(in_chunk.shape).float()
            missing = in_chunk & ~batch[Columns.LOSS_MASK].bool()
            rows = missing.any(dim=1)
        if not bool(rows.any()):
            return values * in_chunk
        sub = {
            Columns.OBS: batch[Columns.OBS][rows],
            Columns.STATE_IN: {"h": batch[Columns.STATE_IN]["h"][rows]},
            Columns.SEQ_LENS: batch[Columns.SEQ_LENS][rows],
        }
        if GRU_RESET in batch:
            sub[GRU_RESET] = batch[GRU_RESET][rows]
        packing, features = self._packed_features(sub)
        fresh = packing.unpack(self.net.value(features), int(rows.sum()))
        values = values.clone()
        values[rows] = torch.where(missing[rows], fresh, values[rows])
        return values * in_chunk
