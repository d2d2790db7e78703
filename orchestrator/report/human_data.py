"""The human expert's files: the console's rows and each human arm's manifest (what it was
played against), written by `hilq console` and read by the report."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa

from core import results
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.paths import DONE_FILE, StudyPaths
from orchestrator.stages import stage_name


def fingerprint(paths: StudyPaths, stages: list[str]) -> str:
    """A hash of the stage markers this arm depends on: a rerun of any of them changes it (an
    old manifest's stage name, `epinet`, hashes as written and reads the renamed stage)."""
    digest = hashlib.sha256()
    for stage in stages:
        marker = paths.stage(stage_name(stage)) / DONE_FILE
        digest.update(stage.encode() + b"\0" + (marker.read_bytes() if marker.exists() else b""))
    return digest.hexdigest()[:16]


def read_console_data(root: Path, study: str) -> tuple[pa.Table, pa.Table] | None:
    """The console's `steps` and `episodes` (validated, one study), or None if none were played.

    Raises `results.ResultsError` (naming the file) for corrupt or foreign rows.
    """
    data = StudyPaths(root).console_data
    if not (data / "steps").is_dir():
        return None
    steps = results.read_dataset(data, "steps", split="console")
    episodes = results.read_dataset(data, "episodes", split="console")
    if steps.num_rows == 0:
        return None
    foreign = sorted(set(steps.column("study").to_pylist()) - {study})
    if foreign:
        raise results.ResultsError(f"{data}: console rows of study {foreign}, not of {study!r}")
    results.check_episodes_match_steps(steps, episodes)
    return steps, episodes


def stale_arms(root: Path, arms: list[str]) -> list[str]:
    """Human arms whose manifest names other trained artefacts than the study's current ones."""
    paths, stale = StudyPaths(root), []
    for arm in arms:
        path = paths.console_manifest(arm)
        try:
            manifest = read_json(path, MAX_RECORD_BYTES, "console manifest")
            if manifest["artefacts"] != fingerprint(paths, manifest["stages"]):
                stale.append(arm)
        except (OSError, ValueError, KeyError):  # no, or a foreign, manifest: cannot tell
            stale.append(arm)
    return stale
