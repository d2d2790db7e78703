"""Helpers shared by the orchestrator tests: the real `hilq` CLI in a subprocess."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def hilq(*args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    """Run `python -m orchestrator ARGS` from the repository root; capture its output."""
    return subprocess.run(
        [sys.executable, "-m", "orchestrator", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
