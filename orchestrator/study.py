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
import os
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from core.arms import (
    AGENT_ALONE,
    BASE_AGENT,
    ENSEMBLE_WITH_ACTOR,
    HANDOVER_SEP,
    ORACLE_ALONE,
    UNREG_AGENT,
    UNREG_ALONE,
    UNREG_EPINET,
    Arm,
    replicate_arm,
    unregularized_agent,
)
from core.atomic import atomic_write
from core.rollout import LoopConfig
from orchestrator.config import StudyConfig
from orchestrator.interrupts import check, handle_signals
from orchestrator.lock import study_lock
from orchestrator.paths import STAGES, StudyError, StudyPaths

NEEDS = {
    "train": (),
    "epinet": ("train",),
    "thresholds": ("train", "epinet"),
    "evaluate": ("train", "epinet", "thresholds"),
    "report": ("evaluate",),
}
# Stage-2 artefacts and the methods that read them.
FITS = {
    "epinet": ("epinet",),
    "epinet_ref": ("epinet_ref", "epinet_mean"),
    "risk": ("risk", "risk_hazard", "risk_epinet"),
}
RUNTIME_KEYS = ("storage", "num_cpus")  # where and how fast, not what: not part of the identity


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
    "epinet_ref": "epinet",
    "risk": "epinet",
    "seeds": "epinet",
    "estimators": "thresholds",
    "methods": "thresholds",
    "thresholds": "thresholds",
    "evaluation": "thresholds",
    "report": "report",
    "replicates": "epinet",  # rotation: which agent acts; independent replicates train (below)
}


def _first_reader(key: str, old: dict[str, Any], new: dict[str, Any]) -> str:
    """The first stage that reads section `key` under either config."""
    if key == "replicates":
        modes = {(c.get(key) or {}).get("mode", "rotation") for c in (old, new)}
        if "independent" in modes:
            return "train"
    return FIRST_READER.get(key, "train")


def first_affected_stage(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The earliest stage whose config sections differ between two identities (a section that
    one of them lacks counts as its defaults: a study saved before the section existed)."""
    defaults = StudyConfig.model_construct().model_dump(mode="json")
    changed = {
        k for k in set(old) | set(new) if old.get(k, defaults.get(k)) != new.get(k, defaults.get(k))
    }
    stages = [_first_reader(k, old, new) for k in changed]
    return min(stages, key=STAGES.index) if stages else None


def check_folder(cfg: StudyConfig, root: Path, fresh: bool, rerun_from: str | None) -> None:
    """Refuse, before anything is touched, a changed config that `fresh`/`rerun_from` do not
    cover: a change is allowed only from the first stage it affects on."""
    saved = StudyPaths(root).config
    if fresh or not saved.exists():
        return
    try:
        old = json.loads(saved.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise StudyError(f"{saved} is corrupt ({err}); --fresh moves the study aside") from None
    old_identity = {k: v for k, v in old.items() if k not in RUNTIME_KEYS}
    with contextlib.suppress(ValueError, TypeError):  # ValidationError is a ValueError
        # Read through today's schema: a key added since the study ran counts as its default.
        old_identity = identity(StudyConfig.model_validate(old))
    first = first_affected_stage(old_identity, identity(cfg))
    if first is not None and (rerun_from is None or STAGES.index(rerun_from) > STAGES.index(first)):
        diff = config_diff(old_identity, identity(cfg))
        raise StudyError(
            f"{root} holds a study run with a different config; the change affects stage "
            f"{first!r} and later: rerun with --rerun-from {first} to keep the stages before "
            f"it, or --fresh to start over (or use another study name):\n{diff}"
        )


def planned_done(paths: StudyPaths, fresh: bool, rerun_from: str | None) -> set[str]:
    """The stages that will count as done once `fresh` / `rerun_from` are applied."""
    if fresh:
        return set()
    keep = STAGES[: STAGES.index(rerun_from)] if rerun_from else STAGES
    return {s for s in keep if paths.done(s)}


def move_aside(root: Path) -> Path:
    """Rename a study folder to `<name>.replaced-<timestamp>` beside it; returns the new path."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    target = root.with_name(f"{root.name}.replaced-{stamp}")
    n = 1
    while target.exists():
        n += 1
        target = root.with_name(f"{root.name}.replaced-{stamp}-{n}")
    root.rename(target)
    return target


def prepare_folder(
    cfg: StudyConfig,
    root: Path,
    fresh: bool,
    rerun_from: str | None = None,
    progress: Callable[[str], None] = print,
) -> None:
    """Check, then create (or with `fresh` move aside and recreate) the study folder, and save
    the resolved config.

    A changed config is refused with a diff before anything is touched, unless `fresh` (start
    over; the old folder is kept as `<name>.replaced-<time>`) or `rerun_from` names a stage no
    later than the first one the change affects: that stage and the later ones are wiped and
    rerun, the earlier ones kept.
    """
    check_folder(cfg, root, fresh, rerun_from)
    if fresh and root.exists():
        progress(f"study: --fresh: the previous {root.name} is kept as {move_aside(root)}")
    if rerun_from is not None:
        for stage in STAGES[STAGES.index(rerun_from) :]:
            if (root / stage).exists():
                shutil.rmtree(root / stage)
    text = json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True)
    atomic_write(StudyPaths(root).config, text)


_URI = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def resolve_storage(storage: str) -> Path:
    """The absolute storage folder (`~` expanded), or a clear refusal: remote URIs, files and
    folders this process cannot write."""
    if _URI.match(storage):
        raise StudyError(
            f"storage {storage!r}: remote URIs are not supported; mount shared storage (NFS, EFS, "
            "Filestore) at the same path on every node and give that path"
        )
    path = Path(storage).expanduser().resolve()  # Tune wants absolute paths
    if path.exists() and not path.is_dir():
        raise StudyError(f"storage {path} is a file, not a folder")
    existing = next(p for p in (path, *path.parents) if p.exists())
    if not os.access(existing, os.W_OK | os.X_OK):
        raise StudyError(f"storage {path}: {existing} is not writable by this user")
    return path


def load_study_config(root: Path) -> StudyConfig:
    """The resolved config saved in a study folder."""
    path = StudyPaths(root).config
    if not path.exists():
        raise StudyError(f"{root} is not a study folder (no {path.name})")
    return StudyConfig.model_validate(json.loads(path.read_text()))


@dataclass(frozen=True)
class Replicate:
    """One replicate of the comparison: the agent that acts, its ensemble, its unregularised
    agent (Table 2) if it has one; its arms are `replicate_arm(name, index)`."""

    index: int
    agent: str
    members: tuple[str, ...]
    unregularized: str | None = None

    def arm_id(self, name: str) -> str:
        """The id of arm `name` in this replicate."""
        return replicate_arm(name, self.index)

    @property
    def with_actor(self) -> tuple[str, ...]:
        """The ensemble with the acting agent among its members."""
        return (self.agent, *self.members)


class Study:
    """One study's stages, run against a Ray that the caller has started."""

    def __init__(self, cfg: StudyConfig, root: Path, progress: Callable[[str], None] = print):
        self.cfg, self.paths, self.progress = cfg, StudyPaths(Path(root)), progress

    # ------------------------------------------------------------------ artefacts
    def replicates(self) -> list[Replicate]:
        """The study's replicates (`replicates` in the config): who acts in each, who forms
        its ensemble and its unregularised agent."""
        rep, train = self.cfg.replicates, self.cfg.train
        members = [f"member_{k}" for k in range(train.members)]
        out = []
        if rep.mode == "rotation":
            pool = [BASE_AGENT, *members]
            for r in range(rep.count):
                unreg = unregularized_agent(r) if r < train.unregularized else None
                others = tuple(a for a in pool if a != pool[r])
                out.append(Replicate(r, pool[r], others, unreg))
        else:
            for r in range(rep.count):
                unreg = replicate_arm(UNREG_AGENT, r) if train.unregularized else None
                names = tuple(replicate_arm(m, r) for m in members)
                out.append(Replicate(r, replicate_arm(BASE_AGENT, r), names, unreg))
        return out

    @property
    def agents(self) -> list[str]:
        """The trained agents that act in evaluation (each replicate's, then unregularised)."""
        reps = self.replicates()
        return [r.agent for r in reps] + [r.unregularized for r in reps if r.unregularized]

    def checkpoints(self) -> dict[str, str]:
        """Train-stage output: trial name -> checkpoint path (under this study folder)."""
        from orchestrator.training import read_checkpoints

        return {k: str(v) for k, v in read_checkpoints(self.paths.stage("train")).items()}

    def artifacts(self):
        """What evaluation workers load: every trained agent (actors and ensemble members), the
        first replicate's members as the default ensemble, and the acting agents' epinets."""
        from orchestrator.evaluation import Artifacts

        ckpts = self.checkpoints()

        def existing(path: Callable[[str], Path]) -> dict[str, str]:
            return {a: str(path(a)) for a in self.agents if path(a).exists()}

        return Artifacts(
            agents=dict(sorted(ckpts.items())),
            members=[ckpts[k] for k in self.replicates()[0].members],
            epinets=existing(self.paths.epinet_params),
            epinet_refs=existing(self.paths.epinet_ref_params),
            risks=existing(self.paths.risk_params),
        )

    def worker_args(self, root: Path) -> tuple:
        """`EvalWorker`'s arguments for datasets under `root`."""
        loop = self.cfg.evaluation.loop()
        return (self.artifacts(), loop, self.cfg.env_spec, self.cfg.study, str(root))

    def arm(
        self,
        name: str,
        method: str | None,
        agent: str = BASE_AGENT,
        tau: float = math.inf,
        members: tuple[str, ...] = (),
    ) -> Arm:
        """An arm with the study's config for its method."""
        params = self.cfg.estimators.get(method, {}) if method else {}
        return Arm(name, method, agent, tau, params, members=members)

    def method_arm(self, rep: Replicate, name: str, tau: float = math.inf) -> Arm:
        """Arm `name` (a method, `ensemble_with_actor`, either as `<it>+<hand-over rule>`) of
        replicate `rep`."""
        base, _, rule = name.partition(HANDOVER_SEP)
        if base == ENSEMBLE_WITH_ACTOR:
            arm = self.arm(rep.arm_id(name), "ensemble", rep.agent, tau, rep.with_actor)
        else:
            members = rep.members if base.startswith("ensemble") else ()
            arm = self.arm(rep.arm_id(name), base, rep.agent, tau, members)
        if not rule:
            return arm
        handover = self.cfg.evaluation.handovers[rule].model_dump()
        return Arm(arm.id, arm.method, arm.agent, tau, arm.params, members=arm.members,
                   handover=handover)  # fmt: skip

    def tuned_names(self) -> list[str]:
        """The names whose tau the thresholds stage tunes in each replicate (random aside):
        each method under the study's hand-over rule, then the chosen ones under each of
        `evaluation.handovers` (`<method>+<rule>`)."""
        names = [m for m in self.cfg.methods if m != "random"]
        if self.cfg.replicates.ensemble_with_actor:
            names.append(ENSEMBLE_WITH_ACTOR)
        ev = self.cfg.evaluation
        chosen = names if ev.handover_methods is None else ev.handover_methods
        return names + [f"{m}{HANDOVER_SEP}{rule}" for rule in ev.handovers for m in chosen]

    # ------------------------------------------------------------------ stages
    def run_train(self) -> dict[str, Any]:
        """Stage 1: the Tune trials."""
        from orchestrator.training import run_training

        rep = self.cfg.replicates
        ckpts = run_training(
            self.cfg.train,
            self.paths.root,
            name="train",
            progress=self.progress,
            replicates=rep.count if rep.mode == "independent" else 1,
        )
        return {"trials": sorted(ckpts)}

    def fits(self) -> list[str]:
        """The stage-2 artefacts the study's methods read: `epinet`, `epinet_ref`, `risk`."""
        return [f for f, users in FITS.items() if set(users) & set(self.cfg.methods)]

    def run_epinet(self) -> dict[str, Any]:
        """Stage 2: per acting agent, the epinets and the risk estimator its methods need, each
        on its own seeds, through the rollout loop."""
        fits = self.fits()
        if not fits:
            return {"skipped": "no method needs a fitted estimator"}
        from agents.policy import Policy
        from core.estimator_data import fit_epinet, fit_risk_stage

        ckpts, out = self.checkpoints(), {}
        for agent in self.agents:
            policy = Policy.from_checkpoint(ckpts[agent])
            for fit in fits:
                t0 = time.perf_counter()
                if fit == "risk":
                    out[f"{agent}.risk"] = self._fit_risk(policy, agent, fit_risk_stage)
                    continue
                ep = self.cfg.epinet if fit == "epinet" else self.cfg.epinet_ref
                path = self.paths.epinet_params if fit == "epinet" else self.paths.epinet_ref_params
                # The agent alone, sampling its actions (as in training): the evaluation's
                # expert and hand-over settings play no part; the batch size changes no row.
                loop = LoopConfig(batch_size=self.cfg.evaluation.batch_size, sample_seed=ep.seed)
                result = fit_epinet(
                    policy, path(agent), ep, self.cfg.seeds.epinet_data, loop, self.cfg.env_spec
                )
                losses = [float(x) for x in result.loss_history]
                out[agent if fit == "epinet" else f"{agent}.{fit}"] = {
                    "final_loss": losses[-1],
                    "first_loss": losses[0],
                    "wall_s": result.wall_s,
                }
                self.progress(
                    f"{fit}[{agent}]: {ep.data_steps} steps, {ep.epochs} epochs, loss "
                    f"{losses[0]:.4f} -> {losses[-1]:.4f} ({time.perf_counter() - t0:.0f} s)"
                )
        return out

    def _fit_risk(self, policy: Any, agent: str, fit: Callable[..., Any]) -> dict[str, Any]:
        """Fit and publish one agent's risk estimator on in-loop data; its summary."""
        t0, stage = time.perf_counter(), self.cfg.risk
        # The evaluation's loop (expert, hand-over, GRU reset) with the stage's own sampling.
        loop = self.cfg.evaluation.loop().model_copy(update={"sample_seed": stage.seed})
        result = fit(
            policy, self.paths.risk_params(agent), stage, self.cfg.seeds.risk_data, loop,
            self.cfg.env_spec,
        )  # fmt: skip
        meta = result.params.meta
        held = ", ".join(f"{k} {v:.3f}" for k, v in sorted(result.holdout.items()) if "auroc" in k)
        self.progress(
            f"risk[{agent}]: {meta['data_steps']} in-loop steps ({meta['episodes']} episodes, "
            f"{meta['queries_per_episode']:.2f} queries/ep), held-out {held} "
            f"({time.perf_counter() - t0:.0f} s)"
        )
        return {"holdout": dict(result.holdout), "wall_s": time.perf_counter() - t0}

    def threshold_templates(self) -> tuple[list[Arm], list[tuple[Arm, str]]]:
        """Per replicate, one template arm per tuned name (and the unregularised epinet), and
        random's arm with the id of the arm whose query rate it matches."""
        tuned, randoms = [], []
        for rep in self.replicates():
            tuned += [self.method_arm(rep, m) for m in self.tuned_names()]
            if "epinet" in self.cfg.methods and rep.unregularized:
                tuned.append(self.arm(rep.arm_id(UNREG_EPINET), "epinet", rep.unregularized))
            if "random" in self.cfg.methods:
                matched = rep.arm_id(self.cfg.thresholds.random_matches)
                randoms.append((self.method_arm(rep, "random"), matched))
        return tuned, randoms

    def run_thresholds(self) -> dict[str, Any]:
        """Stage 3: the Tune grid on validation episodes and the selection rule."""
        from orchestrator import thresholds as th

        cfg, root = self.cfg.thresholds, self.paths.validation_data.resolve()
        validation = th.Validation(
            *self.worker_args(root)[:4],
            root=root,
            n_episodes=cfg.episodes,
            seed_start=self.cfg.seeds.validation,
            shard_episodes=self.cfg.evaluation.shard_episodes,
        )
        tuned, randoms = self.threshold_templates()
        grid, selected = th.run_thresholds(
            tuned,
            randoms,
            dict(cfg.grids),
            cfg.rule,
            cfg.query_band,
            cfg.target_queries,
            lambda points, phase: th.run_grid(points, validation, phase),
            lambda arm_id: th.pilot_scores(root, arm_id),
        )
        th.save(self.paths.threshold_grid, self.paths.selected, grid, selected)
        for name, chosen in sorted(selected.items()):
            row = grid[grid.arm == chosen["arm"]].iloc[-1]
            self.progress(
                f"thresholds: {name} tau={chosen['tau']:.4g} ({chosen['arm']}) -> "
                f"{row.queries_per_episode:.3f} queries/ep, accuracy {row.querying_accuracy:.3f} "
                "(validation)"
            )
        return {"selected": selected}

    def test_arms(self) -> list[Arm]:
        """Every arm evaluated on the test split, at the selected taus: per replicate its
        methods and its agent alone (and its unregularised agent's), the oracle alone once."""
        from orchestrator import thresholds as th

        selected = th.load_selected(self.paths.selected)
        arms = []
        for rep in self.replicates():
            names = list(dict.fromkeys([*self.cfg.methods, *self.tuned_names()]))
            arms += [self.method_arm(rep, n, selected[rep.arm_id(n)]["tau"]) for n in names]
            arms.append(self.arm(rep.arm_id(AGENT_ALONE), None, rep.agent))
            if rep.index == 0:
                arms.append(self.arm(ORACLE_ALONE, None, tau=-math.inf))
            if rep.unregularized:
                arms.append(self.arm(rep.arm_id(UNREG_ALONE), None, rep.unregularized))
                unreg_epinet = rep.arm_id(UNREG_EPINET)
                if unreg_epinet in selected:
                    tau = selected[unreg_epinet]["tau"]
                    arms.append(self.arm(unreg_epinet, "epinet", rep.unregularized, tau))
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
            self.worker_args(self.paths.test_data),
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
    """Run (or resume) the study, holding its lock; returns its folder.

    Every check that can refuse (stages, storage, the lock, a changed config, missing earlier
    stages) runs before anything in the folder is moved, deleted or written.
    """
    wanted = list(stages or STAGES)
    unknown = [s for s in wanted if s not in STAGES]
    if unknown:
        raise StudyError(f"unknown stages {unknown}; stages are {list(STAGES)}")
    if rerun_from is not None and rerun_from not in STAGES:
        raise StudyError(f"unknown stage {rerun_from!r}; stages are {list(STAGES)}")
    root = resolve_storage(storage or cfg.storage) / cfg.study
    if not root.exists():  # refuse before the lock creates the study's folders
        _stages_to_run(cfg, root, wanted, fresh, rerun_from)
    with study_lock(root):  # StudyLocked (a usage error) if another driver holds it
        return _run_locked(cfg, root, address, wanted, fresh, rerun_from, progress)


def _stages_to_run(
    cfg: StudyConfig, root: Path, wanted: list[str], fresh: bool, rerun_from: str | None
) -> list[str]:
    """The stages to run; refuses a changed config or a stage whose inputs no stage provides.
    Reads the folder, writes nothing."""
    check_folder(cfg, root, fresh, rerun_from)
    done = planned_done(StudyPaths(root), fresh, rerun_from)
    todo = [s for s in STAGES if s in wanted and (s == "report" or s not in done)]
    for stage in todo:
        missing = [n for n in NEEDS[stage] if n not in done and n not in todo]
        if missing:
            raise StudyError(f"stage {stage} needs {missing} first (run them, or all stages)")
    return todo


def _run_locked(
    cfg: StudyConfig,
    root: Path,
    address: str | None,
    wanted: list[str],
    fresh: bool,
    rerun_from: str | None,
    progress: Callable[[str], None],
) -> Path:
    """`run_study` once the lock is held: every check first, then the folder, then the stages."""
    from orchestrator.ray_session import ray_session

    todo = _stages_to_run(cfg, root, wanted, fresh, rerun_from)  # again, under the lock
    prepare_folder(cfg, root, fresh, rerun_from, progress)
    study = Study(cfg, root, progress)
    for stage in STAGES:
        if stage in wanted and stage not in todo:
            progress(f"stage {stage}: already done, skipped")
    needs_ray = any(s in ("train", "thresholds", "evaluate") for s in todo)
    session = ray_session(address, cfg.num_cpus) if needs_ray else contextlib.nullcontext()
    with session, handle_signals():  # after ray.init, which sets its own SIGTERM exit
        for stage in todo:
            t0 = time.perf_counter()
            progress(f"stage {stage}: running")
            info = getattr(study, f"run_{stage}")()
            wall = time.perf_counter() - t0
            check(f"stage {stage}")  # a signal during the stage: never mark it done
            study.paths.mark_done(stage, {"wall_s": wall, "finished": time.time(), **info})
            progress(f"stage {stage}: done in {wall:.1f} s")
    return root
