"""`hilq plan STUDY`: how many replicates each claim of a finished study needs, and what they
cost, from its claims table's variance parts (`core.planning` holds the maths)."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from core import metrics, planning
from orchestrator.config import StudyConfig, TrainConfig
from orchestrator.paths import DONE_FILE, StudyError, StudyPaths

CLAIMS_FILE = "claims.parquet"
# What the planner reads of each claim (claims.parquet of a report written since `hilq plan`).
PLAN_COLUMNS = (
    "claim",
    "stat",
    "kind",
    "null",
    "value",
    "p_value",
    "paper_effect",
    "equivalence_margin",
    "n_replicates",
    "reason",
    "var_replicates",
    "var_shared",
    "var_episodes",
)
LATER_STAGES = ("fit", "thresholds", "evaluate", "hindsight")  # their work grows with R


def read_claims(root: Path) -> tuple[StudyConfig, pd.DataFrame, Path]:
    """A finished study's config and claims table; refuses a folder that is not a study, a
    study without a claims table, or one whose table lacks the variance parts."""
    from orchestrator.report import StudyDataError, read_study_config

    cfg = read_study_config(root)
    path = StudyPaths(root).stage("report") / CLAIMS_FILE
    if not path.is_file():
        raise StudyError(
            f"{path}: no claims table (the study's report stage has not run: `hilq run` the "
            "study, or `hilq report` it)"
        )
    try:
        frame = pd.read_parquet(path)
    except (OSError, ValueError) as err:
        raise StudyDataError(f"{path}: not a readable Parquet table ({err})") from err
    missing = [c for c in PLAN_COLUMNS if c not in frame.columns]
    if missing:
        raise StudyError(
            f"{path}: the claims lack the columns {missing} (a report written before `hilq "
            f"plan`): rerun `hilq report {root}`"
        )
    return cfg, frame, path


@dataclass(frozen=True)
class Costs:
    """What a replicate costs this study: hours per trained agent, trials in parallel, and
    the later stages' wall time per replicate."""

    hours_per_agent: float  # NaN: no finished train stage to time
    source: str
    parallel_here: int
    per_node: int
    later_hours_per_replicate: float


def trial_cpus(cfg: StudyConfig) -> float:
    """The CPUs one training trial holds (its main process and its env runners)."""
    return cfg.train.cpus_per_trial + cfg.train.num_env_runners


def study_costs(root: Path, cfg: StudyConfig, node_cpus: int) -> Costs:
    """Hours per agent from the trials' own training times (the learning curves' last
    `total_s` per trial), else from the train stage's wall time over its waves of parallel
    trials (`_DONE`'s wall_s, the trials of checkpoints.json)."""
    paths = StudyPaths(root)
    cpus = cfg.num_cpus or os.cpu_count() or 1
    here = max(int(cpus // trial_cpus(cfg)), 1)
    per_node = max(int(node_cpus // trial_cpus(cfg)), 1)
    hours, source = math.nan, "no finished train stage: costs unknown"
    curves = paths.learning_curves
    if curves.is_file():
        try:
            table = pd.read_parquet(curves, columns=["trial", "total_s"])
            per_trial = table.groupby("trial")["total_s"].max().dropna()
        except (OSError, ValueError, KeyError):
            per_trial = pd.Series(dtype=float)
        if len(per_trial):
            hours = float(per_trial.mean()) / 3600
            source = f"the mean training time of its {len(per_trial)} trials (learning curves)"
    info = paths.info("train")
    if not math.isfinite(hours) and isinstance(info.get("wall_s"), int | float):
        try:
            n = len(json.loads(paths.checkpoints.read_text()))
        except (OSError, ValueError, TypeError):
            n = 0
        if n:
            waves = math.ceil(n / here)
            hours = float(info["wall_s"]) / waves / 3600
            source = f"the train stage's wall time over {n} trials, {here} at a time"
    later = 0.0
    for stage in LATER_STAGES:
        wall = paths.info(stage).get("wall_s")
        if isinstance(wall, int | float) and (paths.stage(stage) / DONE_FILE).exists():
            later += float(wall)
    reps = max(cfg.replicates.count, 1)
    return Costs(hours, source, here, per_node, later / 3600 / reps)


def _pts(metric: str, x: float, signed: bool = True) -> str:
    if not math.isfinite(x):
        return "n/a"
    text = metrics.format_value(metric, x, points=True, signed=signed, decimals=2)
    return text + (" pts" if metrics.metric_def(metric).unit == metrics.PERCENT else "")


def _hours(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.2f}"


def levels(frame: pd.DataFrame, alpha: float, step: str) -> list[float]:
    """Each claim's test level in the family of m claims: alpha / m (Holm's first step, the
    worst case: `worst`), or the step its current p sits at (`holm`: alpha / (m - k + 1),
    k its rank among the claims with a p)."""
    m = max(len(frame), 1)
    if step == "worst":
        return [alpha / m] * len(frame)
    p = pd.to_numeric(frame["p_value"], errors="coerce")
    ranks = p.rank(method="first")
    return [alpha / (m - int(k) + 1) if math.isfinite(k) else alpha / m for k in ranks]


def plan_lines(
    root: Path,
    *,
    nodes: int = 1,
    node_cpus: int | None = None,
    target: float = planning.POWER,
    alpha: float = 0.05,
    step: str = "worst",
) -> list[str]:
    """The plan as printed: a header, one line per (claim, effect), the reasons."""
    from orchestrator.study import Study

    cfg, frame, path = read_claims(root)
    study = Study(cfg, root, lambda _: None)  # a sequential study: what its rounds trained
    current = study.n_replicates
    train = study.train_config(current)
    node_cpus = node_cpus or cfg.num_cpus or os.cpu_count() or 1
    sizing = _Sizing(
        cfg.replicates.mode, train, current, study_costs(root, cfg, node_cpus), nodes, target
    )
    lines = _intro(cfg, path, sizing, alpha, len(frame), step)
    header = (
        "Claim",
        "Effect",
        "R now",
        "R needed",
        "Power",
        "Agents +",
        "Agent-h",
        "Here h",
        f"{nodes} nodes h",
    )
    rows: list[tuple[str, ...]] = []
    notes: list[str] = []
    for r, a in zip(frame.itertuples(index=False), levels(frame, alpha, step), strict=True):
        _claim_rows(r, a, sizing, rows, notes)
    widths = [max(len(x[i]) for x in (header, *rows)) for i in range(len(header))]
    for row in (header, *rows):
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    if notes:
        lines += ["", "Why not:", *notes]
    return lines


@dataclass(frozen=True)
class _Sizing:
    """What turns a claim's replicates into agents and hours: the study's training, its cost."""

    mode: str  # replicates.mode: rotation or independent
    train: TrainConfig  # the training of the replicates there are now
    current: int  # replicates now
    costs: Costs
    nodes: int  # cluster nodes
    target: float  # the power to plan for


def _intro(
    cfg: StudyConfig, path: Path, sizing: _Sizing, alpha: float, m: int, step: str
) -> list[str]:
    """The plan's header: the study, the test each claim is planned for, the model, the costs."""
    train, costs = sizing.train, sizing.costs
    which = (
        f"alpha / m = {alpha:g} / {m} (Holm's first step: the worst case)"
        if step == "worst"
        else "the Holm step each claim's current p sits at"
    )
    unreg = f", {train.unregularized} unregularised" if train.unregularized else ""
    return [
        f"hilq plan: study {cfg.study} ({path}): {sizing.current} replicate(s) by {sizing.mode}, "
        f"{train.members + 1} regularised agents{unreg} trained",
        f"Replicates for {sizing.target:.0%} power to decide each claim (supported or refuted; "
        f"equivalent on the equivalence lines) by the report's test, two-sided at {alpha:g} "
        f"within the family of {m} claims: each at {which}.",
        "Model: the claim's variance parts as this study measured them; the replicate part "
        "shrinks as 1/R (t with R - 1 df), the shared test episodes' part does not.",
        f"Cost per agent: {_hours(costs.hours_per_agent)} h, {costs.source}; here "
        f"{costs.parallel_here} trial(s) at a time, plus the later stages' "
        f"{_hours(costs.later_hours_per_replicate)} h per replicate; {sizing.nodes} node(s) x "
        f"{costs.per_node} trial(s) at a time (training only).",
        "",
    ]


def _claim_rows(
    r: Any, a: float, sizing: _Sizing, rows: list[tuple[str, ...]], notes: list[str]
) -> None:
    """Append claim `r`'s rows (observed and paper effect, equivalence where it applies) at
    level `a`, and a note for each effect that no number of replicates decides."""
    _, _, metric = str(r.stat).partition(":")
    r0 = int(r.n_replicates)
    parts = planning.Parts.of(r.var_replicates, r.var_shared, r.var_episodes, r0)
    plans = [
        ("observed " + _pts(metric, r.value), r.value, False),
        ("paper " + _pts(metric, r.paper_effect), r.paper_effect, False),
    ]
    if math.isfinite(r.value) and abs(r.value) < r.equivalence_margin:
        plans.append((f"equivalent ±{_pts(metric, r.equivalence_margin, False)}", r.value, True))
    for k, (label, effect, equivalence) in enumerate(plans):
        if r.reason:
            need = planning.Need(None, math.nan, f"not planned: {r.reason}")
        elif equivalence:
            need = planning.replicates_for_equivalence(
                parts, effect, r.equivalence_margin, a, sizing.target
            )
        else:
            need = planning.replicates_needed(parts, effect - r.null, a, sizing.target)
        name = str(r.claim) if k == 0 else ""
        if need.replicates is None:
            rows.append((name, label, str(r0), "never" if "not reachable" in need.reason
                         or "null" in need.reason else "n/a", "", "", "", "", ""))  # fmt: skip
            sd = _pts(metric, math.sqrt(parts.shared), signed=False)
            why = need.reason + (f" (shared sd {sd})" if "not reachable" in need.reason else "")
            notes.append(f"- {r.claim}, {label}: {why}")
            continue
        rows.append((name, label, str(r0), *_cost_cells(need.replicates, need.power, sizing)))


def _cost_cells(n: int, power: float, sizing: _Sizing) -> tuple[str, ...]:
    """`n` replicates needed, their power, the agents to train and their hours (agent-hours,
    here, on the cluster)."""
    train, costs, current = sizing.train, sizing.costs, sizing.current
    reg, unr = planning.agents_to_train(sizing.mode, train.members, train.unregularized, current, n)
    agents = reg + unr
    h = costs.hours_per_agent
    later = max(n - current, 0) * costs.later_hours_per_replicate
    here = planning.wall_hours(agents, h, costs.parallel_here) + later
    cluster = planning.wall_hours(agents, h, sizing.nodes * costs.per_node)
    return (str(n), f"{power:.0%}", str(agents), _hours(agents * h),
            _hours(here), _hours(cluster))  # fmt: skip
