"""Hindsight value of help: each step of the agent's own episodes replayed with the expert in
control, and compared with the agent carrying on alone (issue 25, DESIGN "Replay").

Every random choice of an episode derives from its seed and t, so "the agent alone" and "the
same episode, but the agent asks at step t" differ only from step t on. `help_replays`:

1. plays the agent alone once per seed, keeping the episode's full state before every step
   (`core.rollout.Resume`: env snapshot and random state, sampling stream, GRU row, return);
2. continues every episode from every step t under a query at t (`QueryAt`): the expert acts
   per the loop's hand-over rule, then the agent carries on alone to the episode's end.

A replay's rows are those of a full run that queries exactly at t
(`tests/core/test_hindsight.py`), because the loop pads its network calls and every draw
derives from (seed, t). `help_table` folds them into one row per (episode, t): the outcome
alone, the outcome with help, and the expert steps the help took.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.policy import Policy
from core.rollout import (
    LockStep,
    LoopConfig,
    LoopResult,
    Recorder,
    Resume,
    add_stats,
    run_episodes,
)
from envs.spec import EnvSpec
from estimators.base import BaseEstimator, StepContext

# The tau under which `QueryAt` queries (it scores 1 at its step, 0 elsewhere).
QUERY_TAU = 0.5
# Episodes per pass: the pass keeps a `Resume` per step, a few kB each, until its replays ran.
DEFAULT_CHUNK = 256

HELP_DTYPES: dict[str, Any] = {
    "episode_id": np.int64,
    "seed": np.int64,
    "t": np.int32,  # the step at which the agent asks
    "alone_success": np.bool_,
    "alone_return": np.float64,
    "alone_length": np.int32,
    "help_success": np.bool_,
    "help_return": np.float64,
    "help_length": np.int32,
    "help_termination": object,
    "expert_steps": np.int32,  # the expert's steps in the replay (the hand-over's cost)
}


class QueryAt(BaseEstimator):
    """Scores 1 at one step per episode and 0 elsewhere, so that under `QUERY_TAU` the agent
    asks exactly there: step `at[seed]` of an episode run from its seed, or the step that a
    `Resume` names (its estimator state). After a hand-over it never asks again."""

    name = "query_at"

    def __init__(self, at: Mapping[int, int] | None = None) -> None:
        super().__init__()
        self.at = {int(k): int(v) for k, v in (at or {}).items()}

    def _reset(self, batch_size: int) -> None:
        self._target = np.full(batch_size, -1, dtype=np.int64)

    def _reset_envs(self, mask: np.ndarray) -> None:
        self._target[mask] = -1  # a new episode, or the GRU reset after the expert's step

    def env_states(self) -> np.ndarray:
        """Each env's resumed query step (-1: none)."""
        return self._target.copy()

    def env_state(self, states: np.ndarray, b: int) -> int:
        """Env `b`'s query step."""
        return int(states[b])

    def set_env_state(self, b: int, state: int) -> None:
        """Env `b` asks at step `state` (a `Resume`'s t)."""
        self._target[b] = state

    def _score(self, obs: np.ndarray, step_out: Any, context: StepContext) -> np.ndarray:
        seeds = context.episode_seed.tolist()
        fallback = np.array([self.at.get(s, -1) for s in seeds], dtype=np.int64)
        target = np.where(self._target >= 0, self._target, fallback)
        return (context.t == target).astype(np.float64)


class _EveryStep:
    """The agent-alone pass's `Replay`: the episode's state before each of its steps."""

    scorers: tuple[()] = ()  # nothing is scored beside the pass (every score is 0)

    def __init__(self, policy: Policy):
        self.policy = policy
        self.resumes: list[Resume] = []
        self.asks: list[tuple[int, int]] = []  # per kept state: (the alone episode id, t)

    def see(self, step: LockStep) -> None:
        """Keep a `Resume` of every running episode before this step."""
        for b, slot in enumerate(step.slots):
            if not slot.active:
                continue
            rng = step.rng_states[b]
            assert rng is not None
            row = self.policy.row(step.policy_state, b)
            # The replay's episode id is its index here (the caller maps it back).
            k = len(self.resumes)
            self.resumes.append(Resume(k, slot.seed, slot.t, slot.env.snapshot(), rng, row,
                                       slot.t, slot.ret))  # fmt: skip
            self.asks.append((slot.episode_id, slot.t))


@dataclass(frozen=True)
class HelpReplays:
    """One chunk's agent-alone rows, its replays' rows (episode id = index into `asks`) and
    where each replay asks: (the alone episode's id, t)."""

    alone: LoopResult
    replays: LoopResult
    asks: list[tuple[int, int]]


def check_loop(loop: LoopConfig) -> None:
    """Hindsight replays hand over for a fixed number of steps (`until_safe` reads a method's
    score, which a replay that asks at a chosen step does not have)."""
    if loop.handover_rule().rule != "steps":
        raise ValueError(
            "hindsight replays need a `steps` hand-over rule (until_safe releases on a "
            "method's score); set evaluation.handover_steps instead"
        )


def help_replays(
    policy: Policy,
    seeds: Sequence[int],
    loop: LoopConfig,
    env_spec: EnvSpec | None = None,
    *,
    episode_ids: Sequence[int] | None = None,
    recorders: Sequence[Recorder] = (),
) -> tuple[HelpReplays, dict[str, int]]:
    """The agent alone on `seeds` (its lock steps shown to `recorders`), and every one of its
    steps replayed with a query there; and what was run (`LoopResult.stats`, summed)."""
    check_loop(loop)
    watcher = _EveryStep(policy)
    alone = run_episodes(policy, None, seeds, float("inf"), loop, env_spec,
                         episode_ids=episode_ids, recorders=recorders, replay=watcher)  # fmt: skip
    stats = dict(alone.stats)
    replays = run_episodes(policy, QueryAt(), [], QUERY_TAU, loop, env_spec,
                           resumes=watcher.resumes)  # fmt: skip
    add_stats(stats, replays.stats)
    return HelpReplays(alone, replays, watcher.asks), stats


def help_table(
    policy: Policy,
    seeds: Sequence[int],
    loop: LoopConfig,
    env_spec: EnvSpec | None = None,
    *,
    episode_ids: Sequence[int] | None = None,
    chunk: int = DEFAULT_CHUNK,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """One row per (episode, t) of the agent's episodes on `seeds` (`HELP_DTYPES`), sorted by
    (episode_id, t), in chunks of `chunk` episodes; and what was run."""
    ids = list(range(len(seeds))) if episode_ids is None else list(episode_ids)
    if len(ids) != len(seeds):
        raise ValueError("episode_ids and seeds differ in length")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    parts: list[dict[str, np.ndarray]] = []
    stats: dict[str, int] = {}
    for start in range(0, len(seeds), chunk):
        part, cost = help_replays(
            policy, seeds[start : start + chunk], loop, env_spec,
            episode_ids=ids[start : start + chunk],
        )  # fmt: skip
        parts.append(fold_replays(part))
        add_stats(stats, cost)
        if progress is not None:
            progress(min(start + chunk, len(seeds)), len(seeds))
    if not parts:
        return {k: np.zeros(0, dtype=v) for k, v in HELP_DTYPES.items()}, stats
    table = {k: np.concatenate([p[k] for p in parts]) for k in HELP_DTYPES}
    order = np.lexsort((table["t"], table["episode_id"]))
    return {k: v[order] for k, v in table.items()}, stats


def fold_replays(part: HelpReplays) -> dict[str, np.ndarray]:
    """One row per replay: the alone episode's outcome beside the replay's."""
    alone, replays = part.alone.episodes, part.replays
    n = len(part.asks)
    episode = np.array([e for e, _ in part.asks], dtype=np.int64)
    where = np.searchsorted(alone["episode_id"], episode)
    helped = replays.episodes
    if not np.array_equal(helped["episode_id"], np.arange(n)):
        raise AssertionError("every replay must finish once")
    expert = np.bincount(
        replays.steps["episode_id"], weights=replays.steps["expert_acting"], minlength=n
    )
    cols = {
        "episode_id": episode,
        "seed": alone["seed"][where],
        "t": np.array([t for _, t in part.asks]),
        "alone_success": alone["success"][where],
        "alone_return": alone["return"][where],
        "alone_length": alone["length"][where],
        "help_success": helped["success"],
        "help_return": helped["return"],
        "help_length": helped["length"],
        "help_termination": helped["termination"],
        "expert_steps": expert,
    }
    return {k: np.asarray(v, dtype=HELP_DTYPES[k]) for k, v in cols.items()}
