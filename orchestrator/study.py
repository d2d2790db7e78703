"""A whole study in five resumable stages: train -> epinet -> thresholds -> evaluate -> report.

Every stage writes under `<storage>/<study>/<stage>/` and marks completion (`_DONE`, with its
wall time) only after its outputs are fully written, so rerunning the same command after an
interruption skips finished stages, restores Tune stages and keeps finished evaluation shards.
The resolved config is saved as `<storage>/<study>/config.json`; a changed config against an
existing study folder is refused with a diff unless `fresh=True`.
"""

from __future__ import annotations

import contextlib
import difflib
import json
import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from orchestrator.config import StudyConfig

STAGES = ("train", "epinet", "thresholds", "evaluate", "report")
NEEDS = {
    "train": (),
    "epinet": ("train",),
    "thresholds": ("train", "epinet"),
    "evaluate": ("train", "epinet", "thresholds"),
    "report": ("evaluate",),
}
CONFIG_FILE = "config.json"
DONE_FILE = "_DONE"
RUNTIME_KEYS = ("storage", "num_cpus")  # where and how fast, not what: not part of the identity

# Evaluated arms beyond the estimators (their `method` names in the datasets).
AGENT_ALONE = "agent"
ORACLE_ALONE = "oracle"
UNREG_ALONE = "agent_unregularized"
UNREG_EPINET = "epinet_unregularized"


class StudyError(RuntimeError):
    """A study cannot run as asked (changed config, missing stage, failed stage)."""


@dataclass(frozen=True)
class StudyPaths:
    """Where a study's stages live."""

    root: Path

    def stage(self, name: str) -> Path:
        """The folder of one stage."""
        return self.root / name

    def done(self, name: str) -> bool:
        """Whether the stage finished (its marker exists)."""
        return (self.stage(name) / DONE_FILE).exists()

    def mark_done(self, name: str, info: dict[str, Any]) -> None:
        """Write the stage's completion marker atomically."""
        path = self.stage(name) / DONE_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(info, indent=2, sort_keys=True, default=str))
        tmp.replace(path)

    def info(self, name: str) -> dict[str, Any]:
        """The completion marker's contents ({} while not done)."""
        path = self.stage(name) / DONE_FILE
        return json.loads(path.read_text()) if path.exists() else {}


def identity(cfg: StudyConfig) -> dict[str, Any]:
    """The config fields that determine the results (runtime keys removed)."""
    data = cfg.model_dump(mode="json")
    for key in RUNTIME_KEYS:
        data.pop(key, None)
    return data


def config_diff(old: dict[str, Any], new: dict[str, Any]) -> str:
    """A unified diff of two configs' JSON renderings."""
    a = json.dumps(old, indent=2, sort_keys=True).splitlines()
    b = json.dumps(new, indent=2, sort_keys=True).splitlines()
    return "\n".join(difflib.unified_diff(a, b, "saved config", "this config", lineterm=""))


# The first stage that reads each top-level config section: a change there invalidates that
# stage and every later one, never an earlier one.
FIRST_READER = {
    "study": "train",
    "train": "train",
    "epinet": "epinet",
    "seeds": "epinet",
    "estimators": "thresholds",
    "methods": "thresholds",
    "thresholds": "thresholds",
    "evaluation": "thresholds",
    "report": "report",
}


def first_affected_stage(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The earliest stage whose config sections differ between two identities."""
    changed = {k for k in set(old) | set(new) if old.get(k) != new.get(k)}
    stages = [FIRST_READER.get(k, "train") for k in changed]
    return min(stages, key=STAGES.index) if stages else None


def prepare_folder(
    cfg: StudyConfig, root: Path, fresh: bool, rerun_from: str | None = None
) -> None:
    """Create (or check, or with `fresh` wipe) the study folder and save the resolved config.

    A changed config is refused with a diff, unless `fresh` (start over) or `rerun_from` names a
    stage no later than the first one the change affects: that stage and the later ones are
    wiped and rerun, the earlier ones kept.
    """
    saved = root / CONFIG_FILE
    if fresh and root.exists():
        shutil.rmtree(root)
    if saved.exists():
        old = json.loads(saved.read_text())
        old_identity = {k: v for k, v in old.items() if k not in RUNTIME_KEYS}
        first = first_affected_stage(old_identity, identity(cfg))
        if first is not None and (
            rerun_from is None or STAGES.index(rerun_from) > STAGES.index(first)
        ):
            diff = config_diff(old_identity, identity(cfg))
            raise StudyError(
                f"{root} holds a study run with a different config; the change affects stage "
                f"{first!r} and later: rerun with --rerun-from {first} to keep the stages before "
                f"it, or --fresh to start over (or use another study name):\n{diff}"
            )
    if rerun_from is not None:
        for stage in STAGES[STAGES.index(rerun_from) :]:
            if (root / stage).exists():
                shutil.rmtree(root / stage)
    root.mkdir(parents=True, exist_ok=True)
    tmp = saved.with_suffix(".tmp")
    tmp.write_text(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True))
    tmp.replace(saved)


def load_study_config(root: Path) -> StudyConfig:
    """The resolved config saved in a study folder."""
    path = Path(root) / CONFIG_FILE
    if not path.exists():
        raise StudyError(f"{root} is not a study folder (no {CONFIG_FILE})")
    return StudyConfig.model_validate(json.loads(path.read_text()))


class Study:
    """One study's stages, run against a Ray that the caller has started."""

    def __init__(self, cfg: StudyConfig, root: Path, progress: Callable[[str], None] = print):
        self.cfg, self.paths, self.progress = cfg, StudyPaths(Path(root)), progress

    # ------------------------------------------------------------------ artefacts
    @property
    def agents(self) -> list[str]:
        """The trained agents used for evaluation."""
        return ["base", *(["base_unregularized"] if self.cfg.train.train_unregularized else [])]

    def checkpoints(self) -> dict[str, str]:
        """Train-stage output: trial name -> checkpoint path."""
        from orchestrator.training import CHECKPOINTS_FILE

        return json.loads((self.paths.stage("train") / CHECKPOINTS_FILE).read_text())

    def epinet_path(self, agent: str) -> Path:
        """Epinet-stage output for one agent."""
        return self.paths.stage("epinet") / f"{agent}.npz"

    def artifacts(self):
        """What evaluation workers load."""
        from orchestrator.evaluation import Artifacts

        ckpts = self.checkpoints()
        members = [ckpts[k] for k in sorted(ckpts) if k.startswith("member_")]
        epinets = {a: str(self.epinet_path(a)) for a in self.agents if self.epinet_path(a).exists()}
        return Artifacts(
            agents={a: ckpts[a] for a in self.agents},
            members=sorted(members, key=lambda p: int(Path(p).parent.name.split("_")[-1])),
            epinets=epinets,
            estimator_configs=self.cfg.estimators,
        )

    def loop_settings(self):
        """The HIL loop settings shared by thresholds and evaluation."""
        from orchestrator.hil_loop import LoopSettings

        ev = self.cfg.evaluation
        return LoopSettings(
            oracle=ev.oracle,  # type: ignore[arg-type]
            oracle_horizon=ev.oracle_horizon,
            handover_reset=ev.handover_reset,
            handover_steps=ev.handover_steps,
            batch_size=ev.batch_size,
            sample_seed=ev.sample_seed,
            env_kwargs=dict(self.cfg.train.env_kwargs),
        )

    # ------------------------------------------------------------------ stages
    def run_train(self) -> dict[str, Any]:
        """Stage 1: the Tune trials."""
        from orchestrator.training import run_training

        ckpts = run_training(self.cfg.train, self.paths.root, name="train", progress=self.progress)
        return {"trials": sorted(ckpts)}

    def run_epinet(self) -> dict[str, Any]:
        """Stage 2: one epinet per evaluated agent, on seeds disjoint from validation and test."""
        if "epinet" not in self.cfg.methods:
            return {"skipped": "epinet not in methods"}
        from agents.policy import Policy
        from estimators.epinet import EpinetNetworkConfig, EpinetTrainConfig, RolloutConfig
        from estimators.epinet.stage import train_epinet

        ep, seeds = self.cfg.epinet, self.cfg.seeds
        exclude = [
            range(seeds.validation, seeds.validation + self.cfg.thresholds.episodes),
            range(seeds.test, seeds.test + self.cfg.evaluation.episodes),
        ]
        ckpts, out = self.checkpoints(), {}
        for agent in self.agents:
            t0 = time.perf_counter()
            policy = Policy.from_checkpoint(ckpts[agent])
            result = train_epinet(
                policy,
                self.epinet_path(agent),
                RolloutConfig(
                    n_steps=ep.data_steps,
                    first_episode_seed=seeds.epinet_data,
                    action_seed=ep.seed,
                ),
                EpinetNetworkConfig.from_dict(
                    {"feature_dim": policy.config.gru_hidden, **ep.network}
                ),
                EpinetTrainConfig(
                    learning_rate=ep.learning_rate,
                    batch_size=ep.batch_size,
                    epochs=ep.epochs,
                    index_samples=ep.index_samples,
                    seed=ep.seed,
                ),
                exclude_seeds=exclude,
            )
            losses = [float(x) for x in result.loss_history]
            out[agent] = {
                "final_loss": losses[-1],
                "first_loss": losses[0],
                "wall_s": result.wall_s,
            }
            self.progress(
                f"epinet[{agent}]: {ep.data_steps} steps, {ep.epochs} epochs, "
                f"loss {losses[0]:.4f} -> {losses[-1]:.4f} ({time.perf_counter() - t0:.0f} s)"
            )
        return out

    def threshold_arms(self):
        """One template arm per tuned method (and the unregularised epinet), and random's."""
        from orchestrator.evaluation import Arm

        tuned = [Arm(m, "base", m) for m in self.cfg.methods if m != "random"]
        if "epinet" in self.cfg.methods and "base_unregularized" in self.agents:
            tuned.append(Arm(UNREG_EPINET, "base_unregularized", "epinet"))
        random_arm = Arm("random", "base", "random") if "random" in self.cfg.methods else None
        return tuned, random_arm

    def run_thresholds(self) -> dict[str, Any]:
        """Stage 3: the Tune grid on validation episodes and the selection rule."""
        from orchestrator import thresholds as th

        cfg, stage = self.cfg.thresholds, self.paths.stage("thresholds")
        tuned, random_arm = self.threshold_arms()
        grids = {**cfg.grids}
        if UNREG_EPINET not in grids and "epinet" in grids:
            grids[UNREG_EPINET] = grids["epinet"]

        def run(arms, name):
            return th.run_grid(
                arms,
                self.artifacts(),
                self.loop_settings(),
                self.cfg.study,
                stage / "data",
                cfg.episodes,
                self.cfg.seeds.validation,
                self.cfg.evaluation.shard_episodes,
                name=name,
            )

        def pilot(arms):
            run(arms, "pilot")
            return {a.name: th.pilot_scores((stage / "data").resolve(), a) for a in arms}

        table, selected = th.run_thresholds(
            tuned,
            random_arm,
            cfg.random_matches,
            grids,
            cfg.rule,
            cfg.query_band,
            cfg.target_queries,
            run,
            pilot,
        )
        th.save(stage, table, selected)
        for method, tau in sorted(selected.items()):
            row = table[(table.method == method) & (table.tau == tau)].iloc[-1]
            self.progress(
                f"thresholds: {method} tau={tau:.4g} -> {row.queries_per_episode:.3f} queries/ep, "
                f"accuracy {row.querying_accuracy:.3f} (validation)"
            )
        return {"selected": selected}

    def test_arms(self):
        """Every arm evaluated on the test split, at the selected taus."""
        from orchestrator import thresholds as th
        from orchestrator.evaluation import Arm

        selected = th.load_selected(self.paths.stage("thresholds"))
        arms = [Arm(m, "base", m, selected[m]) for m in self.cfg.methods]
        arms += [
            Arm(AGENT_ALONE, "base", None, math.inf),
            Arm(ORACLE_ALONE, "base", None, -math.inf),
        ]
        if "base_unregularized" in self.agents:
            arms.append(Arm(UNREG_ALONE, "base_unregularized", None, math.inf))
            if UNREG_EPINET in selected:
                arms.append(
                    Arm(UNREG_EPINET, "base_unregularized", "epinet", selected[UNREG_EPINET])
                )
        return arms

    def run_evaluate(self) -> dict[str, Any]:
        """Stage 4: the test episodes of every arm on Ray actors."""
        from orchestrator.evaluation import evaluate, make_shards

        ev = self.cfg.evaluation
        shards = make_shards(
            self.test_arms(), "test", ev.episodes, self.cfg.seeds.test, ev.shard_episodes
        )
        return evaluate(
            shards,
            self.artifacts(),
            self.loop_settings(),
            self.cfg.study,
            self.paths.stage("evaluate"),
            num_actors=ev.num_actors,
            progress=self.progress,
        )

    def run_report(self) -> dict[str, Any]:
        """Stage 5: tables, metrics.parquet and figures from the datasets."""
        from orchestrator.report import write_report

        out = write_report(self.paths.root, self.cfg)
        self.progress(f"report: {out}")
        return {"report": str(out)}


def run_study(
    cfg: StudyConfig,
    *,
    storage: str | None = None,
    address: str | None = None,
    stages: Sequence[str] | None = None,
    fresh: bool = False,
    rerun_from: str | None = None,
    progress: Callable[[str], None] = print,
) -> Path:
    """Run (or resume) the study; returns its folder."""
    from orchestrator.ray_session import ray_session

    root = (Path(storage or cfg.storage) / cfg.study).resolve()  # Tune wants absolute paths
    wanted = list(stages or STAGES)
    unknown = [s for s in wanted if s not in STAGES]
    if unknown:
        raise StudyError(f"unknown stages {unknown}; stages are {list(STAGES)}")
    if rerun_from is not None and rerun_from not in STAGES:
        raise StudyError(f"unknown stage {rerun_from!r}; stages are {list(STAGES)}")
    prepare_folder(cfg, root, fresh, rerun_from)
    study = Study(cfg, root, progress)
    todo = [s for s in STAGES if s in wanted and (s == "report" or not study.paths.done(s))]
    for stage in STAGES:
        if stage in wanted and stage not in todo:
            progress(f"stage {stage}: already done, skipped")
    for stage in todo:
        missing = [n for n in NEEDS[stage] if not study.paths.done(n) and n not in todo]
        if missing:
            raise StudyError(f"stage {stage} needs {missing} first (run them, or all stages)")
    needs_ray = any(s in ("train", "thresholds", "evaluate") for s in todo)
    session = ray_session(address, cfg.num_cpus) if needs_ray else contextlib.nullcontext()
    with session:
        for stage in todo:
            t0 = time.perf_counter()
            progress(f"stage {stage}: running")
            info = getattr(study, f"run_{stage}")()
            wall = time.perf_counter() - t0
            study.paths.mark_done(stage, {"wall_s": wall, "finished": time.time(), **info})
            progress(f"stage {stage}: done in {wall:.1f} s")
    return root
