"""Estimator cost per evaluation step against the base policy in the same run, and the epinet fit.

.venv/bin/python benchmarks/bench_estimators.py [--members 5] [--steps 50000] [--epochs 100]

Per step at batch 1 and 64: the base policy's own forward (the baseline), each estimator's
`score` (the ensemble as one K-member forward, `agents.MemberBatch`, and as K sequential
`Policy.step`s), then stage 2 at paper scale: the frozen base policy's rollout and the epinet
fit. Untrained networks: the cost does not depend on the weights. torch runs on one thread
(two threads contend on a shared 2-core machine).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import torch

from agents import Policy, PPOGRUNet
from core.estimator_data import collect_features
from core.rollout import LoopConfig
from envs import HazardGridEnv
from envs.spec import EnvSpec
from estimators import (
    EnsembleConfig,
    EnsembleEstimator,
    EntropyEstimator,
    RandomEstimator,
    StepContext,
)
from estimators.epinet import (
    EpinetConfig,
    EpinetEstimator,
    EpinetNetworkConfig,
    EpinetTrainConfig,
    fit,
    initial_params,
)


def per_call(fn: Callable[[], object], repeats: int, inner: int) -> tuple[float, float]:
    """(median, min) seconds per call over `repeats` blocks of `inner` calls, after a warm-up."""
    for _ in range(max(3, inner // 4)):
        fn()
    blocks = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        blocks.append((time.perf_counter() - t0) / inner)
    return float(np.median(blocks)), float(np.min(blocks))


def observations(batch: int, seed: int = 0) -> np.ndarray:
    """A batch of real observations a few random steps into seeded episodes."""
    rng = np.random.default_rng(seed)
    out = np.empty((batch, 5, 5, 3), dtype=np.uint8)
    for i in range(batch):
        env = HazardGridEnv()
        obs, _ = env.reset(seed=seed + i)
        for _ in range(int(rng.integers(0, 4))):
            step_obs, _, terminated, truncated, _ = env.step(int(rng.integers(0, 3)))
            if terminated or truncated:
                break
            obs = step_obs
        out[i] = obs
    return out


def seeded_policy(seed: int) -> Policy:
    """An untrained default-size PPO-GRU (the paper's architecture)."""
    torch.manual_seed(seed)
    return Policy(PPOGRUNet())


Rows = dict[str, list[tuple[float, float]]]  # row name -> (median, min) s per batch size


def main() -> None:
    """Print the per-step table, the ratios, and the stage-2 figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=5)
    parser.add_argument("--steps", type=int, default=50_000, help="epinet rollout steps")
    parser.add_argument("--epochs", type=int, default=100, help="epinet fit epochs")
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)

    base = seeded_policy(1000)
    members = [seeded_policy(k) for k in range(args.members)]
    print(f"per evaluation step (median / min over {args.repeats} blocks), K = {args.members}")
    print(f"{'':32s}{'batch 1':>22s}{'batch 64':>22s}")
    rows, compile_s = time_scores(base, members, args.repeats)
    print_scores(rows, compile_s)
    time_stage2(base, args.steps, args.epochs)


def time_scores(base: Policy, members: list[Policy], repeats: int) -> tuple[Rows, dict[int, float]]:
    """Per-step seconds of the base policy and each estimator at batch 1 and 64, and the
    epinet's first call (its compile) at each."""
    params = initial_params(EpinetNetworkConfig(), seed=0)
    rows: Rows = {}
    compile_s: dict[int, float] = {}
    for batch in (1, 64):
        inner = 200 if batch == 1 else 50
        obs = observations(batch)
        state = base.initial_state(batch)
        out = base.step(obs, state)
        context = StepContext.first_steps(np.arange(batch))
        rows.setdefault("base policy step (baseline)", []).append(
            per_call(lambda: base.step(obs, state), repeats, inner)  # noqa: B023
        )
        estimators = {
            "ensemble, batched": EnsembleEstimator(members, EnsembleConfig(batched=True)),
            "ensemble, sequential": EnsembleEstimator(members, EnsembleConfig(batched=False)),
            "epinet (M = 10)": EpinetEstimator(params, EpinetConfig()),
            "entropy": EntropyEstimator(),
            "random": RandomEstimator(),
        }
        for name, est in estimators.items():
            est.reset(batch)
            if name.startswith("epinet"):
                t0 = time.perf_counter()
                est.score(obs, out, context)
                compile_s[batch] = time.perf_counter() - t0
            rows.setdefault(name, []).append(
                per_call(
                    lambda est=est: est.score(obs, out, context),  # noqa: B023
                    repeats,
                    inner,
                )
            )
    return rows, compile_s


def print_scores(rows: Rows, compile_s: dict[int, float]) -> None:
    """Print the per-step table, each estimator's ratio to the base policy, and the epinet's."""
    for name, cells in rows.items():
        text = "".join(f"{1e3 * med:10.3f} / {1e3 * low:6.3f} ms" for med, low in cells)
        print(f"{name:32s}{text}")
    base_t = [med for med, _ in rows["base policy step (baseline)"]]
    for name in ("ensemble, batched", "ensemble, sequential", "epinet (M = 10)"):
        ratios = "   ".join(
            f"batch {b}: {med / bt:5.2f}x"
            for b, (med, _), bt in zip((1, 64), rows[name], base_t, strict=True)
        )
        print(f"{name + ' / base policy':42s}{ratios}")
    pairs = zip(rows["ensemble, sequential"], rows["ensemble, batched"], strict=True)
    speedup = [s[0] / b[0] for s, b in pairs]
    print(
        f"ensemble sequential / batched: batch 1: {speedup[0]:.2f}x   batch 64: {speedup[1]:.2f}x"
    )
    epi64 = rows["epinet (M = 10)"][1]
    print(
        f"epinet score at batch 64: {1e3 * epi64[0]:.3f} ms median, {1e3 * epi64[1]:.3f} ms min"
        f" (target <= 0.2 ms); first call (compile) {compile_s[1]:.2f} s at batch 1,"
        f" {compile_s[64]:.2f} s at batch 64"
    )


def time_stage2(base: Policy, steps: int, epochs: int) -> None:
    """Time and print stage 2 at this scale: the base policy's rollout, then the epinet fit."""
    t0 = time.perf_counter()
    seeds = range(steps)  # every episode lasts at least one step
    data = collect_features(base, steps, seeds, LoopConfig(batch_size=32), EnvSpec())
    rollout_s = time.perf_counter() - t0
    print(
        f"epinet data: {steps} rollout steps of the base policy (32 envs) in {rollout_s:.1f} s"
        f" ({steps / rollout_s:.0f} steps/s, {len(np.unique(data.episode_seed))} episodes)"
    )
    train = EpinetTrainConfig(epochs=epochs)
    result = fit(data.features, data.entropy, EpinetNetworkConfig(), train)
    n_updates = epochs * (steps // train.batch_size)
    print(
        f"epinet fit: {steps} samples x {epochs} epochs (batch {train.batch_size},"
        f" {n_updates} updates) in {result.wall_s:.1f} s (target <= 120 s),"
        f" {1e3 * result.wall_s / n_updates:.2f} ms/update incl. compile;"
        f" loss {result.loss_history[0]:.4f} -> {result.loss_history[-1]:.4f}"
    )


if __name__ == "__main__":
    main()
