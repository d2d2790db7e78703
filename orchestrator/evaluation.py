"""Human-in-the-loop evaluation on Ray actors: deterministic shards written to Parquet.

An *arm* is one evaluated configuration: which trained agent acts, which estimator scores its
steps (or none), and the threshold. Episodes of a split are cut into shards by seed range; an
`EvalWorker` (a Ray actor with the models loaded once) runs a shard through the vectorised HIL
loop and writes its `steps` and `episodes` rows with `orchestrator.results` under a
deterministic name, so a retried shard overwrites and a rerun skips the shards already written.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.policy import Policy
from orchestrator import results
from orchestrator.hil_loop import LoopResult, LoopSettings, run_episodes


class EvaluationError(RuntimeError):
    """An evaluation shard failed for good (after its retries)."""


@dataclass(frozen=True)
class Arm:
    """One evaluated configuration; its `name` is the `method` column of the datasets."""

    name: str
    agent: str = "base"  # which trained agent acts (a train trial name)
    estimator: str | None = None  # a registered estimator method, or None (score 0)
    tau: float = math.inf  # query when score > tau: +inf never (agent alone), -inf always

    def __post_init__(self) -> None:
        object.__setattr__(self, "tau", float(self.tau))  # a plain float: its repr names files
        if math.isnan(self.tau):
            raise ValueError(f"arm {self.name}: tau must be a number or +-inf, not nan")


@dataclass(frozen=True)
class Shard:
    """A contiguous range of episodes of one arm on one split."""

    arm: Arm
    split: str
    first_episode: int
    n_episodes: int
    seed_start: int  # seed of episode 0 of this split

    @property
    def seeds(self) -> list[int]:
        """The episode seeds of this shard."""
        start = self.seed_start + self.first_episode
        return list(range(start, start + self.n_episodes))

    @property
    def episode_ids(self) -> list[int]:
        """The episode ids of this shard (0-based within the split)."""
        return list(range(self.first_episode, self.first_episode + self.n_episodes))

    @property
    def name(self) -> str:
        """Deterministic file name: the arm's tau and the seed range."""
        seeds = self.seeds
        return results.shard_name(seeds[0], seeds[-1], tag=f"tau{self.arm.tau!r}")


def make_shards(
    arms: Sequence[Arm], split: str, n_episodes: int, seed_start: int, shard_episodes: int
) -> list[Shard]:
    """Every arm's episodes cut into shards of at most `shard_episodes`."""
    if n_episodes < 1 or shard_episodes < 1:
        raise ValueError("n_episodes and shard_episodes must be at least 1")
    return [
        Shard(arm, split, first, min(shard_episodes, n_episodes - first), seed_start)
        for arm in arms
        for first in range(0, n_episodes, shard_episodes)
    ]


@dataclass(frozen=True)
class Artifacts:
    """What the workers load: agent checkpoints, ensemble members, epinet params per agent."""

    agents: Mapping[str, str]  # agent name -> RLlib checkpoint
    members: Sequence[str] = ()  # ensemble member checkpoints (they score the base agent)
    epinets: Mapping[str, str] = field(default_factory=dict)  # agent name -> epinet .npz
    estimator_configs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


class EvalWorker:
    """Runs shards; models are loaded on first use and kept (one worker per Ray actor)."""

    def __init__(self, artifacts: Artifacts, settings: LoopSettings, study: str, root: str):
        self.artifacts, self.settings, self.study = artifacts, settings, study
        self.root = Path(root)
        self._policies: dict[str, Policy] = {}
        self._estimators: dict[tuple[str, str], Any] = {}

    def policy(self, agent: str) -> Policy:
        """The agent's policy (loaded once)."""
        if agent not in self._policies:
            if agent not in self.artifacts.agents:
                raise EvaluationError(f"no checkpoint for agent {agent!r}")
            self._policies[agent] = Policy.from_checkpoint(self.artifacts.agents[agent])
        return self._policies[agent]

    def estimator(self, agent: str, method: str | None):
        """The arm's estimator (built once per agent and method), or None."""
        if method is None:
            return None
        key = (agent, method)
        if key not in self._estimators:
            from estimators import StageOutputs, build_estimator

            epinet = self.artifacts.epinets.get(agent)
            outputs = StageOutputs(
                member_checkpoints=tuple(self.artifacts.members),
                epinet_params=Path(epinet) if epinet else None,
            )
            config = self.artifacts.estimator_configs.get(method)
            self._estimators[key] = build_estimator(method, config, outputs)
        return self._estimators[key]

    def run(self, shard: Shard) -> LoopResult:
        """Run a shard's episodes (no I/O)."""
        arm = shard.arm
        return run_episodes(
            self.policy(arm.agent),
            self.estimator(arm.agent, arm.estimator),
            shard.seeds,
            arm.tau,
            self.settings,
            episode_ids=shard.episode_ids,
        )

    def run_and_write(self, shard: Shard) -> dict[str, Any]:
        """Run a shard and write its two datasets; returns a small summary."""
        t0 = time.perf_counter()
        out = self.run(shard)
        write_result(self.root, self.study, shard, out)
        return {
            "arm": shard.arm.name,
            "shard": shard.name,
            "pid": os.getpid(),
            "episodes": out.n_episodes,
            "steps": len(out.steps["t"]),
            "success": int(out.episodes["success"].sum()),
            "seconds": time.perf_counter() - t0,
        }


def write_result(root: Path, study: str, shard: Shard, out: LoopResult) -> None:
    """Add the study/method/split/tau columns and write both shards (steps last: done marker)."""
    for kind, cols in (("episodes", out.episodes), ("steps", out.steps)):
        n = len(next(iter(cols.values())))
        full = {
            "study": [study] * n,
            "method": [shard.arm.name] * n,
            "split": [shard.split] * n,
            "tau": np.full(n, shard.arm.tau),
            **cols,
        }
        if kind == "episodes":
            full["termination"] = [str(x) for x in cols["termination"]]
        results.write_shard(root, kind, full, shard.name)


def shard_done(root: Path, shard: Shard) -> bool:
    """Whether both of a shard's files exist and read back valid (so a rerun skips it)."""
    for kind in ("episodes", "steps"):
        path = results.partition_dir(root, kind, shard.arm.name, shard.split) / (
            shard.name + ".parquet"
        )
        if not path.exists():
            return False
        try:
            results.read_shard(path, kind)
        except results.ResultsError:
            return False
    return True


def evaluate(
    shards: Sequence[Shard],
    artifacts: Artifacts,
    settings: LoopSettings,
    study: str,
    root: Path,
    num_actors: int = 2,
    progress: Callable[[str], None] = print,
    max_retries: int = 2,
    on_shard: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run every shard not yet on disk on `num_actors` Ray actors; raise if any fails for good.

    An actor that dies is restarted (up to `max_retries` times) and its in-flight shard is
    retried; shard writes are atomic renames, so a retry overwrites and never duplicates.
    """
    import ray
    from ray.util import ActorPool

    root = Path(root)
    todo = [s for s in shards if not shard_done(root, s)]
    skipped = len(shards) - len(todo)
    total = sum(s.n_episodes for s in todo)
    if skipped:
        progress(f"evaluate: {skipped} of {len(shards)} shards already written, skipped")
    if not todo:
        return {"shards": 0, "episodes": 0, "skipped": skipped, "seconds": 0.0}
    Actor = ray.remote(num_cpus=1, max_restarts=max_retries, max_task_retries=max_retries)(
        EvalWorker
    )
    actors = [
        Actor.remote(artifacts, settings, study, str(root))
        for _ in range(max(1, min(num_actors, len(todo))))
    ]
    pool = ActorPool(actors)
    t0, done_eps, failures = time.perf_counter(), 0, []
    for shard in todo:
        pool.submit(lambda a, s: a.run_and_write.remote(s), shard)
    while pool.has_next():
        try:
            summary = pool.get_next_unordered()
        except ray.exceptions.RayError as err:
            failures.append(str(err).splitlines()[0])
            continue
        done_eps += summary["episodes"]
        if on_shard is not None:
            on_shard(summary)
        rate = done_eps / max(time.perf_counter() - t0, 1e-9)
        progress(
            f"evaluate: {done_eps}/{total} episodes ({rate:.1f} episodes/s), "
            f"last shard {summary['arm']}: {summary['success']}/{summary['episodes']} successes"
        )
    for actor in actors:
        ray.kill(actor)
    if failures:
        raise EvaluationError(f"{len(failures)} evaluation shard(s) failed: {failures[0]}")
    return {
        "shards": len(todo),
        "episodes": done_eps,
        "skipped": skipped,
        "seconds": time.perf_counter() - t0,
    }
