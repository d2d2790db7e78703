"""An evaluation shard's path through the rollout loop's code, traced call by call.

    PYTHONPATH=<tree> python benchmarks/rollout_path.py ART   # ART: rows_before_after's artefacts

Runs `EvalWorker.run_group` in-process on a group of two arms' shards (shared prefixes) and on
one arm's shard (a full run), with `sys.setprofile` recording every call between the project's
own functions (a call edge is counted once, however often it runs). Prints, per case:
- the functions of `core/rollout.py` the episodes pass through, and of the loop's modules
  (`core/rollout.py` and whatever it is split into: `core/stepper.py`, `core/rows.py`,
  `core/handover.py`);
- entries: distinct call edges into `core/rollout.py` (and into the loop's modules) from
  outside;
- returns to a file it had left: distinct call edges into a file that is already on the call
  stack below the caller's file (the reader goes back to a file they had left).
"""

from __future__ import annotations

import sys
from pathlib import Path

LOOP_FILES = ("core/rollout.py", "core/stepper.py", "core/rows.py", "core/handover.py")


def _trace(fn, root: Path) -> set[tuple[tuple[str, str], tuple[str, str], tuple[str, ...]]]:
    """Run `fn` and return its call edges between project functions (caller, callee, and the
    files on the stack below the caller)."""
    edges: set[tuple[tuple[str, str], tuple[str, str], tuple[str, ...]]] = set()
    stack: list[tuple[str, str] | None] = []
    prefix = str(root) + "/"

    def where(frame) -> tuple[str, str] | None:
        path = frame.f_code.co_filename
        if not path.startswith(prefix) or "/.venv/" in path or "/benchmarks/" in path:
            return None
        return path[len(prefix) :], frame.f_code.co_qualname

    def profile(frame, event, _arg):
        if event == "call":
            here = where(frame)
            mine = [s for s in stack if s is not None]
            if here is not None and mine:
                below = tuple(dict.fromkeys(f for f, _ in mine[:-1]))
                edges.add((mine[-1], here, below))
            stack.append(here)
        elif event == "return" and stack:
            stack.pop()

    sys.setprofile(profile)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return edges


def _report(name: str, edges) -> None:
    """Print one case's counts."""
    rollout = sorted({callee[1] for _, callee, _ in edges if callee[0] == "core/rollout.py"})
    loop = sorted({f"{c[0]}:{c[1]}" for _, c, _ in edges if c[0] in LOOP_FILES})
    pairs = {(a, b) for a, b, _ in edges}
    into_rollout = {(a, b) for a, b in pairs if b[0] == "core/rollout.py" != a[0]}
    into_loop = {(a, b) for a, b in pairs if b[0] in LOOP_FILES and a[0] not in LOOP_FILES}
    back = {(a, b) for a, b, below in edges if b[0] != a[0] and b[0] in below}
    back_loop = {(a, b) for a, b in back if b[0] in LOOP_FILES}
    print(f"== {name}")
    print(f"functions of core/rollout.py passed through: {len(rollout)} {rollout}")
    print(f"functions of the loop's modules passed through: {len(loop)}")
    print(f"entries into core/rollout.py (distinct call edges from outside): {len(into_rollout)}")
    print(f"entries into the loop's modules from outside: {len(into_loop)}")
    print(f"returns to a file it had left (distinct call edges): {len(back)}")
    print(f"  of them into the loop's modules: {len(back_loop)}")
    for a, b in sorted(back):
        print(f"  {a[0]}:{a[1]} -> {b[0]}:{b[1]}")


def main(art: Path) -> None:
    """Trace a shared group and a single shard of a tiny evaluation."""
    import core.rollout
    from core.arms import Arm
    from core.rollout import LoopConfig
    from envs.spec import EnvSpec
    from orchestrator.evaluation import Artifacts, EvalWorker, make_shards

    artifacts = Artifacts(
        agents={"base": str(art / "base")},
        members=[str(art / "member_0"), str(art / "member_1")],
        params={"epinet": {"base": str(art / "epinet.npz")}},
    )
    worker = EvalWorker(artifacts, LoopConfig(batch_size=4), EnvSpec(), "path", "/nonexistent")
    arms = [Arm("random", "random", "base", 0.8), Arm("entropy", "entropy", "base", 1.0)]
    group = make_shards(arms, "test", 4, 800_000, 4)
    root = Path(core.rollout.__file__).resolve().parents[1]  # the tree on PYTHONPATH
    worker.run_group(group)  # warm: models loaded, imports done, before the trace
    _report("shared group (2 arms, 4 episodes)", _trace(lambda: worker.run_group(group), root))
    _report("one shard (1 arm, 4 episodes)", _trace(lambda: worker.run_group(group[:1]), root))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
