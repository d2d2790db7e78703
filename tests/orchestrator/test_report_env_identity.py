"""The report names each env's own expert, and prints the paper's figures only beside the
paper's env (its Table 1 and Table 2 are HazardGrid's)."""

from __future__ import annotations

import pandas as pd

from core import metrics
from core.arms import AGENT_ALONE, ORACLE_ALONE
from core.claims import claims
from core.pooled import Pooled
from envs.registry import DEFAULT_ENV_ID, EnvEntry
from envs.spec import EnvSpec
from orchestrator.config import EquivalenceMargins
from orchestrator.report.common import PAPER_TABLE1, PAPER_TABLE2, labels
from orchestrator.report.sections.claims import NO_CLAIMS, NOT_THE_PAPERS_ENV, PAPER, claims_table
from orchestrator.report.sections.table1 import reference_rows, table1
from orchestrator.report.sections.table2 import table2


def summary_rows(arms: list[str]) -> pd.DataFrame:
    """A test summary (metrics.parquet's columns) with every Table 1 metric of `arms`."""
    rows = [
        [arm, arm, "base", 0.1, metric, 0.5, 0.4, 0.6, 100, 20]
        for arm in arms
        for metric in (*PAPER_TABLE1["epinet"], metrics.SUCCESS_RATE)
    ]
    return pd.DataFrame(rows, columns=list(metrics.SUMMARY_COLUMNS)).drop_duplicates(
        ["arm", "metric"]
    )


def test_the_oracle_label_is_the_envs_own():
    assert labels(EnvSpec())[ORACLE_ALONE] == "A* oracle alone"  # the paper's, as before
    lava = EnvSpec.of(env_id="HILQ/MiniGrid-LavaGapS5-v0")
    assert labels(lava)[ORACLE_ALONE] == "Shortest-path oracle alone"
    # A plugin env that does not name its oracle is not called A*.
    assert EnvEntry("Plug/X-v0", "m:env", "m:query").oracle_name == "oracle"
    summary = summary_rows([AGENT_ALONE, ORACLE_ALONE])
    assert "| Shortest-path oracle alone |" in reference_rows(summary, 0.9, labels(lava))
    assert "A*" not in reference_rows(summary, 0.9, labels(lava))


def test_the_papers_figures_stand_only_beside_the_papers_env():
    summary = summary_rows(["epinet", AGENT_ALONE])
    names = labels(EnvSpec.of(env_id=DEFAULT_ENV_ID), with_actor=False)
    assert "(paper 95.7%)" in table1(summary, ["epinet"], names, PAPER_TABLE1)
    assert "(paper" not in table1(summary, ["epinet"], names, {})
    assert "| Paper |" in table2(summary, PAPER_TABLE2) and "75.7%" in table2(summary, PAPER_TABLE2)
    other = table2(summary, None)
    assert "Paper" not in other and "75.7%" not in other
    assert other.splitlines()[0] == "| Configuration | Success rate (95% CI) |"


def test_no_testable_claim_is_one_sentence_naming_the_methods_it_needs():
    empty = Pooled(pd.DataFrame(columns=["stat"]))
    assert claims(empty, ["random", "entropy"], PAPER, 200, EquivalenceMargins()).empty
    assert "`epinet`" in NO_CLAIMS and "`ensemble`" in NO_CLAIMS and NO_CLAIMS.count(".") == 1


def test_the_claims_table_shows_the_papers_sizes_only_beside_the_papers_env():
    from tests.orchestrator.test_plan import pooled_row

    rows = pd.DataFrame(
        [
            pooled_row("epinet-ensemble:querying_accuracy", 0.15, 2.5e-3),
            pooled_row("ensemble-random:querying_accuracy", 0.10, 1e-3),
        ]
    )
    frame = claims(Pooled(rows), ["random", "ensemble", "epinet"], PAPER, 200, EquivalenceMargins())
    assert len(frame) >= 2
    mine = claims_table(frame, {}, paper_env=True)
    other = claims_table(frame, {}, paper_env=False)
    paper_cell = str(frame.iloc[0]["paper"])
    assert paper_cell in mine and paper_cell not in other
    assert other.count(NOT_THE_PAPERS_ENV) == 2 * len(frame)
    assert NOT_THE_PAPERS_ENV not in mine
    assert other.splitlines()[0] == mine.splitlines()[0]  # the same columns
