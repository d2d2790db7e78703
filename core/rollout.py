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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents.policy import Policy, StepOut, sample_actions
from envs.oracle import DEFAULT_HORIZON
from envs.spec import EnvSpec

if TYPE_CHECKING:  # a runtime import would load JAX for every loop user
    from estimators.base import Estimator, StepContext


# Bounds of the loop's sizes (a larger value is a typo or a blow-up, not a study): an episode
# lasts at most `envs.hazard_grid.MAX_STEPS` steps, so no hand-over needs more.
MAX_HANDOVER_STEPS = 1000
MAX_ORACLE_HORIZON = 64  # A* searches (x, y, direction, t) with the ball's cells up to t
MAX_BATCH_SIZE = 4096
# Every batched network call runs on a multiple of this many rows (padding rows are inactive
# slots): measured on this project's CPUs, a row's logits, GRU state and epinet score are then
# bit-identical at any batch size and position (`tests/orchestrator/test_replay.py` and
# `test_evaluation.py::test_rows_do_not_depend_on_the_batch_size_or_the_shard` check it).
COMPUTE_BLOCK = 32


class Handover(BaseModel):
    """How long the expert keeps control after a query (a switch of control).

    `steps`: the expert acts `steps` steps, then hands back (paper: 1). `until_safe`: the expert
    keeps control until, at a later step, the score has fallen to the release level
    (`tau - (1 - release_fraction) * |tau|`, i.e. `release_fraction * tau` for tau > 0), or the
    agent's intended action has matched the expert's for `agree_steps` consecutive expert steps,
    or it has acted `max_steps` steps. The agent keeps stepping (and is scored) meanwhile.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    rule: Literal["steps", "until_safe"] = Field("steps", description="steps | until_safe")
    steps: int = Field(1, ge=1, le=MAX_HANDOVER_STEPS, description="steps: expert steps per query")
    release_fraction: float = Field(
        0.5, ge=0, le=1, description="until_safe: hand back once the score is this far down"
    )
    agree_steps: int = Field(
        2,
        ge=1,
        le=MAX_HANDOVER_STEPS,
        description="until_safe: or once the agent agreed with the expert this often",
    )
    max_steps: int = Field(
        8, ge=1, le=MAX_HANDOVER_STEPS, description="until_safe: the most expert steps per query"
    )

    def release_level(self, tau: float) -> float:
        """The score at or below which `until_safe` hands control back."""
        return tau - (1.0 - self.release_fraction) * abs(tau)

    def label(self) -> str:
        """A short description for reports."""
        if self.rule == "steps":
            return f"{self.steps} step(s)"
        return (
            f"until safe (score <= {self.release_fraction:g} tau, or {self.agree_steps} "
            f"agreeing steps, at most {self.max_steps})"
        )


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
class Resume:
    """An episode's full state before step `t`: a run started from it continues the episode
    exactly as a run from its seed would have, had the agent acted alone up to `t`."""

    episode_id: int
    seed: int
    t: int
    env: Any  # the env's `snapshot()` before step t
    rng: dict[str, Any]  # the agent's sampling stream before step t's draw
    policy_state: Any  # the agent's recurrent state fed into step t (`Policy.row`)
    estimator_state: Any  # the estimator's per-env state before step t (`env_state`)
    ret: float  # the return so far (a running sum, in the loop's order)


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


class _Slot:
    """One env of the batch and the bookkeeping of the episode it is running."""

    def __init__(self, env_spec: EnvSpec):
        self.env = env_spec.make()
        self.query = env_spec.oracle()  # the env's expert (`envs.registry.EnvEntry.oracle`)
        self.active = False
        self.obs = np.zeros(self.env.observation_space.shape, dtype=np.uint8)
        self.episode_id, self.seed, self.t = -1, -1, 0

    def start(self, item: _Item, sample_seed: int, variants: Sequence[_Variant]) -> Resume | None:
        """Begin an episode from its seed, or from a `Resume` (returned, for the caller to put
        the policy's and the estimator's rows back), under variant `k` of the run."""
        if isinstance(item, tuple) and isinstance(item[0], Resume):
            item, self.variant = item
        else:
            self.variant = 0
        self.tau, self.rule, self.release = variants[self.variant]
        if isinstance(item, Resume):
            self.obs = self.env.restore(item.env)
            self.episode_id, self.seed, self.t = item.episode_id, item.seed, item.t
            self.rng = np.random.default_rng([sample_seed, item.seed])
            self.rng.bit_generator.state = item.rng
            self.ret = item.ret
        else:
            episode_id, seed = item
            self.obs, _ = self.env.reset(seed=seed)
            self.episode_id, self.seed, self.t = episode_id, seed, 0
            self.rng = np.random.default_rng([sample_seed, seed])
            self.ret = 0.0
        self.n_queries, self.avoided = 0, False
        # The hand-over in progress: the expert in control, its steps so far, and the
        # agent's current run of intended actions that matched the expert's.
        self.control, self.control_steps, self.agreed = False, 0, 0
        self.active = True
        return item if isinstance(item, Resume) else None


# A queue item: (episode id, seed), a `Resume`, or a `Resume` under variant k of the run.
_Item = tuple[int, int] | Resume | tuple[Resume, int]
_Variant = tuple[float, Handover, float]  # tau, the hand-over rule, its release level


def _variant(tau: float, rule: Handover) -> _Variant:
    """A (tau, rule) pair with its release level."""
    if np.isnan(tau):
        raise ValueError(f"tau must be a number or +-inf, got {tau}")
    return tau, rule, rule.release_level(tau) if np.isfinite(tau) else -np.inf


@dataclass(frozen=True)
class _Watch:
    """A shared pass's view of one lock step, for `core.replay` (after scoring, before the
    envs move): the extra scorers' scores, their per-env states and the slots' sampling
    streams before this step, and the policy's input state."""

    scores: list[np.ndarray]  # per extra scorer: float64 [B]
    scorer_states: list[Any]  # per extra scorer: `env_states()` before this step
    rng_states: list[dict[str, Any] | None]  # per slot
    policy_state: Any  # the state fed into this step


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
) -> LoopResult:
    """Run one episode per seed (and one per `Resume`, continued from its step) and record
    every step.

    With `estimator=None` every score is 0, so `tau=inf` never queries (the agent alone) and
    `tau=-inf` always does (the expert alone). A recorder that asks to stop ends the run at
    once; episodes still running then are left out of the result. `expert` (default: the
    oracle, `loop.oracle`) is who acts on the expert's steps.
    """
    return _run(policy, estimator, seeds, tau, loop, env_spec, episode_ids, recorders, expert,
                resumes)  # fmt: skip


def _run(
    policy: Policy,
    estimator: Estimator | None,
    seeds: Sequence[int],
    tau: float,
    loop: LoopConfig,
    env_spec: EnvSpec | None,
    episode_ids: Sequence[int] | None,
    recorders: Sequence[Recorder],
    expert: Expert | None,
    resumes: Sequence[Resume],
    scorers: Sequence[Estimator] = (),
    watch: Callable[[list[_Slot], _Watch], None] | None = None,
    variants: Sequence[tuple[float, Handover]] = (),
    tagged: Sequence[tuple[Resume, int]] = (),
) -> LoopResult:
    """`run_episodes`, and for `core.replay`: `scorers` score every step beside the
    estimator (their scores come back as `score:<k>` step columns) and `watch` sees each lock
    step after scoring (the shared pass); `tagged` resumes run under `variants[k]` (tau, rule)
    instead of (tau, the loop's rule), their rows marked by a `variant` column (suffixes of
    several arms in one batch)."""
    from estimators.base import StepContext

    env_spec = env_spec or EnvSpec()
    ids = list(range(len(seeds))) if episode_ids is None else list(episode_ids)
    if len(ids) != len(seeds):
        raise ValueError("episode_ids and seeds differ in length")
    rules = [_variant(tau, loop.handover_rule())]
    rules += [_variant(v_tau, v_rule) for v_tau, v_rule in variants]
    tagged = [(r, k + 1) for r, k in tagged]
    queue: list[_Item] = [*zip(ids, seeds, strict=True), *resumes, *tagged][::-1]
    n_envs = max(1, min(loop.batch_size, len(queue)))
    n_slots = -(-n_envs // COMPUTE_BLOCK) * COMPUTE_BLOCK  # the rest are padding rows
    slots = [_Slot(env_spec) for _ in range(n_envs)]
    pad = np.zeros((n_slots - n_envs, *slots[0].obs.shape), dtype=np.uint8)
    state = policy.initial_state(n_slots)
    scoring = [e for e in (estimator, *scorers) if e is not None]
    for e in scoring:
        e.reset(n_slots)
    started = [slot.start(queue.pop(), loop.sample_seed, rules) for slot in slots if queue]
    state = _put_back(policy, state, estimator, dict(enumerate(started)))
    steps: dict[str, list] = {k: [] for k in STEP_DTYPES}
    extra: list[list[float]] = [[] for _ in scorers]
    episodes: dict[str, list] = {k: [] for k in EPISODE_DTYPES}
    stats = dict.fromkeys(("env_steps", "policy_rows", "policy_calls", "estimator_rows"), 0)
    stats["oracle_queries"] = 0
    step_variant: list[int] = []
    episode_variant: list[int] = []

    while any(s.active for s in slots):
        obs = np.concatenate([np.stack([s.obs for s in slots]), pad])
        out = policy.step(obs, state)
        active = np.zeros(n_slots, dtype=bool)
        active[:n_envs] = [s.active for s in slots]
        rng_states = (  # a shared pass keeps the sampling streams from before this step
            [s.rng.bit_generator.state if s.active else None for s in slots] if watch else []
        )
        uniforms = np.zeros(n_slots)
        uniforms[:n_envs] = [s.rng.random() if s.active else 0.0 for s in slots]
        intended = out.logits.argmax(axis=1) if loop.greedy else sample_actions(out.probs, uniforms)
        context = StepContext(
            episode_seed=np.array([s.seed for s in slots] + [-1] * len(pad), dtype=np.int64),
            t=np.array([s.t for s in slots] + [0] * len(pad), dtype=np.int64),
            intended=intended.astype(np.int64),
        )
        n_active = int(active.sum())
        stats["policy_calls"] += 1
        stats["policy_rows"] += n_active
        stats["estimator_rows"] += n_active * len(scoring)
        scores = (
            np.zeros(n_slots)
            if estimator is None
            else np.asarray(estimator.score(obs, out, context), dtype=np.float64)
        )
        if watch is not None:
            before = [e.env_states() for e in scorers]
            extras = [np.asarray(e.score(obs, out, context), dtype=np.float64) for e in scorers]
            watch(slots, _Watch(extras, before, rng_states, state))
        batch = StepBatch(active, obs, out, context, scores)
        if any([r.on_step(batch) for r in recorders]):  # a list: every recorder sees the step
            break
        expert_acted = np.zeros(n_slots, dtype=bool)
        refill = np.zeros(n_slots, dtype=bool)
        restarted: dict[int, Resume | None] = {}
        for b, slot in enumerate(slots):
            if not slot.active:
                continue
            stats["oracle_queries"] += 1
            stats["env_steps"] += 1
            answer = slot.query(slot.env, loop.oracle, horizon=loop.oracle_horizon)
            agent_action = int(intended[b])
            would_die = slot.env.would_terminate(agent_action)
            rule = slot.rule
            if slot.control and _hands_back(rule, slot, float(scores[b]), slot.release):
                slot.control = False
            queried = bool(scores[b] > slot.tau) and not slot.control
            if queried:
                slot.control, slot.control_steps, slot.agreed = True, 0, 0
            executed, latency = agent_action, np.nan
            if slot.control:
                executed = answer.action
                if expert is not None:
                    request = ExpertRequest(
                        slot.env, slot.obs, slot.episode_id, slot.seed, slot.t, float(scores[b]),
                        slot.tau, queried, slot.n_queries + queried, slot.control_steps + 1,
                    )  # fmt: skip
                    given = expert.act(request)
                    executed, latency = int(given.action), float(given.latency_s)
            expert_acted[b] = slot.control
            if slot.control:
                slot.control_steps += 1
                slot.agreed = slot.agreed + 1 if agent_action == executed else 0
                cap = rule.steps if rule.rule == "steps" else rule.max_steps
                slot.control = slot.control_steps < cap
            slot.obs, reward, terminated, truncated, info = slot.env.step(executed)
            slot.ret += reward
            slot.n_queries += queried
            slot.avoided |= queried and would_die
            for key, value in (
                ("episode_id", slot.episode_id),
                ("seed", slot.seed),
                ("t", slot.t),
                ("score", scores[b]),
                ("queried", queried),
                ("agent_action", agent_action),
                ("oracle_action", answer.action),
                ("agent_action_optimal", agent_action in answer.optimal_actions),
                ("agent_would_terminate", would_die),
                ("executed_action", executed),
                ("expert_acting", expert_acted[b]),
                ("answer_latency_s", latency),
                ("reward", reward),
                ("raw_reward", info["raw_reward"]),
                ("terminated", terminated),
                ("truncated", truncated),
            ):
                steps[key].append(value)
            if watch is not None:
                for k, column in enumerate(extra):
                    column.append(extras[k][b])
            step_variant.append(slot.variant)
            slot.t += 1
            if terminated or truncated:
                for key, value in (
                    ("episode_id", slot.episode_id),
                    ("seed", slot.seed),
                    ("length", slot.t),
                    ("return", slot.ret),
                    ("success", info["termination"] == "goal"),
                    ("n_queries", slot.n_queries),
                    ("terminal_avoided", slot.avoided),
                    ("termination", info["termination"]),
                ):
                    episodes[key].append(value)
                episode_variant.append(slot.variant)
                slot.active = False
                refill[b] = True
                if queue:
                    restarted[b] = slot.start(queue.pop(), loop.sample_seed, rules)
        # The agent's GRU restarts after each expert step (paper 4.6) and with a new episode.
        reset_rows = refill | (expert_acted if loop.handover_reset else False)
        state = policy.reset_state(out.state, reset_rows) if reset_rows.any() else out.state
        if reset_rows.any():
            for e in scoring:
                e.reset_envs(reset_rows)
        state = _put_back(policy, state, estimator, restarted)

    step_cols = _columns(steps, STEP_DTYPES)
    for k, column in enumerate(extra):
        step_cols[f"score:{k}"] = np.asarray(column, dtype=np.float64)
    episode_cols = _columns(episodes, EPISODE_DTYPES)
    if variants:
        step_cols["variant"] = np.asarray(step_variant, dtype=np.int64) - 1
        episode_cols["variant"] = np.asarray(episode_variant, dtype=np.int64) - 1
    finished = np.isin(step_cols["episode_id"], episode_cols["episode_id"])
    if not finished.all():  # a recorder stopped the run: drop the unfinished episodes
        step_cols = {k: v[finished] for k, v in step_cols.items()}
    tag = step_cols.get("variant", np.zeros(len(step_cols["t"]), dtype=np.int64))
    order = np.lexsort((step_cols["t"], step_cols["episode_id"], tag))
    no_tag = np.zeros(len(episode_cols["episode_id"]), dtype=np.int64)
    episode_tag = episode_cols.get("variant", no_tag)
    first = np.lexsort((episode_cols["episode_id"], episode_tag))
    return LoopResult(
        steps={k: v[order] for k, v in step_cols.items()},
        episodes={k: v[first] for k, v in episode_cols.items()},
        stats=stats,
    )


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


def _hands_back(rule: Handover, slot: _Slot, score: float, release: float) -> bool:
    """Whether the expert, in control since an earlier step, hands back before this one."""
    if rule.rule == "steps":
        return False  # the step count alone ends it (after the expert's last step)
    return score <= release or slot.agreed >= rule.agree_steps


def _columns(rows: dict[str, list], dtypes: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=dtypes[k]) for k, v in rows.items()}
