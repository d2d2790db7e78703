"""The risk estimator's stage-2 fit: labelled steps of the agent in the evaluation's loop.

The agent plays with a random query at a small per-step rate (`FitData.in_loop`: the expert
takes over per the study's hand-over rule and the GRU resets after it, as in a test episode), so
the states that follow a hand-over are in the data; each step is labelled from the loop's own
shadow columns (`risk_labels`), its hazards those the env declares (`FitData.hazards`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from estimators.fit_data import FitData, LoopSteps, check_feature_dim, seed_range
from estimators.risk.config import RiskStageConfig
from estimators.risk.data import TARGETS, RiskData
from estimators.risk.network import RISK_NPZ
from estimators.risk.train import RiskFitResult, fit_risk
from estimators.spec import FitJob


def risk_labels(
    steps: Mapping[str, np.ndarray],
    episodes: Mapping[str, np.ndarray],
    hazard_k: int,
    hazards: Iterable[str],
) -> np.ndarray:
    """bool [N, len(TARGETS)] for the loop's step rows: the intended action was not optimal;
    it would have terminated the episode; the episode ended in one of the env's `hazards`
    within `hazard_k` steps of this one (this step included)."""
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


def risk_data(steps: LoopSteps, hazard_k: int, hazards: Iterable[str]) -> RiskData:
    """The loop's recorded steps with their labels."""
    labels = risk_labels(steps.steps, steps.episodes, hazard_k, hazards)
    x = steps.inputs
    return RiskData(x.features, x.logits, x.intended, labels, x.episode_seed)


def publish(
    data: FitData,
    fitted: RiskFitResult,
    labelled: RiskData,
    collect_s: float,
    **meta: object,
) -> RiskFitResult:
    """Publish a fitted risk network (risk or help targets) with its data's metadata."""
    positives = {t: float(labelled.labels[:, k].mean()) for k, t in enumerate(labelled.targets)}
    params = fitted.params.with_meta(
        data_steps=len(labelled),
        positive_share=positives,
        episode_seeds=seed_range(labelled.episode_seed),
        env=data.env,
        collect_wall_s=collect_s,
        fit_wall_s=fitted.wall_s,
        holdout=fitted.holdout,
        **meta,
    )
    data.publish(RISK_NPZ.encode_params(params))
    return dataclasses.replace(fitted, params=params)


def fit_stage(data: FitData, stage: RiskStageConfig) -> RiskFitResult:
    """Collect labelled in-loop steps, fit, and publish."""
    check_feature_dim(data, stage.network.feature_dim, "risk")
    t0 = time.perf_counter()
    steps = data.in_loop(stage.data_steps, stage.query_prob, stage.seed, stage.seed)
    labelled = risk_data(steps, stage.hazard_k, data.hazards)
    collect_s = time.perf_counter() - t0
    fitted = fit_risk(labelled, stage.network, stage.fit_config())
    n = steps.n_episodes
    return publish(
        data, fitted, labelled, collect_s,
        episodes=int(n),
        queries_per_episode=float(steps.steps["queried"].sum() / max(n, 1)),
        hazard_k=stage.hazard_k,
    )  # fmt: skip


def aurocs(holdout: Mapping[str, float]) -> str:
    """A fit's held-out AUROCs, for its progress line."""
    return ", ".join(f"{k} {v:.3f}" for k, v in sorted(holdout.items()) if "auroc" in k)


def summary(result: RiskFitResult, t0: float, what: str) -> dict[str, Any]:
    """A risk-network fit's summary: held-out figures, wall time and its progress line."""
    wall = time.perf_counter() - t0
    return {
        "holdout": dict(result.holdout),
        "wall_s": wall,
        "message": f"{what}, held-out {aurocs(result.holdout)} ({wall:.0f} s)",
    }


def run_risk(job: FitJob) -> dict[str, Any]:
    """The risk estimator on labelled data from the evaluation's own loop (expert, hand-over,
    GRU reset), with the fit's own sampling."""
    t0, cfg = time.perf_counter(), job.config
    result = fit_stage(job.data, cfg)
    meta = result.params.meta
    return summary(result, t0, f"{meta['data_steps']} in-loop steps ({meta['episodes']} "
                   f"episodes, {meta['queries_per_episode']:.2f} queries/ep)")  # fmt: skip
