"""A Tune callback that moves a `progress.Meter` as trials report.

Tune pickles its run config (callbacks included) into the experiment folder and restores it
on resume, so the callback holds only a key; the driver that runs the experiment binds the
key to a meter and a counting function (`bind`) for the duration of `fit`, and a restored
experiment's callback finds the binding of the driver that resumes it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

from ray.tune import Callback

from orchestrator.progress import Meter

Count = Callable[[dict[str, Any]], float]  # a trial's latest result -> its units done
Note = Callable[[Any, dict[str, Any]], str]  # (trial, result) -> a line for the run's log
_BOUND: dict[str, tuple[Meter, Count, Note | None]] = {}


class MeterCallback(Callback):
    """Sets the bound meter to the sum of the count over the experiment's trials at every
    trial result: the reporting trial's new result, the others' last (finished trials of an
    earlier run count through theirs; Tune updates a trial's own after its callbacks)."""

    def __init__(self, key: str):
        self.key = key

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info):
        bound = _BOUND.get(self.key)
        if bound is None:
            return
        m, count, note = bound
        m.update(sum(count(result if t is trial else last_result(t)) for t in trials))
        if note is not None:
            m.detail(note(trial, result))


@contextlib.contextmanager
def bind(key: str, m: Meter, count: Count, note: Note | None = None) -> Iterator[None]:
    """Within the block, the callbacks named `key` move `m`."""
    _BOUND[key] = (m, count, note)
    try:
        yield
    finally:
        _BOUND.pop(key, None)


def last_result(trial: Any) -> dict[str, Any]:
    """A trial's last reported result ({} before its first)."""
    return dict(getattr(trial, "last_result", None) or {})
