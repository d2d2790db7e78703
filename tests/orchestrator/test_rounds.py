"""Sequential replicates (`replicates.until_decided`, `orchestrator.rounds`): the schedule of
looks, who acts and forms the ensemble in a later round, which trials each round trains, why a
study stops, and a real study interrupted in its second round that resumes with nothing done
twice."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from pydantic import ValidationError

from core import results
from orchestrator import rounds
from orchestrator.cli import load_config
from orchestrator.config import ReplicateConfig, StudyConfig
from orchestrator.study import Study
from tests.orchestrator.helpers import hilq
from tests.orchestrator.test_minimal_study import minimal_config
from tests.orchestrator.test_replicates import interval_row
from tests.orchestrator.test_study import run_and_signal

ROOT = Path(__file__).resolve().parents[2]


def local(**replicates) -> StudyConfig:
    """local.yaml with another replicates section."""
    data = yaml.safe_load((ROOT / "tune_configs" / "local.yaml").read_text())
    data["replicates"] = replicates
    return StudyConfig.model_validate(data)


def at_round(cfg: StudyConfig, root: Path, n: int) -> Study:
    """The study as it stands once its current round has `n` replicates."""
    rounds.write(root, rounds.Rounds(n))
    return Study(cfg, root)


def test_the_looks_are_start_then_each_step_then_max_and_count_is_the_start():
    rep = ReplicateConfig.model_validate({"until_decided": {"start": 3, "step": 2, "max": 12}})
    assert rep.count == 3 and rep.most == 12
    assert rounds.schedule(rep) == (3, 5, 7, 9, 11, 12)
    assert rounds.next_replicates(rep, 3) == 5 and rounds.next_replicates(rep, 11) == 12
    with pytest.raises(ValueError, match="no look after 12"):
        rounds.next_replicates(rep, 12)
    assert rounds.schedule(ReplicateConfig(count=4)) == (4,)
    with pytest.raises(ValidationError, match=r"first round has until_decided\.start=3"):
        ReplicateConfig.model_validate({"count": 4, "until_decided": {"start": 3}})
    with pytest.raises(ValidationError, match="max=2 is below start=3"):
        ReplicateConfig.model_validate({"until_decided": {"start": 3, "max": 2}})


def test_a_later_replicate_by_rotation_acts_with_a_new_agent_and_the_k_trained_before_it(
    tmp_path,
):
    cfg = local(mode="rotation", until_decided={"start": 3, "step": 2, "max": 7})
    first = at_round(cfg, tmp_path, 3).replicates()
    assert [(r.agent, r.members) for r in first] == [
        ("base", ("member_0", "member_1")),
        ("member_0", ("base", "member_1")),
        ("member_1", ("base", "member_0")),
    ]  # the first round is local.yaml's rotation, unchanged
    later = at_round(cfg, tmp_path, 7).replicates()
    assert later[:3] == first  # growing the pool changes no earlier replicate
    assert [(r.agent, r.members) for r in later[3:]] == [
        ("member_2", ("member_0", "member_1")),
        ("member_3", ("member_1", "member_2")),
        ("member_4", ("member_2", "member_3")),
        ("member_5", ("member_3", "member_4")),
    ]
    # local.yaml gives each replicate its own unregularised agent: so does every later round
    assert [r.unregularized for r in later] == [
        "base_unregularized",
        *(f"base_unregularized_{k}" for k in range(1, 7)),
    ]


def test_each_round_trains_only_its_new_replicates_agents_as_an_experiment_of_its_own(tmp_path):
    cfg = local(mode="rotation", until_decided={"start": 3, "step": 2, "max": 7})
    study = at_round(cfg, tmp_path, 7)
    experiments = study.experiments()
    assert [(storage.name, name) for storage, name, _ in experiments] == [
        (tmp_path.name, "train"),
        ("train", "round-1"),
        ("train", "round-2"),
    ]
    names = [[s.name for s in specs] for _, _, specs in experiments]
    assert names[0] == ["base", "member_0", "member_1", *study_unreg(0, 3)]
    assert names[1] == ["member_2", "member_3", *study_unreg(3, 5)]
    assert names[2] == ["member_4", "member_5", *study_unreg(5, 7)]
    seeds = [s.seed for _, _, specs in experiments for s in specs]
    assert len(seeds) == len(set(seeds))  # no agent is another's retraining

    data = yaml.safe_load((ROOT / "tune_configs" / "local.yaml").read_text())
    data["replicates"] = {"mode": "independent", "until_decided": {"start": 2, "step": 1, "max": 3}}
    data["train"].update(members=2, unregularized=1)
    cfg = StudyConfig.model_validate(data)
    experiments = at_round(cfg, tmp_path, 3).experiments()
    assert [s.name for s in experiments[1][2]] == [
        "base.r2", "member_0.r2", "member_1.r2", "base_unregularized.r2",
    ]  # fmt: skip


def study_unreg(a: int, b: int) -> list[str]:
    """The unregularised agents of rotation replicates a..b-1."""
    return ["base_unregularized" if k == 0 else f"base_unregularized_{k}" for k in range(a, b)]


def test_a_study_stops_when_decided_at_max_or_past_its_budget_and_says_which():
    rep = ReplicateConfig.model_validate(
        {"until_decided": {"start": 3, "step": 2, "max": 7, "max_agent_hours": 5.0}}
    )
    assert rounds.stop_reason(rep, 3, 10, 10, 1.0) == rounds.STOP_DECIDED
    assert rounds.stop_reason(rep, 3, 9, 10, 1.0) is None
    assert rounds.stop_reason(rep, 7, 0, 10, 1.0) == rounds.STOP_MAX
    assert rounds.stop_reason(rep, 5, 0, 10, 5.0) == rounds.STOP_BUDGET
    assert rounds.stop_reason(rep, 5, 0, 0, 1.0) is None  # no claims: nothing is decided
    assert rounds.stop_reason(ReplicateConfig(count=3), 3, 0, 10, 1.0) is None


def test_a_sequential_config_validates_beyond_the_rotation_pool_and_is_bounded(tmp_path):
    data = yaml.safe_load((ROOT / "tune_configs" / "local.yaml").read_text())
    data["replicates"] = {"until_decided": {"start": 3, "step": 2, "max": 12}}
    path = tmp_path / "seq.yaml"
    path.write_text(yaml.safe_dump(data))
    assert load_config(path).replicates.most == 12
    data["replicates"] = {
        "until_decided": {"start": 3, "step": 2, "max": 100},
        "mode": "independent",
    }
    data["train"]["unregularized"] = 1
    path.write_text(yaml.safe_dump(data))
    run = hilq("validate", str(path))
    assert run.returncode == 2 and "training trials, at most" in run.stderr, run.stderr


@pytest.mark.parametrize(
    "text, why",
    [("{not json", "corrupt rounds file"), ('{"looks": []}', "corrupt rounds file"),
     ('{"replicates": 4, "looks": []}', "is not a planned look")],
)  # fmt: skip
def test_a_damaged_rounds_file_is_refused_naming_it(tmp_path, text, why):
    from orchestrator.paths import StudyError

    cfg = local(mode="rotation", until_decided={"start": 3, "step": 2, "max": 7})
    rounds.rounds_path(tmp_path).write_text(text)
    with pytest.raises(StudyError, match=why) as err:
        rounds.read(tmp_path, cfg.replicates)
    assert str(rounds.rounds_path(tmp_path)) in str(err.value)


def sequential_config(folder: Path) -> Path:
    """The minimal study (random and entropy, no fits) by rotation over sequential rounds:
    2 replicates, then 3."""
    data = yaml.safe_load(minimal_config(folder).read_text())
    data.update(study="seq", replicates={"until_decided": {"start": 2, "step": 1, "max": 3}})
    data["train"]["members"] = 1
    data["evaluation"].pop("conditions")
    path = folder / "seq.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.study  # a sequential study of its own, interrupted and resumed (~3 min)
def test_a_study_stopped_in_its_second_round_resumes_with_nothing_trained_or_written_twice(
    tmp_path,
):
    config = sequential_config(tmp_path)
    root = tmp_path / "seq"
    new_rows = root / "thresholds" / "data" / "steps"

    def in_second_round() -> bool:  # round 2's thresholds grid has written a new agent's rows
        state = rounds.rounds_path(root)
        return (
            state.exists()
            and json.loads(state.read_text())["replicates"] == 3
            and any(new_rows.glob("arm=*.r2*/*/*.parquet"))
        )

    code, out = run_and_signal(tmp_path, in_second_round, signal.SIGINT, config=str(config))
    assert code == 130, out[-3000:]
    assert "look at 2 replicates" in out and "rerun the same command to resume" in out
    status = hilq("status", str(root))  # an unfinished round is no damage
    assert status.returncode == 0, status.stdout + status.stderr
    assert "rounds     3 replicates now; looks at 2 (0/0 decided)" in status.stdout
    run = hilq("run", str(config), "--storage", str(tmp_path))
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "stage train: already done, skipped" in run.stdout  # round 2's agent was trained
    state = json.loads(rounds.rounds_path(root).read_text())
    assert [look["replicates"] for look in state["looks"]] == [2, 3]
    assert state["looks"][-1]["stop"] == rounds.STOP_MAX
    assert rounds.look_path(root, 2).exists() and rounds.look_path(root, 3).exists()
    # Every agent trained once: each in one experiment, its iterations never repeated.
    experiments = [root / "train", root / "train" / "round-1"]
    trained = [set(json.loads((e / "checkpoints.json").read_text())) for e in experiments]
    assert trained == [{"base", "member_0"}, {"member_1"}]
    for e, names in zip(experiments, trained, strict=True):
        for name in names:
            lines = (e / name / "result.json").read_text().splitlines()
            iterations = [json.loads(line)["training_iteration"] for line in lines]
            assert iterations == sorted(set(iterations)), (name, iterations)
    # Every test and validation row written once, for all three replicates.
    for folder in (root / "evaluate", root / "thresholds" / "data"):
        for kind, keys in (("episodes", ["arm", "split", "episode_id"]),
                           ("steps", ["arm", "split", "episode_id", "t"])):  # fmt: skip
            rows = results.read_dataset(folder, kind).to_pandas()
            assert not rows.duplicated(keys).any(), (folder, kind)
    test = results.read_dataset(root / "evaluate", "episodes").to_pandas()
    assert {a for a in test["arm"] if a.endswith(".r2")}  # the new replicate's arms ran
    assert (test.groupby("arm").size() == 20).all()
    metrics = pd.read_parquet(root / "report" / "metrics.parquet")
    assert {int(r) for r in metrics["replicate"]} == {0, 1, 2}


def test_sequential_claims_spend_the_error_over_the_looks_and_say_where_they_were_decided():
    from core.claims import Looks, claims
    from core.pooled import Pooled
    from orchestrator.config import EquivalenceMargins

    methods = ["random", "ensemble", "epinet"]
    strong, moderate = "epinet-ensemble:querying_accuracy", "ensemble-random:querying_accuracy"
    null = "epinet-random:querying_accuracy"

    def look(r: int, spread: float) -> Pooled:
        return Pooled(pd.DataFrame([
            interval_row(strong, 0.30, 1e-6, r),  # decided at once
            interval_row(moderate, 0.06, spread, r),  # p ~ 0.01 at 3: not yet
            interval_row(null, 0.0, 1e-6, r),  # no difference, a narrow interval
        ]))  # fmt: skip

    first = look(3, 4e-5)
    fixed = claims(first, methods, {}, 2000, EquivalenceMargins()).set_index("claim")
    design = Looks((first,), (3,), 12, "obrien_fleming", False)
    seq = claims(first, methods, {}, 2000, EquivalenceMargins(), looks=design).set_index("claim")
    a = "Querying accuracy: Epinet > Deep ensemble"
    b = "Querying accuracy: Deep ensemble > Random"
    c = "Querying accuracy: Epinet > Random"
    for claim in (a, b):  # Holm at full alpha decides both at once...
        assert fixed.loc[claim, "verdict"] == "supported", claim
        assert np.isnan(fixed.loc[claim, "decided_at"])
    # ... the first of 12 planned looks spends almost nothing (2 degrees of freedom: no t
    # statistic reaches its threshold)
    assert (seq.loc[[a, b], "verdict"] == "inconclusive").all()
    assert seq.loc[b, "nominal_level"] < 1e-5 and np.isnan(seq.loc[b, "decided_at"])
    second, later = look(5, 1e-4), look(7, 1e-5)  # b: p ~ 0.004 at 5, tiny at 7
    design = Looks((first, second, later), (3, 5, 7), 12, "obrien_fleming", False)
    seq = claims(later, methods, {}, 2000, EquivalenceMargins(), looks=design).set_index("claim")
    assert seq.loc[a, "verdict"] == "supported" and seq.loc[a, "decided_at"] == 5
    assert seq.loc[b, "verdict"] == "supported" and seq.loc[b, "decided_at"] == 7
    assert seq.loc[b, "p_value"] < seq.loc[b, "nominal_level"]
    assert seq.loc[c, "verdict"] == "equivalent"
    assert seq.loc[a, "value"] == 0.30 and seq.loc[a, "n_replicates"] == 7  # the latest look
