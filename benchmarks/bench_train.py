"""Training throughput: the fast learner against the reference one, two concurrent trials.

    .venv/bin/python benchmarks/bench_train.py [--checkpoint CKPT] [--iterations 6] [--rounds 2]
    .venv/bin/python benchmarks/bench_train.py --whole [--learner fast] [--steps 300000]

Side by side (the default): for each learner (`train.learner`: "reference" is the implementation
before the fast one, RLlib's zero-padded chunks through an autograd GRU with per-tensor Adam),
two Ray actors of one CPU each train one PPO trial of the config at once (`base` and
`member_0`, their seeds), as a Tune pair does. Every trial starts from the weights of CKPT (a
trained agent's checkpoint: its episode lengths, so its padding) or, without it, from fresh
weights. After one warm-up iteration each trial times `--iterations` iterations; the learners
alternate over `--rounds` rounds, so drift in the machine's speed hits both. Prints aggregate
env steps/s of each learner (sum of the two trials' steps / wall), the padded-step share of
its train batches, the learner update's and sampling's seconds per iteration, the first
trial's loss per iteration (the same seeds and weights: equal losses say the two learners
compute the same update), and the ratio.

`--whole`: one learner trains the config's pair for `--steps` env steps each through the
study's own Tune path (`run_training`) and prints the pair's aggregate env steps/s over the
whole run (start-up included, and steady), the paper-scale training time it implies, and the
checkpoints (score them with `benchmarks/learning.py`). `--whole --learner both` trains one
trial per learner at once on the same seed, so a drifting machine (a shared VM) slows both
alike, and prints each one's steady env steps/s and their ratio.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import pandas as pd
import ray

from orchestrator.config import TrainConfig
from orchestrator.paths import CURVES_FILE
from orchestrator.ray_session import ray_session
from orchestrator.training import run_training, trial_specs

PAPER_AGENTS, PAPER_STEPS = 7, 300_000


@ray.remote(num_cpus=1)
class TrialRunner:
    """One PPO trial of the config, built as the train stage builds it, timed per iteration."""

    def __init__(self, cfg: TrainConfig, trial: int, checkpoint: str | None) -> None:
        from orchestrator.training import build_ppo_config

        self.algo = build_ppo_config(cfg, trial_specs(cfg)[trial]).build_algo()
        if checkpoint is not None:
            from ray.rllib.core.rl_module.rl_module import RLModule

            from agents.policy import resolve_module_dir

            state = RLModule.from_checkpoint(resolve_module_dir(Path(checkpoint))).get_state()
            group = self.algo.learner_group
            group.foreach_learner(lambda learner: learner.module["default_policy"].set_state(state))
            self.algo.env_runner_group.sync_weights(from_worker_or_learner_group=group)

    def run(self, iterations: int) -> list[dict[str, float]]:
        """One warm-up iteration, then `iterations` timed ones."""
        self.algo.train()
        rows = []
        for _ in range(iterations):
            t0 = time.perf_counter()
            result = self.algo.train()
            learner = result["learners"]["default_policy"]
            rows.append(
                {
                    "wall": time.perf_counter() - t0,
                    "steps": float(result["env_runners"]["num_env_steps_sampled"]),
                    "padded": float(learner.get("padded_share", float("nan"))),
                    "learn": float(result["timers"]["learner_update_timer"]),
                    "sample": float(result["timers"]["env_runner_sampling_timer"]),
                    "episode_len": float(result["env_runners"]["episode_len_mean"]),
                    "loss": float(learner["total_loss"]),
                }
            )
        return rows

    def stop(self) -> None:
        """Release the algorithm's env runners and learner."""
        self.algo.stop()


def side_by_side(cfg: TrainConfig, learner: str, checkpoint: str | None, iterations: int):
    """Two concurrent trials with `learner`; per-trial iteration rows."""
    cfg = cfg.model_copy(update={"learner": learner})
    runners = [TrialRunner.remote(cfg, k, checkpoint) for k in (0, 1)]
    try:
        return ray.get([r.run.remote(iterations) for r in runners])
    finally:
        ray.get([r.stop.remote() for r in runners])
        for r in runners:
            ray.kill(r)


def summarise(trials: list[list[dict[str, float]]]) -> dict[str, float]:
    """Aggregate steps/s (sum over trials of steps / wall) and per-iteration means."""
    rows = [row for trial in trials for row in trial]

    def mean(key: str) -> float:
        return statistics.fmean(row[key] for row in rows)

    return {
        "aggregate": sum(sum(r["steps"] for r in t) / sum(r["wall"] for r in t) for t in trials),
        "padded": mean("padded"),
        "learn": mean("learn"),
        "sample": mean("sample"),
        "wall": mean("wall"),
        "episode_len": mean("episode_len"),
        "losses": [row["loss"] for row in trials[0]],  # the first trial's, per iteration
    }


def run_side_by_side(cfg: TrainConfig, args: argparse.Namespace) -> None:
    """Alternate the two learners over rounds and print their figures and the ratio."""
    results: dict[str, list[dict[str, float]]] = {"reference": [], "fast": []}
    for r in range(args.rounds):
        order = ("reference", "fast") if r % 2 == 0 else ("fast", "reference")
        for learner in order:
            out = summarise(side_by_side(cfg, learner, args.checkpoint, args.iterations))
            results[learner].append(out)
            print(
                f"round {r} {learner:9s}: {out['aggregate']:6.0f} env steps/s aggregate, "
                f"padded share {out['padded']:.3f}, per iteration {out['wall']:.2f} s "
                f"(learner ~{out['learn']:.2f} s, sampling ~{out['sample']:.2f} s), "
                f"episode length {out['episode_len']:.1f}; losses of trial 0: "
                + " ".join(f"{x:.4f}" for x in out["losses"]),
                flush=True,
            )
    means = {
        k: {m: statistics.fmean(o[m] for o in v) for m in v[0] if m != "losses"}
        for k, v in results.items()
    }
    fast, ref = means["fast"], means["reference"]
    where = args.checkpoint or "fresh weights"
    print(f"start: {where}; {args.rounds} rounds x {args.iterations} iterations per trial")
    for name, m in means.items():
        print(
            f"{name:9s}: {m['aggregate']:6.0f} env steps/s aggregate (two trials), "
            f"padded share {m['padded']:.3f}"
        )
    print(f"ratio fast / reference: {fast['aggregate'] / ref['aggregate']:.2f}x")
    hours = PAPER_AGENTS * PAPER_STEPS / fast["aggregate"] / 3600
    print(
        f"paper-scale training ({PAPER_AGENTS} x {PAPER_STEPS:,} steps) at that rate: {hours:.2f} h"
    )


def run_whole(cfg: TrainConfig, args: argparse.Namespace) -> None:
    """Train the pair through the study's Tune path and print its throughput over the run."""
    cfg = cfg.model_copy(update={"learner": args.learner, "env_steps": args.steps})
    storage = Path(args.storage or tempfile.mkdtemp(prefix="hilq-bench-"))
    t0 = time.perf_counter()
    checkpoints = run_training(cfg, storage, progress=lambda _: None)
    wall = time.perf_counter() - t0
    curves = pd.read_parquet(storage / "train" / CURVES_FILE).sort_values(["trial", "iteration"])
    steps = curves.groupby("trial")["env_steps"].max()
    print(
        f"{args.learner} learner, {len(steps)} trials x {args.steps:,} steps: {wall:.0f} s wall, "
        f"{steps.sum() / wall:.0f} env steps/s aggregate end to end, "
        f"{steady_rate(curves).sum():.0f} steady (iterations after the first), padded share "
        f"{curves['padded_share'].mean():.3f}"
    )
    minutes = PAPER_AGENTS * PAPER_STEPS / (steps.sum() / wall) / 60
    print(
        f"paper-scale training ({PAPER_AGENTS} x {PAPER_STEPS:,}) at that rate: ~{minutes:.0f} min"
    )
    for trial, path in checkpoints.items():
        print(f"checkpoint {trial}: {path}")


def steady_rate(curves: pd.DataFrame) -> pd.Series:
    """Env steps/s per trial over its iterations after the first (which holds its start-up)."""
    later = curves[curves["iteration"] > 1]
    first = curves[curves["iteration"] == 1].set_index("trial")["env_steps"]
    by_trial = later.groupby("trial")
    return (by_trial["env_steps"].max() - first) / by_trial["iteration_s"].sum()


def run_mixed(cfg: TrainConfig, args: argparse.Namespace) -> None:
    """One trial per learner, same seed, at once: both see the same machine, drift included."""
    from orchestrator.training import TrialSpec, param_space

    cfg = cfg.model_copy(update={"env_steps": args.steps, "idle_cpu_threads": False})
    seed = trial_specs(cfg)[0].seed
    specs = [TrialSpec(name, seed, True) for name in ("fast", "reference")]
    configs = {name: cfg.model_copy(update={"learner": name}) for name in ("fast", "reference")}
    storage = Path(args.storage or tempfile.mkdtemp(prefix="hilq-bench-"))
    space = param_space(cfg, specs, configs)
    checkpoints = run_training(cfg, storage, progress=lambda _: None, specs=specs, space=space)
    curves = pd.read_parquet(storage / "train" / CURVES_FILE).sort_values(["trial", "iteration"])
    rates = steady_rate(curves)
    # While both ran: the reference's iterations up to the time the fast trial finished.
    end = curves.loc[curves["trial"] == "fast", "total_s"].max()
    both = curves[curves["total_s"] <= end]
    overlap = steady_rate(both)
    print(
        f"one trial per learner at once, seed {seed}, {args.steps:,} steps each: fast "
        f"{rates['fast']:.0f} env steps/s, reference {rates['reference']:.0f} (while both ran: "
        f"{overlap['reference']:.0f}); ratio {rates['fast'] / overlap['reference']:.2f}x "
        f"(two trials of one learner: ~2x these); padded share fast "
        f"{curves.loc[curves['trial'] == 'fast', 'padded_share'].mean():.3f}, reference "
        f"{curves.loc[curves['trial'] == 'reference', 'padded_share'].mean():.3f}"
    )
    for trial, path in checkpoints.items():
        print(f"checkpoint {trial}: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="tune_configs/local.yaml")
    parser.add_argument("--checkpoint", help="start every trial from this agent's weights")
    parser.add_argument("--iterations", type=int, default=6, help="timed iterations per trial")
    parser.add_argument("--rounds", type=int, default=2, help="alternations of the learners")
    parser.add_argument("--whole", action="store_true", help="train a whole pair (Tune)")
    parser.add_argument("--learner", default="fast", choices=("fast", "reference", "both"))
    parser.add_argument("--steps", type=int, default=300_000, help="--whole: steps per trial")
    parser.add_argument("--storage", help="--whole: keep the run here (default: a temp dir)")
    args = parser.parse_args()

    from orchestrator.cli import load_config

    cfg = load_config(args.config).train.model_copy(update={"members": 1, "unregularized": 0})
    with ray_session(num_cpus=2):
        if args.whole and args.learner == "both":
            run_mixed(cfg, args)
        elif args.whole:
            run_whole(cfg, args)
        else:
            run_side_by_side(cfg, args)


if __name__ == "__main__":
    main()
