"""The deep ensemble (paper 3.4, eq. 3): disagreement of K PPO-GRU members' logits.

The K members run as one batched forward over a stacked member dimension: their first convs
concatenated into one conv, their second convs as one grouped conv (groups = K), and their GRU
step and actor heads as `baddbmm` over [K, B, .] with weights pre-transposed to [K, in, out]
(`nn.GRU`'s equations, gate order r, z, n). Each member carries its own GRU state
[K, B, layers, H], advanced once per `score` call, in lock step with the base policy and fed the
same observations.

The GRU step is written here rather than through `agents.gru_unroll`: with stacked weights
`torch.matmul` broadcasts them over the batch by expanding (copying) them B times, which took
seconds per step at batch 64.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from agents import Policy, PPOGRUNet, StepOut
from estimators.base import ArtifactError, BaseEstimator, EstimatorConfig, StageOutputs

Space = Literal["logits", "logprob"]


def logit_variance(member_logits: np.ndarray) -> np.ndarray:
    """Eq. 3: mean over actions of the variance (ddof 0) across members; [K, B, A] -> [B]."""
    z = np.asarray(member_logits, dtype=np.float64)
    if z.ndim != 3 or z.shape[0] < 2:
        raise ValueError(f"member logits must be [K >= 2, B, A], got {z.shape}")
    return z.var(axis=0).mean(axis=-1)


def log_softmax(logits: np.ndarray) -> np.ndarray:
    """Log-probabilities (float64) along the last axis."""
    z = np.asarray(logits, dtype=np.float64)
    z = z - z.max(axis=-1, keepdims=True)
    return z - np.log(np.exp(z).sum(axis=-1, keepdims=True))


def ensemble_score(member_logits: np.ndarray, space: Space = "logits") -> np.ndarray:
    """Eq. 3 on the raw logits, or on the log-softmax outputs (`space="logprob"`)."""
    if space == "logprob":
        member_logits = log_softmax(member_logits)
    elif space != "logits":
        raise ValueError(f"space must be 'logits' or 'logprob', got {space!r}")
    return logit_variance(member_logits)


class StackedMembers:
    """K PPO-GRU networks of one architecture, run as one batched forward (inference only)."""

    def __init__(self, nets: Sequence[PPOGRUNet]):
        if not nets:
            raise ValueError("StackedMembers needs at least one network")
        # The stacked forward runs in float32 whatever precision a member trained with.
        self.config = replace(nets[0].config, compute_dtype="float32")
        for k, net in enumerate(nets):
            if replace(net.config, compute_dtype="float32") != self.config:
                raise ValueError(f"member {k} has config {net.config}, member 0 {self.config}")
        self.k = len(nets)
        with torch.no_grad():
            conv1 = [n.encoder[0] for n in nets]
            conv2 = [n.encoder[2] for n in nets]
            self.conv1_w = torch.cat([c.weight for c in conv1]).detach().clone()
            self.conv1_b = torch.cat([c.bias for c in conv1]).detach().clone()
            self.conv2_w = torch.cat([c.weight for c in conv2]).detach().clone()
            self.conv2_b = torch.cat([c.bias for c in conv2]).detach().clone()
            self.gru = []  # per layer: w_ih^T [K, I, 3H], w_hh^T [K, H, 3H], b_ih, b_hh [K, 1, 3H]
            for layer in zip(*(n.gru_weights() for n in nets), strict=True):
                w_ih, w_hh, b_ih, b_hh = (torch.stack(ws) for ws in zip(*layer, strict=True))
                self.gru.append(
                    (
                        w_ih.transpose(1, 2).detach().contiguous(),
                        w_hh.transpose(1, 2).detach().contiguous(),
                        b_ih.unsqueeze(1).detach().clone(),
                        b_hh.unsqueeze(1).detach().clone(),
                    )
                )
            self.heads = []
            for idx in (0, 2):  # actor: Linear, ReLU, Linear
                w = torch.stack([n.actor[idx].weight for n in nets]).transpose(1, 2)
                b = torch.stack([n.actor[idx].bias for n in nets]).unsqueeze(1)
                self.heads.append((w.detach().contiguous(), b.detach().clone()))
        self.obs_scale = torch.tensor(self.config.obs_scale, dtype=torch.float32)

    def initial_state(self, batch_size: int) -> Tensor:
        """Zeros [K, B, layers, hidden]."""
        cfg = self.config
        return torch.zeros(self.k, batch_size, cfg.gru_layers, cfg.gru_hidden)

    @torch.no_grad()
    def step(self, obs: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """obs [B, 5, 5, 3] (uint8), state [K, B, L, H] -> (logits [K, B, A], new state)."""
        b = obs.shape[0]
        x = (obs.float() * self.obs_scale).permute(0, 3, 1, 2)
        x = F.relu(F.conv2d(x, self.conv1_w, self.conv1_b, padding=1))
        x = F.relu(F.conv2d(x, self.conv2_w, self.conv2_b, padding=1, groups=self.k))
        x = F.adaptive_avg_pool2d(x, self.config.pool_size)
        x = x.reshape(b, self.k, self.config.cnn_features).transpose(0, 1)  # [K, B, 1024]
        finals = []
        for layer, (w_ih_t, w_hh_t, b_ih, b_hh) in enumerate(self.gru):
            h = state[:, :, layer]
            gi_r, gi_z, gi_n = torch.baddbmm(b_ih, x, w_ih_t).chunk(3, dim=-1)
            gh_r, gh_z, gh_n = torch.baddbmm(b_hh, h, w_hh_t).chunk(3, dim=-1)
            r = torch.sigmoid(gi_r + gh_r)
            z = torch.sigmoid(gi_z + gh_z)
            n = torch.tanh(gi_n + r * gh_n)
            x = n + z * (h - n)  # (1 - z) * n + z * h
            finals.append(x)
        (w0, b0), (w1, b1) = self.heads
        hidden = F.relu(torch.baddbmm(b0, x, w0))
        return torch.baddbmm(b1, hidden, w1), torch.stack(finals, dim=2)


@dataclass(frozen=True)
class EnsembleConfig(EstimatorConfig):
    """`batched`: one stacked forward for all members (else K sequential `Policy.step`s)."""

    batched: bool = True


class EnsembleEstimator(BaseEstimator):
    """Variance of K members' logits (`ensemble`) or log-probabilities (`ensemble_logprob`).

    Raw-logit variance also counts per-member constant offsets that softmax ignores; the
    log-softmax variant removes them (each member's log-probs are its logits minus a constant).
    """

    def __init__(
        self,
        members: Sequence[Policy],
        config: EnsembleConfig | None = None,
        space: Space = "logits",
    ):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        if space not in ("logits", "logprob"):
            raise ValueError(f"space must be 'logits' or 'logprob', got {space!r}")
        self.config = config or EnsembleConfig()
        self.space: Space = space
        self.name = "ensemble" if space == "logits" else "ensemble_logprob"
        self.members = list(members)
        self.stacked = StackedMembers([m.net for m in self.members])  # checks configs agree
        self.obs_shape = self.stacked.config.obs_shape
        self._state: Tensor | None = None

    @classmethod
    def from_stage_outputs(
        cls,
        config: EnsembleConfig | None = None,
        outputs: StageOutputs | None = None,
        space: Space = "logits",
    ) -> EnsembleEstimator:
        """Load the K member checkpoints of stage 1 (`outputs.member_checkpoints`)."""
        paths = () if outputs is None else outputs.member_checkpoints
        if len(paths) < 2:
            raise ArtifactError(
                f"method 'ensemble' needs >= 2 StageOutputs.member_checkpoints, got {len(paths)}"
            )
        return cls([Policy.from_checkpoint(p) for p in paths], config, space)

    @property
    def state(self) -> Tensor | None:
        """The members' GRU states [K, B, layers, H] (`None` before `reset`)."""
        return self._state

    def _reset(self, batch_size: int) -> None:
        """All members' GRU states back to zeros."""
        self._state = self.stacked.initial_state(batch_size)

    def _reset_envs(self, mask: np.ndarray) -> None:
        """Zero every member's GRU state for the masked environments."""
        assert self._state is not None
        reset = torch.from_numpy(mask)[None, :, None, None]
        self._state = torch.where(reset, torch.zeros_like(self._state), self._state)

    def member_logits(self, obs: np.ndarray) -> np.ndarray:
        """Advance every member one step on obs [B, 5, 5, 3]; float32 logits [K, B, A]."""
        assert self._state is not None
        obs_t = torch.from_numpy(obs)
        if self.config.batched:
            logits, self._state = self.stacked.step(obs_t, self._state)
            return logits.numpy()
        outs = [m.step(obs, self._state[k]) for k, m in enumerate(self.members)]
        self._state = torch.stack([o.state for o in outs])
        return np.stack([o.logits for o in outs])

    def _score(self, obs: np.ndarray, step_out: StepOut) -> np.ndarray:
        """Eq. 3 on this step's member outputs."""
        return ensemble_score(self.member_logits(obs), self.space)
