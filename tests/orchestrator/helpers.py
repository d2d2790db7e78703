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


def paper_methods_smoke(folder: Path, train: dict | None = None) -> str:
    """A copy of smoke.yaml (written to `folder`) with the paper's four methods only: no
    reference-epinet or risk fits, no extra hand-over arms, no hindsight replays. For the
    tests of orchestration (signals, a cluster) that the method list does not change; the
    smoke study runs them all.
    `train` overrides keys of the train section.

    Its fits are a subset of the smoke study's: on a copy of the session's smoke study,
    `--rerun-from fit` keeps the epinet files and reruns only the thresholds and evaluation."""
    import yaml

    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    cfg["methods"] = ["random", "ensemble", "epinet", "entropy"]
    grids = cfg["thresholds"]["grids"]
    cfg["thresholds"]["grids"] = {m: grids[m] for m in cfg["methods"] if m in grids}
    for key in ("epinet_ref", "risk", "hindsight"):
        cfg.pop(key, None)
    for key in ("handovers", "handover_methods"):
        cfg["evaluation"].pop(key, None)
    cfg["train"].update(train or {})
    path = Path(folder) / "smoke-paper-methods.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return str(path)


def smoke_variant(folder: Path, mutate) -> Path:
    """smoke.yaml changed in place by `mutate(data)`, its storage under `folder`, written to
    `folder/bad.yaml` (for the tests of refusals)."""
    import yaml

    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    data["storage"] = str(Path(folder) / "store")
    mutate(data)
    path = Path(folder) / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def copy_study(study: Path, storage: Path, stages=("train", "fit")) -> Path:
    """A private copy of a study folder (e.g. the session's smoke study) under `storage`: its
    config and the folders of `stages` (the later stages' files are left out, so a rerun of
    them writes every shard anew)."""
    import shutil

    root = Path(storage) / study.name
    root.mkdir(parents=True)
    shutil.copy2(study / "config.json", root / "config.json")
    for stage in stages:
        shutil.copytree(study / stage, root / stage, symlinks=True)
    return root


def install_example(folder: Path, name: str) -> Path:
    """`examples/<name>` built and installed (no dependencies: HILQ is here) into a folder of
    its own under `folder`, which only the plugin's runs put on their path."""
    import shutil

    source, site = Path(folder) / "source", Path(folder) / "site"
    shutil.copytree(
        ROOT / "examples" / name, source, ignore=shutil.ignore_patterns("build", "*.egg-info")
    )
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
         "--target", str(site), str(source)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    return site


def hilq_with(site: Path, *args: str, timeout: int = 900) -> subprocess.CompletedProcess:
    """`hilq ARGS` with a plugin's folder on PYTHONPATH (Ray's workers inherit it)."""
    import os

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)])}
    return subprocess.run(
        [sys.executable, "-m", "orchestrator", *args],
        capture_output=True, text=True, timeout=timeout, cwd=ROOT, env=env,
    )  # fmt: skip


def fake_plugin(site: Path, dist: str, group: str, entry: str, module: str, source: str) -> Path:
    """A one-module plugin distribution written into `site` without pip: `module.py` holding
    `source`, and a dist-info whose entry_points.txt declares `entry` ("name = module:attr") in
    `group` (what importlib.metadata reads of an installed package)."""
    import textwrap

    site = Path(site)
    info = site / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{group}]\n{entry}\n")
    (site / f"{module}.py").write_text(textwrap.dedent(source))
    return site
