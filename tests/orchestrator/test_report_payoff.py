"""The payoff section's goals and figure follow the study's query band (no study is run)."""

from __future__ import annotations

import pandas as pd

from core import metrics
from core.arms import AGENT_ALONE
from core.pooled import Pooled
from orchestrator.report.sections.payoff import PAPER_BAND, goal_lines, payoff_figure


def pooled(queries: float) -> Pooled:
    """One name, `epinet`, with `queries` per episode and the other goals all met."""
    values = {
        f"epinet:{metrics.QUERIES_PER_EPISODE}": queries,
        f"epinet:{metrics.QUERYING_NOT_OPTIMAL}": 0.95,
        f"epinet:{metrics.TERMINAL_AVOIDANCE}": 0.5,
        f"epinet-{AGENT_ALONE}:{metrics.SUCCESS_RATE}": 0.1,
    }
    rows = [{"stat": k, "value": v, "ci_low": v / 2, "ci_high": 2 * v} for k, v in values.items()]
    return Pooled(pd.DataFrame(rows))


def test_the_switch_goal_is_the_study_s_query_band():
    assert PAPER_BAND == (0.2, 0.4)
    assert goal_lines(pooled(0.3), ["epinet"], PAPER_BAND) == [
        "- `epinet`: meets 4 of 4 (0.2-0.4 switches/ep, tie-aware accuracy >= 90%, "
        "avoidance > 4.12%, success +5 points, CI > 0)"
    ]
    assert goal_lines(pooled(0.3), ["epinet"], (0.5, 1.0))[0].startswith(
        "- `epinet`: meets 3 of 4 (tie-aware"
    )
    assert "(0.5-1 switches/ep," in goal_lines(pooled(0.7), ["epinet"], (0.5, 1.0))[0]


def test_the_figure_shades_the_study_s_query_band(tmp_path):
    grid = pd.DataFrame(
        {
            "name": ["epinet", "epinet"],
            "phase": ["grid", "grid"],
            "queries_per_episode": [0.1, 0.8],
            "expert_steps_per_episode": [0.5, 3.0],
            "success_rate": [0.6, 0.7],
        }
    )
    figures = []
    for band in (PAPER_BAND, (0.5, 1.0)):
        assert payoff_figure(tmp_path, grid, {}, lambda fig, path: figures.append(fig), band)
    labels = [fig.axes[0].get_xlabel() for fig in figures]
    assert labels[0].endswith("shaded: the paper's 0.2-0.4 band")
    assert labels[1].endswith("shaded: the study's 0.5-1 band")
    spans = [fig.axes[0].patches[0].get_x() for fig in figures]
    assert spans == [0.2, 0.5]


def test_help_value_is_paired_with_its_rivals_under_the_same_hand_over_rule():
    from core.pooled import help_value_pairs

    names = ["entropy", "risk_hazard", "help_value", "entropy+safe", "help_value+safe", "risk"]
    assert help_value_pairs(names) == [
        ("help_value", "risk_hazard", "success_rate"),
        ("help_value", "entropy", "success_rate"),
        ("help_value+safe", "entropy+safe", "success_rate"),  # no risk_hazard+safe arm
    ]
    assert help_value_pairs(["entropy", "risk"]) == []
