"""The `hilq` command line: run, validate, report, status, demo.

Exit codes: 0 success, 1 a stage failed (a trial, a shard, a selection rule), 2 bad input
(a config that does not validate, a folder that is not a study, a changed config).
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

EXIT_FAILED, EXIT_USAGE = 1, 2


class ConfigError(ValueError):
    """A config file that cannot be read or does not validate (the message names the fields)."""


def load_config(path: str | Path) -> Any:
    """Read and validate a study YAML; every problem names the file and the field path."""
    import yaml
    from pydantic import ValidationError

    from orchestrator.config import StudyConfig

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of config sections")
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as err:
        lines = []
        for e in err.errors():
            where = ".".join(str(p) for p in e["loc"]) or "(top level)"
            lines.append(f"{path}: {where}: {e['msg']}")
        raise ConfigError("\n".join(lines)) from err


def explain(model: Any, prefix: str = "") -> list[str]:
    """One line per config field: its path, default and description."""
    from pydantic import BaseModel

    lines = []
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        key = f"{prefix}{name}"
        if isinstance(value, BaseModel):
            lines.append(f"{key}: {field.description}")
            lines += explain(value, key + ".")
        else:
            lines.append(f"{key} = {json.dumps(value, default=str)}  # {field.description}")
    return lines


def _run(args: argparse.Namespace) -> int:
    from orchestrator.paths import StudyPaths
    from orchestrator.study import run_study

    cfg = load_config(args.config)
    t0 = time.perf_counter()
    root = run_study(
        cfg,
        storage=args.storage,
        address=args.address,
        stages=args.stages,
        fresh=args.fresh,
        rerun_from=args.rerun_from,
    )
    print(f"hilq: study {cfg.study} finished in {time.perf_counter() - t0:.0f} s: {root}")
    report = StudyPaths(root).report_md
    if report.exists():
        print(f"hilq: report at {report}")
    return 0


def _validate(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    print(f"{args.config}: valid (study {cfg.study!r}, methods {cfg.methods})")
    if args.explain:
        print("\n".join(explain(cfg)))
    return 0


def _report(args: argparse.Namespace) -> int:
    from orchestrator.report import write_report
    from orchestrator.study import load_study_config

    root = Path(args.study_dir)
    path = write_report(root, load_study_config(root))
    print(f"hilq: report written to {path}")
    return 0


def _status(args: argparse.Namespace) -> int:
    from core import results
    from orchestrator.paths import STAGES, StudyPaths
    from orchestrator.study import load_study_config

    root = Path(args.study_dir)
    cfg = load_study_config(root)
    paths = StudyPaths(root)
    print(f"study {cfg.study} in {root}")
    for stage in STAGES:
        if paths.done(stage):
            info = paths.info(stage)
            print(f"  {stage:10s} done     ({info.get('wall_s', float('nan')):.0f} s)")
        elif paths.stage(stage).exists():
            print(f"  {stage:10s} started  (not finished: rerun `hilq run` to resume)")
        else:
            print(f"  {stage:10s} pending")
    shards = (
        results.list_shards(paths.test_data, "steps")
        if (paths.test_data / "steps").is_dir()
        else []
    )
    if shards:
        print(f"  evaluation shards written: {len(shards)}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    """Run the oracle alone on seeded episodes and compare with the exact ceiling."""
    from envs import HazardGridEnv
    from envs.oracle import exact_success_rate, query

    env = HazardGridEnv()
    causes: collections.Counter[str] = collections.Counter()
    steps = 0
    start = time.perf_counter()
    for i, seed in enumerate(range(args.seed, args.seed + args.episodes)):
        env.reset(seed=seed)
        if i < args.show:
            print(f"episode seed={seed}: start")
            print(env.pprint_grid())
        while True:
            _, _, term, trunc, info = env.step(query(env, args.oracle).action)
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


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `hilq`."""
    from orchestrator.paths import STAGES

    parser = argparse.ArgumentParser(
        prog="hilq",
        description="Uncertainty-aware human-in-the-loop RL studies on Ray (HILQ).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run (or resume) a study end to end")
    run.add_argument("config", help="study YAML, e.g. tune_configs/local.yaml")
    run.add_argument("--address", help="Ray cluster address ('auto', host:port); default local")
    run.add_argument("--storage", help="override the config's storage folder (S3/NFS on clusters)")
    run.add_argument("--stages", nargs="+", choices=STAGES, help="run only these stages")
    run.add_argument("--fresh", action="store_true", help="wipe the study folder and start over")
    run.add_argument(
        "--rerun-from",
        choices=STAGES,
        help="wipe and rerun this stage and the later ones, keeping the earlier ones (allowed "
        "when a config change does not affect the earlier stages)",
    )
    run.set_defaults(func=_run)

    validate = sub.add_parser("validate", help="check a study config without running anything")
    validate.add_argument("config")
    validate.add_argument("--explain", action="store_true", help="print every field, described")
    validate.set_defaults(func=_validate)

    report = sub.add_parser("report", help="regenerate a study's report from its datasets")
    report.add_argument("study_dir")
    report.set_defaults(func=_report)

    status = sub.add_parser("status", help="which stages of a study are done")
    status.add_argument("study_dir")
    status.set_defaults(func=_status)

    demo = sub.add_parser("demo", help="run the expert oracle alone on seeded HazardGrid episodes")
    demo.add_argument("--episodes", type=_positive, default=200, help="number of episodes")
    demo.add_argument("--seed", type=int, default=0, help="first episode seed")
    demo.add_argument("--oracle", choices=("astar", "optimal"), default="astar")
    demo.add_argument("--show", type=int, default=1, help="print the grid of the first N episodes")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `hilq` console script."""
    from orchestrator.study import StudyError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"hilq: invalid config:\n{err}", file=sys.stderr)
        return EXIT_USAGE
    except StudyError as err:
        print(f"hilq: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hilq: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except Exception as err:  # a failed stage: say which, exit non-zero, keep the traceback
        import traceback

        traceback.print_exc()
        print(f"hilq: failed: {type(err).__name__}: {err}", file=sys.stderr)
        return EXIT_FAILED
