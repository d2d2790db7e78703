"""What a human arm was played against: its oracle twin's id and the fingerprint of the stage
markers it depends on (read by the console that writes it and the report that checks it)."""

from __future__ import annotations

import hashlib

from orchestrator.paths import DONE_FILE, StudyPaths
from orchestrator.stages import stage_name

TWIN_SUFFIX = ".oracle"  # `<human arm>.oracle`: the same episodes with the A* oracle as expert


def fingerprint(paths: StudyPaths, stages: list[str]) -> str:
    """A hash of the stage markers this arm depends on: a rerun of any of them changes it (an
    old manifest's stage name, `epinet`, hashes as written and reads the renamed stage)."""
    digest = hashlib.sha256()
    for stage in stages:
        marker = paths.stage(stage_name(stage)) / DONE_FILE
        digest.update(stage.encode() + b"\0" + (marker.read_bytes() if marker.exists() else b""))
    return digest.hexdigest()[:16]
