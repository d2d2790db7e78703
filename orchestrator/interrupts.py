"""SIGINT and SIGTERM during a study: stop cleanly, mark nothing half-done, exit 130 / 143.

Tune catches the first SIGINT itself, stops its trials, saves the experiment state and returns
from `fit()` normally, so a stage cannot rely on an exception: it checks that its work is
complete (every trial at its budget, every grid arm at its episode count) and raises
`Interrupted` otherwise. SIGTERM is turned into that same graceful SIGINT path (and remembered,
for exit code 143), so `kill PID` from a scheduler resumes as well as Ctrl-C does.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator

EXIT_SIGINT, EXIT_SIGTERM = 130, 143
_TERMINATED = threading.Event()


class Interrupted(KeyboardInterrupt):
    """A stage stopped before its work was complete (a signal, or Tune stopping early)."""


def exit_code() -> int:
    """130 after SIGINT, 143 after SIGTERM (shells' 128 + signal number)."""
    return EXIT_SIGTERM if _TERMINATED.is_set() else EXIT_SIGINT


def signal_name() -> str:
    """The signal that interrupted the run, for messages."""
    return "SIGTERM" if _TERMINATED.is_set() else "SIGINT"


def _on_sigterm(signum: int, frame: object) -> None:
    """Remember SIGTERM, then take SIGINT's path (Tune's graceful stop, or KeyboardInterrupt)."""
    _TERMINATED.set()
    os.kill(os.getpid(), signal.SIGINT)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block (main thread only), SIGTERM stops the study as SIGINT does."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _TERMINATED.clear()
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
