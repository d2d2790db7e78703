"""The hindsight stage: every step of each acting agent's test episodes replayed with the
expert in control (`core.hindsight`), on Ray tasks, one `help` shard per seed range.

The replays are those of the agent-alone test arm (same seeds, the evaluation's loop and its
sampling seed), so the report can check their outcomes alone against that arm's rows and read
the ceiling of asking off them (`core.ceiling`). A shard on disk is skipped on a rerun.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core import help_data
from core.rollout import LoopConfig, add_stats
from envs.spec import EnvSpec
from orchestrator.dispatch import dispatch
from orchestrator.evaluation import SeedRange
from orchestrator.progress import meter

SPLIT = "test"


class HindsightError(RuntimeError):
    """A hindsight shard failed for good (after its retries)."""


@dataclass(frozen=True)
class HelpShard(SeedRange):
    """A contiguous range of one agent's episodes (ids from 0 within the split)."""

    agent: str
    first_episode: int
    n_episodes: int
    seed_start: int  # seed of episode 0 of the split


def help_shards(
    agents: Sequence[str], n_episodes: int, seed_start: int, shard_episodes: int
) -> list[HelpShard]:
    """Every agent's first `n_episodes` episodes cut into shards of at most `shard_episodes`."""
    if n_episodes < 1 or shard_episodes < 1:
        raise ValueError("n_episodes and shard_episodes must be at least 1")
    return [
        HelpShard(agent, first, min(shard_episodes, n_episodes - first), seed_start)
        for agent in dict.fromkeys(agents)
        for first in range(0, n_episodes, shard_episodes)
    ]


def run_shard(
    checkpoint: str, shard: HelpShard, loop: LoopConfig, env_spec: EnvSpec, root: str
) -> dict[str, Any]:
    """Replay one shard and write it (a Ray task's body; also callable in-process)."""
    from agents.policy import Policy
    from core.hindsight import help_table

    t0 = time.perf_counter()
    policy = Policy.from_checkpoint(checkpoint)
    table, stats = help_table(policy, shard.seeds, loop, env_spec, episode_ids=shard.episode_ids)
    help_data.write_shard(root, shard.agent, SPLIT, shard.name, table)
    return {
        "agent": shard.agent,
        "shard": shard.name,
        "episodes": shard.n_episodes,
        "replays": len(table["t"]),
        "rescues": int((table["help_success"] & ~table["alone_success"]).sum()),
        "seconds": time.perf_counter() - t0,
        "stats": stats,
    }


def run_hindsight(
    shards: Sequence[HelpShard],
    checkpoints: dict[str, str],
    loop: LoopConfig,
    env_spec: EnvSpec,
    root: Path,
    progress: Callable[[str], None] = print,
    max_retries: int = 2,
) -> dict[str, Any]:
    """Run every shard not on disk as a Ray task (retried `max_retries` times if its worker
    dies); raise `HindsightError` if one fails for good."""
    import ray

    from core.hindsight import check_loop

    check_loop(loop)
    missing = sorted({s.agent for s in shards} - set(checkpoints))
    if missing:
        raise HindsightError(f"no checkpoint for agents {missing}")
    todo = [s for s in shards if not help_data.shard_done(root, s.agent, SPLIT, s.name)]
    if len(todo) < len(shards):
        progress(f"hindsight: {len(shards) - len(todo)} of {len(shards)} shards already written")
    if not todo:
        return {"shards": 0, "episodes": 0, "replays": 0, "seconds": 0.0, "stats": {}}
    task = ray.remote(num_cpus=1, max_retries=max_retries)(run_shard)
    t0, stats = time.perf_counter(), dict[str, int]()
    done = {"episodes": 0, "replays": 0}
    total = sum(s.n_episodes for s in todo)
    counter = meter(progress, "hindsight", total, "episodes")

    def finished(shard: HelpShard, summary: dict[str, Any]) -> None:
        done["episodes"] += summary["episodes"]
        done["replays"] += summary["replays"]
        add_stats(stats, summary["stats"])
        counter.update(
            done["episodes"],
            note=f"hindsight: {done['episodes']}/{total} episodes ({done['replays']} replays), "
            f"last {shard.agent}/{shard.name}: {summary['replays']} replays, "
            f"{summary['rescues']} rescue a failure ({summary['seconds']:.0f} s)",
        )

    # Ray retries a task whose worker died (`max_retries`); a failure here is for good.
    failures = dispatch(
        todo, lambda s, _slot: task.remote(checkpoints[s.agent], s, loop, env_spec, str(root)),
        finished, lambda s: f"{s.agent}/{s.name}", slots=len(todo),
    )  # fmt: skip
    counter.close()
    if failures:
        raise HindsightError(f"{len(failures)} hindsight shard(s) failed: {failures[0]}")
    return {
        "shards": len(todo),
        "episodes": done["episodes"],
        "replays": done["replays"],
        "seconds": time.perf_counter() - t0,
        "stats": stats,
    }
