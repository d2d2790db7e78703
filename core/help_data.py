"""The `help` dataset: the hindsight help table (`core.hindsight.HELP_DTYPES`) in Parquet.

Layout: ``<root>/agent=<agent>/split=<split>/<shard>.parquet``, one shard per range of
episode seeds (`core.results.shard_name`), written atomically with the results' pinned writer
options; the schema carries a version and each file its partition, so a file moved into the
wrong folder or of another version is refused when read. A shard is complete once its file
exists and reads back (a rerun skips it).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from core.atomic import atomic_write
from core.hindsight import HELP_DTYPES
from core.results import _WRITE_OPTIONS, NAME_RE, PARTITION_KEY, SCHEMA_KEY, ResultsError

VERSION = 1
_ARROW = {
    np.int64: pa.int64(),
    np.int32: pa.int32(),
    np.bool_: pa.bool_(),
    np.float64: pa.float64(),
    object: pa.string(),
}
SCHEMA = pa.schema(
    [(k, _ARROW[v]) for k, v in HELP_DTYPES.items()],
    metadata={SCHEMA_KEY: f"help/v{VERSION}".encode()},
)
PARTITIONS = ("agent", "split")


def shard_path(root: str | os.PathLike[str], agent: str, split: str, name: str) -> Path:
    """Where one shard of `agent`'s help table on `split` lives."""
    for what, value in (("agent", agent), ("split", split), ("shard", name)):
        if not NAME_RE.match(value):
            raise ResultsError(f"bad {what} name {value!r} for a help shard")
    return Path(root) / f"agent={agent}" / f"split={split}" / f"{name}.parquet"


def write_shard(
    root: str | os.PathLike[str], agent: str, split: str, name: str, table: Mapping[str, np.ndarray]
) -> Path:
    """Validate one shard's columns and write them atomically; returns the path."""
    missing = sorted(set(HELP_DTYPES) - set(table))
    if missing:
        raise ResultsError(f"help shard {name!r} lacks columns {missing}")
    arrays = [
        pa.array(np.asarray(table[k], dtype=v), type=_ARROW[v]) for k, v in HELP_DTYPES.items()
    ]
    meta = dict(SCHEMA.metadata)
    meta[PARTITION_KEY] = f"agent={agent}/split={split}".encode()
    body = pa.Table.from_arrays(arrays, schema=SCHEMA.with_metadata(meta))
    if body.num_rows == 0:
        raise ResultsError(f"help shard {name!r} is empty")
    path = shard_path(root, agent, split, name)
    return atomic_write(path, lambda f: pq.write_table(body, f, **_WRITE_OPTIONS))


def read_shard(path: str | os.PathLike[str]) -> pa.Table:
    """One shard, checked against the schema and its folder; `ResultsError` otherwise."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise ResultsError(f"{path}: unreadable help shard ({err})") from None
    meta = table.schema.metadata or {}
    if meta.get(SCHEMA_KEY) != SCHEMA.metadata[SCHEMA_KEY]:
        raise ResultsError(f"{path}: not a help/v{VERSION} shard ({meta.get(SCHEMA_KEY)!r})")
    where = f"{path.parent.parent.name}/{path.parent.name}".encode()
    if meta.get(PARTITION_KEY) != where:
        raise ResultsError(f"{path}: written for {meta.get(PARTITION_KEY)!r}, found in {where!r}")
    if not table.schema.remove_metadata().equals(SCHEMA.remove_metadata()):
        raise ResultsError(f"{path}: columns {table.schema.names} differ from the help schema")
    return table


def shard_done(root: str | os.PathLike[str], agent: str, split: str, name: str) -> bool:
    """Whether a shard's file exists and reads back."""
    path = shard_path(root, agent, split, name)
    if not path.exists():
        return False
    try:
        read_shard(path)
    except ResultsError:
        return False
    return True


def read_help(root: str | os.PathLike[str]) -> pd.DataFrame | None:
    """Every shard under `root` as one frame (with `agent` and `split`), sorted by (agent,
    split, episode_id, t); None without any. A repeated (agent, split, episode_id, t) raises."""
    root = Path(root)
    files = sorted(p for p in root.glob("agent=*/split=*/*.parquet") if not p.name.startswith("."))
    if not files:
        return None
    parts = []
    for path in files:
        frame = read_shard(path).to_pandas()
        frame.insert(0, "split", path.parent.name.removeprefix("split="))
        frame.insert(0, "agent", path.parent.parent.name.removeprefix("agent="))
        parts.append(frame)
    out = pd.concat(parts, ignore_index=True)
    key = [*PARTITIONS, "episode_id", "t"]
    if out.duplicated(key).any():
        raise ResultsError(f"{root}: help rows repeat an (agent, split, episode, t)")
    return out.sort_values(key, ignore_index=True)
