"""The `hilq` command line: run, suite, validate, report, plan, status, methods, envs, demo,
console.

Exit codes: 0 success, 1 a stage failed (a trial, a shard, a selection rule), 2 bad input
(a config that does not validate, a folder that is not a study, a changed config).
"""

from __future__ import annotations

import argparse
import collections
import io
import json
import os
import select
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import yaml

EXIT_FAILED, EXIT_USAGE = 1, 2
EXIT_PIPE = 128 + 13  # as if killed by SIGPIPE: what a shell reports for `yes` in `yes | head`
MAX_ERROR_LINES = 50  # a config with thousands of problems needs its first few fixed first
# Values (YAML nodes) written in one config file: the largest valid study config (1000 taus for
# each of a dozen methods, 16 conditions of 1000 env-kwargs values) has about 30_000.
MAX_YAML_NODES = 50_000
# ... and once its aliases are expanded: past this, a "billion laughs" of a few lines. Below it,
# the config's own bounds name the field (env_kwargs: MAX_ENV_KWARGS_VALUES).
MAX_YAML_EXPANDED = 10_000_000


class ConfigError(ValueError):
    """A config file that cannot be read or does not validate (the message names the fields)."""


class _TooManyNodes(Exception):
    """A YAML document of more than MAX_YAML_NODES values, or MAX_YAML_EXPANDED expanded."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """`yaml.safe_load`'s loader (the same tags and types) that refuses a key given twice, and a
    document of more than MAX_YAML_NODES values (MAX_YAML_EXPANDED, aliases expanded) before
    building it."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._checked: set[int] = set()  # ids of the mapping nodes whose keys were checked
        self._nodes = 0  # nodes composed so far (parsing stops at the bound)

    def compose_node(self, parent: Any, index: Any) -> Any:
        """Count every node (an alias too) as it is parsed: a long list stops at the bound."""
        self._nodes += 1
        if self._nodes > MAX_YAML_NODES:
            raise _TooManyNodes(f"more than {MAX_YAML_NODES:_} values")
        return super().compose_node(parent, index)

    def get_single_node(self) -> Any:
        """The document's node graph, refused if its aliases expand it past the bound (a
        "billion laughs" document is a few lines of anchors)."""
        node = super().get_single_node()
        if node is not None and _expanded_size(node, {}) > MAX_YAML_EXPANDED:
            raise _TooManyNodes(f"more than {MAX_YAML_EXPANDED:_} values once its aliases expand")
        return node

    def flatten_mapping(self, node: yaml.MappingNode) -> None:
        """Check the keys as written, then expand merge keys (`<<: *base`) as usual."""
        # Every mapping (merge sources too) comes here before its merges are expanded, so a
        # merged key that the mapping itself overrides (YAML's rule) is no repeat; once only,
        # as an expanded mapping does repeat its merged keys.
        if id(node) not in self._checked:
            self._checked.add(id(node))
            self._check_unique_keys(node)
        super().flatten_mapping(node)

    def _check_unique_keys(self, node: yaml.MappingNode) -> None:
        """Raise naming the key and both lines if `node` gives a key twice."""
        from orchestrator.config import short_repr

        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node)
            try:
                repeated = key in first_line
            except TypeError:
                continue  # an unhashable key: the base class refuses it
            if repeated:
                first = first_line[key] + 1  # marks count lines from 0
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found key {short_repr(key, 80)} twice (first on line {first})",
                    key_node.start_mark,
                )
            first_line[key] = key_node.start_mark.line


def _expanded_size(node: yaml.Node, memo: dict[int, int]) -> int:
    """How many values `node` stands for once every alias is expanded (a node met again inside
    itself, a recursive document, counts once)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = 1  # while its children are counted: a recursive reference adds one
    children: list[yaml.Node] = []
    if isinstance(node, yaml.SequenceNode):
        children = list(node.value)
    elif isinstance(node, yaml.MappingNode):
        children = [n for pair in node.value for n in pair]
    total = 1
    for child in children:
        total += _expanded_size(child, memo)
        if total > MAX_YAML_EXPANDED:
            break  # enough to refuse: the rest need not be counted
    memo[key] = total
    return total


def _read_yaml(path: Path) -> Any:
    """The one YAML document of `path`, read as `yaml.safe_load` does but refusing repeated keys;
    every problem is a ConfigError that names the file."""
    from orchestrator.config import short_text
    from orchestrator.files import MAX_CONFIG_BYTES, FileTooLargeError, read_bytes

    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    if not path.exists():
        raise ConfigError(f"{path}: no such config file")
    if not path.is_file():
        raise ConfigError(f"{path}: not a regular file")
    try:
        raw = read_bytes(path, MAX_CONFIG_BYTES, "config file")
    except FileTooLargeError as err:
        raise ConfigError(str(err)) from err
    except OSError as err:
        raise ConfigError(f"{path}: cannot be read: {err.strerror}") from err
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start}); a "
            "study config is a UTF-8 YAML file"
        ) from err
    stream = io.StringIO(text)
    stream.name = str(path)  # YAML's error marks then name the file
    try:
        loader = _UniqueKeyLoader(stream)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {short_text(str(err), 1000)}") from err
    except RecursionError as err:
        raise ConfigError(f"{path}: not valid YAML: nested too deeply") from err
    except _TooManyNodes as err:
        raise ConfigError(
            f"{path}: {err}, the bound for a config file: is it the right file?"
        ) from err
    except ValueError as err:  # a scalar Python refuses: an int of over 4300 digits, a bad date
        raise ConfigError(f"{path}: not valid YAML: {short_text(str(err))}") from err


def load_config(path: str | Path) -> Any:
    """Read and validate a study YAML; every problem names the file and the field path."""
    from pydantic import ValidationError

    from orchestrator.config import StudyConfig, error_lines

    path = Path(path)
    data = _read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of config sections")
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError("\n".join(error_lines(err, f"{path}: ", MAX_ERROR_LINES))) from err


def load_suite(path: str | Path) -> Any:
    """Read and validate a suite YAML and every study it lists (paths relative to the suite
    file's folder); every problem names the file and the field path."""
    from pydantic import ValidationError

    from orchestrator.config import error_lines
    from orchestrator.suite import SuiteConfig, check_suite

    path = Path(path)
    data = _read_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping (suite, storage, studies)")
    try:
        cfg = SuiteConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError("\n".join(error_lines(err, f"{path}: ", MAX_ERROR_LINES))) from err
    files = [path.parent / study for study in cfg.studies]
    try:
        return check_suite(cfg, [load_config(f) for f in files], files)
    except ValueError as err:
        raise ConfigError(f"{path}: {err}") from err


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
    from orchestrator.progress import Console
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
        progress=Console(verbose=args.verbose),
    )
    print(f"hilq: study {cfg.study} finished in {time.perf_counter() - t0:.0f} s: {root}")
    report = StudyPaths(root).report_md
    if report.exists():
        print(f"hilq: report at {report}")
    return 0


def _suite(args: argparse.Namespace) -> int:
    from orchestrator.progress import Console
    from orchestrator.suite import run_suite, suite_storage, write_suite_report

    suite = load_suite(args.suite)
    t0 = time.perf_counter()
    if args.report_only:
        path = write_suite_report(suite, suite_storage(suite, args.storage))
    else:
        path = run_suite(
            suite,
            storage=args.storage,
            address=args.address,
            stages=args.stages,
            progress=Console(verbose=args.verbose),
        )
    took = time.perf_counter() - t0
    print(f"hilq: suite {suite.cfg.suite}: {len(suite.studies)} studies in {took:.0f} s")
    print(f"hilq: suite report at {path}")
    return 0


def _storage_folder(storage: str) -> Path:
    """Where a config's storage is, for the checks `validate` makes there (it writes nothing,
    so a folder it cannot write is `run`'s to refuse)."""
    return Path(storage).expanduser().resolve()


def _validate(args: argparse.Namespace) -> int:
    from orchestrator.paths import refuse_suite_folder
    from orchestrator.suite import check_folders

    data = _read_yaml(Path(args.config))
    if isinstance(data, dict) and "suite" in data and "study" not in data:
        suite = load_suite(args.config)
        check_folders(suite, _storage_folder(suite.cfg.storage))
        names = [s.study for s in suite.studies]
        print(f"{args.config}: valid (suite {suite.cfg.suite!r}, studies {names})")
        return 0
    cfg = load_config(args.config)
    refuse_suite_folder(_storage_folder(cfg.storage) / cfg.study)
    print(f"{args.config}: valid (study {cfg.study!r}, methods {cfg.methods})")
    if args.explain:
        print("\n".join(explain(cfg)))
    return 0


MAX_LISTED = 10  # missing files an error message names (`hilq status` lists them all)
# How the stage that wrote a dataset writes its lost shards again.
REWRITE = {
    "thresholds": "rerun `hilq run` with the study's config and `--rerun-from thresholds`",
    "evaluate": "remove {marker} and rerun `hilq run` with the study's config: the evaluate "
    "stage writes the missing shards again and keeps the others",
}


def _missing_files(root: Path, cfg: Any, stage: str) -> list[Path]:
    """The shard files a finished stage (thresholds: its validation data; evaluate: the test
    data it planned) should have written and that are not there."""
    from core.results import condition_split
    from orchestrator.paths import StudyPaths
    from orchestrator.report import missing_shards
    from orchestrator.study import planned_test_shards

    paths = StudyPaths(root)
    if stage == "thresholds":  # its grid arms are its own: each shard's pair is checked
        return missing_shards(paths.validation_data, planned=())
    splits = [condition_split(c) for c in (None, *cfg.evaluation.conditions)]
    done_for = paths.info(stage).get("replicates")  # a sequential study: the round it finished
    done_for = done_for if isinstance(done_for, int) else None
    return missing_shards(paths.test_data, planned_test_shards(cfg, root, done_for), splits)


def _rewrite_hint(root: Path, stage: str) -> str:
    from orchestrator.paths import DONE_FILE, StudyPaths

    return REWRITE[stage].format(marker=StudyPaths(root).stage(stage) / DONE_FILE)


def _listing(items: Sequence[Any]) -> str:
    """One indented line per item, the first MAX_LISTED of them."""
    more = [f"... and {len(items) - MAX_LISTED} more"] if len(items) > MAX_LISTED else []
    return "".join(f"\n  {item}" for item in [*items[:MAX_LISTED], *more])


def _report(args: argparse.Namespace) -> int:
    from orchestrator.paths import StudyPaths
    from orchestrator.report import StudyDataError, check_shards, read_study_config, write_report

    root = Path(args.study_dir)
    cfg = read_study_config(root)
    paths = StudyPaths(root)
    data = {"evaluate": paths.test_data, "thresholds": paths.validation_data}
    for stage, folder in data.items():  # the files the report reads: all there, before any
        missing = _missing_files(root, cfg, stage) if paths.done(stage) else []
        if missing:
            bad = check_shards(folder).bad  # a lost file may be a moved one: name both ends
            corrupt = f"\nand {len(bad)} corrupt:{_listing(bad)}" if bad else ""
            raise StudyDataError(
                f"no report written: {len(missing)} shard file(s) of the {stage} stage are "
                f"missing:{_listing(missing)}{corrupt}\n{_rewrite_hint(root, stage)} "
                f"(`hilq status {root}` lists every problem)"
            )
    _check_writable(root)
    try:
        path = write_report(root, cfg)
    except StudyDataError as err:  # corrupt or foreign data: exit 2, the file and the reason
        raise StudyDataError(f"no report written: {err}") from err
    except PermissionError as err:  # what access() could not tell (an ACL, a root squash)
        raise StudyDataError(
            f"no report written: {err.filename or root} is not writable here ({err.strerror}); "
            "the report is written inside the study folder"
        ) from err
    print(f"hilq: report written to {path}")
    return 0


def _check_writable(root: Path) -> None:
    """Refuse a study folder (or its report folder) this process cannot write: read-only
    storage, another user's study."""
    from orchestrator.paths import StudyError, StudyPaths

    report = StudyPaths(root).stage("report")
    for folder in (root, report):
        if folder.exists() and not os.access(folder, os.W_OK | os.X_OK):
            raise StudyError(
                f"no report written: {folder} is not writable here (read-only storage, or "
                "another user's study); the report is written inside the study folder"
            )


def _plan(args: argparse.Namespace) -> int:
    """`hilq plan STUDY`: the replicates each claim needs, and their cost."""
    from orchestrator.plan import plan_lines

    lines = plan_lines(
        Path(args.study_dir),
        nodes=args.nodes,
        node_cpus=args.node_cpus,
        target=args.power,
        alpha=args.alpha,
        step=args.step,
    )
    print("\n".join(lines))
    return 0


def _fraction(text: str) -> float:
    """An argparse type: a number strictly between 0 and 1."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text}")
    return value


def _methods(args: argparse.Namespace) -> int:
    """`hilq methods`: every installed method, its label, the fit it reads and where it is from."""
    from estimators import methods
    from estimators.registry import ORIGINS

    del args
    rows = [
        (name, spec.title, spec.fit_name or "-", ORIGINS.get(name, "hilq"), spec.summary)
        for name, spec in sorted(methods().items())
    ]
    rows.insert(0, ("method", "label", "fit", "from", "what it scores"))
    width = [max(len(r[k]) for r in rows) for k in range(4)]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row[:4], width, strict=True)) + f"  {row[4]}")
    return 0


def _status(args: argparse.Namespace) -> int:
    """`hilq status`: whether the study runs, each stage's state, and every bad or lost shard."""
    from orchestrator.paths import StudyPaths
    from orchestrator.report import check_help_shards, check_shards, read_study_config

    root = Path(args.study_dir).expanduser().resolve()
    cfg = read_study_config(root)
    paths = StudyPaths(root)
    unfinished = _print_running(root, cfg.study)
    # Every shard is read and validated, so a stage whose data went bad is not just "done".
    checks = {
        "thresholds": ("validation", check_shards(paths.validation_data)),
        "evaluate": ("evaluation", check_shards(paths.test_data)),
        "hindsight": ("hindsight (help)", check_help_shards(paths.help_data)),
    }
    current = None  # a sequential study's current round: its replicates
    if cfg.replicates.until_decided is not None:
        from orchestrator import rounds

        current = rounds.read(root, cfg.replicates).replicates
    missing: dict[str, list[Path]] = {}  # a finished stage -> the shard files it lost
    bad_markers = _print_stages(root, cfg, checks, current, unfinished, missing)
    if current is not None:
        _print_rounds(root, cfg)
    console = ("console (human expert)", check_shards(paths.console_data))
    corrupt = bad_markers + _print_shard_checks([*checks.values(), console])
    _print_missing(root, corrupt, missing)
    if corrupt or any(missing.values()):
        return EXIT_USAGE
    return 0


def _print_running(root: Path, study: str) -> str:
    """Print whether the study runs now; return what a started, unfinished stage is then."""
    from orchestrator.lock import describe, holder_alive, read_holder

    holder = read_holder(root)
    alive = None if holder is None else holder_alive(holder)
    if holder is not None and alive is not False:
        where = "" if alive else " (on another host: cannot check that it still runs)"
        print(f"study {study} in {root}: running, {describe(holder)}{where}")
        return "running or not finished"
    print(f"study {study} in {root}: not running")
    return "interrupted: rerun `hilq run` to resume"


def _print_stages(
    root: Path,
    cfg: Any,
    checks: dict[str, tuple[str, Any]],
    current: int | None,
    unfinished: str,
    missing: dict[str, list[Path]],
) -> int:
    """Print one line per stage (done, started or pending), filling `missing` with each finished
    stage's lost shard files; return how many stage markers are corrupt."""
    from orchestrator.paths import DONE_FILE, STAGES, StudyError, StudyPaths
    from orchestrator.report import read_marker

    paths = StudyPaths(root)
    corrupt = 0
    for stage in STAGES:
        marker = paths.stage(stage) / DONE_FILE
        if not marker.exists():
            state = f"started  ({unfinished})" if paths.stage(stage).exists() else "pending"
            print(f"  {stage:10s} {state}")
            continue
        try:
            info = read_marker(marker)
        except StudyError as err:
            print(f"  {stage:10s} {err}")
            corrupt += 1
            continue
        wall = info.get("wall_s")
        wall = wall if isinstance(wall, int | float) else float("nan")
        n_bad = len(checks[stage][1].bad) if stage in checks else 0
        if stage in REWRITE:
            missing[stage] = _missing_files(root, cfg, stage)
        n_gone = len(missing.get(stage, []))
        problems = [f"{n_bad} corrupt shard(s)"] if n_bad else []
        problems += [f"{n_gone} missing shard file(s)"] if n_gone else []
        warn = f", but {' and '.join(problems)} (below)" if problems else ""
        reps = info.get("replicates") if current is not None else None
        if isinstance(reps, int) and reps != current:  # done for an earlier round only
            print(f"  {stage:10s} started  (a round of {current} replicates; done for "
                  f"{reps}: {unfinished})")  # fmt: skip
            continue
        at = f", {reps} replicates" if isinstance(reps, int) else ""
        print(f"  {stage:10s} done     ({wall:.0f} s{at}){warn}")
    return corrupt


def _print_rounds(root: Path, cfg: Any) -> None:
    """Print a sequential study's rounds: its replicates now, its looks and why it stopped."""
    from orchestrator import rounds

    state = rounds.read(root, cfg.replicates)
    looks = ", ".join(f"{k.replicates} ({k.decided}/{k.claims} decided)" for k in state.looks)
    print(
        f"  rounds     {state.replicates} replicates now; looks at {looks or 'none yet'}; "
        f"{state.stopped or 'not stopped'} (planned: {rounds.schedule(cfg.replicates)})"
    )


def _print_shard_checks(checks: Sequence[tuple[str, Any]]) -> int:
    """Print each dataset's shard counts and its corrupt shards; return how many are corrupt."""
    corrupt = 0
    for label, check in checks:
        if not check.total:
            continue
        counts = " + ".join(f"{n} {kind}" for kind, n in check.found.items())
        good = check.total - len(check.bad)
        print(f"  {label} shards written: {counts}: {good} valid, {len(check.bad)} corrupt")
        for problem in check.bad:
            print(f"    corrupt: {problem}")
        corrupt += len(check.bad)
    return corrupt


def _print_missing(root: Path, corrupt: int, missing: dict[str, list[Path]]) -> None:
    """Print each stage's missing shard files, then (on stderr) what is wrong and how to mend it."""
    for stage, gone in missing.items():
        if gone:
            print(f"  {stage} stage: {len(gone)} shard file(s) missing (each arm and shard has "
                  "a steps and an episodes file):")  # fmt: skip
            for path in gone:
                print(f"    missing: {path}")
    if corrupt:
        print(f"hilq: {root}: {corrupt} corrupt file(s), listed above", file=sys.stderr)
    for stage, gone in missing.items():
        if gone:
            print(
                f"hilq: {root}: {len(gone)} shard file(s) of the {stage} stage missing, listed "
                f"above: {_rewrite_hint(root, stage)}",
                file=sys.stderr,
            )


def _envs(args: argparse.Namespace) -> int:
    """`hilq envs`: every registered environment, its kwargs and where it is from."""
    from envs.registry import ORIGINS, environments

    del args
    rows = [
        (env_id, json.dumps(dict(e.kwargs), sort_keys=True), ORIGINS.get(env_id, "hilq"), e.summary)
        for env_id, e in sorted(environments().items())
    ]
    rows.insert(0, ("env", "kwargs", "from", "what it is"))
    width = [max(len(r[k]) for r in rows) for k in range(3)]
    for row in rows:
        print("  ".join(c.ljust(w) for c, w in zip(row[:3], width, strict=True)) + f"  {row[3]}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    """Run the oracle alone on seeded episodes and compare with the exact ceiling."""
    from envs.protocol import ProtocolError
    from envs.registry import UnknownEnvError, env_entry
    from envs.spec import EnvSpec

    try:
        entry = env_entry(args.env)
        env, query = entry.make(), entry.expert()
        EnvSpec.of(env_id=args.env).check_protocol(env)
    except (UnknownEnvError, ProtocolError) as err:
        print(f"hilq: {err}", file=sys.stderr)
        return EXIT_USAGE
    if args.oracle == "optimal" and not entry.feasible():
        print(f"hilq: {args.env} is too large for the optimal oracle: use astar", file=sys.stderr)
        return EXIT_USAGE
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
    print(f"{args.env}, oracle={args.oracle}: {n} episodes, {steps} steps in {wall:.1f} s")
    for cause in env.terminations:
        print(f"  {cause:8s} {causes[cause]:5d}  ({100 * causes[cause] / n:.1f}%)")
    ceiling = entry.exact_success_rate()
    if ceiling is not None:
        print(f"exact success ceiling (the env's exact solver): {100 * ceiling:.2f}%")
    return 0


def _console(args: argparse.Namespace) -> int:
    """A person answers the agent's queries in a browser page."""
    from orchestrator.console.server import serve
    from orchestrator.console.session import ConsoleSession

    session = ConsoleSession(
        Path(args.study_dir),
        args.method,
        args.episodes,
        seed_start=args.seed_start,
        tau=args.tau,
        arm_id=args.arm,
    )
    try:
        status = serve(session, args.host, args.port, exit_when_done=args.exit_when_done)
    except KeyboardInterrupt:  # a signal: the server shut down, `serve` raises Interrupted
        kept = f"{len(session.written)} of {session.n_episodes} episodes kept"
        print(f"hilq console: stopped; {kept} in {session.data}", file=sys.stderr)
        raise
    print(f"hilq console: {session.message}")
    return EXIT_FAILED if status == "error" else 0


def _float_tau(text: str) -> float:
    """An argparse type: a float, "inf" or "-inf" (never NaN)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if value != value:
        raise argparse.ArgumentTypeError("tau cannot be NaN")
    return value


def _int_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an int of at least `low` (a negative seed would fail mid-run)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {value}")
        return value

    return parse


VERBOSE_HELP = (
    "print Ray's, Tune's and RLlib's output too (by default it goes to <study>/logs/ and the "
    "terminal shows one progress line per stage)"
)


# The commands whose --help says more than their one-line summary: (summary, description).
DESCRIBED = {
    "suite": (
        "run (or resume) a suite of studies, then its claims-by-condition report",
        "Run each study of a suite file in order (each resumes as `hilq run` does), then write "
        "STORAGE/<suite>/report.md: the paper's claims in every study's training env and test "
        "conditions.",
    ),
    "plan": (
        "how many replicates each claim of a finished study needs, and their cost",
        "Read STUDY_DIR/report/claims.parquet (each claim's variance parts) and print, per "
        "claim, the replicates for the given power to decide it at the observed effect and at "
        "the paper's, the agents to train and their hours here and on a cluster of N nodes.",
    ),
    "console": (
        "a person is the expert: answer the agent's queries in a local browser page",
        "Serve a page where a person answers the study's agent whenever it queries (at the "
        "study's chosen tau). Rows go to STUDY_DIR/console/ (arm human-<method>); `hilq report` "
        "adds a human-expert table.",
    ),
}


def _command(sub: Any, name: str) -> argparse.ArgumentParser:
    """The sub-parser of command `name`, with its summary and description from DESCRIBED."""
    summary, description = DESCRIBED[name]
    return sub.add_parser(name, help=summary, description=description)


def _add_run_options(parser: argparse.ArgumentParser, storage: str, stages: str) -> None:
    """The options `hilq run` and `hilq suite` share: --address, --storage and --stages."""
    from orchestrator.paths import STAGES
    from orchestrator.stages import stage_name

    parser.add_argument("--address", help="Ray cluster address ('auto', host:port); default local")
    parser.add_argument("--storage", help=storage)
    parser.add_argument(
        "--stages", nargs="+", type=stage_name, choices=STAGES, metavar="STAGE", help=stages
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of `hilq`."""
    from orchestrator.paths import STAGES
    from orchestrator.stages import stage_name

    parser = argparse.ArgumentParser(
        prog="hilq",
        description="Uncertainty-aware human-in-the-loop RL studies on Ray (HILQ).",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run (or resume) a study end to end")
    run.add_argument("config", help="study YAML, e.g. tune_configs/local.yaml")
    _add_run_options(
        run,
        storage="override the config's storage folder (on a cluster: a shared POSIX path, e.g. "
        "NFS)",
        stages=f"run only these stages ({', '.join(STAGES)})",
    )
    run.add_argument(
        "--fresh",
        action="store_true",
        help="move the study folder aside (kept as <name>.replaced-<time>) and start over",
    )
    run.add_argument(
        "--rerun-from",
        type=stage_name,
        choices=STAGES,
        help="wipe and rerun this stage and the later ones, keeping the earlier ones (allowed "
        "when a config change does not affect the earlier stages)",
    )
    run.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    run.set_defaults(func=_run)

    suite = _command(sub, "suite")
    suite.add_argument("suite", help="suite YAML, e.g. tune_configs/suites/local.yaml")
    _add_run_options(
        suite,
        storage="override the suite's storage folder (every study's)",
        stages="run only these stages of each study (the suite's report needs every report)",
    )
    suite.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the suite's report from the studies' finished reports",
    )
    suite.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    suite.set_defaults(func=_suite)

    validate = sub.add_parser(
        "validate", help="check a study (or suite) config without running anything"
    )
    validate.add_argument("config")
    validate.add_argument("--explain", action="store_true", help="print every field, described")
    validate.set_defaults(func=_validate)

    report = sub.add_parser("report", help="regenerate a study's report from its datasets")
    report.add_argument("study_dir")
    report.set_defaults(func=_report)

    plan = _command(sub, "plan")
    plan.add_argument("study_dir", help="a study folder whose report stage is done")
    plan.add_argument("--nodes", type=_int_at_least(1), default=1, help="cluster nodes (default 1)")
    plan.add_argument(
        "--node-cpus",
        type=_int_at_least(1),
        help="CPUs per cluster node (default: the study's num_cpus, else this machine's)",
    )
    plan.add_argument("--power", type=_fraction, default=0.8, help="target power (0.8)")
    plan.add_argument("--alpha", type=_fraction, default=0.05, help="family-wise level (0.05)")
    plan.add_argument(
        "--step",
        choices=("worst", "holm"),
        default="worst",
        help="each claim's level: alpha/m (Holm's first step, the worst case) or the Holm "
        "step its current p sits at",
    )
    plan.set_defaults(func=_plan)

    listing = sub.add_parser("methods", help="the installed methods (built-in and plugins)")
    listing.set_defaults(func=_methods)

    status = sub.add_parser("status", help="which stages of a study are done")
    status.add_argument("study_dir")
    status.set_defaults(func=_status)

    from envs.registry import DEFAULT_ENV_ID

    listing = sub.add_parser("envs", help="the registered environments (built-in and plugins)")
    listing.set_defaults(func=_envs)

    demo = sub.add_parser("demo", help="run the expert oracle alone on seeded episodes of an env")
    demo.add_argument("--env", default=DEFAULT_ENV_ID, help="a registered env id (`hilq envs`)")
    demo.add_argument("--episodes", type=_int_at_least(1), default=200, help="number of episodes")
    demo.add_argument("--seed", type=_int_at_least(0), default=0, help="first episode seed")
    demo.add_argument("--oracle", choices=("astar", "optimal"), default="astar")
    demo.add_argument(
        "--show", type=_int_at_least(0), default=1, help="print the grid of the first N episodes"
    )
    demo.set_defaults(func=_demo)

    from orchestrator.console.session import DEFAULT_SEED_START

    console = _command(sub, "console")
    console.add_argument("study_dir", help="a study folder whose train/thresholds stages are done")
    console.add_argument("--method", help="the estimator that decides when to ask, or any tuned "
                         "arm such as risk+safe (its hand-over rule too; default: the study's "
                         "first method other than random)")  # fmt: skip
    console.add_argument("--episodes", type=_int_at_least(1), default=10, help="episodes to play")
    console.add_argument("--port", type=_int_at_least(1), default=8765, help="port to serve on")
    console.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default loopback: only this machine)"
    )
    console.add_argument(
        "--tau", type=_float_tau, help="query threshold (default: the study's chosen one)"
    )
    console.add_argument("--arm", help="arm id of the rows (default human-<method>)")
    console.add_argument(
        "--seed-start",
        type=_int_at_least(0),
        default=DEFAULT_SEED_START,
        help="first episode seed (must not overlap the study's own seed ranges)",
    )
    console.add_argument(
        "--exit-when-done", action="store_true", help="stop the server after the last episode"
    )
    console.set_defaults(func=_console)
    return parser


def _stdout_reader_gone() -> bool:
    """Whether stdout is a pipe whose reader has exited (`hilq validate --explain | head`)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):
        return False  # not a real file (captured): the pipe that broke is another one
    if not hasattr(select, "poll"):
        return True  # no poll (Windows): stdout is by far the likeliest pipe
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    # Linux flags a pipe without a reader POLLERR, the BSDs POLLHUP; a live one neither.
    return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))


def _quiet_exit_on_closed_stdout() -> int:
    """Stop without a word, as Unix tools do when their reader leaves."""
    # Python flushes stdout again at exit, and would print that this flush failed too.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    os.close(devnull)
    return EXIT_PIPE


def _failed(err: BaseException) -> int:
    """A failed stage: say which, exit non-zero, keep the traceback."""
    import traceback

    traceback.print_exception(err)
    print(f"hilq: failed: {type(err).__name__}: {err}", file=sys.stderr)
    return EXIT_FAILED


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `hilq` console script."""
    from envs.registry import EnvPluginError
    from estimators.base import PluginError
    from orchestrator.files import FileTooLargeError
    from orchestrator.paths import StudyError

    try:
        args = build_parser().parse_args(argv)  # inside: `hilq --help | head` breaks a pipe too
        code = int(args.func(args))
        sys.stdout.flush()  # a reader that left shows here, not in Python's flush at exit
        return code
    except ConfigError as err:
        print(f"hilq: invalid config:\n{err}", file=sys.stderr)
        return EXIT_USAGE
    except (StudyError, PluginError, EnvPluginError, FileTooLargeError) as err:
        print(f"hilq: {err}", file=sys.stderr)
        return EXIT_USAGE
    except BrokenPipeError as err:
        return _quiet_exit_on_closed_stdout() if _stdout_reader_gone() else _failed(err)
    except KeyboardInterrupt as err:  # SIGINT, SIGTERM, or a stage that Tune stopped early
        from orchestrator.interrupts import exit_code, signal_name

        detail = f": {err}" if str(err) else ""
        print(
            f"hilq: interrupted ({signal_name()}){detail}; nothing unfinished was marked done: "
            "rerun the same command to resume",
            file=sys.stderr,
        )
        return exit_code()
    except Exception as err:
        return _failed(err)
