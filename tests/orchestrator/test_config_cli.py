"""Configs and CLI: shipped YAMLs validate; bad configs exit 2, name the field, touch nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import load_config, main
from orchestrator.config import StudyConfig

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "tune_configs").glob("*.yaml"))


def test_the_shipped_configs_exist_and_validate():
    names = {p.stem for p in CONFIGS}
    assert {"paper", "local", "smoke", "cluster"} <= names
    for path in CONFIGS:
        assert isinstance(load_config(path), StudyConfig)


def test_paper_config_has_the_papers_values():
    cfg = load_config(ROOT / "tune_configs" / "paper.yaml")
    assert cfg.train.members == 5 and cfg.train.env_steps == 300_000
    assert (cfg.epinet.data_steps, cfg.epinet.epochs, cfg.epinet.batch_size) == (50_000, 100, 256)
    assert cfg.epinet.learning_rate == 1e-3 and cfg.evaluation.episodes == 1000
    assert 0.49 in cfg.thresholds.grids["ensemble"] and 0.23 in cfg.thresholds.grids["epinet"]
    assert cfg.thresholds.query_band == (0.2, 0.4) and cfg.train.gru_reset_prob == 0.05
    assert cfg.train.random_start_dir_prob == 0.1


def write(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    data["storage"] = str(tmp_path / "store")
    mutate(data)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda d: d.update(colour="blue"), "colour"),
        (lambda d: d["train"].update(members="five"), "train.members"),
        (lambda d: d["train"].update(env_steps=-10), "train.env_steps"),
        (lambda d: d["thresholds"]["grids"].update(epinet=[]), "grids"),
        (lambda d: d.update(methods=["random", "mc_dropout"]), "methods"),
        (lambda d: d["train"]["ppo"].update(lr="fast"), "train.ppo.lr"),
        (lambda d: d["seeds"].update(test=500_005), "overlap"),
        (lambda d: d["thresholds"]["grids"].update(epinet=[0.1, float("inf")]), "non-finite"),
        (lambda d: d.update(estimators={"epinet": {"n_index_sample": 3}}), "n_index_sample"),
    ],
)
def test_bad_configs_exit_2_name_the_field_and_create_nothing(tmp_path, capsys, mutate, field):
    path = write(tmp_path, mutate)
    for argv in (["validate", str(path)], ["run", str(path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert str(path) in err and field in err
    assert not (tmp_path / "store").exists()


def test_unreadable_yaml_and_missing_files_exit_2(tmp_path, capsys):
    bad = tmp_path / "broken.yaml"
    bad.write_text("study: [unclosed\n")
    assert main(["validate", str(bad)]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    assert main(["validate", str(tmp_path / "none.yaml")]) == 2
    assert main(["status", str(tmp_path)]) == 2  # not a study folder


def test_explain_describes_every_field(capsys):
    assert main(["validate", str(ROOT / "tune_configs" / "local.yaml"), "--explain"]) == 0
    out = capsys.readouterr().out
    for key in ("train.ppo.lr", "thresholds.rule", "evaluation.handover_steps", "seeds.test"):
        assert key in out
    assert all(
        "#" in line or line.endswith(("stage", "ranges", "hyperparameters")) or ":" in line
        for line in out.splitlines()[1:]
    )


def test_python_dash_m_orchestrator_is_the_cli():
    out = subprocess.run(
        [sys.executable, "-m", "orchestrator", "--help"], capture_output=True, text=True, check=True
    )
    for command in ("run", "validate", "report", "status", "demo"):
        assert command in out.stdout


def test_demo_runs_the_oracle(capsys):
    assert main(["demo", "--episodes", "20", "--show", "0"]) == 0
    out = capsys.readouterr().out
    assert "20 episodes" in out and "exact success ceiling" in out


def test_cluster_manifests_agree_with_the_pins():
    text = (ROOT / "pyproject.toml").read_text()
    assert '"ray[tune,rllib]==2.61.*"' in text
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert "FROM rayproject/ray:2.61.0-py311-cpu" in dockerfile
    assert "requirements.lock" in dockerfile
    job = yaml.safe_load((ROOT / "docker" / "kuberay-rayjob.yaml").read_text())
    assert job["kind"] == "RayJob" and job["spec"]["rayClusterSpec"]["rayVersion"] == "2.61.0"
    entry = job["spec"]["entrypoint"].split()
    assert entry[:3] == ["hilq", "run", "tune_configs/cluster.yaml"]
    assert "--address" in entry and entry[entry.index("--address") + 1] == "auto"
    load_config(ROOT / entry[2])  # the entrypoint's config is real and valid
    with pytest.raises(SystemExit) as exit_info:
        main([*entry[1:], "--help"])
    assert exit_info.value.code == 0  # and its arguments parse
    launcher = yaml.safe_load((ROOT / "docker" / "ray-cluster.yaml").read_text())
    assert (
        launcher["docker"]["image"]
        and launcher["head_node_type"] in launcher["available_node_types"]
    )
    lock = (ROOT / "requirements.lock").read_text()
    assert "ray==2.61.0" in lock and "torch==2.13.0" in lock
