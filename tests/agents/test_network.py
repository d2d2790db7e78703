"""PPO-GRU network: the paper's shapes, the hand-unrolled GRU, resets, pooling, bf16, members."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch

from agents.network import (
    NetworkConfig,
    PPOGRUNet,
    adaptive_pool_matrix,
    cpu_has_bf16,
    forward_members,
    gru_unroll,
    resolve_compute_dtype,
    stack_members,
)

SMALL = NetworkConfig(conv_channels=(8, 16), gru_hidden=32, head_hidden=16)


@pytest.fixture(scope="module")
def net() -> PPOGRUNet:
    torch.manual_seed(0)
    return PPOGRUNet()


def obs_batch(b: int, t: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 11, (b, t, 5, 5, 3), dtype=torch.uint8, generator=g)


def test_paper_architecture_and_shapes(net):
    cfg = net.config
    assert (cfg.conv_channels, cfg.pool_size, cfg.gru_hidden, cfg.gru_layers) == (
        (32, 64),
        4,
        512,
        2,
    )
    assert cfg.cnn_features == 1024 and net.gru.input_size == 1024
    assert [m.out_features for m in net.actor if isinstance(m, torch.nn.Linear)] == [256, 3]
    assert [m.out_features for m in net.critic if isinstance(m, torch.nn.Linear)] == [256, 1]
    logits, values, features, state = net(obs_batch(4, 6), net.initial_state(4))
    assert logits.shape == (4, 6, 3) and values.shape == (4, 6)
    assert features.shape == (4, 6, 512) and state.shape == (4, 2, 512)
    assert 4.0e6 < sum(p.numel() for p in net.parameters()) < 4.5e6


def test_parameter_names_shapes_and_order_are_the_checkpoints(net):
    # Checkpoints hold this state_dict; the registration order is also the initialisation order.
    gru = [
        (f"gru.{kind}_{part}_l{k}", shape)
        for k, i in ((0, 1024), (1, 512))
        for kind, part, shape in (
            ("weight", "ih", (1536, i)),
            ("weight", "hh", (1536, 512)),
            ("bias", "ih", (1536,)),
            ("bias", "hh", (1536,)),
        )
    ]
    heads = [
        (f"{head}.{i}.{kind}", shape)
        for head, out in (("actor", 3), ("critic", 1))
        for i, size in ((0, (256, 512)), (2, (out, 256)))
        for kind, shape in (("weight", size), ("bias", size[:1]))
    ]
    expected = [
        ("encoder.0.weight", (32, 3, 3, 3)),
        ("encoder.0.bias", (32,)),
        ("encoder.2.weight", (64, 32, 3, 3)),
        ("encoder.2.bias", (64,)),
        *gru,
        *heads,
    ]
    assert [(k, tuple(v.shape)) for k, v in net.state_dict().items()] == expected
    torch.manual_seed(0)
    again = PPOGRUNet().state_dict()
    assert all(torch.equal(again[k], v) for k, v in net.state_dict().items())


def test_hand_unrolled_gru_equals_torch_gru(net):
    x = torch.rand(3, 7, 1024)
    h0 = torch.randn(3, 2, 512)
    ref_out, ref_h = net.gru(x, h0.transpose(0, 1).contiguous())
    out, h = gru_unroll(x, h0, net.gru_weights())
    torch.testing.assert_close(out, ref_out, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(h, ref_h.transpose(0, 1), atol=1e-5, rtol=1e-5)


def test_a_reset_restarts_the_sequence_from_the_initial_state(net):
    obs = obs_batch(2, 8, seed=1)
    h0 = torch.randn(2, 2, 512)
    reset = torch.zeros(2, 8, dtype=torch.bool)
    reset[0, 5] = True
    logits, _, _, _ = net(obs, h0, reset)
    fresh, _, _, _ = net(obs[:1, 5:], net.initial_state(1))
    torch.testing.assert_close(logits[0, 5:], fresh[0], atol=1e-5, rtol=1e-5)
    plain, _, _, _ = net(obs, h0)
    torch.testing.assert_close(logits[1], plain[1])  # the other row is untouched
    torch.testing.assert_close(logits[0, :5], plain[0, :5])
    assert (logits[0, 5:] - plain[0, 5:]).abs().max() > 1e-4  # and the reset mattered


def test_stacked_members_unroll_like_each_member(net):
    torch.manual_seed(1)
    members = [PPOGRUNet() for _ in range(3)]
    x = torch.randn(5, 4, 1024)
    h0 = torch.randn(3, 5, 2, 512)
    keep = (torch.rand(3, 5, 4) > 0.3).float()
    stacked = [
        tuple(torch.stack([m.gru_weights()[k][i] for m in members]) for i in range(4))
        for k in range(2)
    ]
    out, h = gru_unroll(x.expand(3, -1, -1, -1), h0, stacked, keep)
    for k, m in enumerate(members):
        ref_out, ref_h = gru_unroll(x, h0[k], m.gru_weights(), keep[k])
        torch.testing.assert_close(out[k], ref_out, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(h[k], ref_h, atol=1e-5, rtol=1e-5)


def reference_forward(net: PPOGRUNet, obs, state, reset):
    """The network as plain torch modules (nn.Conv2d, nn.Linear): what one agent must compute."""
    bf16 = net.config.compute_dtype == "bfloat16"
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        x = obs.reshape(-1, 5, 5, 3).float() * net.obs_scale
        x = net.encoder(x.permute(0, 3, 1, 2))
        x = torch.matmul(x.flatten(2), net.pool_matrix.to(x.dtype)).reshape(*obs.shape[:2], -1)
    keep = 1.0 - reset.float()
    low = torch.bfloat16 if bf16 else None
    features, h = gru_unroll(x.float(), state, net.gru_weights(), keep, low)
    return net.actor(features), net.critic(features).squeeze(-1), features, h


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_one_agent_computes_the_plain_modules_bit_for_bit(dtype):
    # K = 1 must train exactly as the modules would: same outputs and gradients to the bit.
    torch.manual_seed(5)
    net = PPOGRUNet(NetworkConfig(compute_dtype=dtype))
    obs = obs_batch(6, 8, seed=5)
    reset = torch.rand(6, 8) < 0.2
    state = torch.randn(6, 2, 512) * 0.5
    weights = [torch.randn(s) for s in ((6, 8, 3), (6, 8), (6, 8, 512), (6, 2, 512))]
    results = []
    for fn in (net, lambda *a: reference_forward(net, *a)):
        net.zero_grad()
        outs = fn(obs, state, reset)
        sum((o * w).sum() for o, w in zip(outs, weights, strict=True)).backward()
        results.append((outs, [p.grad.clone() for p in net.parameters()]))
    (got, got_grads), (want, want_grads) = results
    assert all(torch.equal(a, b) for a, b in zip(got, want, strict=True))
    assert all(torch.equal(a, b) for a, b in zip(got_grads, want_grads, strict=True))
    features = torch.randn(4, 512)
    assert torch.equal(net.value(features), net.critic(features).squeeze(-1))


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_stacked_members_forward_like_each_member(dtype):
    config = NetworkConfig(
        conv_channels=(8, 16), gru_hidden=32, head_hidden=16, compute_dtype=dtype
    )
    torch.manual_seed(2)
    nets = [PPOGRUNet(config) for _ in range(3)]
    params = stack_members(nets)
    assert params.members == 3 and params.conv2_weight.shape == (48, 8, 3, 3)
    obs = obs_batch(5, 6, seed=3)
    reset = torch.rand(5, 6) < 0.3
    state = torch.randn(3, 5, 2, 32)
    with torch.no_grad():
        got = forward_members(params, obs, state, 1.0 - reset.float())
        for k, net in enumerate(nets):
            want = net(obs, state[k], reset)
            for a, b in zip(got, want, strict=True):
                if dtype == "float32":
                    torch.testing.assert_close(a[k], b, atol=1e-5, rtol=1e-5)
                else:  # bf16 products: the batched and plain kernels round differently
                    assert (a[k] - b).abs().max() < 0.02 * (b.abs().max() + 1e-3) + 1e-3
    assert [o.shape for o in got] == [(3, 5, 6, 3), (3, 5, 6), (3, 5, 6, 32), (3, 5, 2, 32)]


def test_stacking_needs_one_config_and_a_matching_state():
    torch.manual_seed(0)
    with pytest.raises(ValueError, match="at least one"):
        stack_members([])
    with pytest.raises(ValueError, match="member 1 has config"):
        stack_members([PPOGRUNet(SMALL), PPOGRUNet()])
    bf16 = dataclasses.replace(SMALL, compute_dtype="bfloat16")
    with pytest.raises(ValueError, match="member 1 has config"):
        stack_members([PPOGRUNet(SMALL), PPOGRUNet(bf16)])
    params = stack_members([PPOGRUNet(SMALL), PPOGRUNet(SMALL)])
    with pytest.raises(ValueError, match="state must have shape"):
        forward_members(params, obs_batch(2, 1), torch.zeros(2, 2, 32))


@pytest.mark.parametrize(("size", "out"), [((5, 5), 4), ((7, 7), 3), ((5, 5), 5), ((6, 4), 2)])
def test_pool_matrix_equals_adaptive_avg_pool(size, out):
    x = torch.randn(2, 8, *size)
    ref = torch.nn.AdaptiveAvgPool2d(out)(x).flatten(2)
    got = torch.matmul(x.flatten(2), adaptive_pool_matrix(size, out))
    torch.testing.assert_close(got, ref)


def test_bfloat16_compute_stays_close_and_returns_float32(net):
    fast = PPOGRUNet(NetworkConfig(compute_dtype="bfloat16"))
    fast.load_state_dict(net.state_dict())
    obs, h = obs_batch(8, 5, seed=2), torch.randn(8, 2, 512) * 0.5
    ref = net(obs, h)
    got = fast(obs, h)
    for a, b in zip(ref, got, strict=True):
        assert b.dtype == torch.float32
        assert (a - b).abs().max() < 0.05 * (a.abs().max() + 1e-3) + 1e-3


def test_auto_compute_dtype_follows_the_cpu():
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():  # Linux: the kernel's own flags agree with torch's check
        flags = set(cpuinfo.read_text().split())
        assert cpu_has_bf16() == bool(flags & {"avx512_bf16", "amx_tile"})
    expected = "bfloat16" if cpu_has_bf16() else "float32"
    assert resolve_compute_dtype("auto") == expected
    assert NetworkConfig(compute_dtype="auto").resolved().compute_dtype == expected
    assert NetworkConfig(compute_dtype="bfloat16").resolved().compute_dtype == "bfloat16"
    with pytest.raises(ValueError, match="compute_dtype"):
        resolve_compute_dtype("fp8")


def test_a_network_runs_only_a_resolved_dtype():
    # "auto" is resolved once where the agent trains (PPOGRUModule.setup), never by the network.
    with pytest.raises(ValueError, match="resolve it first"):
        PPOGRUNet(NetworkConfig(compute_dtype="auto"))
    assert PPOGRUNet(NetworkConfig(compute_dtype="bfloat16")).config.compute_dtype == "bfloat16"


def test_config_is_validated():
    with pytest.raises(ValueError, match="gru_hidden"):
        NetworkConfig(gru_hidden=0)
    with pytest.raises(ValueError, match="compute_dtype"):
        NetworkConfig(compute_dtype="float16")
    with pytest.raises(ValueError, match="obs_scale"):
        NetworkConfig(obs_scale=(1.0, 1.0))
    assert NetworkConfig.from_dict(NetworkConfig(head_hidden=8).to_dict()).head_hidden == 8
    with pytest.raises(ValueError, match="expected observations"):
        PPOGRUNet()(torch.zeros(1, 1, 7, 7, 3, dtype=torch.uint8), torch.zeros(1, 2, 512))


def test_a_view_wider_than_the_network_reads_is_refused_and_the_widest_runs():
    from agents.network import MAX_VIEW

    with pytest.raises(ValueError, match=f"views of at most {MAX_VIEW}x{MAX_VIEW}"):
        NetworkConfig(obs_shape=(MAX_VIEW + 2, MAX_VIEW + 2, 3))
    with pytest.raises(ValueError, match="at most"):
        NetworkConfig(obs_shape=(1001, 1001, 3))
    wide = dataclasses.replace(SMALL, obs_shape=(MAX_VIEW, MAX_VIEW, 3))
    net = PPOGRUNet(wide)
    obs = torch.zeros((2, 1, MAX_VIEW, MAX_VIEW, 3), dtype=torch.uint8)
    logits, *_ = net(obs, net.initial_state(2))
    assert logits.shape == (2, 1, 3)
