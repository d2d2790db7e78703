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


def start_hilq(*args: str, capture: bool = True) -> subprocess.Popen:
    """Start `python -m orchestrator ARGS` from the repository root without waiting; with
    `capture`, stdout and stderr come merged, as text, on its `stdout` pipe (else discarded)."""
    out = subprocess.PIPE if capture else subprocess.DEVNULL
    return subprocess.Popen(
        [sys.executable, "-m", "orchestrator", *args],
        cwd=ROOT,
        stdout=out,
        stderr=subprocess.STDOUT if capture else subprocess.DEVNULL,
        text=True,
    )
