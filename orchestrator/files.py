"""The one way `hilq` reads a config or record file: its size checked against a bound first.

Every YAML and JSON file that `hilq` reads (a study or suite config, a study's `config.json`,
the stages' `_DONE` markers, `selected.json`, `checkpoints.json`, the lock, the console's
manifests) goes through `read_bytes`, so a file grown by a mistake (a generated list, a log
pasted in) is refused at once, naming the file and the bound, instead of being parsed for
minutes. Parsers bound what they build on top (`orchestrator.cli`'s YAML loader counts nodes).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

KIB, MIB = 1 << 10, 1 << 20
MAX_CONFIG_BYTES = 1 * MIB  # a study or suite YAML (the shipped ones: a few KiB)
# A study's config.json: hilq writes it from a validated config, every default filled in and
# indented, so it may be a few times its YAML's size.
MAX_SAVED_CONFIG_BYTES = 16 * MIB
MAX_RECORD_BYTES = 16 * MIB  # a stage's marker, selected.json, checkpoints.json, a manifest
MAX_LOCK_BYTES = 64 * KIB  # a lock holder's record: host, pid, time


class FileTooLargeError(RuntimeError):
    """A file over the bound for its kind (the message names the file, its size and the bound)."""


def size_text(n: int) -> str:
    """A byte count as a person reads it (`1 MiB`, `50.0 MiB`, `812 bytes`)."""
    for unit, size in (("GiB", 1 << 30), ("MiB", MIB), ("KiB", KIB)):
        if n >= size:
            value = n / size
            return f"{value:.0f} {unit}" if value == int(value) else f"{value:.1f} {unit}"
    return f"{n} bytes"


def read_bytes(path: str | os.PathLike[str], limit: int, what: str) -> bytes:
    """The bytes of `path` (a `what`, e.g. "study config"), refused with FileTooLargeError when
    over `limit` bytes: by its size before anything is read, and while reading (a file that
    grows, or one whose size the file system does not report)."""
    path = Path(path)
    size = path.stat().st_size  # FileNotFoundError and the like, as the callers expect
    if size > limit:
        raise FileTooLargeError(_too_large(path, what, size, limit))
    with open(path, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise FileTooLargeError(_too_large(path, what, None, limit))
    return data


def read_text(path: str | os.PathLike[str], limit: int, what: str) -> str:
    """`read_bytes` decoded as UTF-8 (UnicodeDecodeError as `Path.read_text` raises it)."""
    return read_bytes(path, limit, what).decode("utf-8")


def read_json(path: str | os.PathLike[str], limit: int, what: str) -> Any:
    """`read_text` parsed as JSON (JSONDecodeError and UnicodeDecodeError as `json.loads`)."""
    return json.loads(read_text(path, limit, what))


def _too_large(path: Path, what: str, size: int | None, limit: int) -> str:
    shown = None if size is None else size_text(size)
    if shown is not None and float(shown.split()[0]) == float(size_text(limit).split()[0]):
        shown = f"{size:,} bytes"  # "1.0 MiB, over the 1 MiB bound" would read as a contradiction
    has = "larger than" if shown is None else f"{shown}, over"
    return f"{path}: {has} the {size_text(limit)} bound for a {what}: is it the right file?"
