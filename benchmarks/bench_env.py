"""Env and oracle throughput, as ratios against MiniGrid's Dynamic-Obstacles in the same run.

.venv/bin/python benchmarks/bench_env.py [--steps 50000] [--queries 20000]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import minigrid  # noqa: F401  (registers MiniGrid ids)
import numpy as np
from minigrid.wrappers import ImgObsWrapper

from envs import HazardGridEnv
from envs.hazard_grid import ball_moves, free_cells
from envs.oracle import _agent_steps, _layout, exact_tables, query


def steps_per_second(env: gym.Env, n_steps: int, seed: int = 0) -> float:
    """Random actions among {left, right, forward}, resetting at episode ends."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 3, size=n_steps).tolist()
    env.reset(seed=seed)
    episode = 0
    start = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            episode += 1
            env.reset(seed=seed + episode)
    return n_steps / (time.perf_counter() - start)


def oracle_latency(kind: str, n_queries: int) -> tuple[np.ndarray, int]:
    """Per-query seconds over states visited by the oracle itself; also the episodes used."""
    env = HazardGridEnv()
    times: list[float] = []
    seed = 0
    while len(times) < n_queries:
        env.reset(seed=seed)
        seed += 1
        query(env, kind)  # the exact planner builds its table for this layout here (once)
        while True:
            t0 = time.perf_counter()
            answer = query(env, kind)
            times.append(time.perf_counter() - t0)
            _, _, term, trunc, _ = env.step(answer.action)
            if term or trunc:
                break
    return np.array(times[:n_queries]), seed


def table_build_seconds(n_layouts: int = 10) -> float:
    """Median wall time of one exact-planner table build (value iteration for one layout)."""
    env = HazardGridEnv()
    walls = []
    for seed in range(n_layouts):
        env.reset(seed=seed)
        for cache in (exact_tables, _agent_steps, ball_moves, free_cells):
            cache.cache_clear()  # a fresh layout: everything the build derives from it
        t0 = time.perf_counter()
        exact_tables(_layout(env.state()), True, env.max_steps)
        walls.append(time.perf_counter() - t0)
    return float(np.median(walls))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--queries", type=int, default=20_000)
    args = parser.parse_args()

    ours = steps_per_second(HazardGridEnv(), args.steps)
    ref_env = ImgObsWrapper(gym.make("MiniGrid-Dynamic-Obstacles-6x6-v0").unwrapped)
    ref = steps_per_second(ref_env, args.steps)
    print(f"HazardGrid-7x7             {ours:10.0f} env steps/s")
    print(f"Dynamic-Obstacles-6x6 (img) {ref:9.0f} env steps/s")
    print(f"ratio HazardGrid / Dynamic-Obstacles: {ours / ref:.2f}x (target >= 1.0)")

    for kind in ("astar", "optimal"):
        t, episodes = oracle_latency(kind, args.queries)
        median, p99 = 1e6 * np.median(t), 1e6 * np.percentile(t, 99)
        print(
            f"oracle {kind:8s} median {median:7.1f} us  p99 {p99:7.1f} us per query"
            f" ({len(t)} queries, {episodes} episodes)"
        )
    print(f"exact planner table build: {1e3 * table_build_seconds():.1f} ms per lava layout (once)")


if __name__ == "__main__":
    main()
