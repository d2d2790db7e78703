"""Evaluation throughput: vectorised Ray actors vs a one-env-at-a-time loop, same episodes.

    .venv/bin/python benchmarks/bench_eval.py STUDY_DIR [--episodes 1000] [--method ensemble]

STUDY_DIR is a study whose train and epinet stages are done (e.g. results/local after
`make study`): its trained agents and estimators are used. Prints the wall time of the test
episodes through `orchestrator.evaluation` (2 actors, batched envs), of the same episodes run
one env at a time in one process (batch 1, no Ray), their ratio, and the wall time the study's
own validation grid (thresholds stage) took.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from orchestrator.evaluation import EvalWorker, evaluate, make_shards
from orchestrator.ray_session import ray_session
from orchestrator.study import Study, load_study_config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study_dir")
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--method", default="ensemble")
    parser.add_argument("--tau", type=float, default=None, help="default: the study's choice")
    args = parser.parse_args()

    root = Path(args.study_dir)
    cfg = load_study_config(root)
    study = Study(cfg, root, progress=lambda _: None)
    tau = args.tau
    if tau is None:
        from orchestrator.thresholds import load_selected

        tau = load_selected(study.paths.selected).get(args.method, {"tau": 0.0})["tau"]
    arm = study.arm(args.method, args.method, tau=tau)
    shards = make_shards([arm], "test", args.episodes, cfg.seeds.test, 100)

    with tempfile.TemporaryDirectory(prefix="hilq-bench-eval-") as tmp, ray_session(num_cpus=2):
        worker_args = study.worker_args(Path(tmp))
        t0 = time.perf_counter()
        evaluate(shards, worker_args, num_actors=2, progress=lambda _: None)
        vectorised = time.perf_counter() - t0

    torch.set_num_threads(1)  # as in an actor: one core
    artifacts, loop, env_spec = worker_args[:3]
    worker = EvalWorker(artifacts, loop.model_copy(update={"batch_size": 1}), env_spec, "b", ".")
    worker.policy(arm.agent), worker.estimator(arm)  # load outside the timing
    t0 = time.perf_counter()
    for shard in shards:
        worker.run(shard)
    sequential = time.perf_counter() - t0

    print(f"{args.episodes} test episodes, method {args.method}, tau {tau:.4g}")
    print(
        f"  vectorised (2 Ray actors, batch {loop.batch_size}): {vectorised:7.1f} s"
        f"  ({args.episodes / vectorised:.1f} episodes/s; target <= 60 s)"
    )
    print(f"  one env at a time (1 process, batch 1): {sequential:7.1f} s")
    print(f"  ratio: {sequential / vectorised:.1f}x (target >= 5x)")
    grid = study.paths.info("thresholds").get("wall_s")
    if grid is not None:
        print(f"  the study's validation grid (thresholds stage) took {grid:.0f} s")


if __name__ == "__main__":
    main()
