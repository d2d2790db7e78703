"""Loading one entry-point group of plugins once per process: what the env registry
(`hilq.envs`) and the method registry (`hilq.methods`) share.

`EntryPointGroup.load(add)` imports each entry point of the group (sorted by name), checks that
it names one declaration of the group's type or a sequence of them, and hands each one to
`add(item, origin)`, where origin is `"<distribution> (<module:attribute>)"`. It runs once per
process; the first call does the work, under a re-entrant lock:

- another thread that looks a name up meanwhile waits until loading is done;
- a lookup from the loading thread itself (a plugin module that looks up an env or a method
  while it is imported) does not wait, and cannot deadlock: it returns at once, and the lookup
  sees the built-ins and what has been registered so far (`loading` is true meanwhile, so that
  a registry can say why a name is missing);
- an entry point that fails (its import raises, it names something else, it declares a name
  already taken) is left out and the others still load; the failures are raised once, as the
  group's error, by this call (or, with `defer_errors`, by the next call without it), naming
  each entry point.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from importlib import metadata
from typing import Any


class EntryPointGroup:
    """One entry-point group, loaded once per process (see the module doc)."""

    def __init__(self, group: str, declares: type, error: type[Exception]) -> None:
        self.group, self.declares, self.error = group, declares, error
        self.lock = threading.RLock()
        self._started = False
        self._loading = False
        self._pending: list[Exception] = []  # failures not raised yet

    @property
    def loading(self) -> bool:
        """Whether the entry points are being loaded (by the thread that holds the lock)."""
        return self._loading

    def load(self, add: Callable[[Any, str], None], *, defer_errors: bool = False) -> None:
        """Load the group once (see the module doc). `add(item, origin)` registers one
        declaration; it may raise the group's error (e.g. a name already taken)."""
        with self.lock:
            if not self._started:
                self._started = True
                self._loading = True
                try:
                    self._pending = self._load_all(add)
                finally:
                    self._loading = False
            if self._pending and not defer_errors:
                pending, self._pending = self._pending, []
                if len(pending) == 1:
                    raise pending[0]
                raise self.error("; ".join(str(e) for e in pending)) from pending[0]

    def _load_all(self, add: Callable[[Any, str], None]) -> list[Exception]:
        """Every entry point's declarations handed to `add`; the failures, in order."""
        kind = self.declares.__name__
        article = "an" if kind[:1] in "AEIOU" else "a"
        failures: list[Exception] = []
        points = sorted(metadata.entry_points(group=self.group), key=lambda e: (e.name, e.value))
        for point in points:
            where = f"the {self.group} entry point {point.name!r} ({point.value})"
            try:
                declared = point.load()
            except Exception as err:
                failures.append(_caused(self.error(f"{where} failed to load: {err}"), err))
                continue
            items = [declared] if isinstance(declared, self.declares) else declared
            if isinstance(items, Iterable) and not isinstance(items, str | bytes):
                try:
                    items = list(items)
                except Exception:  # an iterable that fails to iterate: refused below
                    items = None
            if not isinstance(items, list) or not all(isinstance(i, self.declares) for i in items):
                failures.append(
                    self.error(
                        f"{where} must name {article} {kind} or a sequence of them, "
                        f"got {type(declared).__name__}"
                    )
                )
                continue
            origin = f"{point.dist.name if point.dist else '?'} ({point.value})"
            for item in items:
                try:
                    add(item, origin)
                except self.error as err:
                    failures.append(_caused(self.error(f"{where} {err}"), err))
        return failures


def _caused(err: Exception, cause: Exception) -> Exception:
    """`err` with `cause` as its `__cause__` (as `raise err from cause` sets it)."""
    err.__cause__ = cause
    return err
