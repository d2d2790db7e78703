"""Estimators' training data, collected through the one rollout loop, and the stage-2 fits.

The epinets: the frozen agent plays alone (tau = +inf, no estimator) on its own episode seeds,
exactly as in a test episode; a `FeatureRecorder` keeps the GRU features and action entropies
of the first `n_steps` steps (in lock-step order), then ends the run.

`help_value` learns what help is worth: the agent plays alone on its own seeds and each of its
steps is replayed with the expert in control (`core.hindsight`); a step is labelled a rescue
(help turns the failure into a success) or a harm (the reverse), by its own replay.

The risk estimator learns the agent's mistakes inside the loop: the agent plays with a random
query at a small per-step rate (the expert takes over per the study's hand-over rule and the
GRU resets after it, as in a test episode), so the states that follow a hand-over are in the
data; each recorded step is labelled from the loop's own shadow columns (`risk_labels`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from agents.policy import Policy
from core import help_data
from core.atomic import atomic_write
from core.hindsight import DEFAULT_CHUNK, fold_replays, help_replays
from core.results import shard_name
from core.rollout import LoopConfig, LoopResult, StepBatch, add_stats, run_episodes
from envs.hazard_grid import HAZARDS
from envs.spec import EnvSpec
from estimators.base import EstimatorError
from estimators.epinet import EpinetStageConfig, FitResult, encode_params, fit
from estimators.help_value import HELP_TARGETS, HelpStageConfig
from estimators.risk import (
    TARGETS,
    RiskData,
    RiskFitResult,
    RiskStageConfig,
    encode_risk_params,
    fit_risk,
)
from estimators.simple import RandomConfig, RandomEstimator


@dataclass(frozen=True, eq=False)
class FeatureData:
    """Per recorded step: what the policy computed (the epinet's input and target)."""

    features: np.ndarray  # float32 [N, H]: the GRU output h_t
    entropy: np.ndarray  # float32 [N]: H(pi_t) in nats
    obs: np.ndarray  # uint8 [N, 5, 5, 3]
    episode_seed: np.ndarray  # int64 [N]
    t: np.ndarray  # int64 [N]: the step within its episode (0: a fresh GRU state)
    logits: np.ndarray  # float32 [N, A]: the policy's action logits
    intended: np.ndarray  # int64 [N]: the action the agent sampled (intended)

    def __len__(self) -> int:
        return int(self.entropy.shape[0])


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
        out, ctx = batch.out, batch.context
        self._parts.append(
            (
                out.features[rows],
                out.entropy[rows].astype(np.float32),
                batch.obs[rows],
                ctx.episode_seed[rows],
                ctx.t[rows],
                out.logits[rows],
                ctx.intended[rows],
            )
        )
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

    def data(self) -> FeatureData:
        """Everything recorded, in lock-step order."""
        # A run that ended by itself finished every episode it had open.
        count = self._count + sum(n for _, n in self._open.values())
        if count < self.n_steps:
            raise EstimatorError(
                f"the rollout ended after {count} of {self.n_steps} steps: give it more "
                "episode seeds"
            )
        columns = [np.concatenate(c) for c in zip(*self._parts, strict=True)]
        return FeatureData(*columns)


def _check_feature_dim(policy: Policy, feature_dim: int, fit: str) -> None:
    """A fit's network reads the policy's GRU output: their sizes must agree."""
    hidden = policy.config.gru_hidden
    if feature_dim != hidden:
        raise EstimatorError(f"{fit} feature_dim {feature_dim} != the policy's GRU size {hidden}")


def collect_features(
    policy: Policy, n_steps: int, seeds: range, loop: LoopConfig, env_spec: EnvSpec
) -> FeatureData:
    """The frozen `policy` alone on episodes `seeds` until `n_steps` steps are recorded.

    Every episode lasts at least one step, so `len(seeds) >= n_steps` always suffices.
    """
    recorder = FeatureRecorder(n_steps)
    run_episodes(policy, None, list(seeds), np.inf, loop, env_spec, recorders=[recorder])
    return recorder.data()


def fit_epinet(
    policy: Policy,
    out_path: str | Path,
    stage: EpinetStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> FitResult:
    """Collect `stage.data_steps` steps from episode seed `first_seed` on, fit, and publish."""
    _check_feature_dim(policy, stage.network.feature_dim, "epinet")
    seeds = range(first_seed, first_seed + stage.data_steps)
    t0 = time.perf_counter()
    data = collect_features(policy, stage.data_steps, seeds, loop, env_spec)
    collect_s = time.perf_counter() - t0
    result = fit(data.features, data.entropy, stage.network, stage.fit_config())
    params = result.params.with_meta(
        data_steps=stage.data_steps,
        episode_seeds=[int(data.episode_seed.min()), int(data.episode_seed.max())],
        env=env_spec.describe(),
        collect_wall_s=collect_s,
        fit_wall_s=result.wall_s,
    )
    atomic_write(out_path, encode_params(params))
    return FitResult(params=params, loss_history=result.loss_history, wall_s=result.wall_s)


def risk_labels(
    steps: dict[str, np.ndarray],
    episodes: dict[str, np.ndarray],
    hazard_k: int,
    hazards: Iterable[str] = HAZARDS,
) -> np.ndarray:
    """bool [N, len(TARGETS)] for the loop's step rows: the intended action was not optimal;
    it would have terminated the episode; the episode ended in a hazard within `hazard_k`
    steps of this one (this step included)."""
    ends = {e: i for i, e in enumerate(episodes["episode_id"].tolist())}
    where = np.array([ends[e] for e in steps["episode_id"].tolist()], dtype=np.int64)
    length = episodes["length"][where].astype(np.int64)
    # The terminations the `hazard` target counts (np.isin takes a sequence, not a set).
    hazard_end = np.isin(episodes["termination"].astype(str), sorted(hazards))[where]
    columns = {
        "not_optimal": ~steps["agent_action_optimal"].astype(bool),
        "terminate": steps["agent_would_terminate"].astype(bool),
        "hazard": hazard_end & (steps["t"].astype(np.int64) >= length - hazard_k),
    }
    return np.stack([columns[t] for t in TARGETS], axis=1)


def collect_risk_data(
    policy: Policy, stage: RiskStageConfig, first_seed: int, loop: LoopConfig, env_spec: EnvSpec
) -> tuple[RiskData, LoopResult]:
    """At least `stage.data_steps` labelled steps (whole episodes) of `policy` in the loop,
    querying at random with probability `stage.query_prob` per step."""
    recorder = FeatureRecorder(stage.data_steps, whole_episodes=True)
    seeds = list(range(first_seed, first_seed + stage.data_steps))
    querying = RandomEstimator(RandomConfig(seed=stage.seed))
    tau = 1.0 - stage.query_prob  # random scores are U[0, 1)
    result = run_episodes(policy, querying, seeds, tau, loop, env_spec, recorders=[recorder])
    rec = recorder.data()
    # The loop leaves out the episodes the stop cut short and sorts its rows by (episode, t),
    # here (seed, t): the recorded rows of the finished ones, so sorted, are its rows. The
    # data keep the recorder's order (lock step, then slot), in which the fit has always
    # drawn its minibatches.
    rows = np.flatnonzero(np.isin(rec.episode_seed, result.episodes["seed"]))
    order = np.lexsort((rec.t[rows], rec.episode_seed[rows]))
    if not (
        np.array_equal(rec.episode_seed[rows][order], result.steps["seed"])
        and np.array_equal(rec.t[rows][order], result.steps["t"])
    ):
        raise EstimatorError("the recorded steps do not line up with the loop's rows")
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    # the loop's rows in the data's order (what the caller lines up with the data)
    result = result.take(inverse, np.arange(result.n_episodes))
    hazards = env_spec.entry.constructor().hazards  # the env's terminal failures
    labels = risk_labels(result.steps, result.episodes, stage.hazard_k, hazards)
    data = RiskData(
        features=rec.features[rows],
        logits=rec.logits[rows],
        intended=rec.intended[rows],
        labels=labels,
        episode_seed=rec.episode_seed[rows],
    )
    return data, result


def fit_risk_stage(
    policy: Policy,
    out_path: str | Path,
    stage: RiskStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
) -> RiskFitResult:
    """Collect labelled in-loop steps from episode seed `first_seed` on, fit, and publish."""
    _check_feature_dim(policy, stage.network.feature_dim, "risk")
    t0 = time.perf_counter()
    data, result = collect_risk_data(policy, stage, first_seed, loop, env_spec)
    collect_s = time.perf_counter() - t0
    fitted = fit_risk(data, stage.network, stage.fit_config())
    return _publish(
        out_path, fitted, data, env_spec, collect_s,
        episodes=int(result.n_episodes),
        queries_per_episode=float(result.steps["queried"].sum() / max(result.n_episodes, 1)),
        hazard_k=stage.hazard_k,
    )  # fmt: skip


def _publish(
    out_path: str | Path,
    fitted: RiskFitResult,
    data: RiskData,
    env_spec: EnvSpec,
    collect_s: float,
    **meta: object,
) -> RiskFitResult:
    """Write a fitted risk network (risk or help targets) with its data's metadata."""
    positives = {t: float(data.labels[:, k].mean()) for k, t in enumerate(data.targets)}
    params = fitted.params.with_meta(
        data_steps=len(data),
        positive_share=positives,
        episode_seeds=[int(data.episode_seed.min()), int(data.episode_seed.max())],
        env=env_spec.describe(),
        collect_wall_s=collect_s,
        fit_wall_s=fitted.wall_s,
        holdout=fitted.holdout,
        **meta,
    )
    atomic_write(out_path, encode_risk_params(params))
    return dataclasses.replace(fitted, params=params)


HELP_GUESS_LENGTH = 16  # steps per episode, before the first chunk tells


@dataclass
class _StepInputs:
    """A `Recorder` keeping every active row's estimator inputs, keyed by (seed, t)."""

    parts: list[tuple[np.ndarray, ...]] = field(default_factory=list)

    def on_step(self, batch: StepBatch) -> bool:
        """Keep this lock step's active rows; never stop the run."""
        rows = np.flatnonzero(batch.active)
        ctx, out = batch.context, batch.out
        self.parts.append((ctx.episode_seed[rows], ctx.t[rows], out.features[rows],
                           out.logits[rows], ctx.intended[rows]))  # fmt: skip
        return False

    def columns(self) -> tuple[np.ndarray, ...]:
        """(seed, t, features, logits, intended), sorted by (seed, t)."""
        cols = [np.concatenate(c) for c in zip(*self.parts, strict=True)]
        order = np.lexsort((cols[1], cols[0]))
        return tuple(c[order] for c in cols)


def collect_help_data(
    policy: Policy, stage: HelpStageConfig, first_seed: int, loop: LoopConfig, env_spec: EnvSpec
) -> tuple[RiskData, dict[str, np.ndarray], dict[str, int]]:
    """At least `stage.data_steps` states (whole episodes) of `policy` alone from episode seed
    `first_seed` on, each labelled by its hindsight replay (rescue, harm); the help table the
    labels come from, and what was run."""
    seed, have, stats = first_seed, 0, {}
    inputs, tables = [], []
    while have < stage.data_steps:
        # Episodes enough for the states still wanted, at the mean length so far (a guess of
        # HELP_GUESS_LENGTH steps before any): the overshoot is about one episode.
        length = have / (seed - first_seed) if seed > first_seed else HELP_GUESS_LENGTH
        n = max(1, min(DEFAULT_CHUNK, math.ceil((stage.data_steps - have) / length)))
        recorder = _StepInputs()
        first = seed - first_seed  # episode ids count from the first seed
        part, cost = help_replays(policy, list(range(seed, seed + n)), loop, env_spec,
                                  episode_ids=list(range(first, first + n)),
                                  recorders=[recorder])  # fmt: skip
        add_stats(stats, cost)
        table = fold_replays(part)
        order = np.lexsort((table["t"], table["seed"]))
        tables.append({k: v[order] for k, v in table.items()})
        inputs.append(recorder.columns())
        have += len(table["t"])
        seed += n
    table = {k: np.concatenate([t[k] for t in tables]) for k in tables[0]}
    seeds, t, features, logits, intended = (np.concatenate(c) for c in zip(*inputs, strict=True))
    if not (np.array_equal(seeds, table["seed"]) and np.array_equal(t, table["t"])):
        raise EstimatorError("the recorded steps do not line up with the hindsight rows")
    alone, helped = table["alone_success"], table["help_success"]
    labels = np.stack([helped & ~alone, ~helped & alone], axis=1)  # HELP_TARGETS' order
    data = RiskData(features, logits, intended, labels, seeds, targets=HELP_TARGETS)
    return data, table, stats


def fit_help_stage(
    policy: Policy,
    out_path: str | Path,
    stage: HelpStageConfig,
    first_seed: int,
    loop: LoopConfig,
    env_spec: EnvSpec,
    rows_root: str | Path | None = None,
    agent: str = "agent",
) -> RiskFitResult:
    """Collect hindsight-labelled states from episode seed `first_seed` on, fit, and publish
    (and, with `rows_root`, the help rows the labels come from: `core.help_data`, split
    `fit`)."""
    _check_feature_dim(policy, stage.network.feature_dim, "help")
    t0 = time.perf_counter()
    data, table, stats = collect_help_data(policy, stage, first_seed, loop, env_spec)
    collect_s = time.perf_counter() - t0
    if rows_root is not None:
        name = shard_name(int(table["seed"].min()), int(table["seed"].max()))
        help_data.write_shard(rows_root, agent, "fit", name, table)
    fitted = fit_risk(data, stage.network, stage.fit_config())
    return _publish(
        out_path, fitted, data, env_spec, collect_s,
        episodes=int(np.unique(data.episode_seed).size),
        replay_env_steps=int(stats.get("env_steps", 0)),
    )  # fmt: skip
