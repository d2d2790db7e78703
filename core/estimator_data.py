"""The study's side of a stage-2 fit: `StudyFitData`, `estimators.fit_data.FitData` over the one
rollout loop, handed to each fit in its `FitJob`.

Agent alone (`agent_alone`): the frozen agent plays alone (tau = +inf, no estimator) on the
fit's episode seeds, exactly as in a test episode; a `FeatureRecorder` keeps what the policy
computed at the first `n_steps` steps (in lock-step order), then ends the run.

In the loop (`in_loop`): the agent plays with a random query at a small per-step rate (the
expert takes over per the study's hand-over rule and the GRU resets after it, as in a test
episode), so the states that follow a hand-over are in the data; the recorded steps come with
the loop's own rows of the same steps (its shadow columns label them).

Hindsight (`hindsight`): the agent plays alone on its seeds and each of its steps is replayed
with the expert in control (`core.hindsight`); the help table's rows come with the recorded
inputs and are kept beside the fit's file (`core.help_data`, split `fit`).

`collect_features`, `collect_risk_data`, `fit_epinet` and `fit_risk_stage` are the epinet's and
the risk fit's data and fits by their signatures before `FitData` (tests, benchmarks).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.policy import Policy
from core import help_data
from core.atomic import atomic_write
from core.hindsight import DEFAULT_CHUNK, fold_replays, help_replays
from core.results import shard_name
from core.rollout import LoopConfig, StepBatch, add_stats, run_episodes
from envs.spec import EnvSpec
from estimators.base import EstimatorError
from estimators.epinet import EpinetStageConfig, FitResult
from estimators.epinet.stage import fit_stage as fit_epinet_stage
from estimators.fit_data import AgentSteps, HindsightSteps, LoopSteps
from estimators.risk import RiskData, RiskFitResult, RiskStageConfig
from estimators.risk.stage import fit_stage as fit_risk_network_stage
from estimators.risk.stage import risk_data
from estimators.simple import RandomConfig, RandomEstimator

FeatureData = AgentSteps  # its name before fits asked through `estimators.fit_data`
HELP_GUESS_LENGTH = 16  # steps per episode, before the first chunk tells


def _step_columns(batch: StepBatch, rows: np.ndarray) -> tuple[np.ndarray, ...]:
    """The `AgentSteps` columns of a lock step's `rows`."""
    out, ctx = batch.out, batch.context
    return (out.features[rows], out.entropy[rows].astype(np.float32), batch.obs[rows],
            ctx.episode_seed[rows], ctx.t[rows], out.logits[rows], ctx.intended[rows])  # fmt: skip


def _concat(parts: list[tuple[np.ndarray, ...]]) -> list[np.ndarray]:
    """Recorded lock steps' columns, concatenated column by column."""
    return [np.concatenate(c) for c in zip(*parts, strict=True)]


@dataclass
class FeatureRecorder:
    """A `Recorder` keeping the active envs' features and entropies until it holds `n_steps`
    (`whole_episodes`: until the episodes that have finished hold at least `n_steps`, so that
    labels drawn from the episodes' ends cover them all)."""

    n_steps: int
    whole_episodes: bool = False
    _parts: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    _count: int = 0
    _open: dict[int, tuple[int, int]] = field(default_factory=dict)  # slot -> (seed, rows)

    def on_step(self, batch: StepBatch) -> bool:
        """Keep this lock step's active rows (as many as still fit); stop when full."""
        if self.whole_episodes:
            self._count += self._finished_rows(batch)
            if self._count >= self.n_steps:
                return True  # the loop stops before this step: its rows are not recorded
            rows = np.flatnonzero(batch.active)
            for b in rows.tolist():
                seed, n = self._open[b]
                self._open[b] = (seed, n + 1)
        else:
            rows = np.flatnonzero(batch.active)[: self.n_steps - self._count]
        self._parts.append(_step_columns(batch, rows))
        if not self.whole_episodes:
            self._count += rows.size
        return self._count >= self.n_steps

    def _finished_rows(self, batch: StepBatch) -> int:
        """Rows of the episodes that ended since the last step (a slot's seed changed, or it
        went idle); opens this step's new episodes."""
        done = 0
        seeds = batch.context.episode_seed
        for b in range(len(batch.active)):
            seed = int(seeds[b]) if batch.active[b] else None
            previous = self._open.get(b)
            if previous is not None and previous[0] != seed:
                done += previous[1]
                del self._open[b]
            if seed is not None and b not in self._open:
                self._open[b] = (seed, 0)
        return done

    def data(self) -> AgentSteps:
        """Everything recorded, in lock-step order."""
        # A run that ended by itself finished every episode it had open.
        count = self._count + sum(n for _, n in self._open.values())
        if count < self.n_steps:
            raise EstimatorError(
                f"the rollout ended after {count} of {self.n_steps} steps: give it more "
                "episode seeds"
            )
        return AgentSteps(*_concat(self._parts))


@dataclass
class _StepInputs:
    """A `Recorder` keeping every active row's `AgentSteps` columns, never stopping the run."""

    parts: list[tuple[np.ndarray, ...]] = field(default_factory=list)

    def on_step(self, batch: StepBatch) -> bool:
        """Keep this lock step's active rows."""
        self.parts.append(_step_columns(batch, np.flatnonzero(batch.active)))
        return False

    def data(self) -> AgentSteps:
        """Everything recorded, sorted by (seed, t)."""
        steps = AgentSteps(*_concat(self.parts))
        order = np.lexsort((steps.t, steps.episode_seed))
        return AgentSteps(*(c[order] for c in _astuple(steps)))


def _astuple(steps: AgentSteps) -> tuple[np.ndarray, ...]:
    """An `AgentSteps`' columns in field order (no copies)."""
    return tuple(getattr(steps, f.name) for f in dataclasses.fields(steps))


def collect_features(
    policy: Policy, n_steps: int, seeds: range, loop: LoopConfig, env_spec: EnvSpec
) -> AgentSteps:
    """The frozen `policy` alone on episodes `seeds` until `n_steps` steps are recorded.

    Every episode lasts at least one step, so `len(seeds) >= n_steps` always suffices.
    """
    recorder = FeatureRecorder(n_steps)
    run_episodes(policy, None, list(seeds), np.inf, loop, env_spec, recorders=[recorder])
    return recorder.data()


@dataclass(frozen=True, eq=False)
class StudyFitData:
    """`estimators.fit_data.FitData` for one fit of one acting agent, over the rollout loop."""

    policy: Policy  # the frozen acting agent
    loop: LoopConfig  # the study's evaluation loop (expert, hand-over, GRU reset)
    env_spec: EnvSpec  # the study's env
    first_seed: int  # the fit's first episode seed
    out_path: Path  # where `publish` writes the parameter file
    agent: str = "agent"  # the acting agent's name (the help rows' partition)
    rows_root: Path | None = None  # where `hindsight` keeps the help rows (None: nowhere)

    @property
    def feature_dim(self) -> int:
        """The size of the policy's GRU output."""
        return int(self.policy.config.gru_hidden)

    @property
    def hazards(self) -> frozenset[str]:
        """The env's terminal failures (as the env declares them)."""
        return frozenset(self.env_spec.entry.constructor().hazards)

    @property
    def env(self) -> dict:
        """The env's description, for the params file's metadata."""
        return self.env_spec.describe()

    def _loop(self, sample_seed: int) -> LoopConfig:
        """The evaluation's loop with the fit's own action sampling."""
        return self.loop.model_copy(update={"sample_seed": sample_seed})

    def agent_alone(self, n_steps: int, sample_seed: int) -> AgentSteps:
        """The first `n_steps` steps of the agent alone (the expert and hand-over play no part;
        the batch size changes no row)."""
        loop = LoopConfig(batch_size=self.loop.batch_size, sample_seed=sample_seed)
        seeds = range(self.first_seed, self.first_seed + n_steps)
        return collect_features(self.policy, n_steps, seeds, loop, self.env_spec)

    def in_loop(
        self, n_steps: int, query_prob: float, query_seed: int, sample_seed: int
    ) -> LoopSteps:
        """At least `n_steps` steps (whole episodes) in the loop, querying at random."""
        recorder = FeatureRecorder(n_steps, whole_episodes=True)
        seeds = list(range(self.first_seed, self.first_seed + n_steps))
        querying = RandomEstimator(RandomConfig(seed=query_seed))
        tau = 1.0 - query_prob  # random scores are U[0, 1)
        result = run_episodes(self.policy, querying, seeds, tau, self._loop(sample_seed),
                              self.env_spec, recorders=[recorder])  # fmt: skip
        rec = recorder.data()
        # The loop leaves out the episodes the stop cut short and sorts its rows by (episode,
        # t), here (seed, t): the recorded rows of the finished ones, so sorted, are its rows.
        # The data keep the recorder's order (lock step, then slot), in which the fit has
        # always drawn its minibatches.
        rows = np.flatnonzero(np.isin(rec.episode_seed, result.episodes["seed"]))
        order = np.lexsort((rec.t[rows], rec.episode_seed[rows]))
        if not (
            np.array_equal(rec.episode_seed[rows][order], result.steps["seed"])
            and np.array_equal(rec.t[rows][order], result.steps["t"])
        ):
            raise EstimatorError("the recorded steps do not line up with the loop's rows")
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        # the loop's rows in the data's order
        result = result.take(inverse, np.arange(result.n_episodes))
        inputs = AgentSteps(*(c[rows] for c in _astuple(rec)))
        return LoopSteps(inputs, result.steps, result.episodes)

    def hindsight(self, n_steps: int, sample_seed: int) -> HindsightSteps:
        """At least `n_steps` agent-alone states (whole episodes), each replayed with help."""
        first_seed, loop = self.first_seed, self._loop(sample_seed)
        seed, have, stats = first_seed, 0, {}
        inputs, tables = [], []
        while have < n_steps:
            # Episodes enough for the states still wanted, at the mean length so far (a guess
            # of HELP_GUESS_LENGTH steps before any): the overshoot is about one episode.
            length = have / (seed - first_seed) if seed > first_seed else HELP_GUESS_LENGTH
            n = max(1, min(DEFAULT_CHUNK, math.ceil((n_steps - have) / length)))
            recorder = _StepInputs()
            first = seed - first_seed  # episode ids count from the first seed
            part, cost = help_replays(self.policy, list(range(seed, seed + n)), loop,
                                      self.env_spec, episode_ids=list(range(first, first + n)),
                                      recorders=[recorder])  # fmt: skip
            add_stats(stats, cost)
            table = fold_replays(part)
            order = np.lexsort((table["t"], table["seed"]))
            tables.append({k: v[order] for k, v in table.items()})
            inputs.append(_astuple(recorder.data()))
            have += len(table["t"])
            seed += n
        table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
        steps = AgentSteps(*_concat(inputs))
        if not (
            np.array_equal(steps.episode_seed, table["seed"])
            and np.array_equal(steps.t, table["t"])
        ):
            raise EstimatorError("the recorded steps do not line up with the hindsight rows")
        if self.rows_root is not None:
            name = shard_name(int(table["seed"].min()), int(table["seed"].max()))
            help_data.write_shard(self.rows_root, self.agent, "fit", name, table)
        return HindsightSteps(steps, table, int(stats.get("env_steps", 0)))

    def publish(self, body: bytes) -> Path:
        """Write the parameter file atomically."""
        return atomic_write(self.out_path, body)


def collect_risk_data(
    policy: Policy, stage: RiskStageConfig, first_seed: int, loop: LoopConfig, env_spec: EnvSpec
) -> tuple[RiskData, LoopSteps]:
    """The risk fit's labelled data on `loop` (its own sampling seed) and the loop's rows."""
    data = StudyFitData(policy, loop, env_spec, first_seed, Path())
    steps = data.in_loop(stage.data_steps, stage.query_prob, stage.seed, loop.sample_seed)
    return risk_data(steps, stage.hazard_k, data.hazards), steps


def fit_epinet(
    policy: Policy,
    out_path: str | Path,
    stage: EpinetStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> FitResult:
    """The epinet fit from episode seed `first_seed` on, published at `out_path`."""
    return fit_epinet_stage(StudyFitData(policy, loop, env_spec, first_seed, Path(out_path)), stage)


def fit_risk_stage(
    policy: Policy,
    out_path: str | Path,
    stage: RiskStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> RiskFitResult:
    """The risk fit from episode seed `first_seed` on, published at `out_path`."""
    data = StudyFitData(policy, loop, env_spec, first_seed, Path(out_path))
    return fit_risk_network_stage(data, stage)
