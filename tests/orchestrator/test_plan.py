"""`hilq plan STUDY`: a small study-like folder (its config, a real claims table, the train
stage's times) planned end to end, and the folders it refuses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from core import planning, replicated
from core.claims import claims
from core.pooled import Pooled
from orchestrator import cli
from orchestrator.config import EquivalenceMargins, StudyConfig
from orchestrator.report.sections.claims import PAPER

GRIDS = {"ensemble": "auto", "epinet": "auto", "entropy": "auto"}


def pooled_row(key: str, value: float, spread: float, shared: float = 1e-6) -> dict:
    """A pooled row at 3 replicates whose CI is the report's, from its variance parts."""
    parts, r = (spread, shared, 3e-5), 3
    half = replicated.half_width(*parts, r)
    return {
        "stat": key, "value": value, "ci_low": value - half, "ci_high": value + half,
        "p_value": replicated.p_value(value, *parts, r), "var_replicates": spread,
        "var_shared": shared, "var_episodes": 3e-5, "undefined_resamples": 0,
        "n_replicates": r, "per_replicate": [value] * r, "n_episodes": 1000,
    }  # fmt: skip


def study_folder(root: Path, mode: str = "rotation") -> Path:
    """A finished study's files as `hilq plan` reads them."""
    cfg = StudyConfig(
        study="p",
        num_cpus=2,
        train={"members": 2, "unregularized": 3 if mode == "rotation" else 1},
        thresholds={"grids": GRIDS},
        replicates={"count": 3, "mode": mode},
    )
    root.mkdir(parents=True)
    (root / "config.json").write_text(json.dumps(cfg.model_dump(mode="json")))
    rows = pd.DataFrame(
        [
            pooled_row("epinet-ensemble:querying_accuracy", 0.15, 2.5e-3),
            pooled_row("ensemble-random:querying_accuracy", 0.10, 1e-3),
            # The shared episodes' sd (1 point) alone leaves +0.3 points undecidable.
            pooled_row("epinet-agent:success_rate", 0.003, 3e-6, shared=1e-4),
            pooled_row("epinet_unregularized-agent_unregularized:success_rate", 0.005, 2.5e-5),
        ]
    )
    table = claims(
        Pooled(rows), ["random", "ensemble", "epinet"], PAPER, 2000, EquivalenceMargins()
    )
    report = root / "report"
    report.mkdir()
    table.to_parquet(report / "claims.parquet")
    (report / "_DONE").write_text(json.dumps({"wall_s": 30.0}))
    train = root / "train"
    train.mkdir()
    trials = ["base", "member_0", "member_1", "base_unregularized"]
    (train / "checkpoints.json").write_text(json.dumps({t: t for t in trials}))
    (train / "_DONE").write_text(json.dumps({"wall_s": 1440.0}))
    curves = pd.DataFrame({"trial": np.repeat(trials, 2), "total_s": [100.0, 360.0] * len(trials)})
    curves.to_parquet(train / "learning_curves.parquet")
    for stage, wall in (("fit", 60.0), ("thresholds", 120.0), ("evaluate", 180.0)):
        (root / stage).mkdir()
        (root / stage / "_DONE").write_text(json.dumps({"wall_s": wall}))
    return root


def test_plan_prints_the_replicates_each_claim_needs_and_their_cost(tmp_path, capsys):
    root = study_folder(tmp_path / "p")
    assert cli.main(["plan", str(root), "--nodes", "4", "--node-cpus", "8"]) == 0
    out = capsys.readouterr().out
    assert "study p" in out and "within the family of 5 claims" in out
    assert "0.05 / 5 (Holm's first step: the worst case)" in out
    assert "0.10 h, the mean training time of its 4 trials (learning curves)" in out
    lines = out.splitlines()
    acc = next(k for k, x in enumerate(lines) if x.startswith("Querying accuracy: Epinet >"))
    observed, paper = lines[acc].split(), lines[acc + 1].split()
    # Against the planner itself: the observed +15 points at level 0.05/4.
    parts = planning.Parts.of(2.5e-3, 1e-6, 3e-5, 3)
    need = planning.replicates_needed(parts, 0.15, 0.05 / 5)
    assert "observed" in lines[acc] and str(need.replicates) in observed
    # Rotation: each replicate beyond the 3 trained agents is one more regularised agent and
    # one more unregularised agent (Table 2), 0.1 h each; 2 trials at a time here.
    agents = 2 * (need.replicates - 3)
    assert observed[observed.index(str(need.replicates)) + 2] == str(agents)
    assert "paper" in lines[acc + 1] and "+9.91" in lines[acc + 1]
    assert int(paper[paper.index("+9.91") + 3]) > need.replicates  # a smaller effect
    # The small success effect: the shared episodes make it undecidable, with the reason.
    assert "Success: Epinet + oracle > agent alone" in out
    assert "never" in out and "not reachable: the shared test episodes' error alone" in out
    assert "(shared sd 1.00 pts)" in out
    # Its effect lies inside the 1-point margin: an equivalence line too.
    assert "equivalent ±1.00 pts" in out


def test_plan_costs_independent_replicates_a_whole_set(tmp_path, capsys):
    root = study_folder(tmp_path / "p", mode="independent")
    assert cli.main(["plan", str(root), "--step", "holm"]) == 0
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("Querying accuracy: Epinet >"))
    cells = line.split()
    r = int(cells[cells.index("3") + 1])
    assert int(cells[cells.index("3") + 3]) == (r - 3) * 4  # base, 2 members, unregularised
    assert "the Holm step each claim's current p sits at" in out


def test_plan_refuses_what_is_not_a_finished_study(tmp_path, capsys):
    assert cli.main(["plan", str(tmp_path)]) == 2
    assert "is not a study folder (no config.json)" in capsys.readouterr().err
    root = study_folder(tmp_path / "p")
    (root / "report" / "claims.parquet").unlink()
    assert cli.main(["plan", str(root)]) == 2
    err = capsys.readouterr().err
    assert str(root / "report" / "claims.parquet") in err and "no claims table" in err
    # A claims table written before the planner (no variance parts): named, with the fix.
    pd.DataFrame({"claim": ["x"], "stat": ["a-b:success_rate"]}).to_parquet(
        root / "report" / "claims.parquet"
    )
    assert cli.main(["plan", str(root)]) == 2
    err = capsys.readouterr().err
    assert "var_replicates" in err and "rerun `hilq report" in err


@pytest.mark.parametrize("bad", [["--power", "1.5"], ["--nodes", "0"]])
def test_plan_refuses_bad_options(tmp_path, bad):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["plan", str(tmp_path), *bad])
    assert exit_.value.code == 2


def test_the_equivalence_margins_are_a_validated_config_section():
    from pydantic import ValidationError

    cfg = StudyConfig(study="p", thresholds={"grids": GRIDS})
    margins = cfg.report.equivalence
    assert (margins.success_rate, margins.querying_accuracy, margins.terminal_avoidance) == (
        0.01,
        0.05,
        0.01,
    )
    assert margins.margin("accuracy_epinet_random", "querying_accuracy") == 0.05
    mine = EquivalenceMargins(success_rate=0.02, claims={"table2_unregularised_hurt": 0.05})
    assert mine.margin("success_over_alone", "success_rate") == 0.02
    assert mine.margin("table2_unregularised_hurt", "success_rate") == 0.05
    for bad in (
        {"success_rate": 0.0},
        {"querying_accuracy": 1.5},
        {"claims": {"no_such_claim": 0.01}},
        {"claims": {"success_highest": -0.01}},
        {"accuracy": 0.05},  # not a field: extra="forbid"
    ):
        with pytest.raises(ValidationError):
            StudyConfig(study="p", thresholds={"grids": GRIDS}, report={"equivalence": bad})
    # A study saved before the section existed reads with its defaults.
    old = cfg.model_dump(mode="json")
    del old["report"]["equivalence"]
    assert StudyConfig.model_validate(old).report.equivalence == margins


def test_every_claim_has_one_of_the_config_s_keys():
    from core.claims import paper_claims
    from orchestrator.config import CLAIM_KEYS

    keys = [c.key for c in paper_claims(["random", "ensemble", "epinet"], PAPER)]
    assert keys == list(CLAIM_KEYS)
