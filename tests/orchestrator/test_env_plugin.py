"""An environment from another package: `examples/tiny_grid`, installed into a folder of its own
and found through its `hilq.envs` entry point by the real CLI (driver and Ray workers)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from core import results
from tests.orchestrator.helpers import (
    ROOT,
    fake_plugin,
    hilq,
    hilq_with,
    install_example,
    paper_methods_smoke,
    smoke_variant,
)

ENV_ID = "TinyGrid/Lava-5x5-v0"
TERMINATIONS = {"goal", "lava", "timeout"}  # TinyGrid's (HazardGrid's add "ball")
MAX_STEPS = 20  # TinyGrid's default episode cap (HazardGrid's: 100)
METHODS = ["random", "ensemble", "epinet", "entropy"]


@pytest.fixture(scope="module")
def plugin_site(tmp_path_factory):
    """The example installed into a folder that only the plugin's runs put on their path, so
    the rest of the suite never sees it."""
    return install_example(tmp_path_factory.mktemp("env_plugin"), "tiny_grid")


run_with_plugin = hilq_with


def naming_the_plugin_env(folder: Path) -> Path:
    """smoke.yaml with `train.env` the plugin's id."""
    return smoke_variant(folder, lambda data: data["train"].update(env=ENV_ID))


def test_without_the_plugin_its_env_is_unknown():
    from envs.registry import known_envs

    assert ENV_ID not in known_envs()
    assert known_envs()  # the built-ins load: the id is missing, not the registry


def test_hilq_envs_lists_the_plugin_env_with_its_distribution(plugin_site):
    listing = run_with_plugin(plugin_site, "envs")
    assert listing.returncode == 0, listing.stderr
    row = next(line for line in listing.stdout.splitlines() if line.startswith(ENV_ID))
    assert "hilq-tiny-grid" in row and "hilq_tiny_grid:ENTRIES" in row
    assert "one lava tile" in row


def test_validate_of_a_config_naming_the_plugin_env_needs_the_plugin(plugin_site, tmp_path):
    path = naming_the_plugin_env(tmp_path)
    valid = run_with_plugin(plugin_site, "validate", str(path))
    assert valid.returncode == 0, valid.stdout + valid.stderr
    assert "valid" in valid.stdout

    refused = hilq("validate", str(path))  # the plugin's folder not on the path
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert f"unknown environment {ENV_ID!r}; known: " in refused.stderr
    assert "HILQ/HazardGrid-7x7-v0" in refused.stderr  # the known ids are listed
    assert "Traceback" not in refused.stderr


@pytest.mark.parametrize("command", [("envs",), ("validate", "tune_configs/smoke.yaml")])
def test_a_broken_env_entry_point_is_a_clear_usage_error(tmp_path, command):
    """An entry point that names no EnvEntry: a command that reads the envs refuses, naming it."""
    info = tmp_path / "site" / "broken-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[hilq.envs]\nbroken = json:dumps\n")
    out = run_with_plugin(tmp_path / "site", *command)
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    assert "entry point 'broken' (json:dumps) must name an EnvEntry" in out.stderr
    assert "Traceback" not in out.stderr


BROKEN_ID = "Plug/Empty-v0"
BROKEN_POINT = "bad_env_plugin:ENTRIES"


def protocol_breaking_plugin(folder: Path) -> Path:
    """A plugin declaring stock MiniGrid's EmptyEnv: a gymnasium env without HILQ's protocol
    (no terminations, hazards, would_terminate, snapshot, ...)."""
    return fake_plugin(
        folder / "site", "bad-env-plugin", "hilq.envs", f"empty = {BROKEN_POINT}",
        "bad_env_plugin",
        f"""
        from envs.registry import EnvEntry

        ENTRIES = [
            EnvEntry({BROKEN_ID!r}, "minigrid.envs.empty:EmptyEnv", "envs.oracle:query",
                     {{"size": 5}}, summary="stock MiniGrid, not HILQ's protocol")
        ]
        """,
    )  # fmt: skip


def hazard_grid_study_with_a_shard(storage: Path) -> Path:
    """A HazardGrid (smoke) study folder with one valid evaluation episodes shard."""
    import pyarrow as pa

    from core.results import EPISODES_SCHEMA, shard_name, write_shard
    from orchestrator.cli import load_config
    from orchestrator.paths import StudyPaths
    from orchestrator.study import prepare_folder
    from tests.core.test_results import episode_row

    cfg = load_config(ROOT / "tune_configs" / "smoke.yaml")
    root = storage / cfg.study
    prepare_folder(cfg, root, fresh=False, progress=lambda _: None)
    rows = [episode_row(0, 5, 1.0, 0, False, "goal"), episode_row(1, 3, -1.0, 1, True, "ball")]
    table = pa.Table.from_pylist(rows, EPISODES_SCHEMA)
    write_shard(StudyPaths(root).test_data, "episodes", table, shard_name(0, 1))
    return root


def test_an_env_breaking_the_protocol_fails_only_the_commands_that_use_it(tmp_path):
    site = protocol_breaking_plugin(tmp_path)
    study = hazard_grid_study_with_a_shard(tmp_path / "studies")
    status = run_with_plugin(site, "status", str(study), timeout=120)
    assert status.returncode == 0, status.stdout[-2000:] + status.stderr[-2000:]
    assert "1 valid, 0 corrupt" in status.stdout
    warning = [line for line in status.stderr.splitlines() if BROKEN_POINT in line]
    assert len(warning) == 1 and BROKEN_ID in warning[0] and "terminations" in warning[0]
    for command in (("demo", "--episodes", "2"), ("envs",), ("methods",)):
        out = run_with_plugin(site, *command, timeout=120)
        assert out.returncode == 0, (command, out.stderr[-2000:])
        assert "Traceback" not in out.stderr

    demo = run_with_plugin(site, "demo", "--env", BROKEN_ID, "--episodes", "2", timeout=120)
    assert demo.returncode == 2, demo.stdout[-2000:] + demo.stderr[-2000:]
    assert f"{BROKEN_ID} (from the hilq.envs entry point of bad-env-plugin ({BROKEN_POINT}))" in (
        demo.stderr
    )
    assert "breaks the env protocol: EmptyEnv lacks [" in demo.stderr
    assert "'terminations'" in demo.stderr and "Traceback" not in demo.stderr


def test_validate_checks_the_protocol_of_an_env_named_by_id_alone(tmp_path):
    """`train: {env: <id>}` without env_kwargs is built and checked, as every condition is."""
    site = protocol_breaking_plugin(tmp_path)
    for where, mutate in (
        ("train.env_kwargs", lambda data: data["train"].update(env=BROKEN_ID)),
        (
            "evaluation.conditions.empty",
            lambda data: data["evaluation"].update(conditions={"empty": {"env": BROKEN_ID}}),
        ),
    ):
        (tmp_path / where).mkdir()
        path = smoke_variant(tmp_path / where, mutate)
        start = time.monotonic()
        out = run_with_plugin(site, "validate", str(path), timeout=120)
        assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
        assert time.monotonic() - start < 60
        assert f"{path}: " in out.stderr and where in out.stderr
        assert f"{BROKEN_ID} (from the hilq.envs entry point of bad-env-plugin" in out.stderr
        assert "breaks the env protocol: EmptyEnv lacks [" in out.stderr
        assert "Traceback" not in out.stderr


def test_an_env_whose_constructor_fails_to_load_is_refused_naming_its_entry_point(tmp_path):
    """An entry whose "module:attribute" does not import: validate and demo refuse (exit 2)."""
    site = fake_plugin(
        tmp_path / "site", "missing-env", "hilq.envs", "m = missing_env:ENTRY", "missing_env",
        """
        from envs.registry import EnvEntry

        ENTRY = EnvEntry("Plug/Missing-v0", "no_such_module:Env", "envs.oracle:query")
        """,
    )  # fmt: skip
    path = smoke_variant(tmp_path, lambda data: data["train"].update(env="Plug/Missing-v0"))
    said = "Plug/Missing-v0 (from the hilq.envs entry point of missing-env (missing_env:ENTRY)): "
    said += "its env 'no_such_module:Env' fails to load: No module named 'no_such_module'"
    for command in (("validate", str(path)), ("demo", "--env", "Plug/Missing-v0")):
        out = run_with_plugin(site, *command, timeout=120)
        assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
        assert said in out.stderr and "Traceback" not in out.stderr


def test_import_envs_registers_the_plugin_ids_with_gymnasium(plugin_site):
    """`import envs` is enough for `gymnasium.make(<plugin id>)`; a broken entry point beside
    it breaks neither the import nor the good plugin: the first lookup names it, once."""
    site = fake_plugin(plugin_site.parent / "broken-site", "broken", "hilq.envs",
                       "broken = json:dumps", "unused_module", "")  # fmt: skip
    script = (
        "import gymnasium, envs\n"
        f"print(type(gymnasium.make({ENV_ID!r}).unwrapped).__name__)\n"
        "from envs.registry import EnvPluginError, known_envs\n"
        "try:\n    known_envs()\nexcept EnvPluginError as err:\n    print('refused:', err)\n"
        f"print({ENV_ID!r} in known_envs())\n"
    )
    path = os.pathsep.join([str(plugin_site), str(site), str(ROOT)])
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=ROOT,
        env={**os.environ, "PYTHONPATH": path},
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    made, refused, known = out.stdout.splitlines()
    assert made == "TinyGridEnv"
    assert refused.startswith("refused: the hilq.envs entry point 'broken' (json:dumps) must")
    assert known == "True"


def tiny_study_config(folder: Path) -> dict:
    """The paper's four methods on the plugin env, as small as the checks below allow: one
    replicate, no unregularised agent, no hindsight or hand-over arms, few episodes."""
    path = Path(paper_methods_smoke(folder, train={"env": ENV_ID, "unregularized": 0}))
    cfg = yaml.safe_load(path.read_text())
    cfg["study"] = "tiny"
    cfg.pop("help", None)  # help_value's fit: not a method here
    cfg["replicates"] = {"count": 1}
    cfg["epinet"] = {"data_steps": 300, "epochs": 2}
    cfg["thresholds"]["episodes"] = 5
    cfg["evaluation"].update(episodes=6, shard_episodes=6, batch_size=6)
    cfg["report"] = {"bootstrap": 20}
    return cfg


@pytest.mark.study  # a study on the plugin env (~1 min)
@pytest.mark.timeout(900)  # a whole study in the test body (its own subprocess bound)
def test_a_study_runs_end_to_end_on_the_plugin_env(plugin_site, tmp_path):
    cfg = tiny_study_config(tmp_path)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    storage = tmp_path / "studies"
    run = run_with_plugin(plugin_site, "run", str(path), "--storage", str(storage), timeout=1500)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]

    root = storage / cfg["study"]
    assert json.loads((root / "config.json").read_text())["train"]["env"] == ENV_ID
    episodes = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
    assert set(episodes.termination) <= TERMINATIONS, set(episodes.termination)
    assert episodes.length.max() <= MAX_STEPS  # TinyGrid's episodes, not HazardGrid's
    per_arm = episodes.groupby("arm").size()
    assert set(METHODS) <= set(per_arm.index), per_arm
    assert (per_arm == cfg["evaluation"]["episodes"]).all(), per_arm
    report = (root / "report" / "report.md").read_text()
    assert f"Environment: `{ENV_ID}`" in report
