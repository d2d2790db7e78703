"""The `hilq` command line."""

from __future__ import annotations

import argparse
import collections
import sys
import time
from collections.abc import Sequence


def _demo(args: argparse.Namespace) -> int:
    """Run the oracle alone on seeded episodes and compare with the exact ceiling."""
    from envs import HazardGridEnv
    from envs.oracle import exact_success_rate, query

    env = HazardGridEnv(render_mode=None)
    causes: collections.Counter[str] = collections.Counter()
    steps = 0
    start = time.perf_counter()
    for i, seed in enumerate(range(args.seed, args.seed + args.episodes)):
        env.reset(seed=seed)
        if i < args.show:
            print(f"episode seed={seed}: start")
            print(env.pprint_grid())
        while True:
            action = query(env, args.oracle).action
            _, _, term, trunc, info = env.step(action)
            steps += 1
            if term or trunc:
                break
        causes[info["termination"]] += 1
        if i < args.show:
            print(f"episode seed={seed}: {info['termination']} after {env.step_count} steps\n")
    wall = time.perf_counter() - start
    n = args.episodes
    print(f"oracle={args.oracle}: {n} episodes, {steps} steps in {wall:.1f} s")
    for cause in ("goal", "lava", "ball", "timeout"):
        print(f"  {cause:8s} {causes[cause]:5d}  ({100 * causes[cause] / n:.1f}%)")
    print(f"exact success ceiling (value iteration): {100 * exact_success_rate():.2f}%")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `hilq`."""
    parser = argparse.ArgumentParser(
        prog="hilq",
        description="Uncertainty-aware human-in-the-loop RL studies on Ray (HILQ).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="run the expert oracle alone on seeded HazardGrid episodes")
    demo.add_argument("--episodes", type=int, default=200, help="number of episodes (default 200)")
    demo.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    demo.add_argument(
        "--oracle", choices=("astar", "optimal"), default="astar", help="which expert acts"
    )
    demo.add_argument("--show", type=int, default=1, help="print the grid of the first N episodes")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `hilq` console script."""
    args = build_parser().parse_args(argv)
    if getattr(args, "episodes", 1) < 1:
        print("hilq: --episodes must be at least 1", file=sys.stderr)
        return 2
    return int(args.func(args))
