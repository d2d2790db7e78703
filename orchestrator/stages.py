"""The six stages, declared once: what each needs, what of the config it reads, its runner.

A stage's *view* is the part of the study's identity (the resolved config as JSON) it reads; a
changed config invalidates the first stage whose view changed and every later one, so a change
can never reach a stage that reads it without rerunning it (`--rerun-from` below that stage is
refused). The fit stage's view is per fit: a fit's own section, its seeds and the sections its
data comes from (the risk fit plays the evaluation's loop), for the fits the methods read.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from core.fits import fit_specs, fits_of
from core.rollout import LoopConfig


class Study(Protocol):
    """What the runners call (`orchestrator.study.Study`; a protocol keeps imports one way)."""

    def run_train(self) -> dict[str, Any]: ...
    def run_fit(self) -> dict[str, Any]: ...
    def run_thresholds(self) -> dict[str, Any]: ...
    def run_evaluate(self) -> dict[str, Any]: ...
    def run_hindsight(self) -> dict[str, Any]: ...
    def run_report(self) -> dict[str, Any]: ...


Identity = Mapping[str, Any]  # a study's resolved config as JSON, runtime keys removed


@dataclass(frozen=True)
class Stage:
    """A stage: its name (its folder), the stages it needs, its view of the config, its runner."""

    name: str
    needs: tuple[str, ...]
    view: Callable[[Identity], Any]
    run: Callable[[Study], dict[str, Any]]
    uses_ray: bool = True
    keeps_outputs: bool = False  # a rerun keeps the outputs whose own view is unchanged


def _section_view(cfg: Identity, section: str) -> Any:
    """What a fit reads of a section: of `evaluation`, the rollout loop's settings."""
    value = cfg.get(section)
    if section == "evaluation" and isinstance(value, Mapping):  # batch size changes no row;
        skip = ("batch_size", "sample_seed")  # a fit samples with its own seed
        return {k: value.get(k) for k in sorted(LoopConfig.model_fields) if k not in skip}
    return value


def fit_view(cfg: Identity, fit: str) -> dict[str, Any]:
    """What one fit reads: its section, its first seed and the sections its data comes from."""
    spec = fit_specs()[fit]
    seeds = cfg.get("seeds") or {}
    return {
        "config": cfg.get(fit),
        "seed": seeds.get(spec.seeds),
        **{section: _section_view(cfg, section) for section in spec.reads},
    }


def _acting(cfg: Identity) -> Any:
    """Which agents act (rotation: replicate r's agent is the r-th trained one)."""
    rep = cfg.get("replicates") or {}
    return {"count": rep.get("count"), "mode": rep.get("mode")}


def _train_view(cfg: Identity) -> Any:
    rep = cfg.get("replicates") or {}
    independent = rep.get("mode") == "independent"  # independent replicates train per replicate
    replicates = rep if independent else None
    return {"study": cfg.get("study"), "train": cfg.get("train"), "replicates": replicates}


def _fit_view(cfg: Identity) -> Any:
    methods = [m for m in cfg.get("methods") or [] if isinstance(m, str)]
    try:
        fits = fits_of(methods)
    except ValueError:  # an unknown method (a saved config of a plugin no longer installed)
        fits = sorted(set(methods))
    return {"agents": _acting(cfg), "fits": {f: fit_view(cfg, f) for f in fits}}


def _thresholds_view(cfg: Identity) -> Any:
    seeds = cfg.get("seeds") or {}
    keys = ("methods", "estimators", "thresholds", "evaluation", "replicates")
    view = {k: cfg.get(k) for k in keys}
    evaluation = view["evaluation"]
    if isinstance(evaluation, Mapping):  # shared prefixes change no row; conditions are tested
        skip = ("share_prefixes", "conditions")  # with the taus chosen on training's env
        view["evaluation"] = {k: v for k, v in evaluation.items() if k not in skip}
    return {**view, "seed": seeds.get("validation")}


def _evaluate_view(cfg: Identity) -> Any:
    evaluation = cfg.get("evaluation")
    conditions = evaluation.get("conditions") if isinstance(evaluation, Mapping) else None
    return {"seed": (cfg.get("seeds") or {}).get("test"), "conditions": conditions or {}}


def _hindsight_view(cfg: Identity) -> Any:
    evaluation = cfg.get("evaluation")
    if isinstance(evaluation, Mapping):  # the agent-alone arm's loop (any batch size), shards
        keys = [k for k in sorted(LoopConfig.model_fields) if k != "batch_size"]
        evaluation = {k: evaluation.get(k) for k in [*keys, "shard_episodes"]}
    seed = (cfg.get("seeds") or {}).get("test")
    hindsight = cfg.get("hindsight")
    return {"hindsight": hindsight, "seed": seed, "agents": _acting(cfg), "loop": evaluation}


def _report_view(cfg: Identity) -> Any:
    return {"report": cfg.get("report"), "role": (cfg.get("seeds") or {}).get("test_role")}


STAGE_LIST: tuple[Stage, ...] = (
    Stage("train", (), _train_view, lambda study: study.run_train()),
    Stage("fit", ("train",), _fit_view, lambda study: study.run_fit(), False, True),
    Stage("thresholds", ("train", "fit"), _thresholds_view, lambda s: s.run_thresholds()),
    Stage("evaluate", ("train", "fit", "thresholds"), _evaluate_view, lambda s: s.run_evaluate()),
    Stage("hindsight", ("train",), _hindsight_view, lambda s: s.run_hindsight()),
    Stage("report", ("evaluate",), _report_view, lambda study: study.run_report(), False),
)
STAGES: dict[str, Stage] = {stage.name: stage for stage in STAGE_LIST}
STAGE_NAMES: tuple[str, ...] = tuple(STAGES)
# Stage names of studies written before a rename: they still read, and name the new stage.
RENAMED = {"epinet": "fit"}


def stage_name(name: str) -> str:
    """A stage's current name (an old one, `epinet`, is read as `fit`)."""
    return RENAMED.get(name, name)


def first_affected_stage(old: Identity, new: Identity) -> str | None:
    """The earliest stage whose view differs between two identities (a section that one of
    them lacks counts as its defaults: a study saved before the section existed)."""
    for stage in STAGE_LIST:
        if stage.view(old) != stage.view(new):
            return stage.name
    return None
