"""Shared prefixes: every arm of one agent played from one agent-alone pass (DESIGN, "Replay").

An arm's episode is the agent-alone episode up to its first query: before it nobody else has
acted, every random choice derives from the episode's seed and t, and a score depends only on
what the scorer has seen. So, for a set of arms that share the acting agent, the seeds and the
loop's prefix settings, `run_shared`:

1. plays the agent alone once per seed, with every arm's estimator scoring every step (one
   batched call per distinct estimator; they see the same states);
2. notes, per arm and episode, the first step whose score exceeds the arm's tau, and keeps the
   episode's full state before that step (`core.rollout.Resume`: the env's snapshot and random
   state, the agent's sampling stream and recurrent state, the estimator's per-env state and
   the return so far);
3. runs each arm's suffixes only: the loop continues every querying episode from its `Resume`
   under the arm's estimator, tau and hand-over rule;
4. writes each arm's rows as the agent-alone rows before the first query (with the arm's
   scores) followed by the suffix's rows, or the agent-alone rows for an episode that never
   queries.

The rows are bit-identical to a full run of each arm (`tests/core/test_replay.py`), because the
loop pads every batched network call to `COMPUTE_BLOCK` rows and sorts its rows. An estimator
whose per-env state cannot be put back (`estimators.base.resumable`) is played in full.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.policy import Policy
from core.rollout import (
    EPISODE_DTYPES,
    STEP_DTYPES,
    Episode,
    HandoverRule,
    LockStep,
    LoopConfig,
    LoopResult,
    Resume,
    add_stats,
    run_episodes,
    run_loop,
)
from envs.spec import EnvSpec

if TYPE_CHECKING:
    from estimators.base import Estimator

# What must agree between the arms of one shared pass: the loop settings the agent-alone
# prefix depends on (the hand-over rule and the GRU reset act only after the first query, and
# rows do not depend on the batch size).
PREFIX_FIELDS = ("oracle", "oracle_horizon", "sample_seed", "greedy")


@dataclass(frozen=True)
class Play:
    """One arm to play: its estimator (None: every score is 0), tau and loop settings."""

    estimator: Estimator | None
    tau: float
    loop: LoopConfig


def prefix_key(loop: LoopConfig) -> tuple[Any, ...]:
    """The loop settings that arms sharing one agent-alone pass must agree on."""
    return tuple(getattr(loop, f) for f in PREFIX_FIELDS)


def run_shared(
    policy: Policy,
    plays: Sequence[Play],
    seeds: Sequence[int],
    env_spec: EnvSpec | None = None,
    *,
    episode_ids: Sequence[int] | None = None,
) -> tuple[list[LoopResult], dict[str, int]]:
    """Each play's rows on `seeds`, as `run_episodes` would give them, from one agent-alone
    pass and the suffixes after each play's first query; and what was run, summed
    (`LoopResult.stats`, plus `shared_episodes` and `suffix_episodes`)."""
    from estimators.base import resumable

    if not plays:
        return [], {}
    keys = {prefix_key(p.loop) for p in plays}
    if len(keys) > 1:
        raise ValueError(f"plays differ in loop settings {PREFIX_FIELDS}: {sorted(keys)}")
    loop = plays[0].loop  # its hand-over rule never acts: the agent plays alone
    shared = [p for p in plays if p.estimator is None or resumable(p.estimator)]
    scorers: list[Estimator] = []
    for p in shared:
        if p.estimator is not None and all(p.estimator is not s for s in scorers):
            scorers.append(p.estimator)
    scorer_of = [
        None if p.estimator is None else next(k for k, s in enumerate(scorers) if s is p.estimator)
        for p in shared
    ]
    stats = {"shared_episodes": 0, "suffix_episodes": 0}
    out: dict[int, LoopResult] = {}
    if shared:
        _play_shared(policy, shared, scorers, scorer_of, seeds, loop, env_spec, episode_ids,
                     stats, out)  # fmt: skip
    for p in plays:
        if id(p) not in out:  # its estimator cannot resume: the whole episodes
            full = run_episodes(policy, p.estimator, seeds, p.tau, p.loop, env_spec,
                                episode_ids=episode_ids)  # fmt: skip
            add_stats(stats, full.stats)
            out[id(p)] = full
    return [out[id(p)] for p in plays], stats


def _play_shared(
    policy: Policy,
    shared: Sequence[Play],
    scorers: Sequence[Estimator],
    scorer_of: Sequence[int | None],
    seeds: Sequence[int],
    loop: LoopConfig,
    env_spec: EnvSpec | None,
    episode_ids: Sequence[int] | None,
    stats: dict[str, int],
    out: dict[int, LoopResult],
) -> None:
    """The agent-alone pass, then each play's suffixes; rows into `out` (by play id)."""
    finder = _FirstQueries(policy, scorers, scorer_of, [p.tau for p in shared])
    alone = run_episodes(policy, None, seeds, float("inf"), loop, env_spec,
                         episode_ids=episode_ids, replay=finder)  # fmt: skip
    add_stats(stats, alone.stats)
    stats["shared_episodes"] += alone.n_episodes
    # The suffixes of the plays that share an estimator (and the GRU reset) run as one batch,
    # each episode under its own play's tau and hand-over rule.
    batches: dict[tuple[int, bool], list[int]] = {}
    for i, p in enumerate(shared):
        batches.setdefault((id(p.estimator), p.loop.handover_reset), []).append(i)
    suffixes: dict[int, LoopResult | None] = {}
    for members in batches.values():
        episodes = [Episode(r, j) for j, i in enumerate(members) for r in finder.resumes(i)]
        if not episodes:
            suffixes.update(dict.fromkeys(members))
            continue
        first = shared[members[0]]
        rules = [_rule(shared[i]) for i in members]
        run = run_loop(policy, first.estimator, episodes, rules, first.loop, env_spec)
        add_stats(stats, run.stats)
        stats["suffix_episodes"] += run.n_episodes
        for j, i in enumerate(members):
            suffixes[i] = _variant_rows(run, j)
    for i, p in enumerate(shared):
        k = scorer_of[i]
        scores = alone.steps[f"score:{k}"] if k is not None else np.zeros(len(alone.steps["t"]))
        out[id(p)] = _splice(alone, scores, finder.first[i], suffixes[i])


def _rule(play: Play) -> HandoverRule:
    """A play's hand-over rule under its tau."""
    return HandoverRule(play.loop.handover_rule(), play.tau, play.loop.handover_reset)


def _variant_rows(run: LoopResult, k: int) -> LoopResult:
    """The rows of variant `k` of a batched suffix run (the `variant` column dropped; a run of
    one play's suffixes has none)."""
    if "variant" not in run.steps:
        return run.take(slice(None), slice(None))
    rows = run.take(run.steps["variant"] == k, run.episodes["variant"] == k)
    del rows.steps["variant"], rows.episodes["variant"]
    return rows


class _FirstQueries:
    """The shared pass's `Replay`: per play, each episode's first step above its tau, and the
    episode's state before that step."""

    def __init__(
        self,
        policy: Policy,
        scorers: Sequence[Estimator],
        scorer_of: Sequence[int | None],
        taus: Sequence[float],
    ):
        self.policy, self.scorers, self.scorer_of = policy, scorers, list(scorer_of)
        self.taus = np.asarray(taus, dtype=np.float64)[:, None]
        self.first: list[dict[int, int]] = [{} for _ in taus]  # play -> episode -> t
        self.states: dict[tuple[int, int], tuple[int, Any, dict[str, Any], Any, float]] = {}
        self.scorer_states: dict[tuple[int, int, int], Any] = {}
        self.episode: np.ndarray | None = None  # per slot: the episode its `asked` row is for
        self.asked: np.ndarray | None = None  # [plays, slots]: queried already this episode

    def see(self, step: LockStep) -> None:
        """Note the plays whose first query is this step, and the episodes' state before it."""
        slots = step.slots
        n = len(slots)
        episode = np.array([s.episode_id if s.active else -1 for s in slots])
        if self.asked is None or self.episode is None:
            self.asked = np.zeros((len(self.scorer_of), n), dtype=bool)
        else:
            self.asked[:, episode != self.episode] = False
        self.episode = episode
        zero = np.zeros(n)
        scores = np.stack([zero if k is None else step.scores[k][:n] for k in self.scorer_of])
        new = (scores > self.taus) & ~self.asked & (episode >= 0)[None, :]
        if not new.any():
            return
        self.asked |= new
        for i, b in zip(*np.nonzero(new), strict=True):
            slot = slots[b]
            e, t = slot.episode_id, slot.t
            self.first[i][e] = t
            if (e, t) not in self.states:
                rng = step.rng_states[b]
                assert rng is not None
                row = self.policy.row(step.policy_state, int(b))
                self.states[(e, t)] = (slot.seed, slot.env.snapshot(), rng, row, slot.ret)
            k = self.scorer_of[i]
            if k is not None and (e, t, k) not in self.scorer_states:
                saved = step.scorer_states[k]
                state = None if saved is None else self.scorers[k].env_state(saved, int(b))
                self.scorer_states[(e, t, k)] = state

    def resumes(self, play: int) -> list[Resume]:
        """Where play `play`'s suffixes start, in episode order."""
        k, out = self.scorer_of[play], []
        for e, t in sorted(self.first[play].items()):
            seed, env, rng, row, ret = self.states[(e, t)]
            estimator_state = None if k is None else self.scorer_states[(e, t, k)]
            out.append(Resume(e, seed, t, env, rng, row, estimator_state, ret))
        return out


def _splice(
    alone: LoopResult, scores: np.ndarray, first: dict[int, int], suffix: LoopResult | None
) -> LoopResult:
    """One play's rows: the agent-alone rows before each episode's first query (scored by the
    play's estimator), then the suffix's rows; sorted as the loop sorts them."""
    steps = alone.steps
    ids = alone.episodes["episode_id"]
    limit = np.array([first.get(int(e), np.iinfo(np.int32).max) for e in ids], dtype=np.int64)
    row_limit = limit[np.searchsorted(ids, steps["episode_id"])]
    before = steps["t"] < row_limit
    prefix = {k: steps[k][before] for k in STEP_DTYPES}
    prefix["score"] = np.asarray(scores, dtype=np.float64)[before]
    never = limit == np.iinfo(np.int32).max
    kept = {k: alone.episodes[k][never] for k in EPISODE_DTYPES}
    if suffix is not None:
        prefix = {k: np.concatenate([prefix[k], suffix.steps[k]]) for k in STEP_DTYPES}
        kept = {k: np.concatenate([kept[k], suffix.episodes[k]]) for k in EPISODE_DTYPES}
    order = np.lexsort((prefix["t"], prefix["episode_id"]))
    first_ep = np.argsort(kept["episode_id"], kind="stable")
    return LoopResult(
        steps={k: v[order] for k, v in prefix.items()},
        episodes={k: v[first_ep] for k, v in kept.items()},
    )
