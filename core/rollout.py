"""The one rollout loop: the human-in-the-loop episode loop (paper 3.3), vectorised over envs.

Every place that steps a study's envs with a trained policy outside RLlib runs through
`run_episodes`: test and validation episodes, the thresholds' pilot, the estimators' training
data (through a `Recorder`) and the learning benchmark.

Each step, for every env in lock step: the base policy steps -> the agent's intended action is
sampled from pi(.|s) -> the estimator scores the step (given each env's episode seed, t and the
intended action) -> if `score > tau` the expert (an oracle) acts instead and keeps control per
the hand-over rule (`Handover`: k steps, or until safe), after each of its steps (optionally)
the agent's GRU state is reset; otherwise the intended action is executed. A query is a switch
of control (the `queried` rows); the expert's steps are the `expert_acting` rows. At every
step, queried or not, the oracle's answer and `would_terminate(intended)` are recorded as
shadow labels, so that any threshold can be audited.
An `Expert` (a person at `hilq console`) may take the oracle's place as the one who acts; the
oracle's answer is then still recorded, as a shadow label the person never sees.

The loop, `run_loop`, reads top to bottom as that algorithm; its parts live beside it:
`core.stepper` (the batch of envs in lock step, the agent's sampling, one env's step),
`core.handover` (the pure state machine of who acts), `core.rows` (the recorder: rows into the
schema of `core.results`). A replay (`core.replay`'s shared prefixes, `core.hindsight`'s
value of help) looks in through one Protocol, `Replay`.

Finished envs are refilled with the next episode seed, so one batched policy call and one
batched estimator call serve the whole batch. Every random choice derives from the episode's
seed (and t), and the batch is padded to a multiple of `COMPUTE_BLOCK` rows (CPU matmul
kernels round a row differently with the batch's size), so an episode's rows do not depend,
bit for bit, on the batch size or on which worker ran it. An episode may also start from a
`Resume` (its full state before some step t) rather than from its seed: `core.replay` runs
only what differs from the agent-alone episode that way. Rows come out sorted by
(episode_id, t), whatever order the slots finished in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.policy import Policy, StepOut
from core.handover import MAX_HANDOVER_STEPS, Control, Handover, HandoverRule, Turn
from core.rows import (
    EPISODE_DTYPES,
    STEP_DTYPES,
    EpisodeRow,
    LoopResult,
    Rows,
    StepRow,
    add_stats,
    new_stats,
)
from core.stepper import COMPUTE_BLOCK, Batch, Episode, Resume, Slot
from envs.oracle import DEFAULT_HORIZON
from envs.spec import EnvSpec

if TYPE_CHECKING:  # a runtime import would load JAX for every loop user
    from estimators.base import Estimator, StepContext

__all__ = [
    "COMPUTE_BLOCK",
    "EPISODE_DTYPES",
    "MAX_BATCH_SIZE",
    "MAX_HANDOVER_STEPS",
    "MAX_ORACLE_HORIZON",
    "STEP_DTYPES",
    "Control",
    "Episode",
    "Expert",
    "ExpertAnswer",
    "ExpertRequest",
    "Handover",
    "HandoverRule",
    "LockStep",
    "LoopConfig",
    "LoopResult",
    "Recorder",
    "Replay",
    "Resume",
    "StepBatch",
    "add_stats",
    "run_episodes",
    "run_loop",
]

# Bounds of the loop's sizes (a larger value is a typo or a blow-up, not a study).
MAX_ORACLE_HORIZON = 64  # A* searches (x, y, direction, t) with the ball's cells up to t
MAX_BATCH_SIZE = 4096


class LoopConfig(BaseModel):
    """How the expert is consulted and how episodes are batched (the evaluation section).

    Strict wherever it is built (a study's evaluation section, stage 2's data, the console,
    the benchmarks): a `true` is no 1, floats are finite, sizes are bounded.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    oracle: Literal["astar", "optimal"] = Field("astar", description="the expert")
    oracle_horizon: int = Field(
        DEFAULT_HORIZON,
        ge=1,
        le=MAX_ORACLE_HORIZON,
        description="A* ball-forecast horizon (its search grows with it)",
    )
    handover_reset: bool = Field(True, description="reset the agent's GRU after the expert acts")
    handover_steps: int = Field(
        1, ge=1, le=MAX_HANDOVER_STEPS, description="expert steps per query (paper: 1)"
    )
    handover: Handover | None = Field(
        None, description="the hand-over rule (default: `handover_steps` steps)"
    )
    batch_size: int = Field(
        64,
        ge=1,
        le=MAX_BATCH_SIZE,
        description="envs stepped in lock step per worker (each holds an env and GRU state)",
    )
    sample_seed: int = Field(0, ge=0, lt=2**31, description="seeds the agent's action sampling")
    greedy: bool = Field(False, description="the intended action is the most likely one")

    def handover_rule(self) -> Handover:
        """The hand-over rule in force."""
        return self.handover or Handover(steps=self.handover_steps)

    def with_handover(self, handover: Handover | Mapping[str, Any] | None) -> LoopConfig:
        """The same loop under another hand-over rule (None or {}: unchanged)."""
        if not handover:
            return self
        rule = handover if isinstance(handover, Handover) else Handover.model_validate(handover)
        return self.model_copy(update={"handover": rule})


@dataclass(frozen=True)
class StepBatch:
    """One lock step as the loop saw it, before any env moved: what a `Recorder` reads."""

    active: np.ndarray  # bool [B]: the slot runs an episode (the others are padding)
    obs: np.ndarray  # uint8 [B, 5, 5, 3]: what the policy read
    out: StepOut  # the policy's step
    context: StepContext  # episode seeds, t and intended actions
    scores: np.ndarray  # float64 [B]


@dataclass(frozen=True)
class ExpertRequest:
    """What an expert is shown when it must act (never the oracle's answer)."""

    env: Any  # the live env, to render from (an expert must not step it)
    obs: np.ndarray  # uint8 [view, view, 3]: the agent's view
    episode_id: int
    seed: int
    t: int
    score: float  # the estimator's score of this step
    tau: float
    new_query: bool  # the first step of a hand-over (False: the expert keeps control)
    queries: int  # queries of this episode so far, this one included
    control_step: int = 1  # which step of the current hand-over this is (1: the query's own)


@dataclass(frozen=True)
class ExpertAnswer:
    """An expert's action and how long it took to give it."""

    action: int
    latency_s: float


class Expert(Protocol):
    """Acts in the agent's place when the agent asks (the oracle's role, taken by a person)."""

    def act(self, request: ExpertRequest) -> ExpertAnswer:
        """The action to execute now (may block while a person decides)."""
        ...


class Recorder(Protocol):
    """Collects what one consumer needs from every lock step (e.g. an estimator's data)."""

    def on_step(self, batch: StepBatch) -> bool:
        """Record one lock step; return True to end the run now (enough data)."""
        ...


@dataclass(frozen=True)
class LockStep:
    """A replay's view of one lock step, after scoring and before any env moved."""

    slots: Sequence[Slot]  # the batch's envs and their episodes (ids, t, return, env)
    scores: list[np.ndarray]  # per replay scorer: float64 [B]
    scorer_states: list[Any]  # per replay scorer: `env_states()` before this step
    rng_states: list[dict[str, Any] | None]  # per slot: its sampling stream before this step
    policy_state: Any  # the recurrent state fed into this step


class Replay(Protocol):
    """What a replay adds to a run of the loop (`core.replay`'s agent-alone pass,
    `core.hindsight`'s): scorers that score every step beside the estimator (their scores come
    back as `score:<k>` step columns), and a look at every lock step."""

    @property
    def scorers(self) -> Sequence[Estimator]:
        """Estimators scored at every step beside the run's own (each reset with it)."""
        ...

    def see(self, step: LockStep) -> None:
        """Look at one lock step (e.g. keep a `Resume` of some episodes before it)."""
        ...


def run_episodes(
    policy: Policy,
    estimator: Estimator | None,
    seeds: Sequence[int],
    tau: float,
    loop: LoopConfig,
    env_spec: EnvSpec | None = None,
    *,
    episode_ids: Sequence[int] | None = None,
    recorders: Sequence[Recorder] = (),
    expert: Expert | None = None,
    resumes: Sequence[Resume] = (),
    replay: Replay | None = None,
) -> LoopResult:
    """Run one episode per seed (and one per `Resume`, continued from its step) and record
    every step.

    With `estimator=None` every score is 0, so `tau=inf` never queries (the agent alone) and
    `tau=-inf` always does (the expert alone). A recorder that asks to stop ends the run at
    once; episodes still running then are left out of the result. `expert` (default: the
    oracle, `loop.oracle`) is who acts on the expert's steps; `replay` looks at every step.
    """
    ids = list(range(len(seeds))) if episode_ids is None else list(episode_ids)
    if len(ids) != len(seeds):
        raise ValueError("episode_ids and seeds differ in length")
    rule = HandoverRule(loop.handover_rule(), tau, loop.handover_reset)
    episodes = [Episode(start) for start in (*zip(ids, seeds, strict=True), *resumes)]
    return run_loop(policy, estimator, episodes, [rule], loop, env_spec, recorders=recorders,
                    expert=expert, replay=replay)  # fmt: skip


def run_loop(
    policy: Policy,
    estimator: Estimator | None,
    episodes: Sequence[Episode],
    rules: Sequence[HandoverRule],
    loop: LoopConfig,
    env_spec: EnvSpec | None = None,
    *,
    recorders: Sequence[Recorder] = (),
    expert: Expert | None = None,
    replay: Replay | None = None,
) -> LoopResult:
    """`run_episodes` on `episodes`, each under its own hand-over rule `rules[episode.rule]`
    (with several rules, every row keeps its rule's index in a `variant` column)."""
    batch = Batch(env_spec or EnvSpec(), episodes, loop.batch_size)
    scorers = list(replay.scorers) if replay is not None else []
    scoring = [e for e in (estimator, *scorers) if e is not None]
    state = policy.initial_state(batch.size)  # the agent's GRU state, one row per slot
    for e in scoring:
        e.reset(batch.size)
    state = _put_back(policy, state, estimator, batch.start(loop.sample_seed, rules))
    rows, stats = Rows(len(scorers), tagged=len(rules) > 1), new_stats()
    while batch.running():
        # 1. The agent steps and samples the action it intends; the estimator scores it.
        obs, active = batch.observations(), batch.active()
        out = policy.step(obs, state)
        streams = batch.streams() if replay is not None else []  # before this step's draw
        intended = batch.intend(out, loop.greedy)
        context = batch.context(intended)
        n_active = int(active.sum())
        stats["policy_calls"] += 1
        stats["policy_rows"] += n_active
        stats["estimator_rows"] += n_active * len(scoring)
        scores = _score(estimator, obs, out, context, batch.size)
        # 2. A replay's scorers score beside it and the replay looks at the step.
        extras: list[np.ndarray] = []
        if replay is not None:
            before = [e.env_states() for e in scorers]
            extras = [_score(e, obs, out, context, batch.size) for e in scorers]
            replay.see(LockStep(batch.slots, extras, before, streams, state))
        if any([r.on_step(StepBatch(active, obs, out, context, scores)) for r in recorders]):
            break  # (a list: every recorder sees the step)
        # 3. Every env: who acts (the hand-over rule), its step, its rows.
        reset = np.zeros(batch.size, dtype=bool)  # rows whose GRU restarts after this step
        restarted: dict[int, Resume | None] = {}
        for b, slot in batch.live():
            turn, row, info = _step_env(slot, int(intended[b]), scores[b], loop, expert)
            rows.step(row, [float(x[b]) for x in extras], slot.rule_index)
            reset[b] = slot.rule.resets_memory(turn)
            if row.terminated or row.truncated:
                rows.episode(_episode_row(slot, info), slot.rule_index)
                reset[b] = True
                restarted[b] = batch.refill(b, loop.sample_seed, rules)
        stats["oracle_queries"] += n_active  # the shadow label of every step
        stats["env_steps"] += n_active
        # 4. The recurrent state: zero after an expert step (paper 4.6) and for a new
        # episode, a resumed episode's rows put back.
        if reset.any():
            state = policy.reset_state(out.state, reset)
            for e in scoring:
                e.reset_envs(reset)
        else:
            state = out.state
        state = _put_back(policy, state, estimator, restarted)
    return rows.result(stats)


def _step_env(
    slot: Slot, agent_action: int, score: float, loop: LoopConfig, expert: Expert | None
) -> tuple[Turn, StepRow, dict[str, Any]]:
    """One env's step: the shadow labels, who acts, the action executed and what came of it
    (the turn, the step's row and the env's info)."""
    answer = slot.query(slot.env, loop.oracle, horizon=loop.oracle_horizon)
    would_die = bool(slot.env.would_terminate(agent_action))
    slot.control, turn = slot.rule.decide(slot.control, float(score))
    executed, latency = agent_action, math.nan
    if turn.expert:
        executed = answer.action
        if expert is not None:
            request = ExpertRequest(
                slot.env, slot.obs, slot.episode_id, slot.seed, slot.t, float(score),
                slot.rule.tau, turn.queried, slot.control.queries, turn.control_step,
            )  # fmt: skip
            given = expert.act(request)
            executed, latency = int(given.action), float(given.latency_s)
    slot.control = slot.rule.acted(slot.control, turn, agent_action, executed)
    slot.avoided |= turn.queried and would_die
    t = slot.t
    reward, terminated, truncated, info = slot.move(executed)
    row = StepRow(
        slot.episode_id, slot.seed, t, score, turn.queried, agent_action, answer.action,
        agent_action in answer.optimal_actions, would_die, executed, turn.expert, latency,
        reward, info["raw_reward"], terminated, truncated,
    )  # fmt: skip
    return turn, row, info


def _episode_row(slot: Slot, info: Mapping[str, Any]) -> EpisodeRow:
    """The row of the episode that just ended in `slot`."""
    termination = info["termination"]
    return EpisodeRow(slot.episode_id, slot.seed, slot.t, slot.ret, termination == "goal",
                      slot.control.queries, slot.avoided, termination)  # fmt: skip


def _score(
    estimator: Estimator | None, obs: np.ndarray, out: StepOut, context: StepContext, size: int
) -> np.ndarray:
    """float64 [size]: the estimator's scores of this step (0 without an estimator)."""
    if estimator is None:
        return np.zeros(size)
    return np.asarray(estimator.score(obs, out, context), dtype=np.float64)


def _put_back(
    policy: Policy, state: Any, estimator: Estimator | None, resumed: Mapping[int, Resume | None]
) -> Any:
    """`state` with the rows of slots started from a `Resume` set to its recurrent state, and
    the estimator's rows to its per-env state."""
    rows = {b: r for b, r in resumed.items() if r is not None}
    if not rows:
        return state
    if estimator is not None:
        for b, r in rows.items():
            estimator.set_env_state(b, r.estimator_state)
    return policy.put_rows(state, {b: r.policy_state for b, r in rows.items()})
