"""Arms on Ray actors: the rollout loop's episodes in deterministic shards, written to Parquet.

Episodes of a split are cut into shards by seed range; an `EvalWorker` (a Ray actor, or a Tune
trial's process, with the models loaded once) runs a shard through `core.rollout` and writes
its `steps` and `episodes` rows with `core.results` under `arm=<id>/split=<split>/seeds-A-B`,
so a retried shard overwrites and a rerun skips the shards already written.

The shards of one seed range whose arms share the acting agent (`shard_groups`) are one task:
`core.replay` plays the agent alone once and each arm only after its first query, and writes
the same rows as running every shard in full (`share_prefixes: false`).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.policy import Policy
from core import results
from core.arms import Arm
from core.replay import Play, prefix_key, run_shared
from core.rollout import LoopConfig, LoopResult, add_stats, run_episodes
from envs.spec import EnvSpec
from estimators.base import StageOutputs
from orchestrator.dispatch import dispatch
from orchestrator.progress import meter


class EvaluationError(RuntimeError):
    """An evaluation shard failed for good (after its retries)."""


class SeedRange:
    """A contiguous range of a split's episodes (`first_episode`, `n_episodes`, and the split's
    `seed_start`, fields of the dataclass that mixes it in): its seeds, ids and file name."""

    first_episode: int
    n_episodes: int
    seed_start: int  # seed of episode 0 of the split

    @property
    def seeds(self) -> list[int]:
        """The episode seeds of this range."""
        start = self.seed_start + self.first_episode
        return list(range(start, start + self.n_episodes))

    @property
    def episode_ids(self) -> list[int]:
        """The episode ids of this range (0-based within the split)."""
        return list(range(self.first_episode, self.first_episode + self.n_episodes))

    @property
    def name(self) -> str:
        """Deterministic file name: the seed range (the folder names the rest)."""
        seeds = self.seeds
        return results.shard_name(seeds[0], seeds[-1])


@dataclass(frozen=True)
class Shard(SeedRange):
    """A contiguous range of episodes of one arm on one split."""

    arm: Arm
    split: str
    first_episode: int
    n_episodes: int
    seed_start: int  # seed of episode 0 of this split


def make_shards(
    arms: Sequence[Arm], split: str, n_episodes: int, seed_start: int, shard_episodes: int
) -> list[Shard]:
    """Every arm's episodes cut into shards of at most `shard_episodes`."""
    if n_episodes < 1 or shard_episodes < 1:
        raise ValueError("n_episodes and shard_episodes must be at least 1")
    ids = [a.id for a in arms]
    if len(set(ids)) != len(ids):
        raise ValueError(f"arm ids must be unique, got {ids}")
    return [
        Shard(arm, split, first, min(shard_episodes, n_episodes - first), seed_start)
        for arm in arms
        for first in range(0, n_episodes, shard_episodes)
    ]


def shard_groups(
    shards: Sequence[Shard], loop: LoopConfig, share: bool = True, tasks: int = 4
) -> list[list[Shard]]:
    """The shards that one agent-alone pass serves (same agent and split, the oracle as the
    expert), in order of first appearance; each shard alone when `share` is false.

    The seed ranges of an agent whose arms are the same run as one pass (fuller batches: fewer
    lock steps for the same episodes), cut so that there are at least `tasks` groups where the
    ranges allow (the workers' parallelism).
    """
    if not share:
        return [[s] for s in shards]
    by_range: dict[tuple[Any, ...], list[Shard]] = {}
    for s in shards:
        arm = s.arm
        line = (arm.agent, s.split, s.seed_start, prefix_key(loop.with_handover(arm.handover)))
        if arm.expert != "oracle":
            line = (*line, arm.id)  # a person's episodes are never replayed
        by_range.setdefault((*line, s.first_episode, s.n_episodes), []).append(s)
    lines: dict[tuple[Any, ...], list[list[Shard]]] = {}
    for key, group in by_range.items():
        lines.setdefault(key[:-2], []).append(group)
    chunks = max(1, -(-tasks // len(lines)))
    out: list[list[Shard]] = []
    for ranges in lines.values():
        per = max(1, -(-len(ranges) // chunks))
        merged: list[list[Shard]] = []
        for group in ranges:
            arms = [s.arm.id for s in group]
            if merged and len(merged[-1]) < per * len(arms) and _arm_ids(merged[-1]) == arms:
                merged[-1] += group
            else:
                merged.append(list(group))
        out += merged
    return out


def _arm_ids(group: Sequence[Shard]) -> list[str]:
    """The arms of a group, in order (each once)."""
    return list(dict.fromkeys(s.arm.id for s in group))


@dataclass(frozen=True)
class Artifacts:
    """What the workers load: agent checkpoints, ensemble members, fitted parameter files."""

    agents: Mapping[str, str]  # agent name -> RLlib checkpoint (acting agents, named members)
    members: Sequence[str] = ()  # default ensemble members (an arm without `members`)
    params: Mapping[str, Mapping[str, str]] = field(default_factory=dict)  # fit -> agent -> file

    def member_checkpoints(self, names: Sequence[str] = ()) -> tuple[str, ...]:
        """The checkpoints of the named agents (an arm's ensemble), or the default members."""
        if not names:
            return tuple(self.members)
        missing = [n for n in names if n not in self.agents]
        if missing:
            raise EvaluationError(f"no checkpoint for ensemble member(s) {missing}")
        return tuple(self.agents[n] for n in names)

    def outputs(self, agent: str, members: Sequence[str] = ()) -> StageOutputs:
        """What an estimator of `agent` is built from: its ensemble and its fitted files."""
        files = {fit: by_agent[agent] for fit, by_agent in self.params.items() if agent in by_agent}
        return StageOutputs(self.member_checkpoints(members), files)

    def key(self) -> str:
        """A stable text identity (workers are cached per artefacts, loop and env)."""
        params = {fit: dict(files) for fit, files in self.params.items()}
        return json.dumps([dict(self.agents), list(self.members), params], sort_keys=True)


class EvalWorker:
    """Runs shards; models are loaded on first use and kept (one worker per Ray actor)."""

    def __init__(
        self,
        artifacts: Artifacts,
        loop: LoopConfig,
        env_spec: EnvSpec,
        study: str,
        root: str,
        split_envs: Mapping[str, EnvSpec] | None = None,
    ):
        self.artifacts, self.loop, self.env_spec, self.study = artifacts, loop, env_spec, study
        self.root = Path(root)
        # A test condition's split (`test@<name>`) plays in its own env; every other in env_spec.
        self.split_envs = dict(split_envs or {})
        self._policies: dict[str, Policy] = {}
        self._estimators: dict[str, Any] = {}

    def policy(self, agent: str) -> Policy:
        """The agent's policy (loaded once)."""
        if agent not in self._policies:
            if agent not in self.artifacts.agents:
                raise EvaluationError(f"no checkpoint for agent {agent!r}")
            self._policies[agent] = Policy.from_checkpoint(self.artifacts.agents[agent])
        return self._policies[agent]

    def estimator(self, arm: Arm):
        """The arm's estimator (built once per agent, method and params), or None."""
        if arm.method is None:
            return None
        key = json.dumps(
            [arm.agent, arm.method, arm.params, arm.members], sort_keys=True, default=str
        )
        if key not in self._estimators:
            from estimators import build_estimator

            outputs = self.artifacts.outputs(arm.agent, arm.members)
            self._estimators[key] = build_estimator(arm.method, arm.params, outputs)
        return self._estimators[key]

    def env_of(self, split: str) -> EnvSpec:
        """The env a split's episodes play in."""
        return self.split_envs.get(split, self.env_spec)

    def run(self, shard: Shard) -> LoopResult:
        """Run a shard's episodes (no I/O)."""
        arm = shard.arm
        return run_episodes(
            self.policy(arm.agent),
            self.estimator(arm),
            shard.seeds,
            arm.tau,
            self.loop.with_handover(arm.handover),
            self.env_of(shard.split),
            episode_ids=shard.episode_ids,
        )

    def run_group(self, shards: Sequence[Shard]) -> tuple[list[LoopResult], dict[str, int]]:
        """Run shards of one `shard_groups` group: one agent-alone pass and each arm's
        suffixes (a single shard runs in full); and what was run (`LoopResult.stats`)."""
        arms = {s.arm.id: s.arm for s in shards}
        if len(arms) == 1:  # nothing to share
            outs = [self.run(s) for s in shards]
            stats: dict[str, int] = {}
            for out in outs:
                add_stats(stats, out.stats)
            return outs, stats
        ranges = sorted({(s.first_episode, s.n_episodes): s for s in shards}.items())
        seeds = [seed for _, s in ranges for seed in s.seeds]
        ids = [i for _, s in ranges for i in s.episode_ids]
        plays = [
            Play(self.estimator(a), a.tau, self.loop.with_handover(a.handover))
            for a in arms.values()
        ]
        agent = shards[0].arm.agent
        env = self.env_of(shards[0].split)  # a group is one split (`shard_groups`)
        played, stats = run_shared(self.policy(agent), plays, seeds, env, episode_ids=ids)
        by_arm = dict(zip(arms, played, strict=True))
        return [_episodes_of(by_arm[s.arm.id], s) for s in shards], stats

    def run_and_write(self, shard: Shard | Sequence[Shard]) -> dict[str, Any]:
        """Run a shard or a group of them (those not on disk already) and write their
        datasets; a summary of the work (arm, shard, episodes, steps, successes, run cost)."""
        t0 = time.perf_counter()
        group = [shard] if isinstance(shard, Shard) else list(shard)
        todo = [s for s in group if not shard_done(self.root, s)]
        name = ",".join(dict.fromkeys(s.arm.id for s in group))
        if not todo:
            return {"arm": name, "shard": group[0].name, "episodes": 0, "skipped": True}
        outs, stats = self.run_group(todo)
        for s, out in zip(todo, outs, strict=True):
            write_result(self.root, self.study, s, out)
        return {
            "arm": name,
            "shard": group[0].name,
            "shards": len(todo),
            "pid": os.getpid(),
            "node": _node_id(),
            "episodes": sum(o.n_episodes for o in outs),
            "steps": sum(len(o.steps["t"]) for o in outs),
            "success": sum(int(o.episodes["success"].sum()) for o in outs),
            "seconds": time.perf_counter() - t0,
            "stats": stats,
        }


def _episodes_of(out: LoopResult, shard: Shard) -> LoopResult:
    """The rows of `shard`'s episodes in a run over several seed ranges."""
    lo, hi = shard.first_episode, shard.first_episode + shard.n_episodes

    def inside(ids: np.ndarray) -> np.ndarray:
        return (ids >= lo) & (ids < hi)

    return out.take(inside(out.steps["episode_id"]), inside(out.episodes["episode_id"]))


def _node_id() -> str:
    """The Ray node this process runs on (short id), or "local" outside Ray."""
    import ray

    return ray.get_runtime_context().get_node_id()[:8] if ray.is_initialized() else "local"


def write_result(root: Path, study: str, shard: Shard, out: LoopResult) -> None:
    """Add the arm columns and write both shards (steps last: its file marks the shard done)."""
    arm = shard.arm
    for kind, cols in (("episodes", out.episodes), ("steps", out.steps)):
        n = len(next(iter(cols.values())))
        full = {
            "study": [study] * n,
            "arm": [arm.id] * n,
            "method": [arm.method_name] * n,
            "agent": [arm.agent] * n,
            "expert": [arm.expert] * n,
            "split": [shard.split] * n,
            "tau": np.full(n, arm.tau),
            **cols,
        }
        if kind == "episodes":
            full["termination"] = [str(x) for x in cols["termination"]]
        results.write_shard(root, kind, full, shard.name)


def shard_done(root: Path, shard: Shard) -> bool:
    """Whether both of a shard's files exist and read back valid (so a rerun skips it)."""
    for kind in ("episodes", "steps"):
        path = results.shard_path(root, kind, shard.arm.id, shard.split, shard.name)
        if not path.exists():
            return False
        try:
            results.read_shard(path, kind)
        except results.ResultsError:
            return False
    return True


def evaluate(
    shards: Sequence[Shard],
    worker_args: tuple[Any, ...],
    num_actors: int = 2,
    progress: Callable[[str], None] = print,
    max_retries: int = 2,
    on_shard: Callable[[dict[str, Any]], None] | None = None,
    share: bool = True,
) -> dict[str, Any]:
    """Run every shard not yet on disk on `num_actors` Ray actors; raise if any fails for good.

    With `share`, each task is a `shard_groups` group (one agent-alone pass for its arms).

    `worker_args` are `EvalWorker`'s (artifacts, loop, env spec, study, root[, split envs]).
    A shard whose task fails (its actor died, or its node was lost: "may or may not have been
    executed") is submitted again, up to `max_retries` times, to a new actor; shard writes are
    atomic renames of deterministic names, so a retry overwrites and never duplicates.
    `on_shard` sees each finished shard's summary (arm, shard, pid, node, episodes, steps,
    successes, seconds).
    """
    import ray

    root = Path(worker_args[4])
    pending_shards = [s for s in shards if not shard_done(root, s)]
    skipped = len(shards) - len(pending_shards)
    total = sum(s.n_episodes for s in pending_shards)
    if skipped:
        progress(f"evaluate: {skipped} of {len(shards)} shards already written, skipped")
    if not pending_shards:
        return {"shards": 0, "episodes": 0, "skipped": skipped, "seconds": 0.0, "stats": {}}
    todo = shard_groups(pending_shards, worker_args[1], share, tasks=2 * num_actors)
    Actor = ray.remote(num_cpus=1, max_restarts=max_retries, max_task_retries=max_retries)(
        EvalWorker
    )
    actors = [Actor.remote(*worker_args) for _ in range(max(1, min(num_actors, len(todo))))]
    t0, stats = time.perf_counter(), dict[str, int]()
    episodes = meter(progress, "evaluate", total, "episodes")
    done = {"episodes": 0}

    def finished(_group: list[Shard], summary: dict[str, Any]) -> None:
        done["episodes"] += summary["episodes"]
        add_stats(stats, summary.get("stats", {}))
        if on_shard is not None:
            on_shard(summary)
        episodes.update(done["episodes"], note=_progress_note(summary, done["episodes"], total, t0))

    def replace_actor(group: list[Shard], slot: int, reason: str) -> None:
        progress(f"evaluate: {_where(group)} failed ({reason}); retrying")
        # Its actor died, or is unreachable with its node: a new actor, placed on a live
        # node, takes the slot (waiting for the old one's restart could fail again).
        ray.kill(actors[slot], no_restart=True)
        actors[slot] = Actor.remote(*worker_args)

    failures = dispatch(
        todo, lambda group, slot: actors[slot].run_and_write.remote(group), finished, _where,
        slots=len(actors), retries=max_retries, on_retry=replace_actor,
    )  # fmt: skip
    episodes.close()
    for actor in actors:
        ray.kill(actor)
    if failures:
        raise EvaluationError(f"{len(failures)} evaluation shard(s) failed: {failures[0]}")
    return {
        "shards": len(pending_shards),
        "episodes": done["episodes"],
        "skipped": skipped,
        "seconds": time.perf_counter() - t0,
        "stats": stats,
    }


def _where(group: Sequence[Shard]) -> str:
    """A shard group's name in messages: its arms and its first seed range."""
    return f"{','.join(s.arm.id for s in group)}/{group[0].name}"


def _progress_note(summary: Mapping[str, Any], done: int, total: int, t0: float) -> str:
    """The progress line after a finished task."""
    rate = done / max(time.perf_counter() - t0, 1e-9)
    arms = summary["arm"] if len(summary["arm"]) <= 60 else f"{summary['arm'][:57]}..."
    return (
        f"evaluate: {done}/{total} episodes ({rate:.1f} episodes/s), "
        f"last {summary.get('shards', 1)} shard(s) {arms}: {summary.get('success', 0)}/"
        f"{summary['episodes']} successes (node {summary.get('node', '?')})"
    )
