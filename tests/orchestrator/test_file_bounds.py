"""Every YAML and JSON file `hilq` reads has a bound (its size, then its values), checked before
it is parsed: an oversized file is refused in seconds with exit 2, naming the file and the bound.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import MAX_YAML_EXPANDED, MAX_YAML_NODES, main
from orchestrator.files import MAX_CONFIG_BYTES, MAX_RECORD_BYTES, MAX_SAVED_CONFIG_BYTES
from orchestrator.paths import DONE_FILE, StudyPaths
from tests.orchestrator.test_corrupt_data import build_healthy

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "tune_configs" / "smoke.yaml"


def refused(capsys, *argv: str) -> str:
    """Run `hilq ARGV` in this process; assert exit 2 without a traceback; its stderr."""
    capsys.readouterr()
    assert main(list(argv)) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def test_a_suite_file_of_megabytes_is_refused_by_its_size(tmp_path, capsys):
    # 200_000 studies, 2.8 MiB: refused by its size, not after minutes of parsing.
    path = tmp_path / "big.yaml"
    lines = "".join(f"- s{i}.yaml\n" for i in range(200_000))
    path.write_text(f"suite: s\nstorage: {tmp_path}\nstudies:\n{lines}")
    err = refused(capsys, "validate", str(path))
    assert f"{path}: 2.8 MiB, over the 1 MiB bound for a config file" in err, err
    assert refused(capsys, "suite", str(path), "--report-only") == err


def test_a_long_list_in_a_small_file_is_refused_by_its_values(tmp_path, capsys):
    path = tmp_path / "long.yaml"
    entries = ",".join("a" for _ in range(MAX_YAML_NODES + 10))  # 100 KiB of one flow list
    path.write_text(f"suite: s\nstudies: [{entries}]\n")
    assert path.stat().st_size < MAX_CONFIG_BYTES
    err = refused(capsys, "validate", str(path))
    assert f"{path}: more than {MAX_YAML_NODES:_} values, the bound for a config" in err, err


def test_aliases_that_expand_past_the_bound_are_refused(tmp_path, capsys):
    # "A billion laughs": ten lines of anchors stand for 10^8 values.
    lines = ["suite: s", 'l0: &l0 ["x", "x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for k in range(1, 8):
        lines.append(f"l{k}: &l{k} [{', '.join([f'*l{k - 1}'] * 10)}]")
    lines.append("studies: [*l7]")
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    err = refused(capsys, "validate", str(path))
    assert f"{path}: more than {MAX_YAML_EXPANDED:_} values once its aliases expand" in err, err


def test_a_study_config_over_the_bound_is_refused_and_one_under_it_is_valid(tmp_path, capsys):
    text = SMOKE.read_text()
    path = tmp_path / "smoke.yaml"
    path.write_text(text + "# padding\n" * ((MAX_CONFIG_BYTES - len(text)) // 10))
    assert main(["validate", str(path)]) == 0  # just under the bound
    path.write_text(text + "#" * MAX_CONFIG_BYTES)
    err = refused(capsys, "validate", str(path))
    size = path.stat().st_size
    assert f"{path}: {size:,} bytes, over the 1 MiB bound for a config file" in err, err
    refused(capsys, "run", str(path))


@pytest.fixture(scope="module")
def healthy(tmp_path_factory) -> Path:
    return build_healthy(tmp_path_factory.mktemp("store") / "smoke")


@pytest.fixture
def study(healthy, tmp_path) -> Path:
    root = tmp_path / "smoke"
    shutil.copytree(healthy, root)
    return root


def test_a_study_s_config_json_over_the_bound_is_refused(study, capsys):
    path = StudyPaths(study).config
    data = json.loads(path.read_text())
    path.write_text(json.dumps(data) + " " * MAX_SAVED_CONFIG_BYTES)  # still valid JSON
    size = path.stat().st_size
    for command in ("status", "report"):
        err = refused(capsys, command, str(study))
        assert f"{path}: {size:,} bytes, over the 16 MiB bound for a saved study config" in err


def test_a_stage_marker_over_the_bound_is_named_by_status(study, capsys):
    marker = StudyPaths(study).stage("hindsight") / DONE_FILE
    marker.write_text(json.dumps({"wall_s": 1.0, "log": "x" * MAX_RECORD_BYTES}))
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out = capsys.readouterr().out
    size = marker.stat().st_size
    assert f"hindsight  corrupt marker: {marker}: {size:,} bytes, over the 16 MiB bound" in out, out


def test_the_shipped_configs_are_well_within_the_bounds():
    from orchestrator.cli import _expanded_size

    for path in [*ROOT.glob("tune_configs/*.yaml"), *ROOT.glob("tune_configs/suites/*.yaml")]:
        assert path.stat().st_size < MAX_CONFIG_BYTES // 20, path
        assert _expanded_size(yaml.compose(path.read_text()), {}) < MAX_YAML_NODES // 20, path
