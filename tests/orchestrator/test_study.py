"""End to end: a smoke study through the real CLI (real Ray, RLlib, Tune, JAX, Parquet)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import pytest
import yaml

from core import metrics, results
from orchestrator.paths import STAGES, StudyPaths
from tests.orchestrator.helpers import copy_study, hilq, paper_methods_smoke, start_hilq

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def smoke(smoke_run):
    """The shipped smoke config's study (run once per session) and its `hilq run` output."""
    return smoke_run


def test_every_stage_ran_and_wrote_its_outputs(smoke):
    root, run = smoke
    for stage in STAGES:
        assert (root / stage / "_DONE").exists(), stage
        assert f"stage {stage}: done in" in run.stdout
    assert json.loads((root / "config.json").read_text())["study"] == "smoke"
    ckpts = json.loads((root / "train" / "checkpoints.json").read_text())
    assert set(ckpts) == {"base", "member_0", "member_1", "base_unregularized"}
    assert (root / "train" / "learning_curves.parquet").exists()
    assert (root / "fit" / "base.npz").exists()
    assert (root / "fit" / "base_unregularized.npz").exists()
    assert (root / "fit" / "member_0.npz").exists()  # replicate 1's acting agent
    assert not (root / "epinet").exists()  # the stage's old folder name: only old studies
    grid = pd.read_parquet(root / "thresholds" / "thresholds.parquet")
    assert set(grid["method"]) >= {"ensemble", "epinet", "entropy", "random"}
    assert grid["selected"].sum() >= 4
    for name in (
        "report.md",
        "metrics.parquet",
        "pooled.parquet",
        "claims.parquet",
        "uncertainty_histograms.png",
        "tau_sweep.png",
        "learning_curves.png",
    ):
        assert (root / "report" / name).stat().st_size > 0, name
    assert "episodes/s" in run.stdout  # evaluation progress is visible


def test_test_and_validation_rows_are_complete_and_disjoint(smoke):
    root, _ = smoke
    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    test = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    val = results.read_dataset(root / "thresholds" / "data", "episodes").to_pandas()
    n = cfg["evaluation"]["episodes"]
    for _arm, eps in test.groupby("arm"):
        assert sorted(eps["episode_id"]) == list(range(n))
    assert set(test["seed"]).isdisjoint(set(val["seed"]))
    steps = results.read_dataset(root / "evaluate", "steps", split="test")
    results.check_episodes_match_steps(steps, results.read_dataset(root / "evaluate", "episodes"))


def test_report_numbers_equal_metrics_on_the_datasets(smoke):
    root, _ = smoke
    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    summary = metrics.summary_table(steps, episodes, n_resamples=cfg["report"]["bootstrap"], seed=0)
    saved = pd.read_parquet(root / "report" / "metrics.parquet")
    pd.testing.assert_frame_equal(saved.drop(columns=["name", "replicate"]), summary)
    # Replicate 1's arms are `<name>.r1`; metrics.parquet names both parts.
    r1 = saved[saved.arm.str.endswith(".r1")]
    assert len(r1) and (r1.replicate == 1).all() and (r1.arm == r1.name + ".r1").all()
    assert (saved[saved.arm == saved.name].replicate == 0).all()
    text = (root / "report" / "report.md").read_text()
    table1 = text.split("## Table 1: ")[1].split("## Table 2")[0]
    for method in cfg["methods"]:
        for metric in (
            "querying_accuracy",
            "terminal_avoidance",
            "success_rate",
            "queries_per_episode",
        ):
            row = summary[(summary.arm == method) & (summary.metric == metric)].iloc[0]
            assert metrics.format_value(metric, row.value) in table1, (method, metric)
    agent = summary[(summary.arm == "agent") & (summary.metric == "success_rate")].iloc[0]
    assert re.search(
        rf"Agent alone \| {re.escape(metrics.format_value('success_rate', agent.value))}", text
    )


def test_a_study_folder_moved_elsewhere_still_resumes_and_reports(smoke, tmp_path):
    import shutil

    root, _ = smoke
    moved = tmp_path / "elsewhere" / "smoke"
    shutil.copytree(root, moved, symlinks=True)
    ckpts = json.loads((moved / "train" / "checkpoints.json").read_text())
    assert ckpts and not any(Path(p).is_absolute() for p in ckpts.values())
    from orchestrator.cli import load_config
    from orchestrator.study import Study

    study = Study(load_config(ROOT / "tune_configs" / "smoke.yaml"), moved)
    artifacts = study.artifacts()
    for path in [
        *artifacts.agents.values(),
        *artifacts.members,
        *artifacts.params["epinet"].values(),
    ]:
        assert Path(path).is_relative_to(moved) and Path(path).exists(), path
    run = hilq("run", "tune_configs/smoke.yaml", "--storage", str(moved.parent))
    assert run.returncode == 0, run.stderr[-2000:]
    for stage in ("train", "fit", "thresholds", "evaluate"):
        assert f"stage {stage}: already done, skipped" in run.stdout
    assert (moved / "report" / "report.md").read_text() == (
        root / "report" / "report.md"
    ).read_text()


def test_rerun_skips_finished_stages_and_report_is_identical(smoke):
    root, _ = smoke
    before = (root / "report" / "report.md").read_text()
    run = hilq("run", "tune_configs/smoke.yaml", "--storage", str(root.parent))
    assert run.returncode == 0, run.stderr[-2000:]
    for stage in ("train", "fit", "thresholds", "evaluate"):
        assert f"stage {stage}: already done, skipped" in run.stdout
    assert (root / "report" / "report.md").read_text() == before
    again = hilq("report", str(root))
    assert again.returncode == 0 and (root / "report" / "report.md").read_text() == before
    status = hilq("status", str(root))
    assert status.returncode == 0 and status.stdout.count(" done ") == len(STAGES)


def test_a_changed_config_is_refused_with_a_diff(smoke, tmp_path):
    root, _ = smoke
    data = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    data["evaluation"]["episodes"] = data["evaluation"]["episodes"] + 1
    changed = tmp_path / "smoke.yaml"
    changed.write_text(yaml.safe_dump(data))
    run = hilq("run", str(changed), "--storage", str(root.parent), "--stages", "report")
    assert run.returncode == 2
    assert (
        "different config" in run.stderr and '"episodes"' in run.stderr and "--fresh" in run.stderr
    )


def test_the_selected_taus_follow_the_rule_on_the_saved_grid(smoke):
    from orchestrator.thresholds import calibrate_random, interpolate_budget, load_selected

    root, _ = smoke
    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    paths = StudyPaths(root)
    grid = pd.read_parquet(paths.threshold_grid)
    selected = load_selected(paths.selected)
    target = cfg["thresholds"]["target_queries"]
    for name, rows in grid[grid.phase == "grid"].groupby("name"):
        assert selected[name]["tau"] == pytest.approx(interpolate_budget(rows, target)), name
        assert selected[name]["arm"].startswith(f"{name}-")
    partner = grid[grid.arm == selected["epinet"]["arm"]].iloc[-1]
    assert selected["random"]["tau"] == pytest.approx(calibrate_random(partner))
    assert grid["selected"].sum() == len(selected)
    assert grid["arm"].is_unique  # one row per validation arm: ids are the keys, taus values
    # the test arms carry the chosen taus
    test = results.read_dataset(paths.test_data, "episodes").to_pandas()
    for name, chosen in selected.items():
        assert set(test.loc[test.arm == name, "tau"]) == {chosen["tau"]}


def test_an_auto_grid_is_read_off_the_pilot_rows(smoke):
    from orchestrator.thresholds import auto_grid, pilot_scores

    root, _ = smoke
    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    assert cfg["thresholds"]["grids"]["entropy"] == "auto"
    scores, n = pilot_scores(StudyPaths(root).validation_data, "entropy-pilot00")
    assert n == cfg["thresholds"]["episodes"] and len(scores) >= n
    grid = pd.read_parquet(StudyPaths(root).threshold_grid)
    taus = sorted(grid[(grid.name == "entropy") & (grid.phase == "grid")]["tau"])
    assert taus == auto_grid(scores, n, tuple(cfg["thresholds"].get("query_band", (0.2, 0.4))))


GOLDEN = ROOT / "tests" / "data" / "smoke_test_steps_before.parquet"


def test_the_test_rows_are_those_of_the_code_before_the_experiment_core(smoke):
    """The smoke study's test rows equal those written by commit 6361565 (before `core/`).

    Only the new arm columns and the scores of the per-episode seeded methods differ: random's
    uniforms and the epinet's (its training data now come from the one rollout loop and its
    index sets from (episode seed, t)); the ensemble's batched forward is now the agents' own
    network (its pooling matrix instead of adaptive_avg_pool2d), equal to float rounding.
    Training is bit-reproducible only on the same CPU kernels, so other CPUs skip.
    """
    import json

    import numpy as np
    import pyarrow.parquet as pq
    import torch

    from agents.network import cpu_has_bf16

    golden = pq.read_table(GOLDEN)
    made_on = json.loads(golden.schema.metadata[b"hilq.golden"])
    here = {"cpu_capability": torch.backends.cpu.get_cpu_capability(), "bf16": cpu_has_bf16()}
    if {k: made_on[k] for k in here} != here:
        pytest.skip(f"golden rows were written on {made_on}, this CPU is {here}")
    root, _ = smoke
    before = golden.to_pandas()
    after = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    assert set(before["method"]) <= set(after["arm"])  # replicate 0: the arms of before
    for arm, old in before.groupby("method"):
        new = after[after.arm == arm]
        old, new = (f.sort_values(["episode_id", "t"]).reset_index(drop=True) for f in (old, new))
        assert len(new) == len(old), arm
        for column in old.columns:
            if column in ("method", "score"):
                continue
            np.testing.assert_array_equal(new[column], old[column], err_msg=f"{arm}: {column}")
        if arm not in ("random", "epinet", "epinet_unregularized"):
            np.testing.assert_allclose(new["score"], old["score"], rtol=1e-6, atol=1e-9)


@pytest.mark.slow
def test_killing_the_driver_mid_study_then_rerunning_completes_without_duplicates(tmp_path):
    import signal
    import time

    proc = start_hilq("run", "tune_configs/smoke.yaml", "--storage", str(tmp_path), capture=False)
    train = tmp_path / "smoke" / "train"
    deadline = time.time() + 300
    while not list(train.glob("*/checkpoint_*")) and time.time() < deadline:
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (train / "_DONE").exists(), "killed too late to test a resume"
    run = hilq("run", "tune_configs/smoke.yaml", "--storage", str(tmp_path))
    assert run.returncode == 0, run.stderr[-3000:]
    assert "resuming" in run.stdout
    root = tmp_path / "smoke"
    episodes = results.read_dataset(root / "evaluate", "episodes").to_pandas()
    keys = episodes[["arm", "split", "episode_id"]]
    assert not keys.duplicated().any()
    n = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())["evaluation"]["episodes"]
    assert (episodes.groupby("arm").size() == n).all()


def run_and_signal(storage: Path, ready, sig: int, *extra: str, timeout: float = 600, config=None):
    """Start a smoke study (the paper's methods, or `config`) with `extra` arguments, send
    `sig` once `ready()` holds, and return (exit code, output)."""
    import time

    config = config or paper_methods_smoke(storage)
    proc = start_hilq("run", config, "--storage", str(storage), *extra)
    deadline = time.time() + timeout
    while proc.poll() is None and not ready() and time.time() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the stage finished before the signal could be sent"
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


def shards(folder: Path) -> int:
    """How many steps shards an evaluation folder holds."""
    return len(list(folder.glob("steps/*/*/*.parquet")))


@pytest.mark.study  # a study of its own, trained twice (~50 s)
def test_a_signal_in_training_marks_it_not_done_and_the_rerun_trains_only_what_is_left(
    tmp_path,
):
    """SIGINT while the second wave of trials trains (Tune's graceful stop): exit 130, the
    stage not done; the rerun retrains no finished trial and repeats no iteration. Training
    only (`--stages train`): the later stages' signals are the next test's; the whole matrix,
    each signal in each stage of one study, is the slow test below."""
    import signal

    # Three trials on 2 CPUs: base and member_0, then member_1 alone.
    config = paper_methods_smoke(tmp_path, train={"unregularized": 0})
    root = tmp_path / "smoke"
    paths = StudyPaths(root)
    train = root / "train"
    last = train / "member_1"
    code, out = run_and_signal(
        tmp_path, lambda: any(last.glob("checkpoint_*")), signal.SIGINT, "--stages", "train",
        config=config,
    )  # fmt: skip
    assert code == 130, out[-3000:]
    assert not paths.done("train") and "rerun the same command to resume" in out
    finished = {t: len(pd.read_csv(train / t / "progress.csv")) for t in ("base", "member_0")}
    assert all(finished.values()), finished
    run = hilq("run", config, "--storage", str(tmp_path), "--stages", "train")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert paths.done("train") and not paths.done("fit")
    assert {t: len(pd.read_csv(train / t / "progress.csv")) for t in finished} == finished
    # Resumed from its checkpoint: no iteration trained twice (result.json: one line each;
    # its progress.csv gains columns on restore, so it is not read as one table).
    lines = (last / "result.json").read_text().splitlines()
    iterations = [json.loads(line)["training_iteration"] for line in lines]
    assert iterations == sorted(set(iterations)) and len(iterations) >= 2, iterations
    ckpts = json.loads((train / "checkpoints.json").read_text())
    assert set(ckpts) == {"base", "member_0", "member_1"}


@pytest.mark.study  # three runs of a copied study (~105 s)
def test_signals_in_the_grid_and_in_evaluation_mark_nothing_done_and_the_rerun_finishes(
    smoke_study, tmp_path
):
    """On a copy of the session's smoke study, the paper's methods (`--rerun-from fit` keeps
    its epinet files): SIGINT in the threshold grid (a Tune run: Tune's own SIGINT handler
    must not take it), SIGTERM in evaluation (no Tune): exit 130 / 143, the stage not done;
    the rerun trains and fits nothing again and writes every test episode exactly once."""
    import signal

    root = copy_study(smoke_study, tmp_path)
    paths = StudyPaths(root)
    code, out = run_and_signal(
        tmp_path, lambda: shards(paths.validation_data) > 0, signal.SIGINT, "--rerun-from", "fit"
    )
    assert code == 130, out[-3000:]
    assert "rerun the same command to resume" in out
    assert paths.done("train") and paths.done("fit") and not paths.done("thresholds")
    code, out = run_and_signal(tmp_path, lambda: shards(paths.test_data) > 0, signal.SIGTERM)
    assert code == 143, out[-3000:]
    assert paths.done("thresholds") and not paths.done("evaluate")
    run = hilq("run", paper_methods_smoke(tmp_path), "--storage", str(tmp_path))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    for stage in ("train", "fit", "thresholds"):
        assert f"stage {stage}: already done, skipped" in run.stdout, stage
    episodes = results.read_dataset(paths.test_data, "episodes").to_pandas()
    assert not episodes[["arm", "episode_id"]].duplicated().any()
    assert {"random", "ensemble", "epinet", "entropy", "agent"} <= set(episodes["arm"])
    assert not set(episodes["arm"]) & {"risk", "epinet_ref", "risk+safe"}  # the new config's
    n = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())["evaluation"]["episodes"]
    assert (episodes.groupby("arm").size() == n).all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "signals",
    [("SIGINT", "SIGTERM", "SIGINT"), ("SIGTERM", "SIGINT", "SIGTERM")],
    ids=["int-term-int", "term-int-term"],
)
def test_signals_in_each_stage_mark_nothing_done_and_the_rerun_finishes(tmp_path, signals):
    """Each signal in training (while the second pair of trials runs), in the threshold grid
    and in evaluation, of one study from scratch: exit 130 / 143, the stage not done; the
    rerun retrains no finished trial and writes every test episode exactly once. (Slow: two
    studies; the two tests above check one signal in each stage at a fraction of the cost.)"""
    import signal

    in_train, in_grid, in_eval = (getattr(signal, name) for name in signals)
    codes = {signal.SIGINT: 130, signal.SIGTERM: 143}
    root = tmp_path / "smoke"
    paths = StudyPaths(root)
    train = root / "train"

    def second_pair_started() -> bool:
        return any(
            list((train / t).glob("checkpoint_*")) for t in ("member_1", "base_unregularized")
        )

    code, out = run_and_signal(tmp_path, second_pair_started, in_train)
    assert code == codes[in_train], out[-3000:]
    assert not paths.done("train") and "rerun the same command to resume" in out
    finished = {t: len(pd.read_csv(train / t / "progress.csv")) for t in ("base", "member_0")}
    code, out = run_and_signal(tmp_path, lambda: shards(paths.validation_data) > 0, in_grid)
    assert code == codes[in_grid], out[-3000:]
    assert paths.done("train") and paths.done("fit") and not paths.done("thresholds")
    # the trials that had finished before the interrupt were not trained again
    assert {t: len(pd.read_csv(train / t / "progress.csv")) for t in finished} == finished
    code, out = run_and_signal(tmp_path, lambda: shards(paths.test_data) > 0, in_eval)
    assert code == codes[in_eval], out[-3000:]
    assert paths.done("thresholds") and not paths.done("evaluate")
    run = hilq("run", paper_methods_smoke(tmp_path), "--storage", str(tmp_path))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "stage train: already done, skipped" in run.stdout
    episodes = results.read_dataset(paths.test_data, "episodes").to_pandas()
    assert not episodes[["arm", "episode_id"]].duplicated().any()
    n = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())["evaluation"]["episodes"]
    assert (episodes.groupby("arm").size() == n).all()
