"""Configs and CLI: shipped YAMLs validate; bad configs exit 2, name the field, touch nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from orchestrator.cli import load_config, main
from orchestrator.config import StudyConfig
from tests.orchestrator.helpers import smoke_variant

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
    assert set(cfg.thresholds.grids.values()) == {"auto"}  # score scales move with the agent
    assert (cfg.replicates.count, cfg.replicates.mode) == (6, "rotation")  # base + 5 members
    assert cfg.thresholds.query_band == (0.2, 0.4) and cfg.train.gru_reset_prob == 0.05
    assert cfg.train.random_start_dir_prob == 0.1
    assert cfg.train.unregularized >= 3  # Table 2 rests on several unregularised agents
    for name in ("paper", "local"):  # the README's headline figures: confirmatory test seeds
        assert load_config(ROOT / "tune_configs" / f"{name}.yaml").seeds.test_role == "confirmatory"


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
        (lambda d: d["seeds"].update(test_role="confirmatory"), "test_role"),  # a spent range
        (lambda d: d["train"].update(unregularized=3), "train.unregularized"),  # 2 replicates
        (lambda d: d["thresholds"]["grids"].update(epinet=[0.1, float("inf")]), "non-finite"),
        (lambda d: d.update(estimators={"epinet": {"n_index_sample": 3}}), "n_index_sample"),
    ],
)
def test_bad_configs_exit_2_name_the_field_and_create_nothing(tmp_path, capsys, mutate, field):
    path = smoke_variant(tmp_path, mutate)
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
    job = next(yaml.safe_load_all((ROOT / "docker" / "kuberay-rayjob.yaml").read_text()))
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


# ---------------------------------------------------------------- every bad input exits 2 at once


def refused(tmp_path: Path, capsys, path: Path, *fragments: str, commands=("validate", "run")):
    """`hilq <command> path` exits 2 with a message naming the file and `fragments` (no
    traceback), and nothing appears on disk; returns the message."""
    before = sorted(tmp_path.rglob("*"))
    for command in commands:
        assert main([command, str(path)]) == 2  # validate first: `run` only once it refuses
        err = capsys.readouterr().err
        assert str(path) in err and "Traceback" not in err
        for fragment in fragments:
            assert fragment in err, (fragment, err)
    assert sorted(tmp_path.rglob("*")) == before
    return err


def write_text(tmp_path: Path, text: str | bytes, name: str = "bad.yaml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def minimal_with(tmp_path: Path, extra: str) -> Path:
    """A five-line valid config (storage under tmp_path) with `extra` YAML lines appended."""
    head = f"study: t\nstorage: {tmp_path / 'store'}\nmethods: [random, epinet]\nthresholds:\n"
    return write_text(tmp_path, head + "  grids: {epinet: [0.1]}\n" + extra)


def set_train(**values):
    return lambda d: d["train"].update(values)


@pytest.mark.parametrize(
    ("mutate", "where", "why"),
    [
        # 1. every float is finite (config.json would hold a non-standard Infinity or NaN)
        (lambda d: d["train"]["ppo"].update(lr=float("inf")), "train.ppo.lr", "finite"),
        (set_train(cpus_per_trial=float("inf")), "train.cpus_per_trial", "finite"),
        (lambda d: d["thresholds"].update(target_queries=float("nan")), "target_queries", "finite"),
        (lambda d: d["thresholds"].update(query_band=[0.2, float("inf")]), "query_band", "finite"),
        (set_train(env_kwargs={"shaping_gamma": float("inf")}), "train.env_kwargs", "not finite"),
        (lambda d: d["thresholds"]["grids"].update(epinet=[0.1, float("nan")]), "grids", "non-fin"),
        # 2. trial seeds (seed * 1000 + k) must stay below 2**32 for RLlib
        (set_train(seed=5_000_000), "train.seed", "below 2**32"),
        (set_train(seed=4_294_967), "train.seed", "seed * 1000 + k"),
        # 3. budgets and seeds have upper bounds, each with its reason
        (lambda d: d["evaluation"].update(episodes=1e30), "evaluation.episodes", "integer"),
        (lambda d: d["evaluation"].update(episodes=10**30), "evaluation.episodes", "10_000_000"),
        (lambda d: d["thresholds"].update(episodes=10**7 + 1), "thresholds.episodes", "at most"),
        (lambda d: d["evaluation"].update(shard_episodes=10**9), "shard_episodes", "at most"),
        (set_train(env_steps=10**12), "train.env_steps", "at most 1_000_000_000"),
        (lambda d: d["epinet"].update(data_steps=10**8), "epinet", "data_steps must be at most"),
        (set_train(members=1000), "train.members", "at most 100"),
        (lambda d: d["seeds"].update(test=9.2e18), "seeds.test", "integer"),
        (lambda d: d["seeds"].update(test=9_200_000_000_000_000_000), "seeds.test", "2**31"),
        (lambda d: d["seeds"].update(test=2**31 - 10), "seed range test", "2**31"),
        (lambda d: d["report"].update(bootstrap=10**9), "report.bootstrap", "at most"),
        (lambda d: d["report"].update(seed=2**40), "report.seed", "2**31"),
        (lambda d: d["thresholds"]["grids"].update(epinet=list(range(2000))), "grids", "at most"),
        # 4. strict types: booleans are no numbers, strings no ints
        (set_train(members=True), "train.members", "valid integer"),
        (lambda d: d["evaluation"].update(episodes=True), "evaluation.episodes", "valid integer"),
        (lambda d: d["train"]["ppo"].update(lr=True), "train.ppo.lr", "valid number"),
        (lambda d: d["evaluation"].update(batch_size=True), "evaluation.batch_size", "integer"),
        (lambda d: d["evaluation"].update(handover_reset=1), "handover_reset", "valid boolean"),
        (lambda d: d["seeds"].update(test="1000000"), "seeds.test", "valid integer"),
        (lambda d: d["thresholds"].update(query_band=[0.2, True]), "query_band", "valid number"),
        # 6. the study name is a folder name of at most 64 characters
        (lambda d: d.update(study="s" * 300), "study", "at most 64 characters"),
    ],
)
def test_out_of_range_and_mistyped_values_exit_2_with_the_reason(
    tmp_path, capsys, monkeypatch, mutate, where, why
):
    monkeypatch.chdir(tmp_path)  # nothing may appear next to the config either
    refused(tmp_path, capsys, smoke_variant(tmp_path, mutate), where, why)


def test_the_bounds_admit_their_limits_and_ints_for_floats(tmp_path):
    from orchestrator.config import MAX_TRAIN_SEED

    # the largest train.seed keeps the last trial seed (the unregularised one) below 2**32
    assert MAX_TRAIN_SEED * 1000 + 999 < 2**32 <= (MAX_TRAIN_SEED + 1) * 1000 + 999

    def edge(d):
        d["train"].update(seed=MAX_TRAIN_SEED, members=100)
        d["train"]["ppo"].update(lr=1)  # an int is a fine float
        d["thresholds"].update(query_band=[0, 1])  # a YAML list for a tuple
        d["seeds"].update(test=2**31 - 20)  # 20 test episodes end exactly at 2**31

    cfg = load_config(smoke_variant(tmp_path, edge))
    assert cfg.train.seed == MAX_TRAIN_SEED and cfg.train.ppo.lr == 1.0
    assert cfg.thresholds.query_band == (0.0, 1.0) and cfg.seeds.test + 20 == 2**31


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_json_of_every_shipped_config_loads_back(tmp_path, path):
    from orchestrator.paths import StudyPaths
    from orchestrator.study import load_study_config

    cfg = load_config(path)
    text = json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True, allow_nan=False)
    StudyPaths(tmp_path).config.write_text(text)  # as `study.prepare_folder` writes it
    assert load_study_config(tmp_path) == cfg


# 5. a key given twice is refused (YAML would silently keep the last one), naming key and line


@pytest.mark.parametrize(
    ("extra", "key", "lines"),
    [
        ("thresholds: {episodes: 10}\n", "'thresholds'", ("first on line 4", "line 6,")),
        ("report: {bootstrap: 10, bootstrap: 20}\n", "'bootstrap'", ("first on line 6",)),
        ("evaluation:\n  episodes: 20\n  episodes: 30\n", "'episodes'", ("on line 7", "line 8,")),
        ("train:\n  ppo:\n    lr: 0.1\n    lr: 0.2\n", "'lr'", ("first on line 8", "line 9,")),
    ],
)
def test_a_key_given_twice_is_refused_naming_key_and_line(tmp_path, capsys, extra, key, lines):
    path = minimal_with(tmp_path, extra)
    err = refused(tmp_path, capsys, path, "not valid YAML", "twice", key, *lines)
    assert err.count(f'in "{path}"') == 2  # the marks name the file, not "<file>"


def test_merge_keys_may_be_overridden_and_unsafe_tags_stay_refused(tmp_path, capsys):
    merged = minimal_with(
        tmp_path, "evaluation: {<<: {episodes: 20, shard_episodes: 10}, episodes: 30}\n"
    )
    assert load_config(merged).evaluation.episodes == 30  # an override, not a repeat
    marker = tmp_path / "pwned"
    unsafe = write_text(tmp_path, f'study: !!python/object/apply:os.system ["touch {marker}"]\n')
    refused(tmp_path, capsys, unsafe, "not valid YAML", "python/object/apply")
    assert not marker.exists()


# 7. files that are no UTF-8 YAML text: a clear message, no traceback


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("study: café\n".encode("latin-1"), "not UTF-8 text (byte 0xe9 at offset 10)"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe", "not UTF-8 text"),
        (b"study: x\x00\n", "not valid YAML"),  # UTF-8, but a control character
        ("seeds: {test: " + "1" * 5000 + "}\n", "4300 digits"),  # Python's int-from-str limit
        ("study: " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    ],
)
def test_binary_latin1_and_pathological_files_exit_2(tmp_path, capsys, content, fragment):
    refused(tmp_path, capsys, write_text(tmp_path, content), fragment)


def test_a_directory_or_a_missing_file_as_config_exits_2(tmp_path, capsys):
    folder = tmp_path / "configs"
    folder.mkdir()
    refused(tmp_path, capsys, folder, "is a directory")
    refused(tmp_path, capsys, tmp_path / "none.yaml", "no such config file")


def test_a_fifo_as_config_is_refused_by_every_command_without_reading_it(tmp_path, capsys):
    # Opening a FIFO for reading blocks until a writer comes: it must be refused unopened.
    fifo = tmp_path / "config.yaml"
    os.mkfifo(fifo)
    for argv in (["validate"], ["run"], ["run", "--stages", "report"]):
        assert main([argv[0], str(fifo), *argv[1:]]) == 2
        err = capsys.readouterr().err
        assert "not a regular file" in err and str(fifo) in err


def test_a_stage_without_its_inputs_is_refused_before_any_folder_appears(tmp_path, capsys):
    path = smoke_variant(tmp_path, lambda d: None)  # valid; its storage does not exist yet
    assert main(["run", str(path), "--stages", "report"]) == 2
    assert "needs ['evaluate'] first" in capsys.readouterr().err
    assert not (tmp_path / "store").exists()


@pytest.mark.timeout(120)  # a guard against a hang, not a speed check
def test_a_deeply_nested_document_is_refused(tmp_path, capsys):
    # 100k levels of flow mappings: refused as too deep, by `validate` and `run` alike.
    deep = write_text(tmp_path, "study: " + "{a: " * 100_000 + "1" + "}" * 100_000 + "\n")
    refused(tmp_path, capsys, deep, "nested too deeply")


# 8. error messages quote values cut short: a tiny file must not make a huge message


def alias_bomb(levels: int, width: int) -> str:
    """env_kwargs whose `goal_pos` expands to width**levels strings (aliases of aliases)."""
    lines = ["train:", "  env_kwargs:"]
    lines.append("    n_lava: &a0 [" + ", ".join(['"lol"'] * width) + "]")
    for i in range(1, levels):
        lines.append(f"    k{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    lines.append(f"    goal_pos: *a{levels - 1}")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize(("levels", "width"), [(4, 30), (12, 3)])
def test_a_yaml_alias_bomb_in_env_kwargs_is_refused_in_a_short_message(
    tmp_path, capsys, levels, width
):
    path = minimal_with(tmp_path, alias_bomb(levels, width))
    err = refused(tmp_path, capsys, path, "train.env_kwargs")
    assert len(err) < 2000


@pytest.mark.parametrize(
    ("mutate", "where"),
    [
        (set_train(env_kwargs={"n_balls": "x" * 100_000}), "train.env_kwargs"),
        (lambda d: d.update(methods=["random", "y" * 100_000]), "methods"),
        # another module's validator quotes the value: load_config cuts its line too
        (lambda d: d["epinet"].update(network={"torso_hiddens": [0] * 5_000}), "epinet.network"),
        (lambda d: d["thresholds"].update(random_matches="z" * 100_000), "random_matches"),
    ],
)
def test_long_values_are_cut_in_error_messages(tmp_path, capsys, mutate, where):
    err = refused(tmp_path, capsys, smoke_variant(tmp_path, mutate), where)
    assert len(err) < 2000 and all(len(line) < 1000 for line in err.splitlines())


def test_thousands_of_errors_are_summarised(tmp_path, capsys):
    err = refused(tmp_path, capsys, smoke_variant(tmp_path, lambda d: d.update(methods=[1] * 1000)))
    assert len(err.splitlines()) < 60 and "more problems" in err


# 9. a closed stdout (`| head`) ends quietly; the demo refuses a negative seed


def test_a_closed_stdout_ends_quietly_as_unix_tools_do():
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader (`head`) has gone before hilq writes anything
    try:
        proc = subprocess.run(
            [sys.executable, "-m", "orchestrator", "validate", str(CONFIGS[0]), "--explain"],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            timeout=120,
        )
    finally:
        os.close(write_end)
    assert proc.returncode == 141 and proc.stderr == ""  # 128 + SIGPIPE, no traceback


def test_a_broken_pipe_that_is_not_stdout_is_a_failure(tmp_path, capsys, monkeypatch):
    def broken(path):
        raise BrokenPipeError("a worker's pipe")

    monkeypatch.setattr("orchestrator.cli.load_config", broken)
    assert main(["validate", str(CONFIGS[0])]) == 1
    assert "BrokenPipeError: a worker's pipe" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["--seed", "-1"], "--seed: must be at least 0"),
        (["--show", "-2"], "--show: must be at least 0"),
        (["--episodes", "0"], "--episodes: must be at least 1"),
        (["--seed", "x"], "--seed: not an integer"),
    ],
)
def test_demo_refuses_negative_seeds_in_the_parser(capsys, argv, why):
    with pytest.raises(SystemExit) as exit_info:
        main(["demo", *argv])
    assert exit_info.value.code == 2 and why in capsys.readouterr().err
