"""A whole study in six resumable stages (`orchestrator.stages`): train -> fit -> thresholds ->
evaluate -> hindsight -> report; hindsight does nothing with `hindsight.episodes: 0`.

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
from typing import TYPE_CHECKING, Any

from core import results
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
from core.atomic import atomic_write, remove_stale_temporaries
from core.fits import fit_job, fit_specs, fits_of
from estimators import method_spec
from orchestrator import rounds, stages
from orchestrator.config import StudyConfig, TrainConfig
from orchestrator.files import MAX_RECORD_BYTES, MAX_SAVED_CONFIG_BYTES, read_json, read_text
from orchestrator.interrupts import check, handle_signals
from orchestrator.lock import study_lock
from orchestrator.paths import (
    CHECKPOINTS_FILE,
    DONE_FILE,
    STAGES,
    StudyError,
    StudyPaths,
    refuse_suite_folder,
)
from orchestrator.progress import SECONDS_PER_UNIT, Console, detail, meter
from orchestrator.stages import stage_name

if TYPE_CHECKING:
    from orchestrator.training import TrialSpec

RUNTIME_KEYS = ("storage", "num_cpus")  # where and how fast, not what: not part of the identity
CLAIMS_FILE = "claims.parquet"  # the report's claims rows (`report/sections/claims.py`)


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


def first_affected_stage(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The earliest stage whose view of the config differs between two identities (a section
    that one of them lacks counts as its defaults: a study saved before the section existed)."""
    defaults = StudyConfig.model_construct().model_dump(mode="json")
    return stages.first_affected_stage({**defaults, **old}, {**defaults, **new})


def check_folder(cfg: StudyConfig, root: Path, fresh: bool, rerun_from: str | None) -> None:
    """Refuse, before anything is touched, a changed config that `fresh`/`rerun_from` do not
    cover: a change is allowed only from the first stage it affects on."""
    saved = StudyPaths(root).config
    if fresh or not saved.exists():
        return
    try:
        old = read_json(saved, MAX_SAVED_CONFIG_BYTES, "saved study config")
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


def planned_done(
    paths: StudyPaths, fresh: bool, rerun_from: str | None, replicates: int | None = None
) -> set[str]:
    """The stages that will count as done once `fresh` / `rerun_from` are applied (with
    `replicates`, a sequential study's current round: done for that many replicates)."""
    if fresh:
        return set()
    keep = STAGES[: STAGES.index(rerun_from)] if rerun_from else STAGES
    done = {s for s in keep if paths.done(s)}
    if replicates is None:
        return done
    return {s for s in done if paths.info(s).get("replicates", replicates) == replicates}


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
        rounds.forget(root)  # the looks read what is rerun: they start again from the first
        paths = StudyPaths(root)
        for stage in STAGES[STAGES.index(rerun_from) :]:
            folder = paths.stage(stage)
            # A stage that keeps outputs redoes only what changed, unless a stage before it
            # reruns too (retrained agents may reuse a checkpoint path: their fits are stale).
            if stages.STAGES[stage].keeps_outputs and stage == rerun_from:
                (folder / DONE_FILE).unlink(missing_ok=True)
            elif folder.exists():
                shutil.rmtree(folder)
    text = json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True)
    atomic_write(StudyPaths(root).config, text)
    # A writer killed outright (SIGKILL, a Ray worker stopped with its driver) leaves its hidden
    # temporary file: under the lock, before any stage runs, no one else is writing here.
    stale = remove_stale_temporaries(root)
    if stale:
        progress(f"study: removed {len(stale)} temporary file(s) an interrupted run left")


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
    return StudyConfig.model_validate(read_json(path, MAX_SAVED_CONFIG_BYTES, "saved study config"))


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

    def __init__(
        self,
        cfg: StudyConfig,
        root: Path,
        progress: Callable[[str], None] = print,
        replicates: int | None = None,
    ):
        self.cfg, self.paths, self.progress = cfg, StudyPaths(Path(root)), progress
        self._replicates = replicates  # as of an earlier round (a stage marker's), else None

    # ------------------------------------------------------------------ rounds
    @property
    def n_replicates(self) -> int:
        """The replicates of the current round (`replicates.count` unless sequential)."""
        if self._replicates is not None:
            return self._replicates
        return rounds.read(self.paths.root, self.cfg.replicates).replicates

    def train_config(self, n: int) -> TrainConfig:
        """The train section that trains the agents of `n` replicates: by rotation, replicate
        r >= N = K + 1 adds a regularised agent (`member_<r-1>`) and, when every replicate
        of the first round has its own unregularised agent, one of those too."""
        rep, train = self.cfg.replicates, self.cfg.train
        if rep.mode != "rotation" or rep.until_decided is None:
            return train
        unreg = n if train.unregularized == rep.count else train.unregularized
        members = max(train.members, n - 1)
        return train.model_copy(update={"members": members, "unregularized": unreg})

    def trial_specs(self, n: int) -> list[TrialSpec]:
        """The training trials of `n` replicates."""
        from orchestrator.training import trial_specs

        independent = self.cfg.replicates.mode == "independent"
        return trial_specs(self.train_config(n), n if independent else 1)

    def experiments(self) -> list[tuple[Path, str, list[TrialSpec]]]:
        """Each round's Tune experiment up to the current one: (storage, name, its new
        trials); round 0 is `train/` itself, round k `train/round-<k>/`."""
        out, seen = [], set()
        train = self.paths.stage("train")
        looks = [n for n in rounds.schedule(self.cfg.replicates) if n <= self.n_replicates]
        for k, n in enumerate(looks or [self.n_replicates]):
            specs = [s for s in self.trial_specs(n) if s.name not in seen]
            seen.update(s.name for s in specs)
            storage, name = (train.parent, train.name) if k == 0 else (train, f"round-{k}")
            if specs:
                out.append((storage, name, specs))
        return out

    def look(self) -> bool:
        """After a round's report: record its look (once) and say what it decided; True when
        another round follows (its replicates are then the current ones)."""
        rep, root = self.cfg.replicates, self.paths.root
        state = rounds.read(root, rep)
        n = state.replicates
        look = next((old for old in state.looks if old.replicates == n), None)
        if look is None:
            import pandas as pd

            claims_file = self.paths.stage("report") / CLAIMS_FILE
            claims = pd.read_parquet(claims_file, columns=["verdict"])
            decided = int(claims["verdict"].isin(rounds.DECIDED).sum())
            hours = rounds.agent_hours(root)
            stop = rounds.stop_reason(rep, n, decided, len(claims), hours)
            look = rounds.Look(n, decided, len(claims), hours, stop)
            rounds.record_look(root, state, claims_file, look)
            self.progress(
                f"look at {n} replicates: {decided} of {len(claims)} claims decided "
                f"({hours:.2f} agent-hours of training so far)"
            )
        if look.stop is not None:
            self.progress(f"study: no more rounds after {n} replicates: {look.stop}")
            return False
        state.replicates = rounds.next_replicates(rep, n)
        rounds.write(root, state)
        self.progress(f"study: round with {state.replicates} replicates ({n} so far)")
        return True

    # ------------------------------------------------------------------ artefacts
    def replicates(self) -> list[Replicate]:
        """The study's replicates (`replicates` in the config, the current round's when
        sequential): who acts in each, who forms its ensemble and its unregularised agent."""
        rep, n = self.cfg.replicates, self.n_replicates
        train = self.train_config(n)
        members = [f"member_{k}" for k in range(train.members)]
        out = []
        if rep.mode == "rotation":
            pool = [BASE_AGENT, *members]
            first = pool[: self.cfg.train.members + 1]  # the first N agents take turns
            k = self.cfg.train.members
            for r in range(n):
                unreg = unregularized_agent(r) if r < train.unregularized else None
                if r < len(first):
                    ensemble = tuple(a for a in first if a != pool[r])
                else:  # a later replicate: the K agents trained just before its own
                    ensemble = tuple(pool[r - k : r])
                out.append(Replicate(r, pool[r], ensemble, unreg))
        else:
            for r in range(n):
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
        """Train-stage output: trial name -> checkpoint path (under this study folder), over
        every round's experiment."""
        from orchestrator.training import read_checkpoints

        out: dict[str, str] = {}
        for storage, name, _ in self.experiments():
            if (storage / name / CHECKPOINTS_FILE).exists() or not out:
                out |= {k: str(v) for k, v in read_checkpoints(storage / name).items()}
        return out

    def artifacts(self):
        """What evaluation workers load: every trained agent (actors and ensemble members), the
        first replicate's members as the default ensemble, and the acting agents' fitted files."""
        from orchestrator.evaluation import Artifacts

        ckpts = self.checkpoints()
        params = {}
        for fit in fit_specs():
            files = {a: str(self.paths.fit_params(fit, a)) for a in self.agents}
            files = {a: f for a, f in files.items() if Path(f).exists()}
            if files:
                params[fit] = files
        return Artifacts(
            agents=dict(sorted(ckpts.items())),
            members=[ckpts[k] for k in self.replicates()[0].members],
            params=params,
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
            members = rep.members if method_spec(base).uses_members else ()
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

    # ------------------------------------------------------------------ progress
    def work(self, stage: str) -> float:
        """A rough count of a stage's units of work (`progress.SECONDS_PER_UNIT`), from the
        config alone: for the study's expected remaining time before a stage has run."""
        cfg, rep = self.cfg, self.cfg.replicates
        if stage == "train":
            from orchestrator.training import trial_specs

            trials = trial_specs(cfg.train, rep.count if rep.mode == "independent" else 1)
            return float(len(trials) * cfg.train.env_steps)
        if stage == "fit":
            return float(len(self.agents) * len(self.fits()))
        reps = len(self.replicates())
        if stage == "thresholds":  # a pilot, ~9 grid taus and ~3 refined ones per tuned name
            return float(reps * (12 * len(self.tuned_names()) + 1) * cfg.thresholds.episodes)
        if stage == "evaluate":
            arms = len(dict.fromkeys([*cfg.methods, *self.tuned_names()])) + 2
            splits = 1 + len(cfg.evaluation.conditions)
            return float(reps * arms * splits * cfg.evaluation.episodes)
        if stage == "hindsight":
            return float(reps * cfg.hindsight.episodes)
        return 1.0

    # ------------------------------------------------------------------ stages
    def run_train(self) -> dict[str, Any]:
        """Stage 1: the Tune trials (each round's new ones as an experiment of their own; a
        round whose checkpoints are written is not run again)."""
        from orchestrator.training import run_training

        trials = []
        train = self.train_config(self.n_replicates)
        for storage, name, specs in self.experiments():
            if (storage / name / CHECKPOINTS_FILE).exists():
                trials += [s.name for s in specs]
                continue
            ckpts = run_training(train, storage, name=name, progress=self.progress, specs=specs)
            trials += sorted(ckpts)
        return {"trials": sorted(trials)}

    def fits(self) -> list[str]:
        """The stage-2 fits the study's methods read (`epinet`, `epinet_ref`, `risk`, ...)."""
        return fits_of(self.cfg.methods)

    def fit_identity(self, fit: str, agent: str) -> dict[str, Any]:
        """What one fitted file depends on: the fit's view of the config and the agent."""
        view = stages.fit_view(identity(self.cfg), fit)
        checkpoint = os.path.relpath(self.checkpoints()[agent], self.paths.root)  # folder may move
        return {"fit": fit, "agent": agent, "checkpoint": checkpoint, **view}

    def run_fit(self) -> dict[str, Any]:
        """Stage 2: per acting agent, each fit its methods read (per unregularised agent, its
        epinet only), on its own seeds, through the rollout loop; a file whose recorded identity
        still matches is kept (a rerun after adding a fitted method fits only that one)."""
        fits = self.fits()
        if not fits:
            return {"skipped": "no method needs a fitted estimator"}
        from agents.policy import Policy

        ckpts, out, specs = self.checkpoints(), {}, fit_specs()
        loop = self.cfg.evaluation.loop()
        # An unregularised agent acts only in Table 2's epinet arm: no other fit is read of it.
        unregularized = {r.unregularized for r in self.replicates() if r.unregularized}
        jobs = [
            (agent, fit)
            for agent in self.agents
            for fit in fits
            if agent not in unregularized or fit == "epinet"
        ]
        policies: dict[str, Any] = {}
        with meter(self.progress, "fit", len(jobs), "fits") as done:
            for agent, fit in jobs:
                path, spec = self.paths.fit_params(fit, agent), specs[fit]
                key = agent if fit == "epinet" else f"{agent}.{fit}"
                wanted = json.dumps(self.fit_identity(fit, agent), sort_keys=True)
                recorded = path.with_name(path.name + ".json")
                if (
                    path.exists()
                    and recorded.exists()
                    and read_text(recorded, MAX_RECORD_BYTES, "fit record") == wanted
                ):
                    self.progress(f"{fit}[{agent}]: unchanged, kept {path.name}")
                    out[key] = {"kept": True}
                    done.update(add=1)
                    continue
                if agent not in policies:  # one policy per agent, for all of its fits
                    policies.clear()
                    policies[agent] = Policy.from_checkpoint(ckpts[agent])
                job = fit_job(
                    agent, policies[agent], path, self.cfg.fit_config(fit),
                    getattr(self.cfg.seeds, spec.seeds), loop, self.cfg.env_spec,
                )  # fmt: skip
                summary = dict(spec.run(job))
                message = summary.pop("message", "")
                atomic_write(recorded, wanted)
                out[key] = summary
                self.progress(f"{fit}[{agent}]: {message}" if message else f"{fit}[{agent}]: done")
                done.update(add=1)
        return out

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
            share=self.cfg.evaluation.share_prefixes,
        )
        tuned, randoms = self.threshold_templates()
        grid, selected = th.run_thresholds(
            tuned,
            randoms,
            dict(cfg.grids),
            cfg.rule,
            cfg.query_band,
            cfg.target_queries,
            lambda points, phase: th.run_grid(points, validation, phase, self.progress),
            lambda arm_id: th.pilot_scores(root, arm_id),
            expert=self.arm(ORACLE_ALONE, None, tau=-math.inf),
            alpha=cfg.cost_alpha,
        )
        th.save(self.paths.threshold_grid, self.paths.selected, grid, selected)
        for name, chosen in sorted(selected.items()):
            row = grid[grid.arm == chosen["arm"]].iloc[-1]
            detail(
                self.progress,
                f"thresholds: {name} tau={chosen['tau']:.4g} ({chosen['arm']}) -> "
                f"{row.queries_per_episode:.3f} queries/ep, accuracy {row.querying_accuracy:.3f} "
                "(validation)",
            )
        self.progress(f"thresholds: {len(selected)} taus chosen ({self.paths.selected})")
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

    def test_splits(self) -> dict[str, Any]:
        """The evaluate stage's splits and their envs: training's, then each condition's."""
        cfg = self.cfg
        return {results.condition_split(None): cfg.env_spec} | {
            results.condition_split(name): cfg.condition_spec(name)
            for name in cfg.evaluation.conditions
        }

    def test_shards(self) -> list:
        """Every shard the evaluate stage runs: every test arm on the test seeds in training's
        env, then in each condition's (a shift)."""
        from orchestrator.evaluation import make_shards

        ev, arms = self.cfg.evaluation, self.test_arms()
        return [
            shard
            for split in self.test_splits()
            for shard in make_shards(
                arms, split, ev.episodes, self.cfg.seeds.test, ev.shard_episodes
            )
        ]

    def run_evaluate(self) -> dict[str, Any]:
        """Stage 4: the test episodes of every arm on Ray actors."""
        from orchestrator.evaluation import evaluate

        ev = self.cfg.evaluation
        splits, shards = self.test_splits(), self.test_shards()
        return evaluate(
            shards,
            (*self.worker_args(self.paths.test_data), splits),
            num_actors=ev.num_actors,
            progress=self.progress,
            share=ev.share_prefixes,
        )

    def run_hindsight(self) -> dict[str, Any]:
        """Stage 5: each acting agent's test episodes replayed from every step with help (the
        ceiling of asking), on Ray tasks; nothing with `hindsight.episodes: 0`."""
        from orchestrator.hindsight import help_shards, run_hindsight

        n, ev = self.cfg.hindsight.episodes, self.cfg.evaluation
        if n == 0:
            self.progress("hindsight: off (hindsight.episodes: 0)")
            return {"episodes": 0}
        agents = [rep.agent for rep in self.replicates()]
        shards = help_shards(agents, n, self.cfg.seeds.test, ev.shard_episodes)
        return run_hindsight(
            shards, self.checkpoints(), ev.loop(), self.cfg.env_spec, self.paths.help_data,
            self.progress,
        )  # fmt: skip

    def run_report(self) -> dict[str, Any]:
        """Stage 6: tables, metrics.parquet and figures from the datasets."""
        from orchestrator.report import write_report

        out = write_report(self.paths.root, self.cfg)
        self.progress(f"report: {out}")
        return {"report": str(out)}


def planned_test_shards(
    cfg: StudyConfig, root: Path, replicates: int | None = None
) -> list[tuple[str, str, str]] | None:
    """(arm id, split, shard name) of every shard the evaluate stage of the study in `root`
    runs (for `replicates`, a sequential study's round its marker records; default the current
    one), from its config and its chosen taus; None when they cannot be read (no thresholds'
    choice: the checks then rest on the files alone)."""
    try:
        shards = Study(cfg, root, lambda _: None, replicates).test_shards()
    except Exception:  # a missing or damaged selected.json, a plugin method gone: not ours here
        return None
    return [(s.arm.id, s.split, s.name) for s in shards]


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
    wanted = [stage_name(s) for s in (stages or STAGES)]  # an old name (`epinet`) still works
    rerun_from = None if rerun_from is None else stage_name(rerun_from)
    unknown = [s for s in wanted if s not in STAGES]
    if unknown:
        raise StudyError(f"unknown stages {unknown}; stages are {list(STAGES)}")
    if rerun_from is not None and rerun_from not in STAGES:
        raise StudyError(f"unknown stage {rerun_from!r}; stages are {list(STAGES)}")
    root = resolve_storage(storage or cfg.storage) / cfg.study
    refuse_suite_folder(root)  # a suite's report folder is never a study's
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
    restart = fresh or rerun_from is not None  # the rounds (if any) start again
    current = cfg.replicates.count if restart else rounds.read(root, cfg.replicates).replicates
    done = planned_done(StudyPaths(root), fresh, rerun_from, current)
    todo = [s for s in STAGES if s in wanted and (s == "report" or s not in done)]
    for stage in todo:
        missing = [n for n in stages.STAGES[stage].needs if n not in done and n not in todo]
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
    console = progress if isinstance(progress, Console) else None
    # A console's run keeps its full output (Ray's, Tune's, RLlib's) in the study's logs/.
    log = console.capture(study.paths.logs) if console else contextlib.nullcontext()
    with log:
        for stage in STAGES:
            if stage in wanted and stage not in todo:
                progress(f"stage {stage}: already done, skipped")
        if console is not None:
            console.plan({s: study.work(s) * SECONDS_PER_UNIT[s] for s in todo})
        # A sequential study adds rounds after its report while its claims are undecided.
        rounds_on = cfg.replicates.until_decided is not None and set(wanted) == set(STAGES)
        state = rounds.read(root, cfg.replicates)
        needs_ray = any(stages.STAGES[s].uses_ray for s in todo)
        needs_ray = needs_ray or (rounds_on and state.stopped is None)
        session = ray_session(address, cfg.num_cpus) if needs_ray else contextlib.nullcontext()
        with session, handle_signals():  # after ray.init, which sets its own SIGTERM exit
            while True:
                n = study.n_replicates
                for stage in todo:
                    t0 = time.perf_counter()
                    progress(f"stage {stage}: running")
                    if console is not None:
                        console.stage_started(stage)
                    info = stages.STAGES[stage].run(study)
                    wall = time.perf_counter() - t0
                    check(f"stage {stage}")  # a signal during the stage: never mark it done
                    marker = {"wall_s": wall, "finished": time.time(), "replicates": n, **info}
                    study.paths.mark_done(stage, marker)
                    if console is not None:
                        console.stage_finished(wall)
                    progress(f"stage {stage}: done in {wall:.1f} s")
                if not rounds_on or not study.look():
                    break
                todo = list(STAGES)  # the next round: each stage does the new replicates' work
                if console is not None:
                    console.plan({s: study.work(s) * SECONDS_PER_UNIT[s] for s in todo})
    return root
