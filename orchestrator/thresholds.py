"""The thresholds stage: a Ray Tune grid over tau per method, on validation episodes only.

One Tune trial per (arm, tau) runs its validation episodes through the same `EvalWorker` code
as the test evaluation and writes the same `steps`/`episodes` shards; the grid table is then
recomputed from those rows (`metrics.threshold_table`), so every number is auditable.

Selection rules:
- `paper`: among the taus whose queries per episode fall in the band (paper: [0.2, 0.4]), the
  one with the best querying accuracy. Score scales move with the agents, so a grid that steps
  over the band (one tau above it, the next below) is refined once: taus interpolated (in log
  query rate) at a quarter, half and three quarters of the band run as a `refine` phase. A
  grid that lies wholly on one side of the band is an error that suggests a wider grid.
- `budget`: the tau whose queries per episode best match a target, interpolated (in log query
  rate) between the two grid points around the target and checked by one more validation run.
- `auto` grids (`thresholds.grids.<method>: auto`): score scales move with the agents (and K),
  so a pilot run with the agent alone (tau = +inf) records the method's scores on the same
  validation episodes, and the grid is the taus whose expected queries per episode, read off
  those scores, span the band from half its low end to twice its high end. Handovers change
  the trajectories, so the grid rows (and a refine) measure the real rates.
- `random` is not tuned: its tau is calibrated so that its expected queries per episode match
  the chosen tau of the method it is paired with (paper 4.3), then checked by a validation run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from orchestrator import metrics, results
from orchestrator.evaluation import (
    Arm,
    Artifacts,
    EvalWorker,
    make_shards,
    shard_done,
    write_result,
)
from orchestrator.hil_loop import LoopSettings

AUTO = "auto"
GRID_FILE = "thresholds.parquet"
SELECTED_FILE = "selected.json"
SPLIT = "validation"


class ThresholdError(ValueError):
    """No tau satisfies the selection rule, or the grid is malformed."""


_WORKERS: dict[str, EvalWorker] = {}  # per trial process: models stay loaded across trials


def _worker(artifacts: Artifacts, settings: LoopSettings, study: str, root: str) -> EvalWorker:
    key = json.dumps([asdict(artifacts), repr(settings), study, root], sort_keys=True, default=str)
    if key not in _WORKERS:
        _WORKERS.clear()
        _WORKERS[key] = EvalWorker(artifacts, settings, study, root)
    return _WORKERS[key]


def run_arm_on_validation(
    arm: Arm,
    artifacts: Artifacts,
    settings: LoopSettings,
    study: str,
    root: Path,
    n_episodes: int,
    seed_start: int,
    shard_episodes: int,
) -> dict[str, Any]:
    """Run (or reuse) one arm's validation shards and return its row of the grid table."""
    worker = _worker(artifacts, settings, study, str(root))
    for shard in make_shards([arm], SPLIT, n_episodes, seed_start, shard_episodes):
        if not shard_done(root, shard):
            write_result(root, study, shard, worker.run(shard))
    return grid_row(root, arm)


def arm_rows(root: Path, arm: Arm) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The validation step and episode rows of one (arm, tau) on disk."""
    steps = results.read_dataset(root, "steps", method=arm.name, split=SPLIT).to_pandas()
    episodes = results.read_dataset(root, "episodes", method=arm.name, split=SPLIT).to_pandas()
    return steps[steps["tau"] == arm.tau], episodes[episodes["tau"] == arm.tau]


def grid_row(root: Path, arm: Arm) -> dict[str, Any]:
    """The grid-table row of one (arm, tau), from its validation rows on disk."""
    steps, episodes = arm_rows(root, arm)
    row = metrics.threshold_table(steps).iloc[0].to_dict()
    row.update(
        method=arm.name,
        tau=arm.tau,
        success_rate=float(episodes["success"].mean()),
        mean_length=float(episodes["length"].mean()),
        terminal_avoidance=float(episodes["terminal_avoided"].mean()),
    )
    return row


def _trainable(config: dict[str, Any], **fixed: Any) -> None:
    from ray import tune

    row = run_arm_on_validation(Arm(**config["arm"]), **fixed)
    tune.report({k: v for k, v in row.items() if isinstance(v, int | float)})


def run_grid(
    arms: Sequence[Arm],
    artifacts: Artifacts,
    settings: LoopSettings,
    study: str,
    root: Path,
    n_episodes: int,
    seed_start: int,
    shard_episodes: int,
    name: str,
) -> pd.DataFrame:
    """One Tune trial per arm (each arm carries its tau); returns the grid rows from disk."""
    from ray import tune

    from orchestrator.training import legacy_tune_output

    root = Path(root).resolve()
    fixed = dict(
        artifacts=artifacts,
        settings=settings,
        study=study,
        root=root,
        n_episodes=n_episodes,
        seed_start=seed_start,
        shard_episodes=shard_episodes,
    )
    trainable = tune.with_resources(tune.with_parameters(_trainable, **fixed), {"cpu": 1})
    tuner = tune.Tuner(
        trainable,
        param_space={"arm": tune.grid_search([asdict(a) for a in arms])},
        tune_config=tune.TuneConfig(
            reuse_actors=True,
            trial_name_creator=lambda t: f"{t.config['arm']['name']}_tau{t.config['arm']['tau']}",
            trial_dirname_creator=lambda t: f"{t.config['arm']['name']}_{t.trial_id}",
        ),
        run_config=tune.RunConfig(
            name=name,
            storage_path=str(root.parent / "tune"),
            progress_reporter=tune.CLIReporter(
                metric_columns={
                    "queries_per_episode": "queries/ep",
                    "querying_accuracy": "accuracy",
                    "success_rate": "success",
                },
                parameter_columns={"arm/name": "method", "arm/tau": "tau"},
                max_report_frequency=30,
            ),
            verbose=1,
        ),
    )
    with legacy_tune_output():
        grid = tuner.fit()
    failed = [str(r.config["arm"]["name"]) for r in grid if r.error is not None]
    if failed:
        raise ThresholdError(f"threshold trials failed for {sorted(set(failed))}")
    return pd.DataFrame([grid_row(root, a) for a in arms])


def select_paper(table: pd.DataFrame, band: tuple[float, float]) -> pd.Series:
    """Best querying accuracy among the taus whose queries per episode fall in `band`."""
    method = table["method"].iloc[0]
    inside = table[table["queries_per_episode"].between(*band)]
    if inside.empty:
        seen = ", ".join(
            f"tau={r.tau:g}: {r.queries_per_episode:.3f}" for r in table.itertuples(index=False)
        )
        raise ThresholdError(
            f"no tau of {method!r} gives queries per episode in [{band[0]}, {band[1]}] "
            f"({seen}); widen thresholds.grids.{method}"
        )
    best = inside.sort_values(["querying_accuracy", "tau"], ascending=[False, False])
    return best.iloc[0]


def interpolate_budget(table: pd.DataFrame, target: float) -> float:
    """The tau at which queries per episode should reach `target` (log-linear interpolation)."""
    t = table.sort_values("tau")
    taus, q = t["tau"].to_numpy(float), t["queries_per_episode"].to_numpy(float)
    above, below = q >= target, q < target  # q decreases as tau grows
    if not above.any() or not below.any():
        return float(taus[np.argmin(np.abs(q - target))])
    i = int(np.flatnonzero(above)[-1])
    j = int(np.flatnonzero(below)[0])
    lo, hi = math.log(max(q[i], 1e-6)), math.log(max(q[j], 1e-6))
    w = 0.0 if lo == hi else (lo - math.log(target)) / (lo - hi)
    return float(taus[i] + w * (taus[j] - taus[i]))


def pilot_scores(root: Path, arm: Arm) -> tuple[np.ndarray, int]:
    """The per-step scores and the episode count of one arm's validation rows on disk."""
    steps, episodes = arm_rows(root, arm)
    return steps["score"].to_numpy(float), len(episodes)


def auto_grid(scores: np.ndarray, n_episodes: int, band: tuple[float, float]) -> list[float]:
    """Taus at which `scores` (agent alone) would give 0.5 x low .. 2 x high queries/episode."""
    scores = np.asarray(scores, dtype=float)
    scores = scores[np.isfinite(scores)]
    if scores.size == 0 or n_episodes < 1:
        raise ThresholdError("an auto tau grid needs the pilot's scores; the pilot has none")
    lo, hi = band
    rates = [r for r in (0.5 * lo, 0.75 * lo, *np.linspace(lo, hi, 5), 1.5 * hi, 2 * hi) if r > 0]
    taus = set()
    for rate in rates:
        above = rate * n_episodes / scores.size  # share of steps that should score above tau
        if above < 1:
            taus.add(float(f"{np.quantile(scores, 1 - above):.4g}"))
    return sorted(taus)


def refine_taus(table: pd.DataFrame, band: tuple[float, float]) -> list[float]:
    """Taus inside the band, interpolated, when the grid steps over it; else none."""
    lo, hi = band
    q = table["queries_per_episode"].to_numpy(float)
    if ((q >= lo) & (q <= hi)).any() or not ((q > hi).any() and (q < lo).any()):
        return []
    known = set(table["tau"].round(6))
    taus = {round(interpolate_budget(table, lo + f * (hi - lo)), 6) for f in (0.25, 0.5, 0.75)}
    return sorted(taus - known)


def calibrate_random(matched: pd.Series) -> float:
    """Random scores are U[0, 1): query rate per step 1 - tau; match the paired method's rate."""
    per_step = matched["queries_per_episode"] / max(matched["mean_length"], 1e-9)
    return float(min(max(1.0 - per_step, 0.0), 1.0))


def select_all(
    grid: pd.DataFrame, rule: str, band: tuple[float, float], target: float
) -> dict[str, float]:
    """The chosen tau of every tuned arm (before any check runs)."""
    chosen = {}
    for method, table in grid.groupby("method", sort=True):
        if rule == "paper":
            chosen[str(method)] = float(select_paper(table, band)["tau"])
        else:
            chosen[str(method)] = interpolate_budget(table, target)
    return chosen


def save(stage_dir: Path, table: pd.DataFrame, selected: dict[str, float]) -> None:
    """Write the grid (with check rows and the selection marked) and the chosen taus."""
    stage_dir.mkdir(parents=True, exist_ok=True)
    table = table.copy()
    table["selected"] = [
        selected.get(m) == t for m, t in zip(table["method"], table["tau"], strict=True)
    ]
    tmp = stage_dir / f".{GRID_FILE}.tmp"
    table.to_parquet(tmp, index=False)
    tmp.replace(stage_dir / GRID_FILE)
    (stage_dir / SELECTED_FILE).write_text(json.dumps(selected, indent=2, sort_keys=True))


def load_selected(stage_dir: Path) -> dict[str, float]:
    """The chosen taus written by `save`."""
    return {k: float(v) for k, v in json.loads((stage_dir / SELECTED_FILE).read_text()).items()}


def run_thresholds(
    tuned: Sequence[Arm],
    random_arm: Arm | None,
    random_matches: str,
    grids: dict[str, list[float]],
    rule: str,
    band: tuple[float, float],
    target: float,
    run: Callable[[Sequence[Arm], str], pd.DataFrame],
    pilot: Callable[[Sequence[Arm]], dict[str, tuple[np.ndarray, int]]] | None = None,
) -> tuple[pd.DataFrame, dict[str, float]]:
    """(Pilot,) grid, select, then check the calibrated taus (budget rule and random) by a run.

    `tuned` holds one template arm per tuned method (its tau is ignored); `run(arms, name)`
    evaluates arms on validation and returns their grid rows; `pilot(arms)` runs the agent-alone
    arms of the methods with `auto` grids and returns each one's (scores, episodes).
    """
    if not tuned and random_arm is None:
        raise ThresholdError("no methods to select thresholds for")
    lookup = {t.name: grids.get(t.name) or grids.get(t.estimator or "") for t in tuned}
    auto = [Arm(t.name, t.agent, t.estimator, math.inf) for t in tuned if lookup[t.name] == AUTO]
    if auto:
        if pilot is None:
            raise ThresholdError(f"auto tau grids for {[a.name for a in auto]} need a pilot run")
        observed = pilot(auto)
        lookup.update({a.name: auto_grid(*observed[a.name], band) for a in auto})
    arms = []
    for template in tuned:
        taus = lookup[template.name]
        if not taus:
            raise ThresholdError(f"no tau grid for {template.name!r}")
        arms += [Arm(template.name, template.agent, template.estimator, t) for t in taus]
    grid = run(arms, "grid") if arms else pd.DataFrame()
    grid["phase"] = "grid"
    if rule == "paper" and arms:
        extra = [
            Arm(a.name, a.agent, a.estimator, tau)
            for a in tuned
            for tau in refine_taus(grid[grid.method == a.name], band)
        ]
        if extra:
            refined = run(extra, "refine")
            refined["phase"] = "refine"
            grid = pd.concat([grid, refined], ignore_index=True)
    selected = select_all(grid, rule, band, target) if arms else {}
    checks = []
    if rule == "budget":
        checks += [
            Arm(a.name, a.agent, a.estimator, selected[a.name])
            for a in tuned
            if not (grid[(grid.method == a.name)]["tau"] == selected[a.name]).any()
        ]
    if random_arm is not None:
        if random_matches not in selected:
            raise ThresholdError(f"random is paired with {random_matches!r}, which was not tuned")
        row = grid[(grid.method == random_matches) & (grid.tau == selected[random_matches])]
        tau_random = calibrate_random(row.iloc[0])
        selected[random_arm.name] = tau_random
        checks.append(Arm(random_arm.name, random_arm.agent, random_arm.estimator, tau_random))
    if checks:
        checked = run(checks, "check")
        checked["phase"] = "check"
        grid = pd.concat([grid, checked], ignore_index=True)
    return grid, selected
