"""A method from another package: `examples/knn_novelty`, installed into a folder of its own and
found through its `hilq.methods` entry point by a real `hilq run` (driver and Ray workers)."""

from __future__ import annotations

import shutil

import numpy as np
import pandas as pd
import pytest
import yaml

from core import results
from tests.orchestrator.helpers import ROOT, fake_plugin, hilq_with, install_example


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """The example installed into a folder that only the plugin's runs put on their path, so
    the rest of the suite never sees it."""
    return install_example(tmp_path_factory.mktemp("plugin"), "knn_novelty")


run_with_plugin = hilq_with


def test_without_the_plugin_its_method_is_unknown(tmp_path):
    from estimators import known_methods

    assert "knn_novelty" not in known_methods()


def test_hilq_methods_lists_the_plugin_with_its_distribution(plugin_site):
    listing = run_with_plugin(plugin_site, "methods")
    assert listing.returncode == 0, listing.stderr
    row = next(line for line in listing.stdout.splitlines() if line.startswith("knn_novelty"))
    assert "k-NN novelty" in row and " knn " in row and "hilq-knn-novelty" in row


def test_a_broken_entry_point_is_a_clear_usage_error(tmp_path):
    """An entry point that names no MethodSpec: every command refuses, naming it."""
    info = tmp_path / "site" / "broken-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[hilq.methods]\nbroken = json:dumps\n")
    out = run_with_plugin(tmp_path / "site", "validate", "tune_configs/smoke.yaml")
    assert out.returncode == 2, out.stderr
    assert "entry point 'broken' (json:dumps) must name a MethodSpec" in out.stderr
    assert "Traceback" not in out.stderr


LOOKS_UP_AT_IMPORT = """
    from estimators import MethodSpec, method_spec

    _base = method_spec({name!r})  # a lookup while the hilq.methods entry points load
    METHOD = MethodSpec("entropy_again", _base.config_type, _base.build, summary="looked up")
"""


def looking_up_at_import(folder, name: str):
    """A plugin whose module looks up method `name` while it is imported."""
    return fake_plugin(
        folder / "site", "lookup-plugin", "hilq.methods", "entropy_again = lookup_plugin:METHOD",
        "lookup_plugin", LOOKS_UP_AT_IMPORT.format(name=name),
    )  # fmt: skip


def test_a_plugin_that_looks_up_a_built_in_method_at_import_loads(tmp_path):
    """The lookup from inside the loading sees the built-ins: no deadlock (it hung, silent)."""
    out = run_with_plugin(looking_up_at_import(tmp_path, "entropy"), "methods", timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    row = next(line for line in out.stdout.splitlines() if line.startswith("entropy_again"))
    assert "lookup-plugin (lookup_plugin:METHOD)" in row
    assert any(line.startswith("entropy ") for line in out.stdout.splitlines())


def test_a_plugin_that_looks_up_a_method_not_yet_registered_is_a_clear_usage_error(tmp_path):
    """A lookup of a name the loading has not reached is refused at once, naming the plugin."""
    out = run_with_plugin(looking_up_at_import(tmp_path, "later_plugin"), "methods", timeout=60)
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    assert "entry point 'entropy_again' (lookup_plugin:METHOD) failed to load" in out.stderr
    assert "unknown estimator method 'later_plugin' (the hilq.methods plugins are still" in (
        out.stderr
    )
    assert "Traceback" not in out.stderr


@pytest.mark.study  # a study with the plugin (~65 s)
def test_a_plugin_method_runs_end_to_end_and_its_figures_come_from_its_rows(
    plugin_site, smoke_study, tmp_path
):
    # The session's smoke study with the plugin's method added: the fits it no longer reads
    # are not needed, the epinet it still reads is kept, the plugin's bank is fitted.
    storage = tmp_path / "studies"
    root = storage / "smoke"
    shutil.copytree(smoke_study, root, symlinks=True)
    cfg = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())
    cfg["methods"] = ["random", "epinet", "knn_novelty"]
    epinet_grid = cfg["thresholds"]["grids"]["epinet"]
    cfg["thresholds"]["grids"] = {"epinet": epinet_grid, "knn_novelty": "auto"}
    cfg["thresholds"]["random_matches"] = "knn_novelty"
    cfg["knn"] = {"data_steps": 300}
    cfg["replicates"]["ensemble_with_actor"] = False
    for key in ("handovers", "handover_methods"):
        cfg["evaluation"].pop(key)
    path = tmp_path / "knn.yaml"
    path.write_text(yaml.safe_dump(cfg))

    refused = run_with_plugin(plugin_site, "run", str(path), "--storage", str(storage))
    assert refused.returncode == 2, refused.stdout[-2000:] + refused.stderr[-2000:]
    assert "affects stage 'fit'" in refused.stderr
    run = run_with_plugin(
        plugin_site, "run", str(path), "--storage", str(storage), "--rerun-from", "fit"
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    for agent in ("base", "member_0"):  # replicate 1 acts with member_0
        assert f"epinet[{agent}]: unchanged, kept {agent}.npz" in run.stdout
        assert f"knn[{agent}]: " in run.stdout and (root / "fit" / f"{agent}.knn.npz").is_file()
    assert "stage train: already done, skipped" in run.stdout

    grid = pd.read_parquet(root / "thresholds" / "thresholds.parquet")
    tuned = grid[grid.method == "knn_novelty"].arm
    assert tuned.str.contains(".r1", regex=False).any() and not tuned.str.contains(".r1").all()
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    saved = pd.read_parquet(root / "report" / "metrics.parquet")
    for arm in ("knn_novelty", "knn_novelty.r1"):
        s, e = steps[steps.arm == arm], episodes[episodes.arm == arm]
        assert len(e) == cfg["evaluation"]["episodes"] and (s.method == "knn_novelty").all()
        queried = s[s.queried]
        assert len(queried), arm  # the budget rule asks about 0.3 times an episode
        expected = {
            "success_rate": e.success.mean(),
            "queries_per_episode": s.queried.sum() / len(e),
            # the paper's accuracy: the intended action differs from the oracle's pick
            "querying_accuracy": (queried.agent_action != queried.oracle_action).mean(),
            "querying_not_optimal": (~queried.agent_action_optimal).mean(),  # tie-aware
        }
        mine = saved[saved.arm == arm].set_index("metric").value
        for metric, value in expected.items():
            np.testing.assert_allclose(mine[metric], value, equal_nan=True, err_msg=metric)
    report = (root / "report" / "report.md").read_text()
    assert "k-NN novelty" in report
