"""Matmul precision of the PPO-GRU network: bfloat16 against float32 on this CPU, one process.

    .venv/bin/python benchmarks/bench_dtype.py [--repeats 10]

Times one learner minibatch (forward + backward + Adam, the configs' 256 steps = 32 sequences
x max_seq_len 8) and one rollout step (batch 32, the configs' envs per runner) in each precision,
single-threaded as a Tune trial runs, and prints the bf16/fp32 time ratios beside the CPU's bf16
support. This is the measurement behind `compute_dtype: auto`: bf16 only where it is faster.
"""

from __future__ import annotations

import argparse
import time

import torch

from agents.network import NetworkConfig, PPOGRUNet, cpu_has_bf16, resolve_compute_dtype


def time_dtype(dtype: str, repeats: int) -> tuple[float, float]:
    """Seconds per learner minibatch and per rollout step of a fresh network in `dtype`."""
    torch.manual_seed(0)
    net = PPOGRUNet(NetworkConfig(compute_dtype=dtype))
    opt = torch.optim.Adam(net.parameters(), 1e-4)
    obs = torch.randint(0, 10, (32, 8, 5, 5, 3), dtype=torch.uint8)
    state = net.initial_state(32)
    reset = torch.rand(32, 8) < 0.05
    for i in range(repeats + 3):  # 3 warm-up steps
        if i == 3:
            start = time.perf_counter()
        logits, values, _, _ = net(obs, state, reset)
        (logits.square().mean() + values.square().mean()).backward()
        opt.step()
        opt.zero_grad()
    train = (time.perf_counter() - start) / repeats
    one = obs[:, :1]
    with torch.no_grad():
        for i in range(5 * repeats + 5):
            if i == 5:
                start = time.perf_counter()
            _, _, _, state = net(one, state)
    rollout = (time.perf_counter() - start) / (5 * repeats)
    return train, rollout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10, help="timed minibatches per dtype")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(
        f"CPU bf16 units (AVX512-BF16/AMX): {cpu_has_bf16()}; auto -> "
        f"{resolve_compute_dtype('auto')}"
    )
    times = {d: time_dtype(d, args.repeats) for d in ("float32", "bfloat16")}
    for dtype, (train, rollout) in times.items():
        print(
            f"{dtype:>9}: minibatch 256 {train * 1e3:7.1f} ms, rollout step b32 "
            f"{rollout * 1e3:6.2f} ms"
        )
    (t32, r32), (t16, r16) = times["float32"], times["bfloat16"]
    print(
        f"bf16 / fp32 time: minibatch {t16 / t32:.2f}x, rollout step {r16 / r32:.2f}x "
        f"(below 1: bf16 is faster)"
    )


if __name__ == "__main__":
    main()
