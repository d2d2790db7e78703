"""The hand-over state machine on its own: who acts at each step, under every rule."""

from __future__ import annotations

import math

import pytest

from core.handover import Control, Handover, HandoverRule

INF = math.inf
SAFE = {"rule": "until_safe", "release_fraction": 0.5, "agree_steps": 9, "max_steps": 9}

# (name, hand-over rule fields, tau, GRU reset, scores, agent agrees with the expert (one char
# a step, y/n), expected turns (Q: a query, E: the expert keeps control, .: the agent acts),
# expected hand-over step of each turn (0: the agent's)).
CASES = [
    ("one step, a query each time", {}, 0.5, True,
        [0.9, 0.9, 0.1, 0.9], "nnnn", "QQ.Q", [1, 1, 0, 1]),
    ("three steps, then asks again", {"steps": 3}, 0.5, True,
        [0.9] * 4 + [0.1, 0.1], "nnnnnn", "QEEQEE", [1, 2, 3, 1, 2, 3]),
    ("steps ignore the score and agreement", {"steps": 2}, 0.5, False,
        [0.9, 0.0, 0.0], "yyy", "QE.", [1, 2, 0]),
    ("no query at or below tau", {}, 0.5, True,
        [0.5, 0.2, 0.50001], "nnn", "..Q", [0, 0, 1]),
    ("until safe: the score falls to half tau", SAFE, 0.5, True,
        [0.9, 0.4, 0.3, 0.25, 0.6], "nnnnn", "QEE.Q", [1, 2, 3, 0, 1]),
    ("until safe: agreement, then a new query", {**SAFE, "agree_steps": 2}, 0.5, True,
        [0.9] * 5, "ynyyn", "QEEEQ", [1, 2, 3, 4, 1]),
    ("until safe: agreement hands back below tau", {**SAFE, "agree_steps": 1}, 0.5, True,
        [0.9, 0.4, 0.4], "yyy", "Q..", [1, 0, 0]),
    ("until safe: the step cap", {**SAFE, "max_steps": 3}, 0.5, True,
        [0.9] * 5, "nnnnn", "QEEQE", [1, 2, 3, 1, 2]),
    ("until safe: release level of a negative tau", SAFE, -1.0, True,
        [0.0, -1.4, -1.5, -2.0], "nnnn", "QE..", [1, 2, 0, 0]),
    ("release fraction 1: back once at or below tau", {**SAFE, "release_fraction": 1.0}, 0.5, True,
        [0.9, 0.6, 0.5], "nnn", "QE.", [1, 2, 0]),
    ("tau +inf: the agent alone", SAFE, INF, True,
        [0.0, 1e9, 0.0], "nnn", "...", [0, 0, 0]),
    ("tau -inf, one step: the expert alone", {}, -INF, True,
        [0.0, 0.0, 0.0], "yyy", "QQQ", [1, 1, 1]),
    ("tau -inf, until safe: only the cap hands back", {**SAFE, "max_steps": 2}, -INF, True,
        [0.0] * 5, "nnnnn", "QEQEQ", [1, 2, 1, 2, 1]),
]  # fmt: skip


def play(
    rule: HandoverRule, scores: list[float], agrees: str
) -> tuple[str, list[int], list[bool], Control]:
    """The turns of one episode: their letters, hand-over steps, GRU resets, the final state."""
    control, letters, steps, resets = Control(), "", [], []
    for score, agree in zip(scores, agrees, strict=True):
        control, turn = rule.decide(control, score)
        control = rule.acted(control, turn, agent_action=0, executed=0 if agree == "y" else 1)
        letters += "Q" if turn.queried else "E" if turn.expert else "."
        steps.append(turn.control_step)
        resets.append(rule.resets_memory(turn))
    return letters, steps, resets, control


@pytest.mark.parametrize(
    ("name", "fields", "tau", "reset", "scores", "agrees", "turns", "steps"),
    CASES,
    ids=[c[0] for c in CASES],
)
def test_who_acts_follows_the_rule(name, fields, tau, reset, scores, agrees, turns, steps):
    rule = HandoverRule(Handover(**fields), tau, reset_memory=reset)
    letters, control_steps, resets, end = play(rule, scores, agrees)
    assert letters == turns
    assert control_steps == steps
    # Switches and expert steps are counted apart; the GRU restarts after each expert step.
    assert end.queries == turns.count("Q")
    assert end.expert_steps == len(turns) - turns.count(".")
    assert resets == [reset and c != "." for c in turns]


def test_the_state_machine_is_pure():
    rule = HandoverRule(Handover(steps=2), 0.5)
    start = Control()
    first = rule.decide(start, 0.9)
    assert start == Control() and rule.decide(start, 0.9) == first
    control, turn = first
    assert rule.acted(control, turn, 0, 0) == rule.acted(control, turn, 0, 0)
    assert control == Control(expert=True, held=0, agreed=0, queries=1, expert_steps=0)


def test_release_levels_and_a_nan_tau():
    assert HandoverRule(Handover(**SAFE), 0.8).release == pytest.approx(0.4)
    assert HandoverRule(Handover(**SAFE), -2.0).release == pytest.approx(-3.0)
    assert HandoverRule(Handover(**SAFE), INF).release == -INF
    assert HandoverRule(Handover(**SAFE), -INF).release == -INF
    with pytest.raises(ValueError, match="tau must be a number"):
        HandoverRule(Handover(), math.nan)
