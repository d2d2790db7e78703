"""A Tune sweep of training settings: every (variant, seed) is one parallel trial of one Tune run.

Each variant is the base study's `train` section with overrides; each trains a regularised base
agent per seed, as parallel Tune trials through `orchestrator.training.run_training` (the study's
own code path, resumable the same way). The final checkpoints are then scored as
`benchmarks/learning.py` scores them: success with sampled actions on seeded test episodes,
overall and on layouts where lava blocks the straight path, beside the best blind route.

    .venv/bin/python benchmarks/sweep_training.py benchmarks/sweeps/learning.yaml \\
        [--out /tmp/hilq-sweep] [--episodes 1000] [--variants a,b] [--seeds 0,1] [--env-steps N]

The sweep file:

    base: tune_configs/paper.yaml   # the study config whose `train` section variants start from
    seeds: [0, 1]                   # RLlib seeds per variant (a study's base: 1000 * train.seed)
    train: {members: 0}             # overrides applied to every variant (optional)
    variants:                       # name -> overrides of `train` (nested, e.g. ppo.lambda_)
      shipped: {}
      lambda_098: {ppo: {lambda_: 0.98}}

Results go to `<out>/sweep_results.csv` (one row per trial) and a per-variant summary is printed.
A variant may train on another env (`env: HILQ/MiniGrid-LavaGapS5-v0`): the scripted baselines
above are HazardGrid's, so such a trial is reported by its learning curve instead (training
success with sampled actions, and the env's other endings, at tenths of the budget; every
iteration is in `<out>/sweep/learning_curves.parquet`), as `benchmarks/sweeps/envs.yaml` does.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import yaml
from learning import TEST_SEED_START, agent_success, blocked_mask, scripted_success
from pydantic import ValidationError

from agents.policy import Policy
from envs.registry import DEFAULT_ENV_ID
from orchestrator.cli import load_config
from orchestrator.config import TrainConfig
from orchestrator.ray_session import ray_session
from orchestrator.training import CURVES_FILE, TrialSpec, param_space, run_training


def merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """`base` with `over` merged in, nested mappings merged key by key."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


def load_sweep(path: Path) -> tuple[dict[str, TrainConfig], list[int]]:
    """Variant name -> validated TrainConfig, and the seeds; errors name the file and field."""
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict) or not isinstance(data.get("variants"), dict):
        raise SystemExit(f"{path}: needs a `variants` mapping (name -> train overrides)")
    unknown = set(data) - {"base", "seeds", "train", "variants"}
    if unknown:
        raise SystemExit(f"{path}: unknown keys {sorted(unknown)}")
    base = load_config(Path(data.get("base", "tune_configs/paper.yaml")))
    common = merge(base.train.model_dump(), {"unregularized": 0, "members": 0})
    common = merge(common, data.get("train") or {})
    variants: dict[str, TrainConfig] = {}
    for name, over in data["variants"].items():
        try:
            variants[str(name)] = TrainConfig.model_validate(merge(common, over or {}))
        except ValidationError as err:
            raise SystemExit(f"{path}: variants.{name}: {err}") from err
    seeds = [int(s) for s in data.get("seeds", [0])]
    return variants, seeds


def check_shared(variants: dict[str, TrainConfig]) -> TrainConfig:
    """The settings one Tune run shares across trials (stop budget, resources) must agree."""
    first = next(iter(variants.values()))
    for name, cfg in variants.items():
        for key in ("env_steps", "cpus_per_trial", "num_env_runners", "checkpoint_every"):
            if getattr(cfg, key) != getattr(first, key):
                raise SystemExit(f"variant {name}: {key} differs; one Tune run shares it")
    return first


def score(checkpoint: Path, seeds: np.ndarray, blocked: np.ndarray) -> dict[str, float]:
    """Sampled-action success overall, on blocked and on clear layouts, and mean length."""
    success, length = agent_success(Policy.from_checkpoint(checkpoint), seeds)
    return {
        "success": float(success.mean()),
        "blocked": float(success[blocked].mean()),
        "clear": float(success[~blocked].mean()),
        "length": float(length.mean()),
    }


def print_curves(curves: pd.DataFrame, trials: dict[str, str]) -> None:
    """Each trial's training endings (sampled actions) at tenths of its budget."""
    for trial in trials:
        curve = curves[curves["trial"] == trial].reset_index(drop=True)
        rates = [c for c in curve.columns if c.endswith("_rate") and curve[c].notna().any()]
        picks = sorted({min(len(curve) - 1, round(k * len(curve) / 10)) for k in range(1, 11)})
        print(f"\n{trial}: training endings (sampled actions) by env steps")
        print(curve.loc[picks, ["env_steps", *rates, "episode_len_mean"]].round(3).to_string())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sweep", type=Path)
    parser.add_argument("--out", type=Path, default=Path("/tmp/hilq-sweep"))
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--variants", help="comma-separated subset of the variants")
    parser.add_argument("--seeds", help="comma-separated seeds (overrides the file)")
    parser.add_argument("--env-steps", type=int, help="env steps per trial (overrides the file)")
    parser.add_argument("--num-cpus", type=int, default=None)
    parser.add_argument("--address", default=None, help="Ray cluster address (default: local)")
    args = parser.parse_args()

    variants, seeds = load_sweep(args.sweep)
    if args.variants:
        wanted = args.variants.split(",")
        missing = [v for v in wanted if v not in variants]
        if missing:
            raise SystemExit(f"unknown variants {missing}; known: {list(variants)}")
        variants = {v: variants[v] for v in wanted}
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    if args.env_steps:
        variants = {
            v: c.model_copy(update={"env_steps": args.env_steps}) for v, c in variants.items()
        }
    shared = check_shared(variants)
    trials = {f"{v}__s{s}": (v, s) for v in variants for s in seeds}
    specs = [TrialSpec(name, seed, True) for name, (_, seed) in trials.items()]
    configs = {name: variants[v] for name, (v, _) in trials.items()}
    print(
        f"sweep: {len(variants)} variants x {len(seeds)} seeds = {len(specs)} Tune trials, "
        f"{shared.env_steps} env steps each, into {args.out}",
        flush=True,
    )

    t0 = time.time()
    with ray_session(address=args.address, num_cpus=args.num_cpus):
        space = param_space(shared, specs, configs)
        checkpoints = run_training(shared, args.out, "sweep", specs=specs, space=space)
    print(f"trained in {time.time() - t0:.0f} s", flush=True)

    others = {n: v for n, (v, _) in trials.items() if variants[v].env != DEFAULT_ENV_ID}
    if others:
        print_curves(pd.read_parquet(args.out / "sweep" / CURVES_FILE), others)
    checkpoints = {n: c for n, c in checkpoints.items() if n not in others}
    if not checkpoints:
        return
    test_seeds = np.arange(TEST_SEED_START, TEST_SEED_START + args.episodes)
    blocked = blocked_mask(test_seeds)
    best_blind = scripted_success("straight_else_border", test_seeds)
    rows = []
    for name, ckpt in checkpoints.items():
        variant, seed = trials[name]
        rows.append(
            {
                "variant": variant,
                "seed": seed,
                **score(ckpt, test_seeds, blocked),
                "checkpoint": str(ckpt),
            }
        )
        print(
            f"{name:30s} success {rows[-1]['success']:.1%}  blocked {rows[-1]['blocked']:.1%}",
            flush=True,
        )
    frame = pd.DataFrame(rows)
    frame.to_csv(args.out / "sweep_results.csv", index=False)
    print(
        f"\n{args.episodes} test episodes, sampled actions; best blind route "
        f"{best_blind.mean():.1%} (blocked {best_blind[blocked].mean():.1%})"
    )
    summary = frame.groupby("variant", sort=False)[["success", "blocked", "clear", "length"]]
    print(summary.agg(["mean", "min", "max"]).round(3).to_string())
    print(f"rows: {args.out / 'sweep_results.csv'}")


if __name__ == "__main__":
    sys.exit(main())
