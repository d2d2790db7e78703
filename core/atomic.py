"""The one way HILQ publishes a file: temporary name, fsync, rename, fsync of the folder.

A reader never sees a half-written file (the rename is atomic on POSIX file systems, NFS
included), a crash leaves at most a hidden temporary file, and a retried writer overwrites.
Temporary names are unique per process and call, so two writers never share one; they name
the writer's pid, so that `remove_stale_temporaries` can clear those of a writer killed before
it could remove its own (SIGKILL, a Ray worker stopped with its driver).
"""

from __future__ import annotations

import os
import re
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

Payload = bytes | str | Callable[[BinaryIO], None]
# `.<name>.<pid>.<uuid>.tmp`: atomic_write's temporary files (and the report's staging folders).
TEMPORARY = re.compile(r"^\..+\.(\d+)\.[0-9a-f]{32}\.tmp$")


def temporary_name(path: Path) -> Path:
    """A hidden name beside `path`, unique to this process and call (matches TEMPORARY)."""
    return path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"


def _alive(pid: int) -> bool:
    """Whether a process `pid` runs on this host."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True  # another user's (or an impossible pid): not ours to judge
    return True


def remove_stale_temporaries(folder: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files (and staging folders) under `folder` whose writer no longer
    runs on this host; returns what was removed. For a folder no one else writes meanwhile (a
    study under its lock, before its stages start)."""
    removed: list[Path] = []
    for top, dirs, files in os.walk(folder):
        for name in [*dirs, *files]:
            match = TEMPORARY.match(name)
            if match is None or _alive(int(match.group(1))):
                continue
            path = Path(top) / name
            if path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink(missing_ok=True)
            removed.append(path)
        dirs[:] = [d for d in dirs if not d.startswith(".")]  # nothing of ours inside hidden ones
    return removed


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush a folder's entries (a rename inside it) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], payload: Payload) -> Path:
    """Write `payload` (bytes, UTF-8 text, or a callback given the open binary file) to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        with open(tmp, "wb") as f:
            if callable(payload):
                payload(f)
            else:
                f.write(payload.encode() if isinstance(payload, str) else payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # never leave a half-written temporary file behind
        raise
    fsync_dir(path.parent)
    return path
