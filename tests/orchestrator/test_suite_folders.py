"""A suite's report over studies whose saved claims are missing or damaged, and suite and study
folders that would collide: each refused with exit 2, naming the file or folder and the fix.

The study is real (config, markers, Parquet shards as the stages write them, and a report that
`hilq report` wrote from them, a test condition's included) but built without Ray or training,
as in `test_corrupt_data`, so these tests take seconds.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
import yaml

from orchestrator.cli import load_config, main
from orchestrator.paths import StudyPaths
from orchestrator.report.sections import conditions
from orchestrator.study import prepare_folder
from tests.orchestrator.test_corrupt_data import build_healthy, snapshot

ROOT = Path(__file__).resolve().parents[2]
SHIFT = {"more_lava": {"env_kwargs": {"n_lava": 4}}}


def study_file(folder: Path, study: str = "smoke", shift: dict | None = None) -> Path:
    """smoke.yaml as `<folder>/<study>.yaml`, tested also under `shift` (default SHIFT)."""
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    data["study"] = study
    data["evaluation"]["conditions"] = SHIFT if shift is None else shift
    path = folder / f"{study}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def suite_file(folder: Path, name: str, studies: list[str], storage: Path) -> Path:
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"suite": name, "storage": str(storage), "studies": studies}))
    return path


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A storage folder with study `smoke` (one test condition) done and reported."""
    top = tmp_path_factory.mktemp("suite")
    root = build_healthy(top / "store" / "smoke", load_config(study_file(top)))
    assert (StudyPaths(root).stage("report") / conditions.FILE).exists()
    return top


@pytest.fixture
def top(finished, tmp_path) -> Path:
    """A private copy of the finished storage (and the study's config file beside it)."""
    shutil.copytree(finished, tmp_path / "t")
    return tmp_path / "t"


def test_a_suite_over_the_finished_study_names_its_condition(top, capsys):
    suite = suite_file(top, "suite_t", ["smoke.yaml"], top / "store")
    assert main(["suite", str(suite), "--report-only"]) == 0
    text = (top / "store" / "suite_t" / "report.md").read_text()
    assert "`smoke/train`" in text and "`smoke/more_lava`" in text


def test_a_missing_claims_by_condition_file_is_refused_naming_it(top, capsys):
    lost = top / "store" / "smoke" / "report" / conditions.FILE
    lost.unlink()
    suite = suite_file(top, "suite_t", ["smoke.yaml"], top / "store")
    capsys.readouterr()
    assert main(["suite", str(suite), "--report-only"]) == 2
    err = capsys.readouterr().err
    assert str(lost) in err and "missing" in err and "hilq report" in err, err
    assert not (top / "store" / "suite_t").exists()  # nothing written


def test_a_corrupt_claims_by_condition_file_is_refused_naming_it(top, capsys):
    bad = top / "store" / "smoke" / "report" / conditions.FILE
    bad.write_bytes(b"PAR1 not really")
    suite = suite_file(top, "suite_t", ["smoke.yaml"], top / "store")
    capsys.readouterr()
    assert main(["suite", str(suite), "--report-only"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "unreadable Parquet" in err and "hilq report" in err, err
    assert "Traceback" not in err


def test_claims_that_lack_one_of_the_study_s_conditions_are_refused(top, capsys):
    path = top / "store" / "smoke" / "report" / conditions.FILE
    frame = pd.read_parquet(path)
    frame[frame.condition != "more_lava"].to_parquet(path, index=False)
    suite = suite_file(top, "suite_t", ["smoke.yaml"], top / "store")
    capsys.readouterr()
    assert main(["suite", str(suite), "--report-only"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "more_lava" in err, err


def test_a_suite_named_like_an_existing_study_is_refused_before_writing(top, capsys):
    # Study `other` exists in the storage; a suite of that name would write into its folder.
    other = top / "store" / "other"
    prepare_folder(load_config(study_file(top, "other")), other, False, progress=lambda _: None)
    before = snapshot(other)
    suite = suite_file(top, "other", ["smoke.yaml"], top / "store")
    capsys.readouterr()
    for command in (["validate", str(suite)], ["suite", str(suite), "--report-only"]):
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert f"{other} is the folder of study 'other'" in err, err
    assert snapshot(other) == before


def test_a_study_named_like_an_existing_suite_is_refused(top, capsys):
    suite = suite_file(top, "suite_t", ["smoke.yaml"], top / "store")
    assert main(["suite", str(suite), "--report-only"]) == 0
    folder = top / "store" / "suite_t"
    before = snapshot(folder)
    config = study_file(top, "suite_t")
    data = yaml.safe_load(config.read_text())
    data["storage"] = str(top / "store")
    config.write_text(yaml.safe_dump(data))
    capsys.readouterr()
    for command in (["validate", str(config)], ["run", str(config), "--stages", "report"]):
        assert main(command) == 2, command
        err = capsys.readouterr().err
        assert f"{folder} is the folder of suite 'suite_t'" in err, err
    assert snapshot(folder) == before
    assert sorted(p.name for p in folder.parent.iterdir()) == ["smoke", "suite_t"]  # no lock left


def test_a_suite_whose_study_folder_is_another_suite_s_is_refused(top, capsys):
    first = suite_file(top, "smoke_suite", ["smoke.yaml"], top / "store")
    assert main(["suite", str(first), "--report-only"]) == 0
    # A second suite lists a study named like the first suite.
    study_file(top, "smoke_suite")
    second = suite_file(top, "suite_b", ["smoke_suite.yaml"], top / "store")
    capsys.readouterr()
    assert main(["suite", str(second), "--report-only"]) == 2
    err = capsys.readouterr().err
    assert f"{top / 'store' / 'smoke_suite'} is the folder of suite 'smoke_suite'" in err, err
