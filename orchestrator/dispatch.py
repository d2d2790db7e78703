"""One Ray dispatch-and-retry loop for the stages that fan shards out (evaluate, hindsight).

Tasks run on `slots` places at once (actors, or plain tasks); each finished task's summary is
handed to `done` in the order they finish. A task that fails with a `RayError` (its worker
died, or its node was lost) is submitted again, up to `retries` times, after `on_retry` has
had the chance to replace its place; past that it is a failure. Shard writes are atomic
renames of deterministic names, so a retry overwrites and never duplicates.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

Item = TypeVar("Item")


def dispatch(
    items: Sequence[Item],
    submit: Callable[[Item, int], Any],
    done: Callable[[Item, dict[str, Any]], None],
    describe: Callable[[Item], str],
    *,
    slots: int,
    retries: int = 0,
    on_retry: Callable[[Item, int, str], None] | None = None,
) -> list[str]:
    """Run every item (`submit(item, slot)` returns its Ray object ref) with at most `slots`
    in flight; the failures for good, as "<describe(item)>: <first line of the error>"."""
    import ray

    queue = collections.deque(enumerate(items))
    idle = list(range(slots))
    pending: dict[Any, tuple[int, Item, int]] = {}  # ref -> (item index, item, slot)
    attempts: collections.Counter[int] = collections.Counter()
    failures: list[str] = []
    while queue or pending:
        while queue and idle:
            (k, item), slot = queue.popleft(), idle.pop()
            pending[submit(item, slot)] = (k, item, slot)
        (ready,), _ = ray.wait(list(pending), num_returns=1)
        k, item, slot = pending.pop(ready)
        idle.append(slot)
        try:
            summary = ray.get(ready)
        except ray.exceptions.RayError as err:
            attempts[k] += 1
            reason = str(err).splitlines()[0]
            if attempts[k] > retries:
                failures.append(f"{describe(item)}: {reason}")
                continue
            if on_retry is not None:
                on_retry(item, slot, reason)
            queue.append((k, item))
            continue
        done(item, summary)
    return failures
