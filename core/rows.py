"""The rollout loop's recorder: one row per env step and per finished episode, as column arrays.

The rows are the `steps` and `episodes` datasets of `core.results` without the arm columns
(`orchestrator.evaluation.write_result` adds those). `Rows` collects them in the order the loop
produced them and `Rows.result` sorts them by (episode_id, t), whatever order the slots
finished in, so that a run's rows do not depend on the batch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np


class StepRow(NamedTuple):
    """One env step: who acted, what the agent intended, the shadow labels and what came of it."""

    episode_id: int
    seed: int
    t: int
    score: float
    queried: bool  # this step switched control to the expert (a query)
    agent_action: int  # the agent's intended action
    oracle_action: int  # the oracle's pick (a shadow label, recorded at every step)
    agent_action_optimal: bool  # the intended action is among the oracle's optimal ones
    agent_would_terminate: bool  # the intended action would have ended the episode
    executed_action: int
    expert_acting: bool  # the executed action is the expert's (a query or handover)
    answer_latency_s: float  # a person's time to answer; NaN where no person did
    reward: float  # shaped, as the env returns it
    raw_reward: float  # unshaped: +1 goal, -1 hazard or timeout, else 0
    terminated: bool
    truncated: bool


class EpisodeRow(NamedTuple):
    """One finished episode."""

    episode_id: int
    seed: int
    length: int
    ret: float  # the `return` column (a keyword in Python)
    success: bool
    n_queries: int  # switches of control to the expert
    terminal_avoided: bool  # a query came at a step whose intended action would have ended it
    termination: str


STEP_DTYPES: dict[str, Any] = {
    "episode_id": np.int64,
    "seed": np.int64,
    "t": np.int32,
    "score": np.float64,
    "queried": np.bool_,
    "agent_action": np.int8,
    "oracle_action": np.int8,
    "agent_action_optimal": np.bool_,
    "agent_would_terminate": np.bool_,
    "executed_action": np.int8,
    "expert_acting": np.bool_,
    "answer_latency_s": np.float64,
    "reward": np.float64,
    "raw_reward": np.float64,
    "terminated": np.bool_,
    "truncated": np.bool_,
}
EPISODE_DTYPES: dict[str, Any] = {
    "episode_id": np.int64,
    "seed": np.int64,
    "length": np.int32,
    "return": np.float64,
    "success": np.bool_,
    "n_queries": np.int32,
    "terminal_avoided": np.bool_,
    "termination": object,
}
assert tuple(STEP_DTYPES) == StepRow._fields
assert tuple(EPISODE_DTYPES) == tuple(f if f != "ret" else "return" for f in EpisodeRow._fields)


@dataclass
class LoopResult:
    """Column arrays for the `steps` and `episodes` datasets (without the arm columns), and
    what the run cost (`stats`: env steps, policy and estimator rows, oracle queries)."""

    steps: dict[str, np.ndarray]
    episodes: dict[str, np.ndarray]
    stats: dict[str, int] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        """How many episodes finished."""
        return len(self.episodes["episode_id"])

    def take(self, steps: np.ndarray, episodes: np.ndarray) -> LoopResult:
        """The rows selected (or ordered) by `steps` and `episodes` (masks or indices); the
        cost stays with the whole run (`stats` empty)."""
        return LoopResult(
            {k: v[steps] for k, v in self.steps.items()},
            {k: v[episodes] for k, v in self.episodes.items()},
        )


def add_stats(total: dict[str, int], more: Mapping[str, int]) -> None:
    """Add one run's cost (`LoopResult.stats`) to a running total, in place."""
    for k, v in more.items():
        total[k] = total.get(k, 0) + v


def new_stats() -> dict[str, int]:
    """A run's cost counters, all zero."""
    keys = ("env_steps", "policy_rows", "policy_calls", "estimator_rows", "oracle_queries")
    return dict.fromkeys(keys, 0)


class Rows:
    """The rows of one run, in the order they happened.

    `n_scores`: extra scores per step (a replay's scorers), kept as `score:<k>` step columns.
    `tagged`: each row's hand-over rule index is kept as a `variant` column (a run of several
    arms' suffixes in one batch).
    """

    def __init__(self, n_scores: int = 0, tagged: bool = False):
        self.steps: list[StepRow] = []
        self.episodes: list[EpisodeRow] = []
        self.scores: list[Sequence[float]] = []
        self.n_scores, self.tagged = n_scores, tagged
        self.step_rule: list[int] = []
        self.episode_rule: list[int] = []

    def step(self, row: StepRow, scores: Sequence[float] = (), rule: int = 0) -> None:
        """Record one env step (and its extra scores), under hand-over rule `rule`."""
        self.steps.append(row)
        if self.n_scores:
            self.scores.append(scores)
        self.step_rule.append(rule)

    def episode(self, row: EpisodeRow, rule: int = 0) -> None:
        """Record one finished episode, under hand-over rule `rule`."""
        self.episodes.append(row)
        self.episode_rule.append(rule)

    def result(self, stats: dict[str, int]) -> LoopResult:
        """The rows as columns, sorted by (variant,) episode_id and t; the steps of episodes
        that did not finish (a recorder stopped the run) are left out."""
        step_cols = _columns(self.steps, STEP_DTYPES)
        for k in range(self.n_scores):
            step_cols[f"score:{k}"] = np.array([s[k] for s in self.scores], dtype=np.float64)
        episode_cols = _columns(self.episodes, EPISODE_DTYPES)
        if self.tagged:
            step_cols["variant"] = np.asarray(self.step_rule, dtype=np.int64)
            episode_cols["variant"] = np.asarray(self.episode_rule, dtype=np.int64)
        finished = np.isin(step_cols["episode_id"], episode_cols["episode_id"])
        if not finished.all():
            step_cols = {k: v[finished] for k, v in step_cols.items()}
        step_tag = step_cols.get("variant", np.zeros(len(step_cols["t"]), dtype=np.int64))
        order = np.lexsort((step_cols["t"], step_cols["episode_id"], step_tag))
        n_episodes = len(episode_cols["episode_id"])
        episode_tag = episode_cols.get("variant", np.zeros(n_episodes, dtype=np.int64))
        first = np.lexsort((episode_cols["episode_id"], episode_tag))
        return LoopResult(
            steps={k: v[order] for k, v in step_cols.items()},
            episodes={k: v[first] for k, v in episode_cols.items()},
            stats=stats,
        )


def _columns(rows: Sequence[tuple[Any, ...]], dtypes: dict[str, Any]) -> dict[str, np.ndarray]:
    """Rows of named tuples as one typed array per field (empty rows: empty arrays)."""
    values = list(zip(*rows, strict=True)) if rows else [()] * len(dtypes)
    return {k: np.asarray(v, dtype=dtypes[k]) for k, v in zip(dtypes, values, strict=True)}
