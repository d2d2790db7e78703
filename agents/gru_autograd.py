"""One GRU layer's recurrence over a packed sequence, as an autograd Function with its backward.

`gru_unroll` in `agents/network.py` lets autograd record ~12 nodes per step and layer; its
backward then adds the recurrent weight gradient as one rank-B update per step (T small matmuls
and T accumulations into a 3H x H buffer). This Function runs the same forward arithmetic on
the packed layout of `agents/packing.py` (step t: the first `batch_sizes[t]` chunks), saves the
gates, and in backward walks the steps once for the state gradient only; the weight and bias
gradients are then one matmul and one sum over all N real steps (as cuDNN does).

The recurrence, per step t (`nn.GRU`'s (r, z, n) gate order, `gi` the input projections):
    p    = h_{t-1} * k_t       (k_t = 0: the rollout's reset before step t; h_{-1} = h0)
    r, z = sigmoid(gi_r + p W_hr + b_hr), sigmoid(gi_z + p W_hz + b_hz)
    n    = tanh(gi_n + r * (p W_hn + b_hn))
    h_t  = n + z * (p - n)
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor


def _offsets(batch_sizes: tuple[int, ...]) -> list[int]:
    """Where each step's rows begin in the packed layout."""
    out, total = [], 0
    for size in batch_sizes:
        out.append(total)
        total += size
    return out


class GRULayerFunction(torch.autograd.Function):
    """(gi [N, 3H], h0 [C, H], w_hh [3H, H], b_hh [3H], keep [N] | None, batch_sizes, low) -> out.

    gi, keep and the output [N, H] are packed (step t's rows at offset sum(batch_sizes[:t])),
    h0 holds the C chunks' initial states in packed order (longest first). `low` runs the
    recurrent products in that dtype (None: the inputs'; bfloat16 as `gru_unroll` does it: gates
    and state in float32, products in bf16, the weight gradient one bf16 product over all steps).
    """

    @staticmethod
    def forward(ctx, gi, h0, w_hh, b_hh, keep, batch_sizes, low):  # type: ignore[override]
        hidden = w_hh.shape[1]
        w_t = w_hh.t() if low is None else w_hh.t().to(low)
        n_real = gi.shape[0]
        out = gi.new_empty(n_real, hidden)
        save = ctx.needs_input_grad[0] or ctx.needs_input_grad[2] or ctx.needs_input_grad[3]
        # Saved per packed step: the state the step started from, the gates and p W_hn + b_hn.
        prev, gates = (gi.new_empty(n_real, hidden), gi.new_empty(n_real, 4 * hidden))
        h = h0
        for start, size in zip(_offsets(batch_sizes), batch_sizes, strict=True):
            rows = slice(start, start + size)
            p = h[:size] if keep is None else h[:size] * keep[rows, None]
            if low is None:
                gh = torch.addmm(b_hh, p, w_t)
            else:
                gh = torch.mm(p.to(low), w_t).to(p.dtype) + b_hh
            gi_t = gi[rows]
            r = torch.sigmoid(gi_t[:, :hidden] + gh[:, :hidden])
            z = torch.sigmoid(gi_t[:, hidden : 2 * hidden] + gh[:, hidden : 2 * hidden])
            gh_n = gh[:, 2 * hidden :]
            n = torch.tanh(torch.addcmul(gi_t[:, 2 * hidden :], r, gh_n))
            h = torch.addcmul(n, z, p - n)
            out[rows] = h
            if save:
                prev[rows] = p
                g = gates[rows]
                g[:, :hidden], g[:, hidden : 2 * hidden] = r, z
                g[:, 2 * hidden : 3 * hidden], g[:, 3 * hidden :] = n, gh_n
        if save:
            ctx.save_for_backward(w_hh, prev, gates, keep if keep is not None else gi.new_empty(0))
            ctx.batch_sizes, ctx.low, ctx.has_keep = batch_sizes, low, keep is not None
            ctx.chunks = h0.shape[0]
        return out

    @staticmethod
    def backward(ctx, d_out):  # type: ignore[override]
        w_hh, prev, gates, keep = ctx.saved_tensors
        keep = keep if ctx.has_keep else None
        low, hidden = ctx.low, w_hh.shape[1]
        w_low = w_hh if low is None else w_hh.to(low)
        n_real = prev.shape[0]
        d_gh = prev.new_empty(n_real, 3 * hidden)  # d(p W_hh^T + b_hh) per packed step
        d_an = prev.new_empty(n_real, hidden)  # d(gi_n + r * gh_n)
        dh = prev.new_zeros(ctx.chunks, hidden)  # d(state after the step), all chunks
        sizes = ctx.batch_sizes
        for start, size in reversed(list(zip(_offsets(sizes), sizes, strict=True))):
            rows = slice(start, start + size)
            g = gates[rows]
            r, z = g[:, :hidden], g[:, hidden : 2 * hidden]
            n, gh_n = g[:, 2 * hidden : 3 * hidden], g[:, 3 * hidden :]
            dh_t = dh[:size] + d_out[rows]
            dan = dh_t * (1 - z) * (1 - n * n)
            dg = d_gh[rows]
            dg[:, :hidden] = dan * gh_n * r * (1 - r)
            dg[:, hidden : 2 * hidden] = dh_t * (prev[rows] - n) * z * (1 - z)
            dg[:, 2 * hidden :] = dan * r
            d_an[rows] = dan
            if low is None:
                dp = torch.addmm(dh_t * z, dg, w_hh)
            else:
                dp = torch.mm(dg.to(low), w_low).to(dh_t.dtype) + dh_t * z
            dh[:size] = dp if keep is None else dp * keep[rows, None]
        d_w_hh = None
        if ctx.needs_input_grad[2]:  # one product over all steps (bf16: one rounding, not T)
            d_w_hh = d_gh.t().mm(prev) if low is None else d_gh.t().to(low).mm(prev.to(low))
            d_w_hh = d_w_hh.to(w_hh.dtype)
        d_b_hh = d_gh.sum(0) if ctx.needs_input_grad[3] else None
        d_gi = torch.cat((d_gh[:, : 2 * hidden], d_an), dim=1) if ctx.needs_input_grad[0] else None
        return d_gi, dh, d_w_hh, d_b_hh, None, None, None


def gru_layer_packed(
    gi: Tensor,
    h0: Tensor,
    w_hh: Tensor,
    b_hh: Tensor,
    keep: Tensor | None,
    batch_sizes: tuple[int, ...],
    low: torch.dtype | None = None,
) -> Tensor:
    """`GRULayerFunction` with shape checks: packed outputs [N, H] of one GRU layer."""
    hidden = w_hh.shape[1]
    n_real = sum(batch_sizes)
    if gi.shape != (n_real, 3 * hidden):
        raise ValueError(f"gi must be [{n_real}, {3 * hidden}], got {tuple(gi.shape)}")
    if any(b > a for a, b in itertools.pairwise(batch_sizes)):
        raise ValueError(f"batch_sizes must not increase, got {batch_sizes}")
    if batch_sizes and h0.shape != (batch_sizes[0], hidden):
        raise ValueError(f"h0 must be [{batch_sizes[0]}, {hidden}], got {tuple(h0.shape)}")
    if keep is not None and keep.shape != (n_real,):
        raise ValueError(f"keep must be [{n_real}], got {tuple(keep.shape)}")
    return GRULayerFunction.apply(gi, h0, w_hh, b_hh, keep, tuple(batch_sizes), low)
