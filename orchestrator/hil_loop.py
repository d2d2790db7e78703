"""The human-in-the-loop episode loop (paper section 3.3), vectorised over a batch of envs.

Each step, for every env in lock step: the base policy steps -> the agent's intended action is
sampled from pi(.|s) -> the estimator scores the step -> if `score > tau` the expert (an
oracle) acts instead, and (optionally) the agent's GRU state is reset; else the intended action
is executed. At every step, queried or not, the oracle's answer and `would_terminate(intended)`
are recorded as shadow labels, so that any threshold can be audited afterwards.

Finished envs are refilled with the next episode seed, so one batched policy call and one
batched estimator call serve the whole batch. Every random choice is seeded per episode, so a
shard's rows do not depend on the batch size or on which actor ran it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from agents.policy import Policy, sample_actions
from envs import HazardGridEnv
from envs.oracle import DEFAULT_HORIZON, query

if TYPE_CHECKING:  # a runtime import would load JAX for every loop user
    from estimators.base import Estimator

STEP_COLUMNS = (
    "episode_id",
    "seed",
    "t",
    "score",
    "queried",
    "agent_action",
    "oracle_action",
    "agent_action_optimal",
    "agent_would_terminate",
    "executed_action",
    "expert_acting",
    "reward",
    "raw_reward",
    "terminated",
    "truncated",
)
EPISODE_COLUMNS = (
    "episode_id",
    "seed",
    "length",
    "return",
    "success",
    "n_queries",
    "terminal_avoided",
    "termination",
)


@dataclass(frozen=True)
class LoopSettings:
    """How the expert is consulted and how episodes are batched."""

    oracle: Literal["astar", "optimal"] = "astar"
    oracle_horizon: int = DEFAULT_HORIZON
    handover_reset: bool = True  # reset the agent's GRU after the expert acted (the paper's)
    handover_steps: int = 1  # the expert keeps control for this many steps per query
    batch_size: int = 64  # envs stepped in lock step
    sample_seed: int = 0  # seeds the agent's action sampling (with each episode's seed)
    greedy: bool = False  # the agent's intended action is its most likely one, not a sample
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.handover_steps < 1:
            raise ValueError(f"handover_steps must be at least 1, got {self.handover_steps}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")


@dataclass
class LoopResult:
    """Column arrays for the `steps` and `episodes` datasets (without study/method/split/tau)."""

    steps: dict[str, np.ndarray]
    episodes: dict[str, np.ndarray]

    @property
    def n_episodes(self) -> int:
        """How many episodes ran."""
        return len(self.episodes["episode_id"])


class _Slot:
    """One env of the batch and the bookkeeping of the episode it is running."""

    def __init__(self, env_kwargs: dict[str, Any]):
        self.env = HazardGridEnv(**env_kwargs)
        self.active = False
        self.obs = np.zeros(self.env.observation_space.shape, dtype=np.uint8)

    def start(self, episode_id: int, seed: int, sample_seed: int) -> None:
        self.obs, _ = self.env.reset(seed=seed)
        self.episode_id, self.seed, self.t = episode_id, seed, 0
        self.rng = np.random.default_rng([sample_seed, seed])
        self.ret, self.n_queries, self.avoided, self.expert_left = 0.0, 0, False, 0
        self.active = True


def run_episodes(
    policy: Policy,
    estimator: Estimator | None,
    seeds: Sequence[int],
    tau: float,
    settings: LoopSettings,
    episode_ids: Sequence[int] | None = None,
    on_episode: Callable[[int], None] | None = None,
) -> LoopResult:
    """Run one episode per seed and record every step.

    With `estimator=None` every score is 0, so `tau=inf` never queries (the agent alone) and
    `tau=-inf` always does (the expert alone).
    """
    if not np.isfinite(tau) and not np.isinf(tau):
        raise ValueError(f"tau must be a number or +-inf, got {tau}")
    ids = list(range(len(seeds))) if episode_ids is None else list(episode_ids)
    if len(ids) != len(seeds):
        raise ValueError("episode_ids and seeds differ in length")
    queue = list(zip(ids, seeds, strict=True))[::-1]
    n_slots = max(1, min(settings.batch_size, len(queue)))
    slots = [_Slot(settings.env_kwargs) for _ in range(n_slots)]
    for slot in slots:
        if queue:
            slot.start(*queue.pop(), settings.sample_seed)
    state = policy.initial_state(n_slots)
    if estimator is not None:
        estimator.reset(n_slots)
    steps: dict[str, list] = {k: [] for k in STEP_COLUMNS}
    episodes: dict[str, list] = {k: [] for k in EPISODE_COLUMNS}

    while any(s.active for s in slots):
        obs = np.stack([s.obs for s in slots])
        out = policy.step(obs, state)
        uniforms = np.array([s.rng.random() if s.active else 0.0 for s in slots])
        intended = (
            out.logits.argmax(axis=1) if settings.greedy else sample_actions(out.probs, uniforms)
        )
        scores = (
            np.zeros(n_slots)
            if estimator is None
            else np.asarray(estimator.score(obs, out), dtype=np.float64)
        )
        expert_acted = np.zeros(n_slots, dtype=bool)
        refill = np.zeros(n_slots, dtype=bool)
        for b, slot in enumerate(slots):
            if not slot.active:
                continue
            answer = query(slot.env, settings.oracle, horizon=settings.oracle_horizon)
            agent_action = int(intended[b])
            would_die = slot.env.would_terminate(agent_action)
            queried = bool(scores[b] > tau) and slot.expert_left == 0
            if queried:
                slot.expert_left = settings.handover_steps
            executed = answer.action if slot.expert_left > 0 else agent_action
            expert_acted[b] = slot.expert_left > 0
            slot.expert_left = max(0, slot.expert_left - 1)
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
                ("reward", reward),
                ("raw_reward", info["raw_reward"]),
                ("terminated", terminated),
                ("truncated", truncated),
            ):
                steps[key].append(value)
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
                if on_episode is not None:
                    on_episode(1)
                slot.active = False
                refill[b] = True
                if queue:
                    slot.start(*queue.pop(), settings.sample_seed)
        reset_rows = refill | (expert_acted if settings.handover_reset else False)
        state = policy.reset_state(out.state, reset_rows) if reset_rows.any() else out.state
        if estimator is not None and reset_rows.any():
            estimator.reset_envs(reset_rows)

    return LoopResult(
        steps=_columns(steps, STEP_DTYPES), episodes=_columns(episodes, EPISODE_DTYPES)
    )


STEP_DTYPES = {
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
    "reward": np.float64,
    "raw_reward": np.float64,
    "terminated": np.bool_,
    "truncated": np.bool_,
}
EPISODE_DTYPES = {
    "episode_id": np.int64,
    "seed": np.int64,
    "length": np.int32,
    "return": np.float64,
    "success": np.bool_,
    "n_queries": np.int32,
    "terminal_avoided": np.bool_,
    "termination": object,
}


def _columns(rows: dict[str, list], dtypes: dict[str, Any]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v, dtype=dtypes[k]) for k, v in rows.items()}
