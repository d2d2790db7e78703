"""Stage-2 fits, declared once: the built-in ones (epinets, risk) and those of plugin methods.

A `FitSpec` (estimators.base) names the parameter file a fit writes per acting agent, its config
section, its seed field and the other study sections its data depends on; the study derives its
config sections, seed ranges, file names, invalidation and artefact mapping from these specs.
"""

from __future__ import annotations

import time
from typing import Any

from core.estimator_data import fit_epinet, fit_help_stage, fit_risk_stage
from core.rollout import LoopConfig
from estimators import FitJob, FitSpec, method_spec, plugin_fits
from estimators.epinet import EpinetRefStageConfig, EpinetStageConfig
from estimators.help_value import HelpStageConfig
from estimators.risk import RiskStageConfig


def _run_epinet(job: FitJob) -> dict[str, Any]:
    """An epinet on the agent alone, sampling its actions as in training (the evaluation's
    expert and hand-over play no part; the batch size changes no row)."""
    t0, cfg = time.perf_counter(), job.config
    loop = LoopConfig(batch_size=job.loop.batch_size, sample_seed=cfg.seed)
    result = fit_epinet(job.policy, job.out_path, cfg, job.first_seed, loop, job.env_spec)
    losses = [float(x) for x in result.loss_history]
    return {
        "final_loss": losses[-1],
        "first_loss": losses[0],
        "wall_s": result.wall_s,
        "message": f"{cfg.data_steps} steps, {cfg.epochs} epochs, loss {losses[0]:.4f} -> "
        f"{losses[-1]:.4f} ({time.perf_counter() - t0:.0f} s)",
    }


def _aurocs(holdout: dict[str, float]) -> str:
    """A fit's held-out AUROCs, for its progress line."""
    return ", ".join(f"{k} {v:.3f}" for k, v in sorted(holdout.items()) if "auroc" in k)


def _run_risk(job: FitJob) -> dict[str, Any]:
    """The risk estimator on labelled data from the evaluation's own loop (expert, hand-over,
    GRU reset), with the fit's own sampling."""
    t0, cfg = time.perf_counter(), job.config
    loop = job.loop.model_copy(update={"sample_seed": cfg.seed})
    result = fit_risk_stage(job.policy, job.out_path, cfg, job.first_seed, loop, job.env_spec)
    meta = result.params.meta
    held = _aurocs(result.holdout)
    return {
        "holdout": dict(result.holdout),
        "wall_s": time.perf_counter() - t0,
        "message": f"{meta['data_steps']} in-loop steps ({meta['episodes']} episodes, "
        f"{meta['queries_per_episode']:.2f} queries/ep), held-out {held} "
        f"({time.perf_counter() - t0:.0f} s)",
    }


def _run_help(job: FitJob) -> dict[str, Any]:
    """`help_value`'s network on hindsight labels: the agent alone on its own seeds, each step
    replayed under the evaluation's hand-over rule, with the fit's own sampling; the replays'
    rows are kept beside the file (`<fit folder>/help/`)."""
    t0, cfg = time.perf_counter(), job.config
    loop = job.loop.model_copy(update={"sample_seed": cfg.seed})
    rows = job.out_path.parent / "help"
    result = fit_help_stage(job.policy, job.out_path, cfg, job.first_seed, loop, job.env_spec,
                            rows_root=rows, agent=job.agent)  # fmt: skip
    meta = result.params.meta
    share = ", ".join(f"{k} {v:.3f}" for k, v in meta["positive_share"].items())
    held = _aurocs(result.holdout)
    return {
        "holdout": dict(result.holdout),
        "wall_s": time.perf_counter() - t0,
        "message": f"{meta['data_steps']} states ({meta['episodes']} episodes, "
        f"{meta['replay_env_steps']} replay steps; {share}), held-out {held} "
        f"({time.perf_counter() - t0:.0f} s)",
    }


BUILTIN_FITS: dict[str, FitSpec] = {
    spec.name: spec
    for spec in (
        FitSpec(
            "epinet",
            EpinetStageConfig,
            _run_epinet,
            seeds="epinet_data",
            first_seed=100_000,
            suffix=".npz",
            summary="the epinet stage",
        ),
        FitSpec(
            "epinet_ref",
            EpinetRefStageConfig,
            _run_epinet,
            seeds="epinet_data",
            first_seed=100_000,
            suffix=".reference.npz",
            summary="the epinet of `epinet_ref` / `epinet_mean`, trained as ENN trains it",
        ),
        FitSpec(
            "risk",
            RiskStageConfig,
            _run_risk,
            seeds="risk_data",
            first_seed=200_000,
            suffix=".risk.npz",
            reads=("evaluation",),
            summary="the learned risk estimator (`risk*`)",
        ),
        FitSpec(
            "help",
            HelpStageConfig,
            _run_help,
            seeds="help_data",
            first_seed=250_000,
            suffix=".help.npz",
            reads=("evaluation",),
            summary="the hindsight labels and network of `help_value`",
        ),
    )
}


def fit_specs() -> dict[str, FitSpec]:
    """Every fit (built-in, then plugins'), by name; a plugin may not reuse a built-in name."""
    extra = plugin_fits()
    clash = sorted(set(extra) & set(BUILTIN_FITS))
    if clash:
        raise ValueError(f"plugin fits {clash} reuse the name of a built-in fit")
    return {**BUILTIN_FITS, **extra}


def fits_of(methods: list[str] | tuple[str, ...]) -> list[str]:
    """The fits the given methods read, in declaration order."""
    wanted = {method_spec(m).fit_name for m in methods} - {None}
    return [name for name in fit_specs() if name in wanted]
