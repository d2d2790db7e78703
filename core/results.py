"""Result datasets: the one place that defines, versions, writes and reads `steps` and `episodes`.

Rows are keyed by *arm* (`core.arms`): an arm id is a key, its method, acting agent and tau
are values carried in every row, and no float is ever part of a key or a file name.

Layout: ``<root>/<kind>/arm=<arm>/split=<split>/<shard>.parquet`` (hive partitions). The
partition columns ``arm`` and ``split`` live in the path, as the hive convention wants (so
``pandas.read_parquet(<root>/steps)`` also works), and are recorded in each file's metadata too,
so that a file moved into the wrong folder is caught. Every shard is validated on its own when it
is read: Arrow's dataset reader fails as a whole on one truncated file, infers the schema from the
first file (dropping extra columns elsewhere) and silently casts int64 to int32 under an explicit
schema.
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from core.atomic import atomic_write
from core.rows import EPISODE_DTYPES, STEP_DTYPES
from envs.registry import all_terminations

Kind = Literal["steps", "episodes"]
TableLike = pa.Table | pd.DataFrame | Mapping[str, Any]

SCHEMA_KEY = b"hilq.schema"
PARTITION_KEY = b"hilq.partition"
KINDS: tuple[str, ...] = ("steps", "episodes")
# "console": episodes a person played as the expert (`hilq console`), from their own seed range.
SPLITS: tuple[str, ...] = ("validation", "test", "console")
# A test condition's episodes (`evaluation.conditions`): split `test@<condition>`, the test seeds
# in that condition's env (a shift from training's), so that every row says where it was played.
CONDITION_SEP = "@"
CONDITION_NAME = re.compile(r"^[a-z0-9_]{1,24}$")
# The name under which reports show training's own env beside the conditions (the claims-by-
# condition table's column, a suite's `<study>/train`): no condition may take it.
TRAINING_CONDITION = "train"
# Names a condition cannot have: training's column, and the splits' names (a column `test`
# beside `train` would read as training's own test split, `test@test` as a typo).
RESERVED_CONDITION_NAMES = frozenset({TRAINING_CONDITION, *SPLITS})
EXPERTS: tuple[str, ...] = ("oracle", "human")  # who acts when the agent asks
PARTITION_COLUMNS: tuple[str, ...] = ("arm", "split")
# steps/2 added raw_reward (so success is recomputable from steps alone) and expert_acting;
# steps/3 and episodes/2 key rows by arm id (with method, agent and tau as values);
# steps/4 and episodes/3 add the arm's expert and, in steps, a human's answer latency.
SCHEMA_VERSIONS: dict[str, int] = {"steps": 4, "episodes": 3}
NO_METHOD = "none"  # the `method` of arms without an estimator (agent or expert alone)

# Identifies one episode; `seed` is carried along but is not part of the identity.
EPISODE_KEY: tuple[str, ...] = ("study", "arm", "split", "episode_id")
ARM_VALUES: tuple[str, ...] = ("method", "agent", "expert", "tau")  # one value per arm
SORT_KEYS: dict[str, tuple[str, ...]] = {"steps": (*EPISODE_KEY, "t"), "episodes": EPISODE_KEY}

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")  # arm ids and method names: path-safe
_SHARD_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")
_SEEDS_RE = re.compile(r"^seeds-(\d+)-(\d+)$")

# Pinned so that the same rows always give the same bytes (the writer stores no timestamps).
_WRITE_OPTIONS: dict[str, Any] = {
    "compression": "zstd",
    "compression_level": 3,
    "use_dictionary": True,
    "write_statistics": True,
    "version": "2.6",
    "data_page_version": "1.0",
    "data_page_size": 1 << 20,
    "row_group_size": 1 << 20,
    "store_schema": True,
    "write_page_index": False,
}

_KEY_FIELDS = [
    ("study", pa.string()),
    ("arm", pa.string()),
    ("method", pa.string()),
    ("agent", pa.string()),
    ("expert", pa.string()),
    ("split", pa.string()),
    ("tau", pa.float64()),
    ("episode_id", pa.int64()),
    ("seed", pa.int64()),
]
# The loop's row columns (`core.rows`, declared once there), after the key, as Arrow types.
_ARROW_OF = {
    np.dtype(np.int64): pa.int64(),
    np.dtype(np.int32): pa.int32(),
    np.dtype(np.int8): pa.int8(),
    np.dtype(np.float64): pa.float64(),
    np.dtype(np.bool_): pa.bool_(),
    np.dtype(object): pa.string(),  # the episode's termination
}


def _row_fields(dtypes: Mapping[str, Any]) -> list[tuple[str, pa.DataType]]:
    """The key columns, then the loop's own columns of one dataset."""
    keys = {name for name, _ in _KEY_FIELDS}
    own = [(n, _ARROW_OF[np.dtype(d)]) for n, d in dtypes.items() if n not in keys]
    return [*_KEY_FIELDS, *own]


_STEPS_FIELDS = _row_fields(STEP_DTYPES)
_EPISODES_FIELDS = _row_fields(EPISODE_DTYPES)


def _version_tag(kind: str) -> bytes:
    return f"{kind}/{SCHEMA_VERSIONS[kind]}".encode()


# The one column that is not always known; a writer's NaN in it is stored as null.
NULLABLE: frozenset[str] = frozenset({"answer_latency_s"})


def _make_schema(kind: str, fields: list[tuple[str, pa.DataType]]) -> pa.Schema:
    # Non-nullable (but NULLABLE): every other column is always known, a null is a writer bug.
    columns = [pa.field(n, t, nullable=n in NULLABLE) for n, t in fields]
    return pa.schema(columns, metadata={SCHEMA_KEY: _version_tag(kind)})


STEPS_SCHEMA = _make_schema("steps", _STEPS_FIELDS)
EPISODES_SCHEMA = _make_schema("episodes", _EPISODES_FIELDS)
_SCHEMAS = {"steps": STEPS_SCHEMA, "episodes": EPISODES_SCHEMA}


class ResultsError(ValueError):
    """A result table or file that does not match its schema, layout or sibling table."""


def schema(kind: str) -> pa.Schema:
    """The full Arrow schema of `kind` ("steps" or "episodes"), version in its metadata."""
    _check_kind(kind)
    return _SCHEMAS[kind]


def file_schema(kind: str) -> pa.Schema:
    """The schema stored inside a shard file: `schema(kind)` without the partition columns."""
    full = schema(kind)
    return pa.schema([f for f in full if f.name not in PARTITION_COLUMNS], metadata=full.metadata)


def shard_name(start_seed: int, end_seed: int) -> str:
    """Deterministic shard name for the inclusive seed range, e.g. "seeds-000000-000099"."""
    if not 0 <= start_seed <= end_seed:
        raise ResultsError(f"bad seed range {start_seed}..{end_seed}")
    return f"seeds-{start_seed:06d}-{end_seed:06d}"


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ResultsError(f"unknown dataset kind {kind!r}; expected one of {KINDS}")


# ---------------------------------------------------------------------------------------------
# Validation


def _is_string_like(t: pa.DataType) -> bool:
    if pa.types.is_dictionary(t):
        return _is_string_like(t.value_type)
    return pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t)


def _column_from_python(name: str, values: Sequence[Any], target: pa.DataType) -> pa.Array:
    """Type an untyped Python sequence; only integer narrowing (overflow-checked) is allowed."""
    arr = pa.array(values)
    if arr.type == target or pa.types.is_null(arr.type):
        return arr.cast(target)
    ints_to_num = pa.types.is_integer(arr.type) and (
        pa.types.is_integer(target) or pa.types.is_floating(target)
    )
    if ints_to_num:
        try:
            return arr.cast(target, safe=True)
        except pa.ArrowInvalid as e:
            raise ResultsError(f"column {name!r}: values do not fit {target}: {e}") from e
    return arr  # left for the exact type check to refuse, with its message


def _to_table(kind: str, data: TableLike) -> pa.Table:
    """Turn a Table, DataFrame or mapping of columns into a pa.Table, typing only Python lists."""
    if isinstance(data, pa.Table):
        return data
    if isinstance(data, pd.DataFrame):
        return pa.Table.from_pandas(data, preserve_index=False)
    if isinstance(data, Mapping):
        full = schema(kind)
        cols: dict[str, Any] = {}
        for name, values in data.items():
            is_python = isinstance(values, list | tuple)
            if is_python and name in full.names:
                cols[name] = _column_from_python(name, values, full.field(name).type)
            else:
                cols[name] = values
        try:
            return pa.table(cols)
        except (pa.ArrowInvalid, pa.ArrowTypeError) as e:
            raise ResultsError(f"cannot build a {kind} table: {e}") from e
    raise ResultsError(f"expected a pyarrow Table, DataFrame or mapping, got {type(data).__name__}")


def _conform_columns(kind: str, table: pa.Table, expected: pa.Schema, where: str) -> pa.Table:
    """Exact column set and exact types (string encodings aside); returns canonical order."""
    names = table.column_names
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ResultsError(f"{where}: duplicate column(s) {dupes}")
    missing = [n for n in expected.names if n not in names]
    extra = [n for n in names if n not in expected.names]
    if missing:
        raise ResultsError(f"{where}: missing column(s) {missing} for {kind}")
    if extra:
        raise ResultsError(f"{where}: unexpected column(s) {extra} for {kind}")
    arrays = []
    for f in expected:
        col = table.column(f.name)
        if col.type != f.type:
            # Strings are one logical type in several encodings (pandas gives large_string).
            if f.type == pa.string() and _is_string_like(col.type):
                col = col.cast(pa.string())
            elif f.nullable and pa.types.is_null(col.type):  # all unknown (e.g. all None)
                col = col.cast(f.type)
            else:
                raise ResultsError(
                    f"{where}: column {f.name!r} has type {col.type}, expected {f.type} "
                    "(no implicit casts)"
                )
        if f.nullable:
            col = pc.if_else(pc.is_nan(col), pa.scalar(None, f.type), col)
        elif col.null_count:
            raise ResultsError(f"{where}: column {f.name!r} has {col.null_count} null(s)")
        arrays.append(col)
    return pa.Table.from_arrays(arrays, schema=expected)


def _np(table: pa.Table, name: str) -> np.ndarray:
    return table.column(name).to_numpy(zero_copy_only=False)


def condition_split(condition: str | None) -> str:
    """The test split of a condition (`test` for the training distribution itself)."""
    if condition is None:
        return "test"
    if not CONDITION_NAME.match(condition):
        raise ResultsError(f"condition {condition!r}: 1-24 lower-case letters, digits or _")
    return f"test{CONDITION_SEP}{condition}"


def is_split(split: str) -> bool:
    """Whether `split` names a split: one of SPLITS, or a test condition's (`test@<name>`)."""
    base, sep, condition = split.partition(CONDITION_SEP)
    shifted = base == "test" and bool(sep) and bool(CONDITION_NAME.match(condition))
    return split in SPLITS or shifted


def _check_domains(kind: str, table: pa.Table, where: str) -> None:
    """Values that the schema cannot express: enums, path-safe names, signs, NaN."""
    for name in ("arm", "method", "agent"):
        bad = [m for m in np.unique(_np(table, name)) if not NAME_RE.match(m)]
        if bad:
            # The arm id names a folder: no "/", "=" or spaces.
            raise ResultsError(f"{where}: bad {name} name(s) {bad} (letters, digits, _ . + -)")
    bad = sorted(s for s in set(np.unique(_np(table, "split"))) if not is_split(s))
    if bad:
        raise ResultsError(f"{where}: split {bad} not in {SPLITS} (or test@<condition>)")
    if np.isnan(_np(table, "tau")).any():
        raise ResultsError(f"{where}: column 'tau' has NaN")
    bad = sorted(set(np.unique(_np(table, "expert"))) - set(EXPERTS))
    if bad:
        raise ResultsError(f"{where}: expert {bad} not in {EXPERTS}")
    if kind == "steps":
        _check_latency(table, where)
        for name in ("score", "reward"):
            if np.isnan(_np(table, name)).any():
                raise ResultsError(f"{where}: column {name!r} has NaN")
        if (_np(table, "t") < 0).any():
            raise ResultsError(f"{where}: column 't' has negative values")
    else:
        known = all_terminations()  # of every registered env (built-ins and plugins)
        bad = sorted(set(np.unique(_np(table, "termination"))) - set(known))
        if bad:
            raise ResultsError(f"{where}: termination {bad} not in {known}")
        length, n_queries = _np(table, "length"), _np(table, "n_queries")
        if (length < 1).any() or (n_queries < 0).any() or (n_queries > length).any():
            raise ResultsError(f"{where}: need 1 <= length and 0 <= n_queries <= length")
        if np.isnan(_np(table, "return")).any():
            raise ResultsError(f"{where}: column 'return' has NaN")
        wrong = np.flatnonzero(_np(table, "success") != (_np(table, "termination") == "goal"))
        if wrong.size:
            key = _describe_key(table, int(wrong[0]), EPISODE_KEY)
            raise ResultsError(f"{where}: episode {key}: success must be termination == 'goal'")


def _check_latency(table: pa.Table, where: str) -> None:
    """A latency exactly on the steps a person acted: >= 0 there, null everywhere else."""
    latency = _np(table, "answer_latency_s").astype(np.float64)  # nulls read as NaN
    by_human = (_np(table, "expert") == "human") & _np(table, "expert_acting")
    problems = [
        (by_human & ~(latency >= 0), "a person's step has no answer latency (or a negative one)"),
        (~by_human & ~np.isnan(latency), "an answer latency on a step no person acted on"),
    ]
    for mask, what in problems:
        if mask.any():
            row = int(np.flatnonzero(mask)[0])
            raise ResultsError(
                f"{where}: step {_describe_key(table, row, SORT_KEYS['steps'])}: {what}"
            )


def _sorted(kind: str, table: pa.Table) -> pa.Table:
    return table.sort_by([(k, "ascending") for k in SORT_KEYS[kind]])


def _group_starts(table: pa.Table, keys: Sequence[str]) -> np.ndarray:
    """Start row of each run of equal `keys` in a table sorted by them."""
    n = table.num_rows
    change = np.zeros(n, dtype=bool)
    if n:
        change[0] = True
    for k in keys:
        v = _np(table, k)
        change[1:] |= v[1:] != v[:-1]
    return np.flatnonzero(change)


def _episode_bounds(table: pa.Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first row, last row, length) of each episode of a table sorted by EPISODE_KEY."""
    starts = _group_starts(table, EPISODE_KEY)
    lengths = np.diff(np.append(starts, table.num_rows))
    return starts, starts + lengths - 1, lengths


def _key_text(keys: Sequence[str], values: Sequence[Any]) -> str:
    return ", ".join(f"{k}={v!r}" for k, v in zip(keys, values, strict=True))


def _describe_key(table: pa.Table, row: int, keys: Sequence[str]) -> str:
    return _key_text(keys, [table.column(k)[row].as_py() for k in keys])


def _check_unique(kind: str, table: pa.Table, where: str) -> None:
    """No two rows with the same key (table sorted by SORT_KEYS)."""
    starts = _group_starts(table, SORT_KEYS[kind])
    if len(starts) != table.num_rows:
        dup = int(np.flatnonzero(np.diff(np.append(starts, table.num_rows)) > 1)[0])
        raise ResultsError(
            f"{where}: duplicate {kind} row {_describe_key(table, starts[dup], SORT_KEYS[kind])}"
        )


def _check_arm_values(table: pa.Table, where: str) -> None:
    """Every row of one arm carries the same method, agent and tau (the arm's definition)."""
    arms = _np(table, "arm")
    for arm in np.unique(arms):
        rows = arms == arm
        for name in ARM_VALUES:
            values = np.unique(_np(table, name)[rows])
            if len(values) > 1:
                raise ResultsError(f"{where}: arm {arm!r} has several {name}s {list(values)}")


def _check_step_episodes(table: pa.Table, where: str) -> None:
    """Each episode is complete: t = 0..n-1, one seed, and only its last step is done."""
    starts, ends, lengths = _episode_bounds(table)
    n = table.num_rows
    first_row = np.repeat(starts, lengths)
    t = _np(table, "t").astype(np.int64)
    seed = _np(table, "seed")
    done = _np(table, "terminated") | _np(table, "truncated")
    is_last = np.zeros(n, dtype=bool)
    is_last[ends] = True
    problems = [
        (t != np.arange(n) - first_row, "steps are not t = 0..length-1"),
        (seed != seed[first_row], "seed changes"),
        (done & ~is_last, "terminated/truncated before the last step"),
        (~done & is_last, "last step is neither terminated nor truncated"),
    ]
    for mask, what in problems:
        if mask.any():
            row = int(np.flatnonzero(mask)[0])
            raise ResultsError(f"{where}: episode {_describe_key(table, row, EPISODE_KEY)}: {what}")


def validate_table(kind: str, data: TableLike, *, where: str = "table") -> pa.Table:
    """Check `data` against the `kind` schema and invariants; return it typed and sorted."""
    _check_kind(kind)
    table = _conform_columns(kind, _to_table(kind, data), schema(kind), where)
    _check_domains(kind, table, where)
    table = _sorted(kind, table)
    _check_unique(kind, table, where)
    _check_arm_values(table, where)
    if kind == "steps":
        _check_step_episodes(table, where)
    return table


# ---------------------------------------------------------------------------------------------
# Writing


def _single_value(table: pa.Table, name: str) -> str:
    values = np.unique(_np(table, name))
    if len(values) != 1:
        raise ResultsError(f"a shard holds exactly one {name}; got {list(values)}")
    return str(values[0])


def _check_seed_range(table: pa.Table, name: str) -> None:
    """A "seeds-A-B" shard holds only seeds A..B, so a wrong name cannot clobber a neighbour."""
    m = _SEEDS_RE.search(name)
    if m is None:
        return
    lo, hi = int(m.group(1)), int(m.group(2))
    seeds = _np(table, "seed")
    if seeds.min() < lo or seeds.max() > hi:
        raise ResultsError(
            f"shard {name!r} names seeds {lo}..{hi} but holds {seeds.min()}..{seeds.max()}"
        )


def partition_dir(root: str | os.PathLike[str], kind: str, arm: str, split: str) -> Path:
    """The folder of one (arm, split) partition of a dataset."""
    _check_kind(kind)
    return Path(root) / kind / f"arm={arm}" / f"split={split}"


def shard_path(root: str | os.PathLike[str], kind: str, arm: str, split: str, name: str) -> Path:
    """Where one shard file of an (arm, split) partition lives."""
    return partition_dir(root, kind, arm, split) / f"{name}.parquet"


def write_shard(
    root: str | os.PathLike[str], kind: str, table_or_columns: TableLike, shard_name: str
) -> Path:
    """Validate one shard and write it atomically (temp file, fsync, rename); return its path."""
    if not _SHARD_RE.match(shard_name) or shard_name.endswith(".parquet"):
        raise ResultsError(f"bad shard name {shard_name!r} (no suffix; letters, digits, _ . + -)")
    table = validate_table(kind, table_or_columns, where=f"shard {shard_name!r}")
    if table.num_rows == 0:
        raise ResultsError(f"shard {shard_name!r} is empty")
    arm, split = _single_value(table, "arm"), _single_value(table, "split")
    _check_seed_range(table, shard_name)

    meta = dict(file_schema(kind).metadata)
    meta[PARTITION_KEY] = f"arm={arm}/split={split}".encode()
    body = table.drop_columns(list(PARTITION_COLUMNS)).replace_schema_metadata(meta)
    path = shard_path(root, kind, arm, split, shard_name)
    return atomic_write(path, lambda f: pq.write_table(body, f, **_WRITE_OPTIONS))


# ---------------------------------------------------------------------------------------------
# Reading


def _as_filter(value: str | Iterable[str] | None) -> set[str] | None:
    if value is None:
        return None
    return {value} if isinstance(value, str) else set(value)


def _partition_value(entry: Path, key: str) -> str:
    prefix = f"{key}="
    if not entry.is_dir() or not entry.name.startswith(prefix):
        raise ResultsError(f"{entry}: not a '{prefix}...' partition folder")
    return entry.name[len(prefix) :]


def _visible(folder: Path) -> list[Path]:
    # Hidden entries are in-flight or abandoned temp files (and OS litter), never shards.
    return sorted(p for p in folder.iterdir() if not p.name.startswith("."))


def list_shards(
    root: str | os.PathLike[str],
    kind: str,
    *,
    arm: str | Iterable[str] | None = None,
    split: str | Iterable[str] | None = None,
) -> list[Path]:
    """Every shard file of the dataset (optionally of some arms/splits), sorted by path."""
    _check_kind(kind)
    base = Path(root) / kind
    if not base.is_dir():
        raise ResultsError(f"{base}: no {kind} dataset here")
    arms, splits = _as_filter(arm), _as_filter(split)
    shards: list[Path] = []
    for a_dir in _visible(base):
        a = _partition_value(a_dir, "arm")
        for s_dir in _visible(a_dir):
            s = _partition_value(s_dir, "split")
            if not is_split(s):
                raise ResultsError(f"{s_dir}: split {s!r} not in {SPLITS} (or test@<condition>)")
            if (arms is not None and a not in arms) or (splits is not None and s not in splits):
                continue
            for f in _visible(s_dir):
                if not (f.is_file() and f.suffix == ".parquet"):
                    raise ResultsError(f"{f}: not a .parquet shard file")
                shards.append(f)
    return shards


def _read_file_schema(path: Path) -> tuple[pq.ParquetFile, pa.Schema]:
    try:
        pf = pq.ParquetFile(path)
        return pf, pf.schema_arrow
    except (pa.ArrowException, OSError) as e:
        raise ResultsError(f"{path}: unreadable Parquet file: {e}") from e


def _add_oracle_expert(body: pa.Table) -> pa.Table:
    """steps/3, episodes/2 -> this version: every arm then had the oracle as its expert."""
    body = body.append_column("expert", pa.array(["oracle"] * body.num_rows, pa.string()))
    if "expert_acting" in body.column_names:  # steps
        body = body.append_column("answer_latency_s", pa.nulls(body.num_rows, pa.float64()))
    return body


# Files of the previous versions read as this one: (kind, upgrade). Exact, nothing guessed.
_UPGRADES = {
    b"steps/3": ("steps", _add_oracle_expert),
    b"episodes/2": ("episodes", _add_oracle_expert),
}


def read_shard(path: str | os.PathLike[str], kind: str) -> pa.Table:
    """Read and validate one shard file; partition columns come from its folder names."""
    _check_kind(kind)
    path = Path(path)
    arm = _partition_value(path.parent.parent, "arm")
    split = _partition_value(path.parent, "split")
    pf, file_schema_ = _read_file_schema(path)
    meta = file_schema_.metadata or {}
    if SCHEMA_KEY not in meta:
        raise ResultsError(f"{path}: foreign file (no {SCHEMA_KEY.decode()} schema metadata)")
    upgrade = _UPGRADES.get(meta[SCHEMA_KEY])
    if meta[SCHEMA_KEY] != _version_tag(kind) and (upgrade is None or upgrade[0] != kind):
        raise ResultsError(
            f"{path}: schema {meta[SCHEMA_KEY].decode(errors='replace')!r}, "
            f"expected {_version_tag(kind).decode()!r}"
        )
    partition = f"arm={arm}/split={split}".encode()
    if meta.get(PARTITION_KEY) != partition:
        raise ResultsError(
            f"{path}: written for partition {meta.get(PARTITION_KEY)!r}, found in {partition!r}"
        )
    try:
        body = pf.read()
    except (pa.ArrowException, OSError) as e:
        raise ResultsError(f"{path}: unreadable Parquet data: {e}") from e
    n = body.num_rows
    if upgrade is not None:
        body = upgrade[1](body)
    body = body.append_column("arm", pa.array([arm] * n, pa.string()))
    body = body.append_column("split", pa.array([split] * n, pa.string()))
    return validate_table(kind, body, where=str(path))


def read_dataset(
    root: str | os.PathLike[str],
    kind: str,
    *,
    arm: str | Iterable[str] | None = None,
    split: str | Iterable[str] | None = None,
) -> pa.Table:
    """All (matching) shards, each validated, concatenated and sorted by SORT_KEYS[kind]."""
    paths = list_shards(root, kind, arm=arm, split=split)
    tables = [read_shard(p, kind) for p in paths]
    if not tables:
        return schema(kind).empty_table()
    origin = np.repeat(np.arange(len(tables)), [t.num_rows for t in tables])
    table = pa.concat_tables(tables).append_column("__shard", pa.array(origin, pa.int64()))
    table = _sorted(kind, table)
    starts = _group_starts(table, SORT_KEYS[kind])
    if len(starts) != table.num_rows:
        # The same row in two shards: an overlapping seed range, not a retry (that overwrites).
        row = int(starts[np.flatnonzero(np.diff(np.append(starts, table.num_rows)) > 1)[0]])
        files = sorted({str(paths[i]) for i in _np(table, "__shard")[row : row + 2]})
        raise ResultsError(
            f"{kind} row {_describe_key(table, row, SORT_KEYS[kind])} is in several shards: {files}"
        )
    table = table.drop_columns(["__shard"]).replace_schema_metadata(schema(kind).metadata)
    _check_arm_values(table, f"{kind} dataset {Path(root) / kind}")  # across shards too
    return table


# ---------------------------------------------------------------------------------------------
# Episodes from steps


def summarize_steps(steps: TableLike) -> pa.Table:
    """Per-episode facts derivable from steps: length, return, n_queries, terminal_avoided, ends."""
    table = validate_table("steps", steps, where="steps")
    starts, ends, lengths = _episode_bounds(table)
    queried = _np(table, "queried")
    avoided = queried & _np(table, "agent_would_terminate")

    def per_episode(values: np.ndarray) -> np.ndarray:
        # reduceat cannot take an empty index list.
        return np.add.reduceat(values, starts) if starts.size else values[:0]

    cols: dict[str, pa.Array] = {k: table.column(k).take(starts) for k, _ in _KEY_FIELDS}
    cols["length"] = pa.array(lengths.astype(np.int32))
    cols["return"] = pa.array(per_episode(_np(table, "reward")).astype(np.float64))
    cols["n_queries"] = pa.array(per_episode(queried.astype(np.int32)).astype(np.int32))
    cols["terminal_avoided"] = pa.array(per_episode(avoided.astype(np.int32)) > 0)
    cols["terminated"] = table.column("terminated").take(ends)
    cols["truncated"] = table.column("truncated").take(ends)
    cols["success"] = (
        pa.array(_np(table, "raw_reward")[ends] > 0.0) if ends.size else pa.array([], pa.bool_())
    )
    return pa.table(cols)


def _end_cause_ok(termination: np.ndarray, terminated: np.ndarray) -> np.ndarray:
    # goal/lava/ball end by termination; timeout by truncation alone (step 100 may be both).
    return np.where(termination == "timeout", ~terminated, terminated)


def check_episodes_match_steps(steps: TableLike, episodes: TableLike) -> None:
    """Raise ResultsError at the first episode whose row disagrees with its steps."""
    summary = summarize_steps(steps)
    eps = validate_table("episodes", episodes, where="episodes")
    s_keys = list(zip(*(_np(summary, k).tolist() for k in EPISODE_KEY), strict=True))
    e_keys = list(zip(*(_np(eps, k).tolist() for k in EPISODE_KEY), strict=True))
    if s_keys != e_keys:
        only_s, only_e = set(s_keys) - set(e_keys), set(e_keys) - set(s_keys)
        if only_s:
            key = _key_text(EPISODE_KEY, min(only_s))
            raise ResultsError(f"episode {key} has steps but no episode row")
        key = _key_text(EPISODE_KEY, min(only_e))
        raise ResultsError(f"episode {key} has an episode row but no steps")
    checks: list[tuple[str, np.ndarray]] = [
        ("seed", _np(summary, "seed") == _np(eps, "seed")),
        ("length", _np(summary, "length") == _np(eps, "length")),
        ("return", np.isclose(_np(summary, "return"), _np(eps, "return"), rtol=1e-9, atol=1e-9)),
        ("n_queries", _np(summary, "n_queries") == _np(eps, "n_queries")),
        ("terminal_avoided", _np(summary, "terminal_avoided") == _np(eps, "terminal_avoided")),
        ("termination", _end_cause_ok(_np(eps, "termination"), _np(summary, "terminated"))),
        ("success", _np(summary, "success") == _np(eps, "success")),
    ]
    bad = np.zeros(eps.num_rows, dtype=bool)
    for _, ok in checks:
        bad |= ~ok
    if not bad.any():
        return
    row = int(np.flatnonzero(bad)[0])
    fields = []
    for name, ok in checks:
        if not ok[row]:
            in_steps = _step_side(summary, name, row)
            fields.append(f"{name}: {eps.column(name)[row].as_py()!r} in episodes, {in_steps}")
    key = _key_text(EPISODE_KEY, s_keys[row])
    raise ResultsError(f"episode {key} disagrees with its steps: " + "; ".join(fields))


def _step_side(summary: pa.Table, name: str, row: int) -> str:
    """What the steps say about one checked field, for the error message."""
    if name == "termination":
        ended = "terminated" if summary.column("terminated")[row].as_py() else "truncated"
        return f"but the last step is {ended}"
    return f"{summary.column(name)[row].as_py()!r} from steps"
