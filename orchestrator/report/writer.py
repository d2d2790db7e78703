"""The one writer of a report's files, and the staging folder they are published from.

The report is written into a hidden sibling folder and swapped into place only once complete, so
a report that fails (corrupt or foreign data: `StudyDataError`, naming the file) leaves the
previous one as it was.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd

from core.atomic import atomic_write, fsync_dir
from orchestrator.paths import DONE_FILE
from orchestrator.report.data import StudyDataError, read_marker


class ReportWriter:
    """Publishes each file of a report into `folder` with `atomic_write`; remembers the figures."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.figures: list[str] = []  # the PNG names written, in order

    def table(self, name: str, frame: pd.DataFrame) -> None:
        """A Parquet table (without the frame's index)."""
        atomic_write(self.folder / name, lambda f: frame.to_parquet(f, index=False))

    def figure(self, name: str, fig: Any) -> str:
        """A matplotlib figure as PNG, closed afterwards; returns `name`."""
        import matplotlib.pyplot as plt

        try:
            atomic_write(self.folder / name, lambda f: fig.savefig(f, format="png", dpi=110))
        finally:
            plt.close(fig)  # pyplot keeps every open figure alive, a failed one too
        self.figures.append(name)
        return name

    def text(self, name: str, text: str) -> None:
        """A UTF-8 text file."""
        atomic_write(self.folder / name, text)

    def sub(self, folder: str) -> ReportWriter:
        """A writer into a subfolder of this report (e.g. a test condition's own report)."""
        (self.folder / folder).mkdir(parents=True, exist_ok=True)
        return ReportWriter(self.folder / folder)


def _sibling(folder: Path, what: str) -> Path:
    """A hidden name beside `folder`, unique per process and call (as `atomic_write`'s)."""
    return folder.with_name(f".{folder.name}.{os.getpid()}.{uuid.uuid4().hex}.{what}")


def _swap_in(new: Path, final: Path) -> None:
    """Put the complete folder `new` at `final`: the old one aside, the new one in, old removed."""
    # POSIX has no atomic exchange of two folders (renameat2 is Linux-only, and not on NFS):
    # between the two renames `final` is missing for an instant, but never half-written.
    old = None
    if final.exists() or final.is_symlink():
        old = _sibling(final, "old")
        final.rename(old)
    try:
        new.rename(final)
    except BaseException:
        if old is not None:
            old.rename(final)  # the previous report back in place
        raise
    fsync_dir(final.parent)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()


@contextmanager
def staged(final: Path) -> Iterator[ReportWriter]:
    """A writer into a hidden sibling of `final`, swapped in at `final` once the block ends;
    on any failure the staging folder is removed and `final` left as it was."""
    staging = _sibling(final, "tmp")
    staging.mkdir(parents=True)
    try:
        yield ReportWriter(staging)
        marker = final / DONE_FILE
        if marker.is_file():
            try:
                read_marker(marker)
            except StudyDataError:
                pass  # a corrupt marker says nothing: not carried over (status says so)
            else:
                # The report stage stays done: `hilq report` regenerates its outputs only.
                atomic_write(staging / DONE_FILE, marker.read_bytes())
        _swap_in(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
