"""Study folders: resolved config saved, changes refused with a diff, --fresh, --rerun-from."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import load_config
from orchestrator.paths import CONFIG_FILE, StudyPaths
from orchestrator.study import StudyError, first_affected_stage, identity, prepare_folder

ROOT = Path(__file__).resolve().parents[2]


def smoke(**changes):
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    for section, values in changes.items():
        data[section] = {**data.get(section, {}), **values} if isinstance(values, dict) else values
    return type(load_config(ROOT / "tune_configs" / "smoke.yaml")).model_validate(data)


def test_the_earliest_affected_stage():
    base = identity(smoke())
    assert first_affected_stage(base, base) is None
    assert first_affected_stage(base, identity(smoke(report={"bootstrap": 10}))) == "report"
    assert first_affected_stage(base, identity(smoke(evaluation={"episodes": 30}))) == "thresholds"
    assert first_affected_stage(base, identity(smoke(epinet={"epochs": 3}))) == "fit"
    assert first_affected_stage(base, identity(smoke(train={"env_steps": 600}))) == "train"
    # where results live is not part of a study's identity
    assert first_affected_stage(base, identity(smoke(storage="elsewhere"))) is None


def paper_methods(methods=("random", "ensemble", "epinet", "entropy"), **changes):
    """smoke() with the paper's methods (or `methods`): no fit reads the evaluation's loop."""
    grids = {"ensemble": [0.0001, 0.001], "epinet": [0.01, 0.1], "entropy": "auto", "risk": "auto"}
    evaluation = {"handovers": {}, "handover_methods": None, **changes.pop("evaluation", {})}
    thresholds = {"grids": {m: grids[m] for m in methods if m != "random"}}
    return smoke(methods=list(methods), evaluation=evaluation, thresholds=thresholds, **changes)


def test_a_change_reaches_every_stage_that_reads_it():
    """Invalidation follows from what each stage reads (`orchestrator.stages`)."""
    loop = {"handover_steps": 3}
    # The risk fit plays the evaluation's loop: a change there re-fits it.
    assert first_affected_stage(identity(smoke()), identity(smoke(evaluation=loop))) == "fit"
    base = identity(paper_methods())
    assert first_affected_stage(base, identity(paper_methods(evaluation=loop))) == "thresholds"
    # A fitted method added is a change of the fit stage; one without a fit is not.
    risk = paper_methods(("random", "ensemble", "epinet", "entropy", "risk"))
    assert first_affected_stage(base, identity(risk)) == "fit"
    no_entropy = paper_methods(("random", "ensemble", "epinet"))
    assert first_affected_stage(identity(no_entropy), base) == "thresholds"
    # Seeds reach the stage that plays them, and only a fit the methods read.
    seeds = identity(paper_methods())["seeds"]
    for key, stage in (("test", "evaluate"), ("validation", "thresholds"), ("epinet_data", "fit")):
        changed = paper_methods(seeds={**seeds, key: seeds[key] + 1})
        assert first_affected_stage(base, identity(changed)) == stage, key
    # No stage of this study reads the risk fit's seeds.
    changed = paper_methods(seeds={**seeds, "risk_data": seeds["risk_data"] + 1})
    assert first_affected_stage(base, identity(changed)) is None
    # The hindsight stage reads its section and how the test episodes are cut into shards.
    more = paper_methods(hindsight={"episodes": 5})
    assert first_affected_stage(base, identity(more)) == "hindsight"
    assert first_affected_stage(base, identity(paper_methods(report={"seed": 3}))) == "report"


def populate(root: Path) -> StudyPaths:
    paths = StudyPaths(root)
    for stage in ("train", "fit", "thresholds"):
        paths.mark_done(stage, {"wall_s": 1.0})
    return paths


def test_changes_are_refused_unless_fresh_or_rerun_from_a_stage_early_enough(tmp_path):
    prepare_folder(smoke(), tmp_path, fresh=False)
    assert json.loads((tmp_path / CONFIG_FILE).read_text())["study"] == "smoke"
    paths = populate(tmp_path)
    changed = smoke(thresholds={"episodes": 12})
    with pytest.raises(StudyError, match=r"affects stage 'thresholds'.*--rerun-from thresholds"):
        prepare_folder(changed, tmp_path, fresh=False)
    with pytest.raises(StudyError, match="different config"):
        prepare_folder(changed, tmp_path, fresh=False, rerun_from="evaluate")  # too late
    assert paths.done("thresholds")  # nothing was touched by the refusals
    prepare_folder(changed, tmp_path, fresh=False, rerun_from="thresholds")
    assert paths.done("train") and paths.done("fit") and not paths.done("thresholds")
    saved = json.loads((tmp_path / CONFIG_FILE).read_text())
    assert saved["thresholds"]["episodes"] == 12
    # Rerun from fit keeps the fitted files (their identities decide); from train, it does not.
    paths.mark_done("fit", {"wall_s": 1.0})
    (tmp_path / "fit" / "base.npz").write_bytes(b"fitted")
    prepare_folder(changed, tmp_path, fresh=False, rerun_from="fit")
    assert not paths.done("fit") and (tmp_path / "fit" / "base.npz").exists()
    prepare_folder(changed, tmp_path, fresh=False, rerun_from="train")
    assert not (tmp_path / "fit").exists()
    prepare_folder(smoke(train={"env_steps": 600}), tmp_path, fresh=True)
    assert not paths.done("train")


@pytest.mark.study  # a study with other env kwargs (~30 s)
def test_the_epinet_stage_honours_the_env_kwargs(artifacts, tmp_path):
    """A study without a ball fits its epinet on episodes without a ball."""
    from estimators.epinet import load_params
    from estimators.risk import load_risk_params
    from orchestrator.study import Study

    cfg = smoke(
        train={"env_kwargs": {"n_balls": 0}},
        epinet={"data_steps": 256, "epochs": 1},
        epinet_ref={"data_steps": 256, "epochs": 1},
        risk={"data_steps": 300, "epochs": 1, "epinet_epochs": 1, "batch_size": 64},
        help={"data_steps": 256, "epochs": 1, "batch_size": 64},
        replicates={"count": 1},  # the fixture's agents: base and base_unregularized
    )
    study = Study(cfg, tmp_path, progress=lambda _: None)
    study.paths.checkpoints.parent.mkdir(parents=True)
    study.paths.checkpoints.write_text(json.dumps(dict(artifacts.agents)))  # absolute: allowed
    info = study.run_fit()
    # the smoke methods also read the reference epinet, the risk and help fits: fitted too
    suffixes = ("", ".epinet_ref", ".risk", ".help")
    # The unregularised agent acts only in Table 2's epinet arm: its epinet alone is fitted.
    assert set(info) == {f"base{s}" for s in suffixes} | {"base_unregularized"}
    assert not list(study.paths.fit_params("risk", "base_unregularized").parent.glob(
        "base_unregularized.*.npz"
    ))  # fmt: skip
    meta = load_params(study.paths.fit_params("epinet", "base_unregularized")).meta
    assert meta["env"] == {"n_balls": 0} and meta["data_steps"] == 256
    for agent in ("base",):
        meta = load_params(study.paths.fit_params("epinet", agent)).meta
        assert meta["env"] == {"n_balls": 0} and meta["data_steps"] == 256
        assert load_params(study.paths.fit_params("epinet_ref", agent)).meta["env"] == {
            "n_balls": 0
        }
        risk = load_risk_params(study.paths.fit_params("risk", agent)).meta
        assert risk["env"] == {"n_balls": 0} and risk["data_steps"] >= 300
        helped = load_risk_params(study.paths.fit_params("help", agent)).meta
        assert helped["env"] == {"n_balls": 0} and helped["data_steps"] >= 256
    # Run again: every file's recorded identity matches, nothing is refitted.
    assert all(v == {"kept": True} for v in study.run_fit().values())
    # A changed risk section re-fits the risk files only.
    risk = cfg.risk.model_copy(update={"epochs": 2})
    changed = Study(cfg.model_copy(update={"risk": risk}), tmp_path, progress=lambda _: None)
    again = changed.run_fit()
    assert {k for k, v in again.items() if v != {"kept": True}} == {"base.risk"}


SMOKE = str(ROOT / "tune_configs" / "smoke.yaml")


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file below `folder` with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def populated_study(storage: Path) -> Path:
    """A smoke study folder whose first three stages are marked done (with a stand-in file)."""
    root = storage / "smoke"
    prepare_folder(smoke(), root, fresh=False, progress=lambda _: None)
    populate(root)
    (root / "train" / "agent.bin").write_bytes(b"trained weights")
    return root


@pytest.mark.parametrize(
    "flags",
    [
        ["--fresh", "--stages", "report"],
        ["--rerun-from", "epinet", "--stages", "report"],
        ["--rerun-from", "thresholds", "--stages", "evaluate"],
    ],
)
def test_a_refused_command_touches_nothing(tmp_path, capsys, flags):
    from orchestrator.cli import main

    root = populated_study(tmp_path)
    before = snapshot(root)
    assert main(["run", SMOKE, "--storage", str(tmp_path), *flags]) == 2
    assert "needs" in capsys.readouterr().err
    assert snapshot(root) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["smoke"]  # no lock left behind


def test_fresh_moves_the_old_study_aside(tmp_path):
    root = populated_study(tmp_path)
    said = []
    prepare_folder(smoke(), root, fresh=True, progress=said.append)
    (kept,) = tmp_path.glob("smoke.replaced-*")
    assert (kept / "train" / "agent.bin").read_bytes() == b"trained weights"
    assert str(kept) in said[0]
    assert not StudyPaths(root).done("train") and StudyPaths(root).config.exists()


def test_a_second_driver_is_refused_and_a_stale_lock_is_taken_over(tmp_path, capsys):
    import subprocess
    import sys

    from orchestrator.cli import main
    from orchestrator.lock import lock_path, study_lock

    root = populated_study(tmp_path)
    with study_lock(root):
        assert main(["run", SMOKE, "--storage", str(tmp_path), "--stages", "report"]) == 2
        err = capsys.readouterr().err
        assert "in use by another hilq run" in err and f"pid {os.getpid()}" in err
        assert main(["status", str(root)]) == 0
        assert f"running, pid {os.getpid()}" in capsys.readouterr().out
    assert not lock_path(root).exists()
    assert main(["status", str(root)]) == 0
    assert "not running" in capsys.readouterr().out
    # A lock left by a driver that died (SIGKILL, power loss) is stale: taken over.
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lock_path(root).write_text(json.dumps({"host": socket.gethostname(), "pid": dead.pid}))
    with study_lock(root):
        assert json.loads(lock_path(root).read_text())["pid"] == os.getpid()


@pytest.mark.parametrize(
    ("storage", "message"),
    [("s3://bucket/prefix", "remote URIs are not supported"), ("FILE", "is a file")],
)
def test_bad_storage_is_refused(tmp_path, capsys, storage, message):
    from orchestrator.cli import main

    (tmp_path / "FILE").write_text("x")
    storage = str(tmp_path / "FILE") if storage == "FILE" else storage
    assert main(["run", SMOKE, "--storage", storage, "--stages", "report"]) == 2
    assert message in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]


def test_storage_expands_the_home_folder(tmp_path, monkeypatch, capsys):
    from orchestrator.cli import main

    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    from orchestrator.study import resolve_storage

    assert resolve_storage("~/studies") == tmp_path / "home" / "studies"
    assert main(["run", SMOKE, "--storage", "~/studies", "--stages", "report"]) == 2
    assert "needs" in capsys.readouterr().err
    assert not (tmp_path / "~").exists()  # and the refusal created nothing, at home either
    assert not (tmp_path / "home").exists()
