"""The deep ensemble (paper 3.4, eq. 3): disagreement of K PPO-GRU members' logits.

Each member carries its own GRU state [K, B, layers, H], advanced once per `score` call, in lock
step with the base policy and fed the same observations. `batched=True` runs the K members as
one K-member forward of the agents' network (`agents.MemberBatch`: first convs as one conv,
second convs as one grouped conv, GRU and actor head as bmm over the members); `batched=False`
runs K single-member `Policy.step`s, the baseline it is benchmarked against. Both run in the
compute dtype the members were trained in (stored with their checkpoints).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from agents import MemberBatch, Policy, StepOut
from estimators.base import (
    ArtifactError,
    BaseEstimator,
    EstimatorConfig,
    StageOutputs,
    StepContext,
)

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
        self.batch = MemberBatch([m.net for m in self.members])  # checks the configs agree
        self.obs_shape = self.batch.config.obs_shape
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
        self._state = self.batch.initial_state(batch_size)

    def _reset_envs(self, mask: np.ndarray) -> None:
        """Zero every member's GRU state for the masked environments."""
        assert self._state is not None
        self._state = self.batch.reset_state(self._state, mask)

    def env_states(self) -> Tensor | None:
        """The members' GRU states (a new tensor each step, so a reference is a snapshot)."""
        return self._state

    def env_state(self, states: Tensor, b: int) -> Tensor:
        """Env `b`'s members' states [K, layers, H]."""
        return states[:, b].clone()

    def set_env_state(self, b: int, state: Tensor) -> None:
        """Put env `b`'s members' states back."""
        assert self._state is not None
        self._state = self._state.clone()
        self._state[:, b] = state

    def member_logits(self, obs: np.ndarray) -> np.ndarray:
        """Advance every member one step on obs [B, 5, 5, 3]; float32 logits [K, B, A]."""
        assert self._state is not None
        if self.config.batched:
            logits, self._state = self.batch.step(obs, self._state)
            return logits
        outs = [m.step(obs, self._state[k]) for k, m in enumerate(self.members)]
        self._state = torch.stack([o.state for o in outs])
        return np.stack([o.logits for o in outs])

    def _score(self, obs: np.ndarray, step_out: StepOut, context: StepContext) -> np.ndarray:
        """Eq. 3 on this step's member outputs."""
        return ensemble_score(self.member_logits(obs), self.space)
