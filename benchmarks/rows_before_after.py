"""Rows of the rollout loop, before and after a change: seeded episodes of every arm kind and
hand-over rule written to Parquet by one tree, compared byte for byte with another's.

    # artefacts once (untrained seeded agents, a briefly fitted epinet), with either tree:
    PYTHONPATH=/work/base python benchmarks/rows_before_after.py artifacts ART
    # the same episodes under each tree:
    PYTHONPATH=/work/base python benchmarks/rows_before_after.py run ART BEFORE
    PYTHONPATH=$PWD       python benchmarks/rows_before_after.py run ART AFTER
    python benchmarks/rows_before_after.py compare BEFORE AFTER

`run` writes, under two loops (one-step hand-over with the GRU reset; no reset), the arms'
shards through `EvalWorker.run_and_write` twice: one task per shard (full runs) and one per
shard group (shared prefixes); a scripted person in the oracle's place (`run_episodes` with an
`Expert`); and the hindsight help table. It uses only names both trees export, so the script
itself is the same on both sides. `compare` lists every file that differs or is missing.
"""

from __future__ import annotations

import sys
from pathlib import Path

SEEDS = 6  # episodes per arm (two shards of three)


def make_artifacts(out: Path) -> None:
    """Two agents, two ensemble members and a briefly fitted epinet under `out`."""
    import torch

    from agents.policy import Policy
    from agents.rl_module import ModuleConfig, PPOGRUModule
    from core.estimator_data import fit_epinet
    from core.rollout import LoopConfig
    from envs import HazardGridEnv
    from envs.spec import EnvSpec
    from estimators.epinet import EpinetStageConfig

    out.mkdir(parents=True, exist_ok=True)
    env = HazardGridEnv()
    for name, seed in (("base", 0), ("member_0", 1), ("member_1", 2)):
        torch.manual_seed(seed)
        module = PPOGRUModule(
            observation_space=env.observation_space,
            action_space=env.action_space,
            model_config=ModuleConfig().to_model_config(),
        )
        module.save_to_path(out / name)
    stage = EpinetStageConfig(data_steps=300, epochs=2)
    loop = LoopConfig(batch_size=8)
    fit_epinet(Policy.from_checkpoint(out / "base"), out / "epinet.npz", stage, 100_000, loop,
               EnvSpec())  # fmt: skip


def _arms(entropy_tau: float) -> list:
    """Every arm kind: agent and oracle alone, each method, each hand-over rule."""
    from core.arms import Arm

    safe = {"rule": "until_safe", "agree_steps": 2, "max_steps": 4, "release_fraction": 0.5}
    return [
        Arm("agent", None, "base", float("inf")),
        Arm("oracle", None, "base", float("-inf")),
        Arm("random1", "random", "base", 0.8),
        Arm("random3", "random", "base", 0.8, handover={"steps": 3}),
        Arm("random_safe", "random", "base", 0.7, handover=safe),
        Arm("entropy1", "entropy", "base", entropy_tau),
        Arm("entropy_safe", "entropy", "base", entropy_tau, handover=safe),
        Arm("ensemble2", "ensemble", "base", 0.0, handover={"steps": 2}),
        Arm("epinet_safe", "epinet", "base", 0.0, handover=safe),
    ]


class _Person:
    """A scripted person: turns right after a query, else forward; latency grows with t."""

    def act(self, request):
        """The action for `request`."""
        from core.rollout import ExpertAnswer

        return ExpertAnswer(action=1 if request.new_query else 2, latency_s=0.5 + request.t)


def run(art: Path, out: Path) -> None:
    """Every arm's shards (full and shared), a person's episodes and the help table."""
    import numpy as np

    from core import help_data
    from core.hindsight import help_table
    from core.rollout import LoopConfig, run_episodes
    from envs.spec import EnvSpec
    from orchestrator.evaluation import (
        Artifacts,
        EvalWorker,
        make_shards,
        shard_groups,
        write_result,
    )

    artifacts = Artifacts(
        agents={"base": str(art / "base"), "member_0": str(art / "member_0")},
        members=[str(art / "member_0"), str(art / "member_1")],
        params={"epinet": {"base": str(art / "epinet.npz")}},
    )
    loops = {
        "reset": LoopConfig(batch_size=4, sample_seed=3),
        "noreset": LoopConfig(batch_size=8, sample_seed=5, handover_reset=False),
    }
    for name, loop in loops.items():
        probe = EvalWorker(artifacts, loop, EnvSpec(), "rows", str(out / "probe"))
        policy = probe.policy("base")
        from core.arms import Arm

        scores = run_episodes(policy, probe.estimator(Arm("e", "entropy")), list(range(9, 12)),
                              float("inf"), loop).steps["score"]  # fmt: skip
        arms = _arms(float(np.median(scores)))
        shards = make_shards(arms, "test", SEEDS, 500_000, SEEDS // 2)
        for how, tasks in (
            ("full", [[s] for s in shards]),
            ("shared", shard_groups(shards, loop, tasks=1)),
        ):
            worker = EvalWorker(artifacts, loop, EnvSpec(), "rows", str(out / name / how))
            for group in tasks:
                worker.run_and_write(group)
        person = Arm("person", "random", "base", 0.6, expert="human")
        [shard] = make_shards([person], "console", SEEDS, 600_000, SEEDS)
        rows = run_episodes(policy, probe.estimator(person), shard.seeds, person.tau, loop,
                            episode_ids=shard.episode_ids, expert=_Person())  # fmt: skip
        write_result(out / name / "person", "rows", shard, rows)
        if name == "reset":
            continue  # hindsight: one loop is enough (its rule must be `steps`)
        table, _ = help_table(policy, list(range(700_000, 700_000 + SEEDS)), loop, chunk=4)
        help_data.write_shard(out / name / "help", "base", "test", "seeds-700000", table)


def compare(before: Path, after: Path) -> int:
    """Print the files that differ (or exist on one side only); the number of them."""
    names = {p.relative_to(before) for p in before.rglob("*.parquet")}
    names |= {p.relative_to(after) for p in after.rglob("*.parquet")}
    bad = []
    for rel in sorted(names):
        a, b = before / rel, after / rel
        if not (a.exists() and b.exists() and a.read_bytes() == b.read_bytes()):
            bad.append(rel)
            print(f"DIFFERS: {rel}")
    print(f"{len(names) - len(bad)} of {len(names)} Parquet files byte-identical")
    return len(bad)


def main(argv: list[str]) -> int:
    """The command line (see the module's docstring)."""
    if argv[:1] == ["artifacts"] and len(argv) == 2:
        make_artifacts(Path(argv[1]))
    elif argv[:1] == ["run"] and len(argv) == 3:
        run(Path(argv[1]), Path(argv[2]))
    elif argv[:1] == ["compare"] and len(argv) == 3:
        return 1 if compare(Path(argv[1]), Path(argv[2])) else 0
    else:
        print(__doc__)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
