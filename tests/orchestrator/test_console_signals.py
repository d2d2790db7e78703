"""`hilq console` stopped by a signal exits as `hilq run` does: 130 after SIGINT, 143 after SIGTERM.

The study is real but untrained (RLlib modules saved untrained, the train stage's checkpoints
file and marker as the stage writes them); the console serves it over real HTTP on loopback.
"""

from __future__ import annotations

import select
import signal
import socket
import time
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import load_config
from orchestrator.paths import StudyPaths
from orchestrator.study import prepare_folder
from orchestrator.training import checkpoints_json
from tests.orchestrator.conftest import save_module
from tests.orchestrator.helpers import ROOT, start_hilq


@pytest.fixture(scope="module")
def untrained(tmp_path_factory) -> Path:
    """A study whose train stage is done with untrained agents (entropy needs no fit)."""
    top = tmp_path_factory.mktemp("console")
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    for section in ("epinet", "epinet_ref", "risk", "help", "hindsight"):
        data.pop(section)
    for seeds in ("epinet_data", "risk_data"):
        data["seeds"].pop(seeds)
    data.update(methods=["random", "entropy"], replicates={"count": 1})
    data["train"]["unregularized"] = 0
    data["thresholds"].update(grids={"entropy": "auto"}, random_matches="entropy")
    for key in ("handovers", "handover_methods"):
        data["evaluation"].pop(key)
    path = top / "console.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_config(path)
    root = top / "store" / cfg.study
    prepare_folder(cfg, root, fresh=False, progress=lambda _: None)
    paths = StudyPaths(root)
    train = paths.stage("train")
    train.mkdir(parents=True)
    agents = {n: Path(save_module(train / n, k)) for k, n in enumerate(["base", "member_0"])}
    agents["member_1"] = Path(save_module(train / "member_1", 2))
    (train / "checkpoints.json").write_text(checkpoints_json(train, agents))
    paths.mark_done("train", {"wall_s": 1.0})
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc, fragment: str, timeout: float = 180.0) -> str:
    """The output of `proc` up to the line holding `fragment`."""
    seen, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 1.0)
        if not ready:
            continue
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        seen.append(line)
        if fragment in line:
            return "".join(seen)
    raise AssertionError(f"no {fragment!r} in the output:\n{''.join(seen)}")


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_the_console_with_its_exit_code(untrained, sig, code):
    args = ["console", str(untrained), "--method", "entropy", "--tau", "0.5"]
    proc = start_hilq(*args, "--port", str(free_port()))
    try:
        wait_for_line(proc, "open http://127.0.0.1:")
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, out
    assert "hilq console: stopped; 0 of 10 episodes kept" in out
    assert f"hilq: interrupted ({sig.name})" in out and "Traceback" not in out
