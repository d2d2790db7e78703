"""The rollout loop's stepper: the batch of envs stepped in lock step, and one env's step.

A `Batch` holds `Slot`s (an env each, and the episode it runs) padded to a multiple of
`COMPUTE_BLOCK` rows, and the queue of episodes still to start: a finished slot is refilled
with the next one, so that one batched policy call and one batched estimator call serve the
whole batch. Each slot samples the agent's intended action from its own stream (seeded by the
loop's sampling seed and the episode's seed), so every draw derives from (seed, t).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.policy import StepOut, sample_actions
from core.handover import Control, HandoverRule
from envs.spec import EnvSpec

if TYPE_CHECKING:  # a runtime import would load JAX for every loop user
    from estimators.base import StepContext

# Every batched network call runs on a multiple of this many rows (padding rows are inactive
# slots): measured on this project's CPUs, a row's logits, GRU state and epinet score are then
# bit-identical at any batch size and position (`tests/orchestrator/test_replay.py` and
# `test_evaluation.py::test_rows_do_not_depend_on_the_batch_size_or_the_shard` check it).
COMPUTE_BLOCK = 32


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


@dataclass(frozen=True)
class Episode:
    """An episode to run: from its seed (`start`: (episode id, seed)) or from a `Resume`, under
    the run's hand-over rule number `rule`."""

    start: tuple[int, int] | Resume
    rule: int = 0


class Slot:
    """One env of the batch and the bookkeeping of the episode it is running."""

    def __init__(self, env_spec: EnvSpec):
        self.env = env_spec.make()
        self.query = env_spec.oracle()  # the env's expert (`envs.registry.EnvEntry.oracle`)
        self.active = False
        self.obs = np.zeros(self.env.observation_space.shape, dtype=np.uint8)
        self.episode_id, self.seed, self.t = -1, -1, 0

    def start(
        self, episode: Episode, sample_seed: int, rules: Sequence[HandoverRule]
    ) -> Resume | None:
        """Begin an episode from its seed, or from a `Resume` (returned, for the caller to put
        the policy's and the estimator's rows back)."""
        self.rule_index = episode.rule
        self.rule = rules[episode.rule]
        start = episode.start
        if isinstance(start, Resume):
            self.obs = self.env.restore(start.env)
            self.episode_id, self.seed, self.t = start.episode_id, start.seed, start.t
            self.rng = np.random.default_rng([sample_seed, start.seed])
            self.rng.bit_generator.state = start.rng
            self.ret = start.ret
        else:
            episode_id, seed = start
            self.obs, _ = self.env.reset(seed=seed)
            self.episode_id, self.seed, self.t = episode_id, seed, 0
            self.rng = np.random.default_rng([sample_seed, seed])
            self.ret = 0.0
        self.control = Control()  # the agent in control, no query yet
        self.avoided = False  # a query came where the intended action would have ended it
        self.active = True
        return start if isinstance(start, Resume) else None

    def move(self, action: int) -> tuple[float, bool, bool, dict[str, Any]]:
        """Step the env with `action`: (reward, terminated, truncated, info); the slot's obs,
        return and t follow."""
        self.obs, reward, terminated, truncated, info = self.env.step(action)
        self.ret += reward
        self.t += 1
        return float(reward), bool(terminated), bool(truncated), info


class Batch:
    """The envs stepped in lock step (padded to `COMPUTE_BLOCK` rows) and the episodes queued."""

    def __init__(self, env_spec: EnvSpec, episodes: Sequence[Episode], batch_size: int):
        self.queue = list(episodes)[::-1]
        n_envs = max(1, min(batch_size, len(self.queue)))
        self.size = -(-n_envs // COMPUTE_BLOCK) * COMPUTE_BLOCK  # the rest are padding rows
        self.slots = [Slot(env_spec) for _ in range(n_envs)]
        self.pad = np.zeros((self.size - n_envs, *self.slots[0].obs.shape), dtype=np.uint8)

    def start(self, sample_seed: int, rules: Sequence[HandoverRule]) -> dict[int, Resume | None]:
        """Start the first episodes, one per slot (those resumed are returned by slot)."""
        started = [s.start(self.queue.pop(), sample_seed, rules) for s in self.slots if self.queue]
        return dict(enumerate(started))

    def refill(self, b: int, sample_seed: int, rules: Sequence[HandoverRule]) -> Resume | None:
        """Slot `b`'s episode ended: start the next queued one there, if any is left."""
        self.slots[b].active = False
        if not self.queue:
            return None
        return self.slots[b].start(self.queue.pop(), sample_seed, rules)

    def running(self) -> bool:
        """Whether any slot runs an episode."""
        return any(s.active for s in self.slots)

    def live(self) -> Iterator[tuple[int, Slot]]:
        """The slots running an episode at the start of this lock step, with their rows."""
        return ((b, s) for b, s in enumerate(list(self.slots)) if s.active)

    def observations(self) -> np.ndarray:
        """uint8 [size, ...]: what every slot's agent sees (padding rows zero)."""
        return np.concatenate([np.stack([s.obs for s in self.slots]), self.pad])

    def active(self) -> np.ndarray:
        """bool [size]: the rows that run an episode."""
        active = np.zeros(self.size, dtype=bool)
        active[: len(self.slots)] = [s.active for s in self.slots]
        return active

    def streams(self) -> list[dict[str, Any] | None]:
        """Each slot's sampling stream before this step's draw (None: not running)."""
        return [s.rng.bit_generator.state if s.active else None for s in self.slots]

    def intend(self, out: StepOut, greedy: bool) -> np.ndarray:
        """int [size]: the agent's intended actions, sampled from pi(.|s) by each slot's
        stream (drawn even when `greedy` takes the most likely one, to keep the streams)."""
        uniforms = np.zeros(self.size)
        uniforms[: len(self.slots)] = [s.rng.random() if s.active else 0.0 for s in self.slots]
        return out.logits.argmax(axis=1) if greedy else sample_actions(out.probs, uniforms)

    def context(self, intended: np.ndarray) -> StepContext:
        """What the estimator is told of each row: its episode's seed, t and intended action."""
        from estimators.base import StepContext

        n_pad = len(self.pad)
        return StepContext(
            episode_seed=np.array([s.seed for s in self.slots] + [-1] * n_pad, dtype=np.int64),
            t=np.array([s.t for s in self.slots] + [0] * n_pad, dtype=np.int64),
            intended=intended.astype(np.int64),
        )
