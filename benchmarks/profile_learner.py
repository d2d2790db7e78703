"""Where one learner update's time goes: torch profiler per op and per part of the network.

    .venv/bin/python benchmarks/profile_learner.py [--checkpoint CKPT] [--dtype float32]

For each learner ("reference": RLlib's zero-padded chunks through the autograd GRU, per-tensor
Adam; "fast": real steps only, hand-written GRU backward, fused Adam, rollout values for GAE)
builds the config's `base` trial as the train stage does, starts it from CKPT's weights (a
trained agent: its episode lengths), samples one train batch and profiles one whole update
(learner connector with GAE, 4 epochs of minibatches, optimizer) in one thread. Prints the
update's wall time (timed without the profiler) and padded-step share, and the shares of the
profiled torch-op time per part (the optimizer's ops by their `Optimizer.step` span, the rest
by their shapes: CNN, GRU, heads and loss, packing gathers) and per op. `--dtype bfloat16`
profiles the bf16 products (emulated, so slow, on a CPU without bf16 units).
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

import torch

from orchestrator.cli import load_config
from orchestrator.ray_session import ray_session
from orchestrator.training import build_ppo_config, trial_specs

GRU_DIMS = {512, 1024, 1536, 2048}  # hidden, CNN features / 2H, 3H gates, 4H saved gates
HEAD_DIMS = {256, 3}


def part_of(name: str, shapes: list) -> str:
    """Which part of the update an op belongs to, from its name and input shapes."""
    if "adam" in name.lower() or name.startswith("Optimizer"):
        return "optimizer"
    if "conv" in name or any(len(s) == 4 for s in shapes if s):
        return "CNN"
    dims = {d for s in shapes if s for d in s}
    if name in ("aten::index_select", "aten::index_copy", "aten::index", "aten::index_put_"):
        return "packing / gathers"
    if dims & HEAD_DIMS and not dims & {1024, 1536, 2048}:
        return "heads and loss"
    if dims & GRU_DIMS:
        return "GRU"
    return "other"


def profile_update(cfg, checkpoint: str | None) -> None:
    """Build the trial, sample one batch, profile one update; print the tables."""
    from ray.rllib.core.rl_module.rl_module import RLModule

    from agents.policy import resolve_module_dir

    algo = build_ppo_config(cfg, trial_specs(cfg)[0]).build_algo()
    try:
        local = algo.learner_group._learner
        if checkpoint is not None:
            state = RLModule.from_checkpoint(resolve_module_dir(Path(checkpoint))).get_state()
            local.module["default_policy"].set_state(state)
            algo.env_runner.module.set_state(state)
        ppo = cfg.ppo

        def update() -> tuple[float, float]:
            episodes = algo.env_runner.sample(num_timesteps=ppo.train_batch_size)
            t0 = time.perf_counter()
            results = local.update(
                episodes=episodes,
                timesteps={"num_env_steps_sampled_lifetime": 0},
                num_epochs=ppo.num_epochs,
                minibatch_size=ppo.minibatch_size,
                shuffle_batch_per_epoch=True,
            )
            wall = time.perf_counter() - t0
            share = results.get("default_policy", {}).get("padded_share", float("nan"))
            return wall, float(getattr(share, "peek", lambda: share)())

        update()  # warm-up
        # Timed without the profiler (it slows small ops down); median of three batches.
        timed = sorted(update() for _ in range(3))
        wall, share = timed[1]
        with torch.profiler.profile(record_shapes=True) as prof:
            update()
    finally:
        algo.stop()
    parts: dict[str, float] = defaultdict(float)
    ops: dict[str, float] = defaultdict(float)
    for event in prof.events():
        if event.name.startswith("Optimizer."):
            continue  # a record_function span: its ops count themselves
        part, parent = None, event.cpu_parent
        while parent is not None and part is None:
            part = "optimizer" if parent.name.startswith("Optimizer.step") else None
            parent = parent.cpu_parent
        self_s = event.self_cpu_time_total / 1e6
        parts[part or part_of(event.name, event.input_shapes)] += self_s
        ops[event.name] += self_s
    total = sum(parts.values())
    print(
        f"{cfg.learner} learner, {cfg.compute_dtype}: one update {wall:.2f} s (unprofiled), "
        f"padded share {share:.3f}; shares of the profiled torch-op time:"
    )
    for part, secs in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  part {part:18s} {100 * secs / total:5.1f}%")
    for op, secs in sorted(ops.items(), key=lambda kv: -kv[1])[:12]:
        print(f"  op   {op:34s} {100 * secs / total:5.1f}%")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="tune_configs/local.yaml")
    parser.add_argument("--checkpoint", help="start from this agent's weights")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--learner", nargs="+", default=["reference", "fast"])
    args = parser.parse_args()
    torch.set_num_threads(1)  # as a Tune trial of one CPU runs
    base = load_config(args.config).train.model_copy(update={"compute_dtype": args.dtype})
    with ray_session(num_cpus=2):
        for learner in args.learner:
            profile_update(base.model_copy(update={"learner": learner}), args.checkpoint)


if __name__ == "__main__":
    main()
