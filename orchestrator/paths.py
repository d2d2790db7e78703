"""Where everything of a study lives: the one definition of its folders and file names."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, overload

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


class StageFile:
    """A file (or, named "", the folder) of one stage, declared once on `StudyPaths`: read on a
    study's paths it is that path (through `StudyPaths.stage`, so a renamed stage's old folder
    too)."""

    def __init__(self, stage: str, name: str, holds: str) -> None:
        self.stage, self.name = stage, name
        self.__doc__ = f"{stage.capitalize()} stage: {holds}."

    @overload
    def __get__(self, paths: None, owner: type) -> StageFile: ...
    @overload
    def __get__(self, paths: StudyPaths, owner: type) -> Path: ...
    def __get__(self, paths: StudyPaths | None, owner: type) -> Path | StageFile:
        """The path in `paths`' study folder (the declaration itself, read on the class)."""
        if paths is None:
            return self
        folder = paths.stage(self.stage)
        return folder / self.name if self.name else folder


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

    checkpoints = StageFile("train", CHECKPOINTS_FILE, "trial name -> checkpoint (JSON)")
    learning_curves = StageFile("train", CURVES_FILE, "per-iteration metrics of every trial")

    def fit_params(self, fit: str, agent: str) -> Path:
        """Fit stage: one agent's parameter file of fit `fit` (`<agent><suffix>`)."""
        return self.stage("fit") / f"{agent}{fit_specs()[fit].suffix}"

    def epinet_params(self, agent: str) -> Path:
        """Fit stage: one agent's fitted epinet."""
        return self.fit_params("epinet", agent)

    def risk_params(self, agent: str) -> Path:
        """Fit stage: one agent's learned risk estimator (classifier and its epinet)."""
        return self.fit_params("risk", agent)

    validation_data = StageFile("thresholds", "data", "the validation `steps`/`episodes` datasets")
    threshold_grid = StageFile(
        "thresholds", "thresholds.parquet", "every validation arm's row (and which were chosen)"
    )
    selected = StageFile("thresholds", "selected.json", "the chosen arm of each method (JSON)")
    test_data = StageFile("evaluate", "", "the test `steps`/`episodes` datasets")
    help_data = StageFile("hindsight", "", "the `help` dataset (`core.help_data`)")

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

    report_md = StageFile("report", "report.md", "the report")
    metrics = StageFile("report", "metrics.parquet", "every metric of every arm, with CIs")
