"""Study folders: resolved config saved, changes refused with a diff, --fresh, --rerun-from."""

from __future__ import annotations

import json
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
    assert first_affected_stage(base, identity(smoke(epinet={"epochs": 3}))) == "epinet"
    assert first_affected_stage(base, identity(smoke(train={"env_steps": 600}))) == "train"
    # where results live is not part of a study's identity
    assert first_affected_stage(base, identity(smoke(storage="elsewhere"))) is None


def populate(root: Path) -> StudyPaths:
    paths = StudyPaths(root)
    for stage in ("train", "epinet", "thresholds"):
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
    assert paths.done("train") and paths.done("epinet") and not paths.done("thresholds")
    saved = json.loads((tmp_path / CONFIG_FILE).read_text())
    assert saved["thresholds"]["episodes"] == 12
    prepare_folder(smoke(train={"env_steps": 600}), tmp_path, fresh=True)
    assert not paths.done("train")


def test_the_epinet_stage_honours_the_env_kwargs(artifacts, tmp_path):
    """A study without a ball fits its epinet on episodes without a ball."""
    from estimators.epinet import load_params
    from orchestrator.study import Study

    cfg = smoke(train={"env_kwargs": {"n_balls": 0}}, epinet={"data_steps": 256, "epochs": 1})
    study = Study(cfg, tmp_path, progress=lambda _: None)
    study.paths.checkpoints.parent.mkdir(parents=True)
    study.paths.checkpoints.write_text(json.dumps(dict(artifacts.agents)))
    info = study.run_epinet()
    assert set(info) == {"base", "base_unregularized"}
    for agent in info:
        meta = load_params(study.paths.epinet_params(agent)).meta
        assert meta["env"] == {"n_balls": 0} and meta["data_steps"] == 256
