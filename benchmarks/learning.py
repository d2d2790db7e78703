"""Does the agent use its observations? Success at checkpoints, split by lava layout.

Prints, for each checkpoint, the success rate with sampled (and greedy) actions on seeded test
episodes, overall and separately on layouts where lava blocks the straight path, beside the
scripted baselines on the same seeds: blind straight-down, the blind west border route,
"straight if clear, else the border route", and the shortest lava-free path ignoring the ball.

    .venv/bin/python benchmarks/learning.py CHECKPOINT [CHECKPOINT ...] [--episodes 1000]

A CHECKPOINT may be a Tune trial folder: every `checkpoint_*` inside is evaluated in order.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from agents.policy import Policy
from core.rollout import LoopConfig, run_episodes
from envs import HazardGridEnv
from envs.baselines import SCRIPTED, straight_path_blocked

TEST_SEED_START = 1_000_000  # the study's default test range starts here


def blocked_mask(seeds: np.ndarray) -> np.ndarray:
    """Which seeds draw a layout with lava on the straight path."""
    env = HazardGridEnv()
    out = []
    for seed in seeds:
        env.reset(seed=int(seed))
        out.append(straight_path_blocked(env.state()))
    return np.array(out)


def scripted_success(name: str, seeds: np.ndarray) -> np.ndarray:
    """Per-episode success of a scripted policy."""
    env, policy, wins = HazardGridEnv(), SCRIPTED[name], []
    for seed in seeds:
        env.reset(seed=int(seed))
        while True:
            _, _, term, trunc, info = env.step(policy(env.state()))
            if term or trunc:
                break
        wins.append(info["termination"] == "goal")
    return np.array(wins)


def agent_success(
    policy: Policy, seeds: np.ndarray, greedy: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode success and length of the agent alone (rollout loop), in seed order."""
    result = run_episodes(policy, None, seeds.tolist(), np.inf, LoopConfig(greedy=greedy))
    order = np.argsort(result.episodes["seed"])
    return result.episodes["success"][order], result.episodes["length"][order]


def line(label: str, success: np.ndarray, blocked: np.ndarray) -> str:
    """One row: overall, blocked and unblocked success rates."""
    return (
        f"{label:42s} {100 * success.mean():6.1f}%  blocked {100 * success[blocked].mean():6.1f}%"
        f"  clear {100 * success[~blocked].mean():6.1f}%"
    )


def expand(paths: list[str]) -> list[Path]:
    """Checkpoint folders, with Tune trial folders expanded into their checkpoints."""
    out: list[Path] = []
    for p in map(Path, paths):
        inner = sorted(p.glob("checkpoint_*"))
        out.extend(inner or [p])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--seed-start", type=int, default=TEST_SEED_START)
    args = parser.parse_args()

    seeds = np.arange(args.seed_start, args.seed_start + args.episodes)
    blocked = blocked_mask(seeds)
    print(f"{args.episodes} episodes, {blocked.mean():.1%} with lava on the straight path")
    for name in SCRIPTED:
        print(line(f"scripted: {name}", scripted_success(name, seeds), blocked))
    for ckpt in expand(args.checkpoints):
        policy = Policy.from_checkpoint(ckpt)
        for greedy in (False, True):
            t0 = time.perf_counter()
            success, _ = agent_success(policy, seeds, greedy)
            label = f"{ckpt.parent.name}/{ckpt.name} ({'greedy' if greedy else 'sampled'})"
            print(line(label, success, blocked) + f"  [{time.perf_counter() - t0:.1f} s]")


if __name__ == "__main__":
    main()
