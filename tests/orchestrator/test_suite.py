"""Suites (`hilq suite`): a set of studies (environments x shifts) run in order, and one report of
the paper's claims by study and condition, each cell the study's own report's."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
import yaml

from core.claims import CLAIM_COLUMNS
from orchestrator import suite as suite_mod
from orchestrator.cli import ConfigError, load_suite
from tests.orchestrator.helpers import hilq

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ROOT / "tune_configs"
SUITES = CONFIGS / "suites"


def write_suite(folder: Path, studies: list[str], name: str = "suite_t", **extra) -> Path:
    """A suite file in `folder` listing `studies` (paths relative to it)."""
    path = folder / f"{name}.yaml"
    data = {"suite": name, "storage": str(folder / "results"), "studies": studies, **extra}
    path.write_text(yaml.safe_dump(data))
    return path


def renamed(folder: Path, source: Path, study: str, file: str | None = None) -> str:
    """A copy of study config `source` in `folder` under another study name; its file name."""
    data = yaml.safe_load(source.read_text())
    data["study"] = study
    name = file or f"{study}.yaml"
    (folder / name).write_text(yaml.safe_dump(data))
    return name


def test_the_local_suite_lists_its_studies_relative_to_its_own_folder():
    suite = load_suite(SUITES / "local.yaml")
    assert [s.study for s in suite.studies] == [
        "local_shift", "local_lavagap", "local_dynamic_obstacles",
    ]  # fmt: skip
    assert [f.resolve() for f in suite.files] == [
        CONFIGS / f"{s.study}.yaml" for s in suite.studies
    ]
    envs = [s.train.env for s in suite.studies]
    assert len(set(envs)) == 3 and all(s.evaluation.conditions for s in suite.studies)


@pytest.mark.parametrize(
    ("name", "env", "steps"),
    [
        ("local_lavagap", "HILQ/MiniGrid-LavaGapS5-v0", 120_000),
        ("local_dynamic_obstacles", "HILQ/MiniGrid-Dynamic-Obstacles-5x5-v0", 60_000),
    ],
)
def test_the_local_env_studies_are_local_yaml_on_another_env_budget_and_shifts(name, env, steps):
    from orchestrator.cli import load_config
    from orchestrator.study import identity

    local, other = (identity(load_config(CONFIGS / f"{n}.yaml")) for n in ("local", name))
    assert (other["train"].pop("env"), other["train"].pop("env_steps")) == (env, steps)
    assert len(other["evaluation"].pop("conditions")) == 1
    # Sized for episodes 3-5x longer than HazardGrid's, and a rule that always picks a tau.
    assert (other["evaluation"].pop("episodes"), other["thresholds"].pop("episodes")) == (500, 100)
    assert (other["thresholds"].pop("rule"), other["thresholds"].pop("target_queries")) == (
        "budget", 0.3,
    )  # fmt: skip
    for key in ("env", "env_steps"):
        local["train"].pop(key)
    for section, key in (
        ("evaluation", "conditions"), ("evaluation", "episodes"), ("thresholds", "episodes"),
        ("thresholds", "rule"), ("thresholds", "target_queries"),
    ):  # fmt: skip
        local[section].pop(key)
    assert (local.pop("study"), other.pop("study")) == ("local", name)
    assert local == other


def test_hilq_validate_checks_a_suite_and_its_studies():
    run = hilq("validate", str(SUITES / "local.yaml"))
    assert run.returncode == 0, run.stderr
    assert "valid (suite 'suite_local', studies ['local_shift', 'local_lavagap'" in run.stdout


def test_the_cluster_suite_lists_cluster_scale_studies_of_every_environment():
    suite = load_suite(SUITES / "cluster.yaml")
    local = load_suite(SUITES / "local.yaml")
    assert {s.train.env for s in suite.studies} == {s.train.env for s in local.studies}
    for cfg, small in zip(suite.studies, local.studies, strict=True):
        assert small.evaluation.conditions.items() <= cfg.evaluation.conditions.items()
        assert cfg.replicates.count >= 6 and cfg.train.members >= 5  # the paper's scale
        assert cfg.evaluation.episodes >= 1000 and cfg.thresholds.episodes >= 500


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda d: write_suite(d, ["a.yaml", "a.yaml"]), "studies listed more than once"),
        (lambda d: write_suite(d, ["a.yaml", "b.yaml"]), "studies named alike"),
        (lambda d: write_suite(d, ["a.yaml"], name="sa"), "also a study's name"),
        (lambda d: write_suite(d, ["missing.yaml"]), "missing.yaml: no such config file"),
        (lambda d: write_suite(d, []), "studies"),
        (lambda d: write_suite(d, ["a.yaml"], seeds=[1]), "seeds"),
    ],
)
def test_a_bad_suite_is_refused_naming_the_file(tmp_path, make, fragment):
    smoke = CONFIGS / "smoke.yaml"
    renamed(tmp_path, smoke, "sa", "a.yaml")
    renamed(tmp_path, smoke, "sa", "b.yaml")  # another file, the same study name
    path = make(tmp_path)
    with pytest.raises(ConfigError, match=fragment):
        load_suite(path)
    run = hilq("suite", str(path), "--report-only")
    assert run.returncode == 2, run.stdout + run.stderr
    assert "invalid config" in run.stderr and str(path.name) in run.stderr


def test_a_suite_of_studies_not_run_reports_nothing_and_says_why(tmp_path):
    path = write_suite(tmp_path, [renamed(tmp_path, CONFIGS / "smoke.yaml", "sa")])
    run = hilq("suite", str(path), "--report-only")
    assert run.returncode == 2
    assert "is not a study folder" in run.stderr
    assert not (tmp_path / "results" / "suite_t" / "report.md").exists()


def test_a_claim_s_tally_counts_each_verdict():
    assert suite_mod.tally(["supported", "refuted", "refuted", "inconclusive"]) == (
        "1 supported, 2 refuted, 0 equivalent, 1 inconclusive"
    )
    assert suite_mod.tally([]) == "0 supported, 0 refuted, 0 equivalent, 0 inconclusive"


def tiny_study(folder: Path, study: str, env: str, shift: dict, unregularized: int) -> str:
    """smoke.yaml cut to the paper's four methods and two replicates, on `env`, tested also
    under `shift`; its file name in `folder`."""
    data = yaml.safe_load((CONFIGS / "smoke.yaml").read_text())
    for section in ("epinet_ref", "risk", "help", "hindsight"):
        data.pop(section)
    data.update(study=study, methods=["random", "ensemble", "epinet", "entropy"])
    data["seeds"].pop("risk_data")
    data["train"].update(env=env, unregularized=unregularized)
    data["thresholds"]["grids"] = {"ensemble": "auto", "epinet": "auto", "entropy": "auto"}
    data["evaluation"] = {
        "episodes": 20,
        "shard_episodes": 10,
        "batch_size": 10,
        "conditions": shift,
    }
    (folder / f"{study}.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return f"{study}.yaml"


@pytest.mark.study
@pytest.mark.timeout(1800)  # two whole studies, run twice (the second time: reports only)
def test_a_suite_runs_its_studies_and_reports_each_study_s_claims(tmp_path):
    # Two tiny studies, HazardGrid under more lava and LavaGap S5 -> S7 (this one without an
    # unregularised agent: Table 2's claims are n/a in its columns).
    more_lava = {"more_lava": {"env_kwargs": {"n_lava": 4}}}
    s7 = {"s7": {"env": "HILQ/MiniGrid-LavaGapS7-v0"}}
    studies = [
        tiny_study(tmp_path, "sa", "HILQ/HazardGrid-7x7-v0", more_lava, 1),
        tiny_study(tmp_path, "sb", "HILQ/MiniGrid-LavaGapS5-v0", s7, 0),
    ]
    path = write_suite(tmp_path, studies)
    run = hilq("suite", str(path), timeout=1200)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "suite suite_t: study 1/2: sa" in run.stdout and "study 2/2: sb" in run.stdout
    storage = tmp_path / "results"
    folder = storage / "suite_t"
    table = pd.read_parquet(folder / suite_mod.FILE)
    assert list(table.columns) == ["study", "env", "condition", *CLAIM_COLUMNS]
    for study, conditions in (("sa", {"train", "more_lava"}), ("sb", {"train", "s7"})):
        own = pd.read_parquet(storage / study / "report" / suite_mod.FILE)
        mine = table[table.study == study].drop(columns=["study", "env"]).reset_index(drop=True)
        pd.testing.assert_frame_equal(mine, own)
        assert set(mine.condition) == conditions
    assert set(table.loc[table.study == "sb", "env"]) == {"HILQ/MiniGrid-LavaGapS5-v0"}
    text = (folder / "report.md").read_text()
    head = next(line for line in text.splitlines() if line.startswith("| Claim of the paper"))
    columns = ["sa/train", "sa/more_lava", "sb/train", "sb/s7"]
    assert [c.strip(" `") for c in head.split("|")[3:-2]] == columns
    hurt = "Table 2: oracle queries hurt the unregularised agent"
    assert set(table.loc[table.claim == hurt, "study"]) == {"sa"}  # sb has no such agent
    row = next(line for line in text.splitlines() if line.startswith(f"| {hurt} |"))
    assert row.count("n/a") == 2  # sb's two columns
    for claim, group in table.groupby("claim"):
        row = next(line for line in text.splitlines() if line.startswith(f"| {claim} |"))
        assert row.rstrip(" |").endswith(suite_mod.tally(list(group.verdict)))
    assert "`HILQ/MiniGrid-LavaGapS7-v0`" in text
    saved = json.loads((folder / "suite.json").read_text())
    assert saved["studies"] == {s: str(storage / s) for s in ("sa", "sb")}
    # Resuming runs nothing but the reports; --report-only writes the same table.
    again = hilq("suite", str(path), timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("stage train: already done, skipped") == 2
    pd.testing.assert_frame_equal(pd.read_parquet(folder / suite_mod.FILE), table)
    only = hilq("suite", str(path), "--report-only", timeout=600)
    assert only.returncode == 0 and "stage" not in only.stdout, only.stdout
    pd.testing.assert_frame_equal(pd.read_parquet(folder / suite_mod.FILE), table)
