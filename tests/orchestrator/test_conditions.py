"""Tests under shift: `evaluation.conditions` (named test envs other than training's), their
splits, what a change of them reruns, and the report's claims by condition recomputed from the
rows (on a copy of the session's smoke study, a `study` test)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from core import results
from envs.spec import EnvSpec
from orchestrator.config import StudyConfig
from orchestrator.evaluation import Artifacts, EvalWorker
from orchestrator.paths import StudyError, StudyPaths
from orchestrator.study import check_folder
from tests.orchestrator.helpers import copy_study, hilq, smoke_variant

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = ("local.yaml", "local_shift.yaml")
MORE_LAVA = {"env_kwargs": {"n_lava": 4}}
BASE = {  # the fewest sections a config needs: two methods, neither fitted
    "study": "c",
    "methods": ["random", "entropy"],
    "thresholds": {"grids": {"entropy": "auto"}, "random_matches": "entropy"},
}


def config(**conditions) -> StudyConfig:
    """A default-sized config with these test conditions."""
    return StudyConfig(**BASE, evaluation={"conditions": conditions})


def test_a_condition_is_training_s_env_with_its_kwargs_over_them_or_another_id():
    cfg = StudyConfig(
        **BASE,
        train={"env_kwargs": {"n_balls": 0}},
        evaluation={
            "conditions": {
                "more_lava": MORE_LAVA,
                "lava_gap": {"env": "HILQ/MiniGrid-LavaGapS7-v0"},
            }
        },
    )
    assert cfg.condition_spec("more_lava") == EnvSpec.of({"n_balls": 0, "n_lava": 4})
    # Another id starts from that id's own kwargs: training's need not apply to it.
    assert cfg.condition_spec("lava_gap") == EnvSpec.of({}, env_id="HILQ/MiniGrid-LavaGapS7-v0")


@pytest.mark.parametrize(
    ("conditions", "fragment"),
    [
        ({"same": {}}, "is the training env itself"),
        ({"wide": {"env_kwargs": {"agent_view_size": 7}}}, "is not the agents'"),
        ({"balls": {"env_kwargs": {"n_balls": 2}}}, "does not build"),
        ({"Bad": MORE_LAVA}, "must be 1-24 lower-case"),
        ({"x": {"env": "HILQ/NoSuchEnv-v0"}}, "HILQ/NoSuchEnv-v0"),
        ({"x": {"env_kwargs": {"random_start_dir_prob": 0.5}}}, "training's regularisation"),
        ({"x": {"env_kwargs": {"n_lava": 4}, "seeds": 1}}, "Extra inputs are not permitted"),
    ],
)
def test_bad_conditions_are_refused_with_a_reason(conditions, fragment):
    with pytest.raises(ValueError, match=fragment):
        config(**conditions)


def test_the_cli_refuses_a_bad_condition_before_anything_runs(tmp_path, capsys):
    from orchestrator.cli import main

    def mutate(data):
        data["evaluation"]["conditions"] = {"wide": {"env_kwargs": {"agent_view_size": 7}}}

    path = smoke_variant(tmp_path, mutate)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert "evaluation.conditions.wide" in err and "Traceback" not in err
    assert not (tmp_path / "store").exists()


LAVA_GAP = {"env": "HILQ/MiniGrid-LavaGapS7-v0"}
SIX = "HILQ/MiniGrid-Dynamic-Obstacles-6x6-v0"


@pytest.mark.parametrize(
    ("conditions", "fragment"),
    [
        # the report's column of training's own env, and the splits' names
        ({"train": LAVA_GAP}, r"condition names \['train'\] are reserved"),
        ({"test": LAVA_GAP}, r"\['test'\] are reserved"),
        ({"validation": MORE_LAVA, "console": MORE_LAVA}, "are reserved"),
        # names that would break a split (`test@<name>`) or a folder (`conditions/<name>/`)
        ({"": MORE_LAVA}, "must be 1-24 lower-case"),
        ({"a/b": MORE_LAVA}, "must be 1-24 lower-case"),
        ({"a@b": MORE_LAVA}, "must be 1-24 lower-case"),
        ({"a=b": MORE_LAVA}, "must be 1-24 lower-case"),
        ({"..": MORE_LAVA}, "must be 1-24 lower-case"),
        # training's defaults spelt out: the same env, no shift
        ({"two": {"env_kwargs": {"n_lava": 2}}}, "is the training env itself"),
        ({"same": {"env": "HILQ/HazardGrid-7x7-v0", "env_kwargs": {"n_balls": 1}}}, "itself"),
        # kwargs the env would not honour, with the kwarg and what is allowed
        ({"x": {"env_kwargs": {"n_lava": "four"}}}, r"n_lava must be an integer in 0\.\.9"),
        ({"x": {"env": SIX, "env_kwargs": {"n_obstacles": -3}}}, r"n_obstacles must be in 0\.\.4"),
        ({"x": {"env": SIX, "env_kwargs": {"n_obstacles": 10**6}}}, "got 1000000"),
    ],
)
def test_conditions_that_are_no_shift_or_shadow_a_name_are_refused(conditions, fragment):
    with pytest.raises(ValueError, match=fragment):
        config(**conditions)


def test_another_id_with_training_s_settings_is_no_shift():
    with pytest.raises(ValueError, match="is the training env itself"):
        StudyConfig(
            **BASE,
            train={"env_kwargs": {"n_balls": 0}},
            evaluation={"conditions": {"no_ball": {"env": "HILQ/HazardGrid-7x7-NoBall-v0"}}},
        )
    # a real shift of the same env validates
    assert config(more_lava=MORE_LAVA, lava_gap=LAVA_GAP).evaluation.conditions


@pytest.mark.parametrize(
    ("conditions", "fragment"),
    [
        ({"train": LAVA_GAP}, "reserved"),
        ({"two": {"env_kwargs": {"n_lava": 2}}}, "is the training env itself"),
    ],
)
def test_the_cli_refuses_a_condition_named_train_or_equal_to_training(
    tmp_path, capsys, conditions, fragment
):
    from orchestrator.cli import main

    def mutate(data):
        data["evaluation"]["conditions"] = conditions

    path = smoke_variant(tmp_path, mutate)
    for command in ("validate", "run"):
        assert main([command, str(path)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and "evaluation.conditions" in err and fragment in err, err
        assert "Traceback" not in err
    assert not (tmp_path / "store").exists()


def test_condition_splits_are_named_and_checked():
    assert results.condition_split(None) == "test"
    assert results.condition_split("more_lava") == "test@more_lava"
    assert results.is_split("test@more_lava") and results.is_split("console")
    for bad in ("test@", "test@Bad", "validation@x", "train", "test@a/b"):
        assert not results.is_split(bad), bad
    with pytest.raises(results.ResultsError, match="lower-case"):
        results.condition_split("Bad")


def test_a_shard_of_a_condition_split_round_trips_and_a_bad_split_is_refused(tmp_path):
    rows = {
        "study": ["s"] * 2, "arm": ["agent"] * 2, "method": ["none"] * 2, "agent": ["base"] * 2,
        "expert": ["oracle"] * 2, "split": ["test@more_lava"] * 2, "tau": [np.inf] * 2,
        "episode_id": [0, 1], "seed": [5, 6], "length": [3, 4], "return": [1.0, -1.0],
        "success": [True, False], "n_queries": [0, 0], "terminal_avoided": [False, False],
        "termination": ["goal", "lava"],
    }  # fmt: skip
    results.write_shard(tmp_path, "episodes", rows, "seeds-5-6")
    back = results.read_dataset(tmp_path, "episodes", split="test@more_lava")
    assert back.column("split").to_pylist() == ["test@more_lava"] * 2
    assert results.read_dataset(tmp_path, "episodes", split="test").num_rows == 0
    with pytest.raises(results.ResultsError, match="split"):
        results.write_shard(tmp_path, "episodes", {**rows, "split": ["test@Bad"] * 2}, "x")


def test_a_worker_plays_each_split_in_its_own_env(tmp_path):
    spec = EnvSpec.of({"n_lava": 4})
    worker = EvalWorker(Artifacts(agents={}), config().evaluation.loop(), EnvSpec(), "s",
                        str(tmp_path), {"test@more_lava": spec})  # fmt: skip
    assert worker.env_of("test@more_lava") == spec
    assert worker.env_of("test") == EnvSpec() and worker.env_of("validation") == EnvSpec()


def test_a_change_of_conditions_reruns_the_evaluation_not_the_thresholds(tmp_path):
    saved = config().model_dump(mode="json")
    saved["evaluation"].pop("conditions")  # a study saved before conditions existed
    StudyPaths(tmp_path).config.parent.mkdir(parents=True, exist_ok=True)
    StudyPaths(tmp_path).config.write_text(json.dumps(saved))
    check_folder(config(), tmp_path, fresh=False, rerun_from=None)  # no refusal
    with pytest.raises(StudyError, match="--rerun-from evaluate"):
        check_folder(config(more_lava=MORE_LAVA), tmp_path, fresh=False, rerun_from=None)


def test_the_claims_by_condition_are_recomputed_from_each_condition_s_rows(smoke_study, tmp_path):
    # The smoke study's agents, fits and taus, tested again in training's env and under a
    # shift: the table's rows for `train` are the claims section's, a condition's are its own
    # report's, and those rest on its own rows (an independent recomputation of the pooled
    # values and intervals, as for the main report).
    from tests.orchestrator.recompute_intervals import compare

    root = copy_study(smoke_study, tmp_path, stages=("train", "fit", "thresholds"))
    cfg = json.loads((root / "config.json").read_text())
    cfg["evaluation"]["conditions"] = {"more_lava": MORE_LAVA}
    cfg.pop("storage")
    path = tmp_path / "shifted.json"
    path.write_text(json.dumps(cfg))
    # A change of conditions reruns the evaluation on (the thresholds stay, as chosen).
    run = hilq("run", str(path), "--storage", str(tmp_path), "--rerun-from", "evaluate")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "stage thresholds: already done, skipped" in run.stdout
    report = root / "report"
    table = pd.read_parquet(report / "claims_by_condition.parquet")
    assert set(table["condition"]) == {"train", "more_lava"}
    for condition, folder in (
        ("train", report),
        ("more_lava", report / "conditions" / "more_lava"),
    ):
        own = pd.read_parquet(folder / "claims.parquet")
        mine = table[table.condition == condition].drop(columns="condition")
        pd.testing.assert_frame_equal(mine.reset_index(drop=True), own)
    shifted = compare(root, n_resamples=2000, condition="more_lava")
    assert len(shifted) >= 10
    np.testing.assert_allclose(shifted["value"], shifted["recomputed"], rtol=1e-9, atol=1e-12)
    same = shifted[~shifted.clipped & ~shifted.replicates_agree]
    assert same.same_method_ratio.median() == pytest.approx(1.0, abs=0.1), same
    # The shift is visible in the rows: the agent alone ends in lava more often.
    eps = results.read_dataset(root / "evaluate", "episodes", arm="agent").to_pandas()
    lava = eps.assign(lava=eps.termination == "lava").groupby("split")["lava"].mean()
    assert lava["test@more_lava"] > lava["test"]
    text = (report / "report.md").read_text()
    assert text.index("## The paper's claims by test condition") < text.index(
        "## The paper's claims\n"
    )


def test_local_shift_is_local_with_test_conditions_only():
    # Its header says a local study's train/, fit/ and thresholds/ can be copied in.
    from orchestrator.cli import load_config
    from orchestrator.study import identity

    local, shifted = (identity(load_config(ROOT / "tune_configs" / f)) for f in CONFIGS)
    assert shifted["evaluation"].pop("conditions") == {
        "more_lava": {"env": None, "env_kwargs": {"n_lava": 4}},
        "larger_room": {"env": None, "env_kwargs": {"size": 9}},
    }
    local["evaluation"].pop("conditions")
    assert (local.pop("study"), shifted.pop("study")) == ("local", "local_shift")
    assert local == shifted
