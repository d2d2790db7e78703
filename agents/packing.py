"""RLlib's zero-padded BPTT chunks as a packed sequence, so the learner computes no padded step.

RLlib cuts each episode fragment into chunks of `max_seq_len` steps and zero-pads the last one
(`AddTimeDimToBatchAndZeroPad`): every padded step then costs a whole forward and backward of
the network. A `Packing` lays the real steps out time-major with the chunks sorted by length,
longest first (`torch.nn.utils.rnn.PackedSequence`'s layout): step t holds the first
`batch_sizes[t]` chunks, those longer than t. The CNN, the input projections and the heads run
on the N real steps; the recurrence (`GRULayerFunction`) on a batch that shrinks as chunks end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class Packing:
    """Where each real step of a padded [B, T] batch lives in the packed [N] layout."""

    order: Tensor  # [C] the non-empty chunks (rows of the padded batch), longest first
    batch_sizes: tuple[int, ...]  # per step t < longest chunk: how many chunks are longer than t
    src: Tensor  # [N] flat padded index b * T + t of each packed step
    steps: int  # T, the padded batch's time dimension

    @property
    def real_steps(self) -> int:
        """N, the number of steps that are not padding."""
        return int(self.src.numel())

    def pack(self, padded: Tensor) -> Tensor:
        """[B, T, ...] -> [N, ...]: the real steps, time-major, longest chunk first."""
        return padded.reshape(-1, *padded.shape[2:]).index_select(0, self.src)

    def unpack(self, real: Tensor, batch: int) -> Tensor:
        """[N, ...] in packed order -> [B, T, ...], zero at padded steps."""
        if real.shape[0] != self.real_steps:
            raise ValueError(f"expected {self.real_steps} packed steps, got {real.shape[0]}")
        out = real.new_zeros((batch * self.steps, *real.shape[1:]))
        return out.index_copy(0, self.src, real).view(batch, self.steps, *real.shape[1:])


def pack_chunks(seq_lens: Tensor | np.ndarray, steps: int) -> Packing:
    """The packed layout of a padded batch whose row b holds `seq_lens[b]` real steps (a prefix)."""
    lens = np.asarray(seq_lens.cpu() if isinstance(seq_lens, Tensor) else seq_lens, dtype=np.int64)
    if lens.ndim != 1:
        raise ValueError(f"seq_lens must be 1-D, got shape {lens.shape}")
    if lens.size and (lens.min() < 0 or lens.max() > steps):
        raise ValueError(f"seq_lens must lie in [0, {steps}], got {lens.min()}..{lens.max()}")
    order = np.argsort(-lens, kind="stable")
    order = order[lens[order] > 0]
    sorted_lens = lens[order]
    longest = int(sorted_lens[0]) if order.size else 0
    sizes = [int((sorted_lens > t).sum()) for t in range(longest)]
    src = np.concatenate(
        [order[:size] * steps + t for t, size in enumerate(sizes)] or [np.zeros(0, np.int64)]
    )
    return Packing(
        order=torch.from_numpy(order),
        batch_sizes=tuple(sizes),
        src=torch.from_numpy(src),
        steps=steps,
    )
