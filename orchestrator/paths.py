"""Where everything of a study lives: the one definition of its folders and file names."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.atomic import atomic_write
from core.fits import fit_specs
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.stages import RENAMED, STAGE_NAMES

STAGES = STAGE_NAMES
CONFIG_FILE = "config.json"
DONE_FILE = "_DONE"
CHECKPOINTS_FILE = "checkpoints.json"  # in a Tune training experiment's folder
CURVES_FILE = "learning_curves.parquet"  # likewise
SUITE_FILE = "suite.json"  # in a suite's folder (`orchestrator.suite`): what its report read


class StudyError(RuntimeError):
    """A study cannot run as asked (changed config, missing stage, locked or bad folder)."""


def refuse_suite_folder(root: Path) -> None:
    """Refuse to use `root` as a study folder when it is a suite's (it holds SUITE_FILE): the
    study would be built inside the suite's report folder."""
    if (Path(root) / SUITE_FILE).exists():
        raise StudyError(
            f"{root} is the folder of suite {Path(root).name!r} (it holds {SUITE_FILE}): a study "
            "cannot share it; give the study (or the suite) another name"
        )


@dataclass(frozen=True)
class StudyPaths:
    """A study folder: `<storage>/<study>/`, one sub-folder per stage."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    # ---------------------------------------------------------------- stages
    def stage(self, name: str) -> Path:
        """The folder of one stage (a study written before the fit stage was renamed keeps its
        `epinet/` folder, and reads and resumes from it)."""
        if name not in STAGES:
            raise ValueError(f"unknown stage {name!r}; stages are {list(STAGES)}")
        for old, new in RENAMED.items():
            if new == name and not (self.root / name).exists() and (self.root / old).is_dir():
                return self.root / old
        return self.root / name

    def done(self, name: str) -> bool:
        """Whether the stage finished: its marker exists and reads back (a torn one does not)."""
        return bool(self.info(name))

    def mark_done(self, name: str, info: dict[str, Any]) -> None:
        """Write the stage's completion marker atomically."""
        text = json.dumps(info, indent=2, sort_keys=True, default=str)
        atomic_write(self.stage(name) / DONE_FILE, text)

    def info(self, name: str) -> dict[str, Any]:
        """The completion marker's contents ({} while not done, or if it is corrupt)."""
        try:
            info = read_json(self.stage(name) / DONE_FILE, MAX_RECORD_BYTES, "stage marker")
        except (FileNotFoundError, json.JSONDecodeError, UnicodeDecodeError):
            return {}
        return info if isinstance(info, dict) and info else {}

    # ---------------------------------------------------------------- files
    @property
    def config(self) -> Path:
        """The resolved config of the study."""
        return self.root / CONFIG_FILE

    @property
    def checkpoints(self) -> Path:
        """Train stage: trial name -> checkpoint (JSON)."""
        return self.stage("train") / CHECKPOINTS_FILE

    @property
    def learning_curves(self) -> Path:
        """Train stage: per-iteration metrics of every trial."""
        return self.stage("train") / CURVES_FILE

    def fit_params(self, fit: str, agent: str) -> Path:
        """Fit stage: one agent's parameter file of fit `fit` (`<agent><suffix>`)."""
        return self.stage("fit") / f"{agent}{fit_specs()[fit].suffix}"

    def epinet_params(self, agent: str) -> Path:
        """Fit stage: one agent's fitted epinet."""
        return self.fit_params("epinet", agent)

    def risk_params(self, agent: str) -> Path:
        """Fit stage: one agent's learned risk estimator (classifier and its epinet)."""
        return self.fit_params("risk", agent)

    @property
    def validation_data(self) -> Path:
        """Thresholds stage: the validation `steps`/`episodes` datasets."""
        return self.stage("thresholds") / "data"

    @property
    def threshold_grid(self) -> Path:
        """Thresholds stage: every validation arm's row (and which ones were chosen)."""
        return self.stage("thresholds") / "thresholds.parquet"

    @property
    def selected(self) -> Path:
        """Thresholds stage: the chosen arm of each method (JSON)."""
        return self.stage("thresholds") / "selected.json"

    @property
    def test_data(self) -> Path:
        """Evaluate stage: the test `steps`/`episodes` datasets."""
        return self.stage("evaluate")

    @property
    def help_data(self) -> Path:
        """Hindsight stage: the `help` dataset (`core.help_data`)."""
        return self.stage("hindsight")

    @property
    def console_data(self) -> Path:
        """`hilq console`: the human expert's `steps`/`episodes` datasets (not a stage: no rerun
        removes a person's answers)."""
        return self.root / "console"

    def console_manifest(self, arm: str) -> Path:
        """`hilq console`: what one human arm was played against (method, tau, artefacts)."""
        return self.console_data / f"{arm}.json"

    @property
    def logs(self) -> Path:
        """Each `hilq run`'s full output (Ray, Tune, RLlib), one `run-<time>.log` a run."""
        return self.root / "logs"

    @property
    def report_md(self) -> Path:
        """Report stage: the report."""
        return self.stage("report") / "report.md"

    @property
    def metrics(self) -> Path:
        """Report stage: every metric of every arm, with CIs."""
        return self.stage("report") / "metrics.parquet"
