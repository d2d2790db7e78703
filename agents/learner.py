"""PPO learner for the PPO-GRU module: RLlib's, with one fused finiteness check per update.

RLlib's torch learner calls `torch.isfinite(grad).all()` twice per parameter tensor per SGD
step; on this 4.2M-parameter network that measured about 8% of a training iteration on one
CPU. One `_foreach_norm` over all gradients gives the same verdict (a non-finite entry makes
its tensor's norm non-finite). With the module's "fast" learner, Adam is torch's fused kernel
(one pass over all parameters; the same update rule): RLlib's default per-tensor Adam measured
~15% of a minibatch on one CPU core.
"""

from __future__ import annotations

import logging

import torch
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.utils.annotations import override

logger = logging.getLogger(__name__)

PADDED_SHARE = "padded_share"  # learner metric: share of the train batch's cells that are padding


class PPOGRULearner(PPOTorchLearner):
    """Skips an update whose gradients contain nan/inf, checked in one fused call."""

    _cells: dict  # module id -> (real steps, padded cells) of this update's minibatches

    @override(PPOTorchLearner)
    def build(self) -> None:
        self._cells = {}
        super().build()

    @override(PPOTorchLearner)
    def configure_optimizers_for_module(self, module_id, config=None) -> None:
        module = self._module[module_id]
        settings = getattr(module.unwrapped(), "module_config", None)
        if settings is None or settings.learner != "fast":
            super().configure_optimizers_for_module(module_id, config)
            return
        params = self.get_parameters(module)
        self.register_optimizer(
            module_id=module_id,
            optimizer=torch.optim.Adam(params, fused=True),
            params=params,
            lr_or_lr_schedule=config.lr,
        )

    @override(PPOTorchLearner)
    def compute_loss_for_module(self, *, module_id, config, batch, fwd_out):
        seq_lens = batch.get(Columns.SEQ_LENS)
        if seq_lens is not None:  # RLlib's zero-padded [B, T] chunks (a stateful module)
            obs = batch[Columns.OBS]
            real, cells = self._cells.get(module_id, (0, 0))
            real, cells = real + int(seq_lens.sum()), cells + obs.shape[0] * obs.shape[1]
            self._cells[module_id] = (real, cells)
        return super().compute_loss_for_module(
            module_id=module_id, config=config, batch=batch, fwd_out=fwd_out
        )

    @override(PPOTorchLearner)
    def after_gradient_based_update(self, *, timesteps) -> None:
        super().after_gradient_based_update(timesteps=timesteps)
        # The minibatches of one update cycle through its batch: their padding is the batch's.
        for module_id, (real, cells) in self._cells.items():
            if cells:
                self.metrics.log_value((module_id, PADDED_SHARE), 1 - real / cells, window=1)
        self._cells = {}

    @override(PPOTorchLearner)
    def apply_gradients(self, gradients_dict) -> None:
        grads = [g for g in gradients_dict.values() if g is not None]
        if grads and not bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all()):
            logger.warning("skipping an SGD step: its gradients contain nan/inf values")
            return
        # The per-tensor checks are redundant now; `torch_skip_nan_gradients` turns them off.
        super().apply_gradients(gradients_dict)
