"""PPO learner for the PPO-GRU module: RLlib's, with one fused finiteness check per update.

RLlib's torch learner calls `torch.isfinite(grad).all()` twice per parameter tensor per SGD
step; on this 4.2M-parameter network that measured about 8% of a training iteration on one
CPU. One `_foreach_norm` over all gradients gives the same verdict (a non-finite entry makes
its tensor's norm non-finite).
"""

from __future__ import annotations

import logging

import torch
from ray.rllib.algorithms.ppo.torch.ppo_torch_learner import PPOTorchLearner
from ray.rllib.utils.annotations import override

logger = logging.getLogger(__name__)


class PPOGRULearner(PPOTorchLearner):
    """Skips an update whose gradients contain nan/inf, checked in one fused call."""

    @override(PPOTorchLearner)
    def apply_gradients(self, gradients_dict) -> None:
        grads = [g for g in gradients_dict.values() if g is not None]
        if grads and not bool(torch.isfinite(torch.stack(torch._foreach_norm(grads))).all()):
            logger.warning("skipping an SGD step: its gradients contain nan/inf values")
            return
        # The per-tensor checks are redundant now; `torch_skip_nan_gradients` turns them off.
        super().apply_gradients(gradients_dict)
