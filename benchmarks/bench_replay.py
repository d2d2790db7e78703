"""Shared prefixes vs full runs: a study's thresholds and evaluation arms, side by side.

    .venv/bin/python benchmarks/bench_replay.py STUDY_DIR [--validation-episodes N]
        [--test-episodes N]

STUDY_DIR is a study whose thresholds stage is done (e.g. results/local after `make study`,
or a smoke study for CI): its trained agents, fitted estimators, validation grid and selected
taus are used. Both ways run the same shards on the same Ray actors
(`orchestrator.evaluation.evaluate`, `evaluation.num_actors` of them) into two temporary
folders, one after the other in this process: first every arm's whole episodes
(`share_prefixes: false`, what every stage did before), then one agent-alone pass per agent
and seed range with only each arm's suffix after its first query. The validation arms run
phase by phase (pilot, grid, refine, check), as the thresholds stage runs them: each phase
has its own agent-alone pass. Prints env steps, policy calls (batched forwards) and rows,
estimator rows, oracle queries and wall time of each way, their ratios, and whether the two
folders' Parquet files are byte-identical.
"""

from __future__ import annotations

import argparse
import math
import platform
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from core.arms import Arm
from orchestrator.evaluation import Shard, evaluate, make_shards
from orchestrator.ray_session import ray_session
from orchestrator.study import Study, load_study_config
from orchestrator.thresholds import AUTO, PHASE_ORDER, SPLIT, points

COUNTS = ("env_steps", "policy_calls", "policy_rows", "estimator_rows", "oracle_queries")


def validation_phases(study: Study) -> list[tuple[str, list[Arm]]]:
    """The thresholds stage's arms, phase by phase: its auto grids' pilots, then the grid
    table's rows (grid, refine, check) with the taus they ran at."""
    tuned, randoms = study.threshold_templates()
    templates = {a.id: a for a in [*tuned, *(r for r, _ in randoms)]}
    grids = dict(study.cfg.thresholds.grids)
    pilots = [
        p.arm
        for t in tuned
        if (grids.get(t.id) or grids.get(t.method or "")) == AUTO
        for p in points(t.id, "pilot", t, [math.inf])
    ]
    table = pd.read_parquet(study.paths.threshold_grid)
    phases = [("pilot", pilots)] if pilots else []
    for phase in PHASE_ORDER[1:]:
        rows = table[table["phase"] == phase]
        arms = [templates[r.name].at(r.arm, r.tau) for r in rows.itertuples(index=False)]
        if arms:
            phases.append((phase, arms))
    return phases


def run_way(
    study: Study, root: Path, batches: Sequence[list[Shard]], share: bool
) -> tuple[float, dict[str, int]]:
    """Wall time and summed run cost of evaluating each batch of shards in turn."""
    args = study.worker_args(root)
    t0, total = time.perf_counter(), dict.fromkeys(COUNTS, 0)
    for shards in batches:
        out = evaluate(
            shards, args, study.cfg.evaluation.num_actors, progress=lambda _: None, share=share
        )
        for k in COUNTS:
            total[k] += out["stats"].get(k, 0)
    return time.perf_counter() - t0, total


def same_files(a: Path, b: Path) -> tuple[int, int]:
    """(files compared, files that differ) between two dataset folders."""
    files = sorted(p.relative_to(a) for p in a.rglob("*.parquet"))
    differ = sum((a / f).read_bytes() != (b / f).read_bytes() for f in files)
    missing = len({p.relative_to(b) for p in b.rglob("*.parquet")} ^ set(files))
    return len(files), differ + missing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("study_dir")
    parser.add_argument("--validation-episodes", type=int, default=None)
    parser.add_argument("--test-episodes", type=int, default=None)
    args = parser.parse_args()

    root = Path(args.study_dir)
    cfg = load_study_config(root)
    study = Study(cfg, root, progress=lambda _: None)
    n_val = args.validation_episodes or cfg.thresholds.episodes
    n_test = args.test_episodes or cfg.evaluation.episodes
    shard = cfg.evaluation.shard_episodes
    phases = validation_phases(study)
    val = [make_shards(arms, SPLIT, n_val, cfg.seeds.validation, shard) for _, arms in phases]
    test = [make_shards(study.test_arms(), "test", n_test, cfg.seeds.test, shard)]
    n_val_arms = sum(len(arms) for _, arms in phases)
    print(f"study {root} ({cfg.study}); CPU: {platform.processor() or platform.machine()}")
    print(
        f"  validation: {n_val_arms} arms in {len(phases)} phases "
        f"({', '.join(f'{p} {len(a)}' for p, a in phases)}) x {n_val} episodes"
    )
    print(f"  test: {len(study.test_arms())} arms x {n_test} episodes; shards of {shard}")

    rows = []
    with tempfile.TemporaryDirectory(prefix="hilq-bench-replay-") as tmp, ray_session(num_cpus=2):
        for label, batches in (("thresholds", val), ("evaluation", test)):
            for way, share in (("full", False), ("shared", True)):
                wall, counts = run_way(study, Path(tmp) / way / label, batches, share)
                rows.append({"part": label, "way": way, "wall_s": wall, **counts})
                print(f"  {label:<10} {way:<6} {wall:8.1f} s  env steps {counts['env_steps']}")
            n, differ = same_files(Path(tmp) / "full" / label, Path(tmp) / "shared" / label)
            print(f"  {label}: {n} Parquet files, {differ} differ between the two ways")
    table = pd.DataFrame(rows)
    total = table.groupby("way", as_index=False)[["wall_s", *COUNTS]].sum()
    total.insert(0, "part", "both")
    table = pd.concat([table, total], ignore_index=True)
    print()
    print(table.to_string(index=False, float_format=lambda v: f"{v:.1f}"))
    print()
    for part in ("thresholds", "evaluation", "both"):
        full = table[(table.part == part) & (table.way == "full")].iloc[0]
        shared = table[(table.part == part) & (table.way == "shared")].iloc[0]
        ratios = ", ".join(f"{k} {full[k] / max(shared[k], 1):.2f}x" for k in COUNTS)
        print(f"{part}: wall {full.wall_s / shared.wall_s:.2f}x fewer; {ratios}")


if __name__ == "__main__":
    main()
