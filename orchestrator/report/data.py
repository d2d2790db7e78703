"""Reading a study's files for the report, every problem a `StudyDataError`, and `StudyData`.

`load` reads every input the sections use, once and before any write: a corrupt or foreign
file fails the report before its staging folder holds anything. The checks that `hilq status`
runs on a study's files live here too.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa

from core import help_data, metrics, pooled, replicated, results
from envs.registry import DEFAULT_ENV_ID
from envs.spec import EnvSpec
from orchestrator.config import StudyConfig, error_lines, short_text
from orchestrator.files import (
    MAX_RECORD_BYTES,
    MAX_SAVED_CONFIG_BYTES,
    FileTooLargeError,
    read_json,
)
from orchestrator.paths import DONE_FILE, StudyError, StudyPaths
from orchestrator.report.human_data import read_console_data

MAX_CONFIG_ERRORS = 10  # a foreign config.json fails on every field: the first few say enough
# What the report reads from the two optional tables (a foreign file lacks some).
GRID_COLUMNS = (
    "name",
    "arm",
    "tau",
    "phase",
    "selected",
    "queries_per_episode",
    "querying_accuracy",
    "success_rate",
    "terminal_avoidance",
)
CURVE_COLUMNS = ("trial", "env_steps", "success_rate", "return_mean")


class StudyDataError(StudyError):
    """A study file that is corrupt or foreign (the message names the file and the reason)."""


# How each JSON file the report reads says what is wrong with it, by problem ({path}, {detail}).
CONFIG_ERRORS = {
    "large": "{detail}",  # FileTooLargeError's message names the file
    "unreadable": "{path}: cannot be read: {detail}",
    "empty": "{path}: corrupt study config (not JSON: empty file)",
    "not_json": "{path}: corrupt study config (not JSON: {detail})",
    "not_object": "{path}: corrupt study config (not a JSON object)",
}
MARKER_ERRORS = {
    "large": "corrupt marker: {detail}",
    "unreadable": "corrupt marker: {path} ({detail})",
    "empty": "corrupt marker: {path} (empty file)",
    "not_json": "corrupt marker: {path} (not JSON: {detail})",
    "not_object": "corrupt marker: {path} (not a JSON object)",
}


def read_json_object(path: Path, limit: int, what: str, errors: dict[str, str]) -> dict[str, Any]:
    """A JSON object file of at most `limit` bytes; any problem a StudyDataError worded by
    `errors` (CONFIG_ERRORS, MARKER_ERRORS)."""

    def fail(problem: str, detail: object = "") -> StudyDataError:
        return StudyDataError(errors[problem].format(path=path, detail=detail))

    try:
        info = read_json(path, limit, what)
    except FileTooLargeError as err:
        raise fail("large", err) from err
    except OSError as err:
        raise fail("unreadable", err.strerror or err) from err
    except (ValueError, RecursionError) as err:  # JSONDecodeError and UnicodeDecodeError
        if not path.stat().st_size:
            raise fail("empty") from err
        raise fail("not_json", short_text(str(err))) from err
    if not isinstance(info, dict):
        raise fail("not_object")
    return info


def read_study_config(root: Path) -> StudyConfig:
    """The config saved in a study folder; a missing, corrupt or foreign one names the file."""
    from pydantic import ValidationError

    path = StudyPaths(root).config
    if not path.exists():
        raise StudyError(f"{root} is not a study folder (no {path.name})")
    data = read_json_object(path, MAX_SAVED_CONFIG_BYTES, "saved study config", CONFIG_ERRORS)
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as err:
        lines = [f"{path}: not a valid study config:", *error_lines(err, "  ", MAX_CONFIG_ERRORS)]
        raise StudyDataError("\n".join(lines)) from err


def read_marker(path: Path) -> dict[str, Any]:
    """A stage's `_DONE` marker; an unreadable one is "corrupt marker: <path> (<why>)"."""
    return read_json_object(path, MAX_RECORD_BYTES, "stage marker", MARKER_ERRORS)


@dataclass
class ShardCheck:
    """Every entry of one folder's `steps`/`episodes` datasets, each checked on its own."""

    found: dict[str, int] = field(default_factory=dict)  # kind -> entries seen
    bad: list[str] = field(default_factory=list)  # one message per bad entry, naming it

    @property
    def total(self) -> int:
        """How many entries were checked."""
        return sum(self.found.values())


def _visible(folder: Path) -> list[Path]:
    # As core.results: hidden entries are in-flight or abandoned temporary files, never shards.
    return sorted(p for p in folder.iterdir() if not p.name.startswith("."))


def _partition_entries(
    base: Path, bad: list[str], outer: str = "arm", skip: tuple[str, ...] = ()
) -> list[Path]:
    """The candidate shard files under `<base>/<outer>=*/split=*/`; stray entries go to `bad`
    (but not the files named in `skip`)."""
    files: list[Path] = []
    for a_dir in _visible(base):
        if a_dir.name in skip and a_dir.is_file():
            continue
        if not (a_dir.is_dir() and a_dir.name.startswith(f"{outer}=")):
            bad.append(f"{a_dir}: not an '{outer}=...' partition folder")
            continue
        for s_dir in _visible(a_dir):
            split = s_dir.name.removeprefix("split=")
            if not (s_dir.is_dir() and s_dir.name.startswith("split=")):
                bad.append(f"{s_dir}: not a 'split=...' partition folder")
            elif not results.is_split(split):
                bad.append(f"{s_dir}: split {split!r} not in {results.SPLITS} (or test@<name>)")
            else:
                files += _visible(s_dir)
    return files


def check_shards(data: Path) -> ShardCheck:
    """Validate every shard of the datasets under `data` with `core.results.read_shard`.

    Unlike `read_dataset`, which stops at the first problem, this goes on and lists them all.
    """
    check = ShardCheck()
    for kind in results.KINDS:
        base = data / kind
        if not base.exists():
            continue
        if not base.is_dir():
            check.found[kind] = 1
            check.bad.append(f"{base}: not a folder")
            continue
        bad: list[str] = []  # stray folders first, then the shards that fail
        try:
            files = _partition_entries(base, bad)
        except OSError as err:
            files, bad = [], [*bad, f"{base}: cannot be listed: {err.strerror or err}"]
        check.found[kind] = len(bad) + len(files)
        check.bad += bad + _bad_files(files, lambda f, kind=kind: results.read_shard(f, kind))
    return check


def _bad_files(files: list[Path], read: Any) -> list[str]:
    """A message for each of `files` that is not a `.parquet` file `read` accepts."""
    bad = []
    for f in files:
        if not (f.is_file() and f.suffix == ".parquet"):
            bad.append(f"{f}: not a .parquet shard file")
            continue
        try:
            read(f)
        except (results.ResultsError, pa.ArrowException, OSError) as err:
            # the readers' messages name the file; a bare OSError may not.
            bad.append(str(err) if str(f) in str(err) else f"{f}: {err}")
    return bad


def _listed(data: Path, kind: str) -> set[tuple[str, str, str]]:
    """(arm, split, shard name) of every shard file of one dataset, as its folders name them
    (stray entries are `check_shards`' to report; the folders are listed, no file is read)."""
    found: set[tuple[str, str, str]] = set()
    base = data / kind
    if not base.is_dir():
        return found
    for a_dir in _visible(base):
        if not (a_dir.is_dir() and a_dir.name.startswith("arm=")):
            continue
        for s_dir in _visible(a_dir):
            if not (s_dir.is_dir() and s_dir.name.startswith("split=")):
                continue
            arm, split = a_dir.name.removeprefix("arm="), s_dir.name.removeprefix("split=")
            found |= {(arm, split, f.stem) for f in _visible(s_dir) if f.suffix == ".parquet"}
    return found


def missing_shards(
    data: Path,
    planned: Iterable[tuple[str, str, str]] | None = None,
    splits: Iterable[str] = (),
) -> list[Path]:
    """The shard files of the `steps`/`episodes` datasets under `data` that are not there but
    should be: each (arm, split, shard name) of `planned` in both datasets, and the partner of
    every file present (a steps shard's episodes shard, and the reverse).

    `planned` None: the evaluate stage's rule, read off the files: every arm present runs in
    every split of `splits` (and every split present), on every shard name that split has
    (a split with no shard at all: its partition folder is named). Only folders are listed.
    """
    present = {kind: _listed(data, kind) for kind in results.KINDS}
    seen = present["steps"] | present["episodes"]
    empty: list[Path] = []
    if planned is None:
        arms = sorted({arm for arm, _, _ in seen})
        names: dict[str, set[str]] = {split: set() for split in splits}
        for _, split, name in seen:
            names.setdefault(split, set()).add(name)
        planned = {(a, s, n) for a in arms for s, ns in names.items() for n in ns}
        if seen:
            empty = [
                results.partition_dir(data, "steps", a, s) for s, ns in names.items() if not ns
                for a in arms
            ]  # fmt: skip
    return empty + [
        results.shard_path(data, kind, *key)
        for key in sorted(set(planned) | seen)
        for kind in results.KINDS
        if key not in present[kind]
    ]


def check_help_shards(root: Path) -> ShardCheck:
    """Validate every shard of the hindsight stage's `help` dataset (`core.help_data`)."""
    check = ShardCheck()
    if not root.exists():
        return check
    bad: list[str] = []
    try:
        # The dataset is the stage's folder: its marker lies beside the partitions.
        files = _partition_entries(root, bad, outer="agent", skip=(DONE_FILE,))
    except OSError as err:
        files, bad = [], [*bad, f"{root}: cannot be listed: {err.strerror or err}"]
    check.found["help"] = len(bad) + len(files)
    check.bad += bad + _bad_files(files, help_data.read_shard)
    return check


def read_test_data(root: Path, cfg: StudyConfig, split: str = "test") -> tuple[pa.Table, pa.Table]:
    """The test `steps` and `episodes` of a finished evaluation (of one test condition's split),
    each shard validated, read once (the tables and figures all use these rows); any problem
    names the file."""
    paths = StudyPaths(root)
    marker = paths.stage("evaluate") / DONE_FILE
    if not marker.exists():
        # Its datasets may be partial: a report of them would look complete and not be.
        raise StudyDataError(
            f"{root}: the evaluate stage is not done (no {marker}): `hilq run` finishes it"
        )
    read_marker(marker)
    data = paths.test_data
    try:
        steps = results.read_dataset(data, "steps", split=split)
        episodes = results.read_dataset(data, "episodes", split=split)
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    if steps.num_rows == 0:
        raise StudyDataError(f"{data}: no {split} episodes in the steps dataset")
    for kind, table in (("steps", steps), ("episodes", episodes)):
        foreign = sorted(set(table.column("study").to_pylist()) - {cfg.study})
        if foreign:
            raise StudyDataError(_foreign_study_shard(data, kind, cfg.study, foreign, split))
    try:
        results.check_episodes_match_steps(steps, episodes)
    except results.ResultsError as err:
        raise StudyDataError(f"{data}: the steps and episodes datasets disagree: {err}") from err
    return steps, episodes


def _foreign_study_shard(
    data: Path, kind: str, study: str, foreign: list[str], split: str = "test"
) -> str:
    """The message for rows of another study: names the first shard that holds them."""
    for path in results.list_shards(data, kind, split=split):
        studies = set(results.read_shard(path, kind).column("study").to_pylist())
        if studies - {study}:
            return f"{path}: rows of study {sorted(studies - {study})}, not of {study!r}"
    return f"{data / kind}: rows of study {foreign}, not of {study!r}"


def read_optional_table(path: Path, columns: tuple[str, ...]) -> pd.DataFrame | None:
    """A stage's optional Parquet table (None when absent); unreadable or foreign names it."""
    if not path.exists():
        return None
    try:
        frame = pd.read_parquet(path)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise StudyDataError(f"{path}: unreadable Parquet file: {short_text(str(err))}") from err
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise StudyDataError(f"{path}: foreign file (missing column(s) {missing})")
    return frame


def compute_metrics(steps: pd.DataFrame, episodes: pd.DataFrame, cfg: StudyConfig) -> pd.DataFrame:
    """The test-split summary of every arm (one row per arm and metric), from the rows."""
    return metrics.summary_table(
        steps, episodes, n_resamples=cfg.report.bootstrap, seed=cfg.report.seed
    )


def read_validation_per_episode(root: Path, arm_ids: list[str]) -> pd.DataFrame:
    """Per-episode sums of those chosen validation arms that have rows (`thresholds/`), episode
    ids negated (-1 - id); a corrupt shard names the file."""
    data = StudyPaths(root).validation_data
    try:
        steps = results.read_dataset(data, "steps", arm=arm_ids, split="validation")
        episodes = results.read_dataset(data, "episodes", arm=arm_ids, split="validation")
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    out = replicated.per_episode(steps.to_pandas(), episodes.to_pandas())
    # Episode ids count from 0 within each split: key validation episodes apart from the test
    # ones (-1, -2, ...), so that a statistic over both resamples the two splits independently.
    return out.assign(episode_id=-1 - out["episode_id"])


@dataclass(frozen=True)
class StudyData:
    """Everything the report's sections read, read once by `load`."""

    root: Path
    cfg: StudyConfig
    paths: StudyPaths
    steps: pd.DataFrame  # the test split's rows
    episodes: pd.DataFrame
    summary: pd.DataFrame  # compute_metrics: one row per test arm and metric
    grid: pd.DataFrame | None  # thresholds/ grid, None without the stage's output
    curves: pd.DataFrame | None  # train/ learning curves, likewise
    present: set[str]  # the arm ids with test rows
    methods: list[str]  # the config's methods with test rows, in its order
    arms: dict[int, dict[str, str]]  # core.pooled.arm_map: replicate -> name -> arm id
    per_ep: pd.DataFrame  # replicated.per_episode of the test rows (both pooled sections)
    validation: pd.DataFrame | None  # per-episode rows of the carried-over validation arms
    console: tuple[pd.DataFrame, pd.DataFrame] | None  # `hilq console` steps and episodes
    help: pd.DataFrame | None = None  # hindsight/: the help table (`core.help_data`), if run
    condition: str | None = None  # the test condition these rows are of (None: training's env)
    env_spec: EnvSpec | None = None  # the env the test rows played in (None: cfg.env_spec)
    conditions: dict[str, StudyData] = field(default_factory=dict)  # each condition's own data
    # What sections compute from these rows and share (the claims: the conditions table and
    # the claims section both read them), computed once per report.
    memo: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def env(self) -> EnvSpec:
        """The env the test rows played in."""
        return self.cfg.env_spec if self.env_spec is None else self.env_spec

    @property
    def paper_env(self) -> bool:
        """Whether the agents were trained in the paper's env, so that the paper's own figures
        may stand beside these (its Table 1 and Table 2 are HazardGrid's)."""
        return self.cfg.train.env == DEFAULT_ENV_ID


def load(root: Path, cfg: StudyConfig) -> StudyData:
    """Read and check every input of the report (any problem a StudyDataError naming the file):
    the test rows of training's env, and of each test condition (`evaluation.conditions`)."""
    conds = list(cfg.evaluation.conditions)
    paths = StudyPaths(root)
    tables = {c: read_test_data(root, cfg, results.condition_split(c)) for c in [None, *conds]}
    grid = read_optional_table(paths.threshold_grid, GRID_COLUMNS)
    curves = read_optional_table(paths.learning_curves, CURVE_COLUMNS)
    main, *others = [_load_split(root, cfg, tables[c], grid, curves, c) for c in tables]
    try:
        console = read_console_data(root, cfg.study)
        help_rows = help_data.read_help(paths.help_data)
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    conditions = {d.condition: d for d in others if d.condition is not None}
    return replace(
        main,
        console=None if console is None else (console[0].to_pandas(), console[1].to_pandas()),
        help=help_rows,
        conditions=conditions,
    )


def _load_split(
    root: Path,
    cfg: StudyConfig,
    tables: tuple[pa.Table, pa.Table],
    grid: pd.DataFrame | None,
    curves: pd.DataFrame | None,
    condition: str | None,
) -> StudyData:
    """One test condition's data from its rows (`read_test_data`; None: training's env)."""
    paths = StudyPaths(root)
    steps, episodes = tables[0].to_pandas(), tables[1].to_pandas()
    summary = compute_metrics(steps, episodes, cfg)
    present = set(summary["arm"])
    arms = pooled.arm_map(sorted(present))
    carried, carry_arms = pooled.carry_over_arms(grid, arms)
    validation = None
    if carried:
        validation = read_validation_per_episode(root, pooled.chosen_validation_arms(carry_arms))
    return StudyData(
        root=root,
        cfg=cfg,
        paths=paths,
        steps=steps,
        episodes=episodes,
        summary=summary,
        grid=grid,
        curves=curves,
        present=present,
        methods=[m for m in cfg.methods if m in present],
        arms=arms,
        per_ep=replicated.per_episode(steps, episodes),
        validation=validation,
        console=None,
        condition=condition,
        env_spec=None if condition is None else cfg.condition_spec(condition),
    )
