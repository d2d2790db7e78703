"""Damaged study folders found before `report` computes anything: shards deleted (one file, a
steps and episodes pair, a whole planned arm), read-only storage, the hidden temporary files a
killed writer leaves; and what the report's header says its brackets are.

The study is `test_corrupt_data`'s healthy one (real config, markers, Parquet shards and report,
built without Ray or training), so these tests take seconds.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from core import results
from orchestrator.cli import load_config, main
from orchestrator.paths import StudyPaths
from orchestrator.study import Study
from tests.orchestrator.test_corrupt_data import SMOKE, damage_fixtures, first_shard, snapshot

ROOT = Path(__file__).resolve().parents[2]
healthy, study = damage_fixtures()  # test_corrupt_data's healthy study, and a copy per test


def test_status_and_report_name_a_deleted_steps_shard(study, capsys):
    gone = first_shard(study, "steps", arm="epinet")
    gone.unlink()
    report = StudyPaths(study).report_md.parent
    before = snapshot(report)
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out, err = capsys.readouterr()
    assert "evaluate   done     (1 s), but 1 missing shard file(s) (below)" in out, out
    assert f"    missing: {gone}" in out
    assert "missing" in err and "_DONE" in err and "Traceback" not in err
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert "no report written: 1 shard file(s) of the evaluate stage are missing" in err, err
    assert str(gone) in err and "Traceback" not in err
    assert snapshot(report) == before


def test_status_and_report_name_a_deleted_steps_and_episodes_pair(study, capsys):
    pair = [first_shard(study, kind, arm="random") for kind in results.KINDS]
    for path in pair:
        path.unlink()
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out = capsys.readouterr().out
    for path in pair:
        assert f"    missing: {path}" in out, out
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert all(str(path) in err for path in pair), err
    assert "different episode ids" not in err and "Traceback" not in err


def planned_selection(root: Path) -> None:
    """The thresholds stage's selected.json for every tuned arm of the study's config (so the
    evaluate stage's plan can be read: every test arm x shard)."""
    cfg = load_config(SMOKE)
    study = Study(cfg, root, progress=lambda _: None)
    names = list(dict.fromkeys([*cfg.methods, *study.tuned_names()]))
    chosen = {
        rep.arm_id(n): {"arm": rep.arm_id(n), "tau": 0.5}
        for rep in study.replicates()
        for n in names
    }
    StudyPaths(root).selected.write_text(json.dumps(chosen))


def test_status_names_the_shards_of_every_planned_arm_that_is_not_there(study, capsys):
    # The healthy study ran two of the config's arms: with the thresholds' choice readable, the
    # evaluate stage's plan names every other test arm (and each of its shards) as missing.
    planned_selection(study)
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out = capsys.readouterr().out
    data = StudyPaths(study).test_data
    cfg = load_config(SMOKE)
    first = results.shard_name(cfg.seeds.test, cfg.seeds.test + cfg.evaluation.shard_episodes - 1)
    for arm in ("entropy", "ensemble.r1", "oracle", "agent"):
        for kind in results.KINDS:
            path = results.shard_path(data, kind, arm, "test", first)
            assert f"    missing: {path}" in out, out


def run_read_only(folder: Path, *args: str) -> subprocess.CompletedProcess:
    """`hilq ARGS` with `folder` read-only: a read-only bind mount in a mount namespace of its
    own when run as root (root writes through file modes), else the folder's modes."""
    command = [sys.executable, "-m", "orchestrator", *args]
    if os.geteuid() != 0:
        modes = {p: p.stat().st_mode for p in [folder, *folder.rglob("*")]}
        for p, mode in modes.items():
            p.chmod(mode & ~0o222)
        try:
            return subprocess.run(command, capture_output=True, text=True, cwd=ROOT, timeout=300)
        finally:
            for p, mode in modes.items():
                p.chmod(mode)
    mount = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" && exec "$@"'
    if shutil.which("unshare") is None:
        pytest.skip("no unshare: cannot make a read-only folder as root")
    probe = subprocess.run(["unshare", "-m", "sh", "-c", mount, str(folder), "true"],
                           capture_output=True)  # fmt: skip
    if probe.returncode != 0:
        pytest.skip("no mount namespace here: cannot make a read-only folder as root")
    return subprocess.run(
        ["unshare", "-m", "sh", "-c", mount, str(folder), *command],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
    )  # fmt: skip


def test_report_on_read_only_storage_exits_2_naming_the_folder(study):
    before = snapshot(study)
    run = run_read_only(study, "report", str(study))
    assert run.returncode == 2, run.stdout + run.stderr
    assert f"no report written: {study} is not writable here" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr and len(run.stderr.strip().splitlines()) == 1
    assert snapshot(study) == before


def dead_pid() -> int:
    """The pid of a process that has exited."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_resumed_run_removes_the_temporary_files_a_killed_writer_left(study, capsys):
    shard = first_shard(study, "steps")
    stale = shard.parent / f".{shard.name}.{dead_pid()}.{uuid.uuid4().hex}.tmp"
    stale.write_bytes(b"")  # as a SIGINT to the process group left one
    staging = study / f".report.{dead_pid()}.{uuid.uuid4().hex}.tmp"
    staging.mkdir()
    (staging / "report.md").write_text("half a report")
    live = shard.parent / f".{shard.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
    live.write_bytes(b"")  # its writer still runs: not ours to remove
    capsys.readouterr()
    assert main(["run", str(SMOKE), "--storage", str(study.parent), "--stages", "report"]) == 0
    assert "removed 2 temporary file(s) an interrupted run left" in capsys.readouterr().out
    assert not stale.exists() and not staging.exists() and live.exists()
    assert main(["status", str(study)]) == 0


def test_the_report_header_describes_the_intervals_its_tables_use(study):
    header = StudyPaths(study).report_md.read_text().splitlines()[2]
    assert "bootstrap 95% CIs over episodes" not in header
    assert "Brackets: 95% CIs. Over replicates" in header
    assert "resamples the test episodes once for every replicate and arm (200 resamples)" in header
    assert "within one replicate (Table 1, Table 2, the ranking)" in header
