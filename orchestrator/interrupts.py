"""SIGINT and SIGTERM during a study: stop cleanly, mark nothing half-done, exit 130 / 143.

While a study runs, HILQ's own handler takes both signals and remembers the first one. Inside
a Tune run (`tune_fit`) it asks Tune for its graceful stop (Tune's SIGUSR1 handler: trials are
stopped, the experiment state is saved, `fit()` returns normally); anywhere else it raises
`Interrupted` at once. Tune's own SIGINT handler is switched off, since it stays installed
after `fit()` returns and would swallow a signal that arrives between two Tune runs. A stage
whose run saw a signal is never marked done (`check`), whatever Tune returned; a second
signal raises at once, also inside Tune.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from typing import Any

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}  # shells' 128 + signal number
_state: dict[str, Any] = {"signal": None, "in_tune": False}


class Interrupted(KeyboardInterrupt):
    """A stage stopped before its work was complete (a signal, or Tune stopping early)."""


def received() -> int | None:
    """The first signal received while handling was on (None if none)."""
    return _state["signal"]


def exit_code() -> int:
    """130 after SIGINT (or an early stop), 143 after SIGTERM."""
    return EXIT_CODES.get(_state["signal"] or signal.SIGINT, 130)


def signal_name() -> str:
    """The signal that interrupted the run, for messages."""
    return signal.Signals(_state["signal"] or signal.SIGINT).name


def record(signum: int) -> None:
    """Remember `signum` as the signal that stopped the run (for one that another handler took:
    the console's server)."""
    _state["signal"] = signum


def check(what: str) -> None:
    """Raise `Interrupted` if a signal arrived (call before marking `what` done)."""
    if _state["signal"] is not None:
        raise Interrupted(f"{what} was interrupted by {signal_name()}")


def _on_signal(signum: int, frame: object) -> None:
    first = _state["signal"] is None
    if first:
        _state["signal"] = signum
    if first and _state["in_tune"]:
        os.kill(os.getpid(), signal.SIGUSR1)  # Tune's graceful stop
        return
    raise Interrupted(f"stopped by {signal.Signals(signum).name}")


@contextlib.contextmanager
def handle_signals() -> Iterator[None]:
    """Within the block (main thread only), SIGINT and SIGTERM go through `_on_signal`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _state.update(signal=None, in_tune=False)
    previous = {s: signal.signal(s, _on_signal) for s in EXIT_CODES}
    # Until a Tune run installs its own, SIGUSR1 must not take its default action (exit).
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, signal.SIG_IGN)
    tune_flag = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if tune_flag is None:
            os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER", None)
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = tune_flag


def tune_fit(tuner: Any) -> Any:
    """`tuner.fit()`, stopped gracefully by a signal (the caller then checks completeness)."""
    _state["in_tune"] = True
    try:
        return tuner.fit()
    finally:
        _state["in_tune"] = False
