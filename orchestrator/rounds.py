"""Sequential replicates: the rounds of a study whose `replicates.until_decided` is set.

A round trains `step` more replicates' agents (new Tune trials: round k's are the experiment
`train/round-<k>`), runs stages 2-6 again (every stage keeps what is on disk and does only the
new replicates' work) and ends with a *look*: the report's claims at that many replicates,
decided with the error each look may spend (`core.sequential`). The study stops when every
claim is decided, at the last look (`max`), or past the agent-hour budget, and says which.

State lives in `<study>/rounds.json` (the current replicates, and each look: its replicates,
how many claims it decided, the agents' training hours so far, and why it stopped, if it did)
and `<study>/looks/R<n>.parquet` (each look's claims rows, which later looks' reports read).
The current round is written before its stages run, and every stage's marker records the
replicates it was done for, so an interrupted round resumes where it stopped.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from core.atomic import atomic_write
from orchestrator.config import ReplicateConfig
from orchestrator.files import MAX_RECORD_BYTES, FileTooLargeError, read_json
from orchestrator.paths import CURVES_FILE, StudyError

ROUNDS_FILE = "rounds.json"
LOOKS_DIR = "looks"
DECIDED = ("supported", "refuted", "equivalent")
STOP_DECIDED = "every claim decided"
STOP_MAX = "the last look (until_decided.max replicates)"
STOP_BUDGET = "the agent-hour budget (until_decided.max_agent_hours)"


@dataclass(frozen=True)
class Look:
    """One look: at how many replicates, what it decided, and what training had cost."""

    replicates: int
    decided: int
    claims: int
    agent_hours: float
    stop: str | None = None


@dataclass
class Rounds:
    """A sequential study's state: the current round's replicates and the looks so far."""

    replicates: int
    looks: list[Look] = field(default_factory=list)

    @property
    def stopped(self) -> str | None:
        """Why the study stopped adding rounds (None while it goes on)."""
        return self.looks[-1].stop if self.looks else None

    def looked_at(self, n: int) -> bool:
        """Whether the look at `n` replicates is recorded."""
        return any(look.replicates == n for look in self.looks)


def rounds_path(root: Path) -> Path:
    """The study's rounds file."""
    return Path(root) / ROUNDS_FILE


def look_path(root: Path, n: int) -> Path:
    """The claims rows of the look at `n` replicates."""
    return Path(root) / LOOKS_DIR / f"R{n}.parquet"


def read(root: Path, rep: ReplicateConfig) -> Rounds:
    """The study's rounds (the first round's when it has none yet, or is not sequential)."""
    path = rounds_path(root)
    if rep.until_decided is None or not path.exists():
        return Rounds(rep.count)
    try:
        data = read_json(path, MAX_RECORD_BYTES, "rounds file")
        state = Rounds(int(data["replicates"]), [Look(**look) for look in data.get("looks", [])])
    except FileTooLargeError as err:
        raise StudyError(str(err)) from None
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as err:
        raise StudyError(
            f"{path}: corrupt rounds file ({type(err).__name__}: {err}); `hilq run ... "
            "--rerun-from thresholds` starts the looks again from the first round, keeping the "
            "agents"
        ) from None
    if state.replicates not in schedule(rep):
        raise StudyError(
            f"{path}: {state.replicates} replicates is not a planned look "
            f"({schedule(rep)}): the file does not belong to this config"
        )
    return state


def write(root: Path, rounds: Rounds) -> None:
    """Save the rounds atomically."""
    data: dict[str, Any] = {
        "replicates": rounds.replicates,
        "looks": [asdict(look) for look in rounds.looks],
    }
    atomic_write(rounds_path(root), json.dumps(data, indent=2))


def schedule(rep: ReplicateConfig) -> tuple[int, ...]:
    """The replicates at each planned look (one look, `count`, when not sequential)."""
    return rep.until_decided.looks() if rep.until_decided else (rep.count,)


def next_replicates(rep: ReplicateConfig, n: int) -> int:
    """The replicates of the round after one with `n`."""
    later = [m for m in schedule(rep) if m > n]
    if not later:
        raise ValueError(f"no look after {n} replicates (until_decided.max)")
    return later[0]


def stop_reason(
    rep: ReplicateConfig, n: int, decided: int, claims: int, agent_hours: float
) -> str | None:
    """Why the study stops after its look at `n` replicates (None: another round)."""
    until = rep.until_decided
    if until is None:
        return None
    if claims and decided == claims:
        return STOP_DECIDED
    if n >= until.max:
        return STOP_MAX
    if until.max_agent_hours is not None and agent_hours >= until.max_agent_hours:
        return STOP_BUDGET
    return None


def record_look(root: Path, rounds: Rounds, claims_file: Path, look: Look) -> None:
    """Keep the look's claims rows (later reports read them) and add it to the rounds."""
    target = look_path(root, look.replicates)
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(target, claims_file.read_bytes())
    rounds.looks = [old for old in rounds.looks if old.replicates != look.replicates] + [look]
    write(root, rounds)


def agent_hours(root: Path) -> float:
    """The agents' training time so far, in hours: each trial's own, summed over every
    round's experiment (`train/` and `train/round-<k>/`)."""
    import pandas as pd

    train = Path(root) / "train"
    total = 0.0
    for curves in [train / CURVES_FILE, *sorted(train.glob(f"round-*/{CURVES_FILE}"))]:
        if curves.exists():
            frame = pd.read_parquet(curves, columns=["trial", "total_s"])
            total += float(frame.groupby("trial")["total_s"].max().sum())
    return total / 3600


def forget(root: Path) -> None:
    """Remove the rounds state (a rerun of the training stage starts the rounds again)."""
    rounds_path(root).unlink(missing_ok=True)
    shutil.rmtree(Path(root) / LOOKS_DIR, ignore_errors=True)
