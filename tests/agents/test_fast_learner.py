"""The fast learner's parts: packed layout, hand-written GRU backward, packed trunk vs reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.gru_autograd import gru_layer_packed
from agents.network import NetworkConfig, PPOGRUNet, gru_unroll
from agents.packing import pack_chunks

LENGTHS = [8, 3, 0, 8, 5, 1, 7, 8, 2]  # a zero-length row, full and ragged chunks


def test_packing_is_time_major_longest_first_and_round_trips():
    steps = 8
    packing = pack_chunks(torch.tensor(LENGTHS), steps)
    lens = np.array(LENGTHS)
    assert packing.real_steps == lens.sum()
    assert packing.batch_sizes == tuple(int((lens > t).sum()) for t in range(steps))
    assert list(packing.order) == sorted(np.nonzero(lens)[0], key=lambda b: -lens[b])
    # Step t holds the first batch_sizes[t] chunks of `order`, at step t.
    src, start = packing.src.numpy(), 0
    for t, size in enumerate(packing.batch_sizes):
        np.testing.assert_array_equal(src[start : start + size], packing.order[:size] * steps + t)
        start += size
    padded = torch.randn(len(LENGTHS), steps, 3)
    real = torch.arange(steps)[None, :] < torch.tensor(LENGTHS)[:, None]
    round_trip = packing.unpack(packing.pack(padded), len(LENGTHS))
    torch.testing.assert_close(round_trip, padded * real[..., None], rtol=0, atol=0)
    assert sorted(src.tolist()) == sorted(np.flatnonzero(real.numpy().ravel()).tolist())


def test_packing_refuses_bad_lengths():
    with pytest.raises(ValueError, match=r"\[0, 4\]"):
        pack_chunks(torch.tensor([5, 1]), 4)
    with pytest.raises(ValueError, match="1-D"):
        pack_chunks(np.ones((2, 2)), 4)
    with pytest.raises(ValueError, match="expected 3 packed steps"):
        pack_chunks(torch.tensor([2, 1]), 4).unpack(torch.zeros(2, 1), 2)
    assert pack_chunks(torch.tensor([0, 0]), 4).real_steps == 0


def _packed_layer_inputs(dtype=torch.float64, hidden=5, inputs=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    lens = torch.tensor([6, 2, 6, 4, 1])
    packing = pack_chunks(lens, 6)
    b, t = len(lens), 6
    x = torch.randn(b, t, inputs, dtype=dtype, generator=g)
    weights = [
        torch.randn(3 * hidden, inputs, dtype=dtype, generator=g),
        torch.randn(3 * hidden, hidden, dtype=dtype, generator=g),
        torch.randn(3 * hidden, dtype=dtype, generator=g),
        torch.randn(3 * hidden, dtype=dtype, generator=g),
    ]
    h0 = torch.randn(b, 1, hidden, dtype=dtype, generator=g)
    keep = (torch.rand(b, t, generator=g) > 0.25).to(dtype)
    return packing, x, weights, h0, keep


def test_packed_gru_layer_computes_the_unrolled_gru_on_every_real_step():
    packing, x, (w_ih, w_hh, b_ih, b_hh), h0, keep = _packed_layer_inputs()
    ref, _ = gru_unroll(x, h0, [(w_ih, w_hh, b_ih, b_hh)], keep)
    gi = packing.pack(x) @ w_ih.t() + b_ih
    h0_p = h0[:, 0].index_select(0, packing.order)
    out = gru_layer_packed(gi, h0_p, w_hh, b_hh, packing.pack(keep), packing.batch_sizes)
    torch.testing.assert_close(out, packing.pack(ref), rtol=1e-12, atol=1e-12)


def test_the_hand_written_backward_matches_finite_differences():
    packing, x, (w_ih, w_hh, b_ih, b_hh), h0, keep = _packed_layer_inputs()
    gi = (packing.pack(x) @ w_ih.t() + b_ih).requires_grad_()
    h0_p = h0[:, 0].index_select(0, packing.order).requires_grad_()
    w_hh.requires_grad_()
    b_hh.requires_grad_()
    keep_p = packing.pack(keep)

    def layer(gi, h0, w_hh, b_hh):
        return gru_layer_packed(gi, h0, w_hh, b_hh, keep_p, packing.batch_sizes)

    assert torch.autograd.gradcheck(layer, (gi, h0_p, w_hh, b_hh))
    # and without resets (keep None)
    no_resets = lambda *a: gru_layer_packed(*a, None, packing.batch_sizes)  # noqa: E731
    assert torch.autograd.gradcheck(no_resets, (gi, h0_p, w_hh, b_hh))


def test_packed_gru_layer_checks_its_inputs():
    packing, x, (w_ih, w_hh, b_ih, b_hh), h0, keep = _packed_layer_inputs()
    gi = packing.pack(x) @ w_ih.t() + b_ih
    h0_p = h0[:, 0].index_select(0, packing.order)
    with pytest.raises(ValueError, match="gi must be"):
        gru_layer_packed(gi[:-1], h0_p, w_hh, b_hh, None, packing.batch_sizes)
    with pytest.raises(ValueError, match="h0 must be"):
        gru_layer_packed(gi, h0_p[:-1], w_hh, b_hh, None, packing.batch_sizes)
    with pytest.raises(ValueError, match="must not increase"):
        gru_layer_packed(gi, h0_p, w_hh, b_hh, None, tuple(reversed(packing.batch_sizes)))
    with pytest.raises(ValueError, match="keep must be"):
        gru_layer_packed(gi, h0_p, w_hh, b_hh, keep, packing.batch_sizes)


def _agent_batch(seed: int = 0, b: int = 12, t: int = 8):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 11, (b, t, 5, 5, 3), dtype=torch.uint8, generator=g)
    lens = torch.randint(1, t + 1, (b,), generator=g)
    lens[:3] = t
    state = 0.3 * torch.randn(b, 2, 512, generator=g)
    reset = (torch.rand(b, t, generator=g) < 0.15).float()
    return obs, lens, state, reset


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_packed_trunk_equals_the_padded_forward_and_its_gradients(dtype):
    torch.manual_seed(0)
    net = PPOGRUNet(NetworkConfig(compute_dtype=dtype))
    obs, lens, state, reset = _agent_batch()
    b, t = reset.shape
    real = torch.arange(t)[None, :] < lens[:, None]
    packing = pack_chunks(lens, t)

    def reference():
        logits, values, features, _ = net(obs, state, reset)
        return logits, values, features

    def packed():
        features = net.packed_features(obs, state, reset, packing)
        return (
            packing.unpack(net.logits(features), b),
            packing.unpack(net.value(features), b),
            packing.unpack(features, b),
        )

    def grads(forward):
        net.zero_grad()
        logits, values, features = forward()
        weights = torch.linspace(0.5, 1.5, 3)
        loss = (logits * weights).mul(real[..., None]).sum() + values.mul(real).square().sum()
        loss.backward()
        return (logits, values, features), {n: p.grad.clone() for n, p in net.named_parameters()}

    (l_ref, v_ref, f_ref), g_ref = grads(reference)
    (l_new, v_new, f_new), g_new = grads(packed)
    tol = 1e-5 if dtype == "float32" else 2e-2  # bf16 products: rounding of a different order
    torch.testing.assert_close(l_new[real], l_ref[real], rtol=tol, atol=tol)
    torch.testing.assert_close(v_new[real], v_ref[real], rtol=tol, atol=tol)
    torch.testing.assert_close(f_new[real], f_ref[real], rtol=tol, atol=tol)
    assert not f_new[~real].any()  # padded steps: zero, never computed
    for name, grad in g_ref.items():
        scale = grad.abs().max().clamp_min(1e-12)
        err = ((g_new[name] - grad).abs().max() / scale).item()
        assert err < (1e-4 if dtype == "float32" else 0.1), (name, err)
