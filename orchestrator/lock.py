"""One driver per study folder: a lock file beside it naming its holder (host, pid, start).

The lock is `<storage>/.<study>.lock`, outside the study folder, so that `--fresh` can move the
folder aside while holding it. It is created with O_EXCL (atomic on POSIX and NFSv3+); a lock
whose holder ran on this host and is no longer alive is stale and taken over. A lock held from
another host cannot be checked from here: it is reported, never broken.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from orchestrator.files import MAX_LOCK_BYTES, FileTooLargeError, read_json
from orchestrator.paths import StudyError


class StudyLocked(StudyError):
    """Another live driver holds the study's lock."""


def lock_path(root: Path) -> Path:
    """Where the lock of study folder `root` lives."""
    return root.parent / f".{root.name}.lock"


def read_holder(root: Path) -> dict[str, Any] | None:
    """The lock holder's record, or None when the study is not locked (or the file is junk)."""
    try:
        holder = read_json(lock_path(root), MAX_LOCK_BYTES, "lock file")
    except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError, FileTooLargeError):
        return None
    return holder if isinstance(holder, dict) else None


def holder_alive(holder: dict[str, Any]) -> bool | None:
    """Whether the holder still runs: True/False on this host, None when on another host."""
    if holder.get("host") != socket.gethostname():
        return None
    try:
        os.kill(int(holder["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def describe(holder: dict[str, Any]) -> str:
    """`pid 123 on host h since 2026-12-16 19:00:00`."""
    since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder.get("since", 0)))
    return f"pid {holder.get('pid')} on host {holder.get('host')} since {since}"


@contextlib.contextmanager
def study_lock(root: Path) -> Iterator[None]:
    """Hold the study's lock for the block; refuse at once if a live driver holds it."""
    path = lock_path(root)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "since": time.time()})
    for _ in range(2):  # a second try after clearing a stale lock
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            holder = read_holder(root)
            if holder is not None and holder_alive(holder) is not False:
                raise StudyLocked(
                    f"{root} is in use by another hilq run ({describe(holder)}); wait for it, "
                    f"or if that run is gone for good, remove {path}"
                ) from None
            path.unlink(missing_ok=True)  # stale: its holder died on this host (or junk)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(record)
        break
    else:
        raise StudyLocked(f"could not take the lock {path}")
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
