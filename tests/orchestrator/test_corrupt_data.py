"""`hilq report` and `hilq status` on corrupt or foreign study files: exit 2, file and reason.

The study folder is real (config, stage markers, Parquet shards as the stages write them) but
built without Ray or training, so these tests take seconds.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from core import help_data, results
from core.atomic import atomic_write
from core.hindsight import HELP_DTYPES
from orchestrator.cli import load_config, main
from orchestrator.paths import DONE_FILE, STAGES, StudyPaths
from orchestrator.study import prepare_folder

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ROOT / "tune_configs" / "smoke.yaml"
ARMS = ("random", "epinet")  # two of smoke.yaml's methods: a shard can move to the other's folder
SHARDS = ((0, 1), (2, 3))  # episode offsets from the config's first seed, two episodes each
LENGTH = 3


def key(arm: str, episode_id: int, seed: int, split: str) -> dict:
    """The columns that name an episode of arm `arm` (method = arm id, agent base, tau 0.5)."""
    return {
        "study": "smoke",
        "arm": arm,
        "method": arm,
        "agent": "base",
        "expert": "oracle",
        "split": split,
        "tau": 0.5,
        "episode_id": episode_id,
        "seed": seed,
    }


def step_rows(arm: str, episode_id: int, seed: int, split: str) -> list[dict]:
    """One complete episode of `LENGTH` steps that ends at the goal, queried at t = 1."""
    rows = []
    for t in range(LENGTH):
        last = t == LENGTH - 1
        rows.append(
            {
                **key(arm, episode_id, seed, split),
                "t": t,
                "score": 0.1 * t + 0.01 * episode_id,
                "queried": t == 1,
                "agent_action": t % 3,
                "oracle_action": (t + 1) % 3,
                "agent_action_optimal": t % 2 == 0,
                "agent_would_terminate": t == 1 and episode_id % 2 == 0,
                "executed_action": (t + 1) % 3 if t == 1 else t % 3,
                "expert_acting": t == 1,
                "answer_latency_s": None,
                "reward": 0.25 * (t + 1),
                "raw_reward": 1.0 if last else 0.0,
                "terminated": last,
                "truncated": False,
            }
        )
    return rows


def episode_row(arm: str, episode_id: int, seed: int, split: str) -> dict:
    """The episode row that `step_rows` implies."""
    return {
        **key(arm, episode_id, seed, split),
        "length": LENGTH,
        "return": 0.25 * LENGTH * (LENGTH + 1) / 2,
        "success": True,
        "n_queries": 1,
        "terminal_avoided": episode_id % 2 == 0,
        "termination": "goal",
    }


def write_split(data: Path, split: str, first_seed: int) -> None:
    """Steps and episodes shards of every arm, as the evaluation actors write them."""
    for arm in ARMS:
        for lo, hi in SHARDS:
            episodes = [(i, first_seed + i) for i in range(lo, hi + 1)]
            steps = [r for i, seed in episodes for r in step_rows(arm, i, seed, split)]
            name = results.shard_name(first_seed + lo, first_seed + hi)
            rows = [episode_row(arm, i, seed, split) for i, seed in episodes]
            for kind, table in (
                ("steps", pa.Table.from_pylist(steps, results.STEPS_SCHEMA)),
                ("episodes", pa.Table.from_pylist(rows, results.EPISODES_SCHEMA)),
            ):
                results.write_shard(data, kind, table, name)


def write_stage_tables(paths: StudyPaths) -> None:
    """The threshold grid and the learning curves, with the columns their stages write."""
    grid = pd.DataFrame(
        {
            "name": ["epinet", "epinet", "random"],
            "arm": ["epinet-grid00", "epinet-grid01", "random-check00"],
            "phase": ["grid", "grid", "check"],
            "tau": [0.01, 0.1, 0.5],
            "queries_per_episode": [0.5, 0.2, 0.3],
            "querying_accuracy": [0.9, 0.8, 0.5],
            "success_rate": [0.7, 0.6, 0.6],
            "terminal_avoidance": [0.1, 0.05, 0.0],
            "selected": [False, True, True],
        }
    )
    atomic_write(paths.threshold_grid, lambda f: grid.to_parquet(f, index=False))
    curves = pd.DataFrame(
        {
            "trial": ["base", "base"],
            "env_steps": [256.0, 512.0],
            "success_rate": [0.1, 0.2],
            "return_mean": [-0.5, -0.2],
        }
    )
    atomic_write(paths.learning_curves, lambda f: curves.to_parquet(f, index=False))


def snapshot(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` (relative path -> bytes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def build_healthy(root: Path, cfg=None) -> Path:
    """A study of `cfg` (smoke.yaml's by default) in `root` with every stage done, validation
    and test shards (of its test conditions too), and a good report."""
    cfg = cfg or load_config(SMOKE)
    prepare_folder(cfg, root, fresh=False, progress=lambda _: None)
    paths = StudyPaths(root)
    write_split(paths.validation_data, "validation", cfg.seeds.validation)
    for condition in [None, *cfg.evaluation.conditions]:
        write_split(paths.test_data, results.condition_split(condition), cfg.seeds.test)
    write_stage_tables(paths)
    for stage in STAGES:
        paths.mark_done(stage, {"wall_s": 1.0})
    with pytest.MonkeyPatch.context() as mp:
        # The exact ceiling is a value iteration of ~20 s, and no part of what is tested here.
        mp.setattr("envs.oracle.exact_success_rate", lambda **_: 0.96)
        assert main(["report", str(root)]) == 0
    return root


def damage_fixtures() -> tuple[Callable[..., Path], Callable[..., Path]]:
    """The fixtures of a module that damages a healthy study: `healthy` (built once a module)
    and `study` (a private copy of it, for one test to damage)."""

    @pytest.fixture(scope="module")
    def healthy(tmp_path_factory) -> Path:
        """A study with every stage done, validation and test shards, and a good report."""
        return build_healthy(tmp_path_factory.mktemp("store") / "smoke")

    @pytest.fixture
    def study(healthy, tmp_path, monkeypatch) -> Path:
        """A private copy of the healthy study, for one test to damage."""
        monkeypatch.setattr("envs.oracle.exact_success_rate", lambda **_: 0.96)
        root = tmp_path / "smoke"
        shutil.copytree(healthy, root)
        return root

    return healthy, study


healthy, study = damage_fixtures()


def test_the_healthy_study_reports_and_its_status_is_clean(study, capsys):
    paths = StudyPaths(study)
    names = {p.name for p in paths.report_md.parent.iterdir()}
    figures = {"uncertainty_histograms.png", "tau_sweep.png", "learning_curves.png"}
    tables = {"metrics.parquet", "pooled.parquet", "claims.parquet", "payoff.parquet"}
    assert {"report.md", *tables, DONE_FILE, *figures} == names
    assert "| Querying accuracy" in paths.report_md.read_text()
    before = snapshot(paths.report_md.parent)
    capsys.readouterr()
    assert main(["report", str(study)]) == 0
    # Regenerated into a sibling and swapped in: the same bytes, the report stage still done.
    assert snapshot(paths.report_md.parent) == before
    assert sorted(p.name for p in study.iterdir()) == ["config.json", *sorted(STAGES)]
    assert main(["status", str(study)]) == 0
    out = capsys.readouterr().out
    assert out.count(" done ") == len(STAGES)
    assert "evaluation shards written: 4 steps + 4 episodes: 8 valid, 0 corrupt" in out
    assert "validation shards written: 4 steps + 4 episodes: 8 valid, 0 corrupt" in out


def first_shard(root: Path, kind: str = "steps", arm: str = "epinet") -> Path:
    """The first test-split shard of one arm."""
    return results.list_shards(StudyPaths(root).test_data, kind, arm=arm)[0]


def truncate(root: Path) -> Path:
    path = first_shard(root)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return path


def empty_shard(root: Path) -> Path:
    path = first_shard(root, "episodes")
    path.write_bytes(b"")
    return path


def foreign_schema(root: Path) -> Path:
    # A valid Parquet file with HILQ's columns but none of its schema metadata.
    path = first_shard(root)
    pq.write_table(pq.ParquetFile(path).read().replace_schema_metadata(None), path)
    return path


def move_to_other_arm(root: Path) -> Path:
    source = first_shard(root, arm="random")
    target = source.parents[1].with_name("arm=epinet") / "split=test" / "seeds-9-9.parquet"
    source.rename(target)
    return target


def empty_marker(root: Path) -> Path:
    path = StudyPaths(root).stage("evaluate") / DONE_FILE
    path.write_bytes(b"")
    return path


def config_not_json(root: Path) -> Path:
    path = StudyPaths(root).config
    path.write_text('{"study": "smoke", "meth')
    return path


def config_not_a_study(root: Path) -> Path:
    path = StudyPaths(root).config
    path.write_text(json.dumps({"study": "smoke", "methods": []}))
    return path


CORRUPTIONS: dict[str, tuple[Callable[[Path], Path], str]] = {
    "truncated shard": (truncate, "unreadable Parquet"),
    "0-byte shard": (empty_shard, "unreadable Parquet"),
    "foreign schema": (foreign_schema, "foreign file"),
    "shard in another arm's folder": (move_to_other_arm, "written for partition"),
    "empty _DONE": (empty_marker, "corrupt marker"),
    "config.json not JSON": (config_not_json, "not JSON"),
    "config.json not a study config": (config_not_a_study, "not a valid study config"),
}


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_report_refuses_corrupt_data_and_keeps_the_previous_report(study, capsys, name):
    damage, reason = CORRUPTIONS[name]
    report = StudyPaths(study).report_md.parent
    before, entries = snapshot(report), sorted(p.name for p in study.iterdir())
    bad = damage(study)
    capsys.readouterr()
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and reason in err, err
    assert "Traceback" not in err
    assert snapshot(report) == before
    assert sorted(p.name for p in study.iterdir()) == entries  # no temporary folder left


@pytest.mark.parametrize("name", CORRUPTIONS)
def test_status_exits_2_and_names_the_corrupt_file(study, capsys, name):
    damage, reason = CORRUPTIONS[name]
    bad = damage(study)
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out, err = capsys.readouterr()
    assert str(bad) in out + err and reason in out + err, out + err
    assert "Traceback" not in err


def test_status_counts_good_and_bad_shards_and_does_not_call_a_bad_marker_done(study, capsys):
    paths = StudyPaths(study)
    val = results.list_shards(paths.validation_data, "steps", arm="random")[0]
    val.write_bytes(b"")
    zero, moved = empty_shard(study), move_to_other_arm(study)
    empty_marker(study)
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out = capsys.readouterr().out
    assert f"evaluate   corrupt marker: {paths.stage('evaluate') / DONE_FILE}" in out
    assert out.count(" done ") == len(STAGES) - 1  # evaluate is not called done
    assert "thresholds done     (1 s), but 1 corrupt shard(s)" in out
    assert "evaluation shards written: 4 steps + 4 episodes: 6 valid, 2 corrupt" in out
    assert "validation shards written: 4 steps + 4 episodes: 7 valid, 1 corrupt" in out
    for path in (val, zero, moved):
        assert f"    corrupt: {path}" in out


def test_status_validates_the_hindsight_help_shards(study, capsys):
    root = StudyPaths(study).help_data
    row = {k: np.zeros(1, dtype=v) for k, v in HELP_DTYPES.items()}
    row["help_termination"] = np.array(["goal"], dtype=object)
    good = help_data.write_shard(root, "base", "test", results.shard_name(0, 1), row)
    bad = help_data.write_shard(root, "base", "test", results.shard_name(2, 3), row)
    bad.write_bytes(b"not parquet")
    stray = root / "base"
    stray.mkdir()
    capsys.readouterr()
    assert main(["status", str(study)]) == 2
    out = capsys.readouterr().out
    assert "hindsight (help) shards written: 3 help: 1 valid, 2 corrupt" in out
    assert f"    corrupt: {bad}" in out and f"    corrupt: {stray}" in out
    assert str(good) not in out


def test_a_failure_while_writing_leaves_no_partial_report(study, capsys, monkeypatch):
    report = StudyPaths(study).report_md.parent
    before, entries = snapshot(report), sorted(p.name for p in study.iterdir())

    def broken(**_):
        raise RuntimeError("ceiling failed")

    # metrics.parquet and the claims tables are written by then: only the staging folder has them.
    monkeypatch.setattr("envs.oracle.exact_success_rate", broken)
    assert main(["report", str(study)]) == 1
    assert "ceiling failed" in capsys.readouterr().err
    assert snapshot(report) == before
    assert sorted(p.name for p in study.iterdir()) == entries
    shutil.rmtree(report)  # with no report before, a failure leaves none
    assert main(["report", str(study)]) == 1
    assert not report.exists()
    assert sorted(p.name for p in study.iterdir()) == [e for e in entries if e != "report"]


def test_a_folder_that_is_not_a_study_and_an_unfinished_evaluation_exit_2(study, capsys):
    (study / "config.json").unlink()
    for command in ("report", "status"):
        assert main([command, str(study)]) == 2
        assert "not a study folder (no config.json)" in capsys.readouterr().err
    prepare_folder(load_config(SMOKE), study, fresh=False, progress=lambda _: None)
    marker = StudyPaths(study).stage("evaluate") / DONE_FILE
    marker.unlink()
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert "evaluate stage is not done" in err and str(marker) in err and "Traceback" not in err


def test_rows_of_another_study_name_their_shard(study, capsys):
    path = first_shard(study, "episodes")
    table = pq.ParquetFile(path).read()
    foreign = table.set_column(
        table.schema.get_field_index("study"), "study", pa.array(["other"] * table.num_rows)
    )
    pq.write_table(foreign.replace_schema_metadata(table.schema.metadata), path)
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "rows of study ['other']" in err


@pytest.mark.parametrize("table", ["threshold_grid", "learning_curves"])
def test_a_corrupt_or_foreign_stage_table_is_named(study, capsys, table):
    path = getattr(StudyPaths(study), table)
    report = StudyPaths(study).report_md.parent
    before = snapshot(report)
    path.write_bytes(b"PAR1 not really")
    assert main(["report", str(study)]) == 2
    err = capsys.readouterr().err
    assert f"no report written: {path}: unreadable Parquet file" in err and "Traceback" not in err
    pd.DataFrame({"x": [1]}).to_parquet(path)
    assert main(["report", str(study)]) == 2
    assert f"{path}: foreign file (missing column(s)" in capsys.readouterr().err
    assert snapshot(report) == before
