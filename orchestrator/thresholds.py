"""The thresholds stage: a Ray Tune grid of arms per method, on validation episodes only.

A tau grid is a list of arms (`core.arms.grid_arms`): ids `<name>-grid00`, `<name>-grid01`, ...
carrying their taus as values. Each arm's validation episodes run through the same
`EvalWorker` code as the test evaluation and are written as the same `steps`/`episodes` shards
under its own `arm=<id>` folder; its row of the grid table is recomputed from exactly those
rows (`metrics.threshold_table`, the summary's per-episode fold), so every number is auditable
and no float is a key. One Tune trial runs one validation shard of every arm of a phase that
one agent acts in (`evaluation.shard_groups`): the agent alone is played once for all of them
and each arm only after its first query (`core.replay`); `share_prefixes: false` gives each
arm's shard its own full run, with the same rows.

Selection rules:
- `paper`: among the arms whose queries per episode fall in the band (paper: [0.2, 0.4]), the
  one with the best querying accuracy. Score scales move with the agents, so a grid that steps
  over the band (one tau above it, the next below) is refined once: taus interpolated (in log
  query rate) at a quarter, half and three quarters of the band run as `refine` arms. An auto
  grid (below) that lies wholly on one side of the band is extended once, in the same phase
  (`extend_taus`); an explicit grid that does is an error that suggests a wider grid.
- `lcb`: the paper's band, ranked by the lower end of the 95% Wilson interval of querying
  accuracy (from the arm's query count) rather than by the point estimate: with ~50 queries a
  tau the point estimate favours is often luck, and its accuracy does not carry over to test.
- `success`: the paper's band, ranked by validation success rate instead of querying accuracy
  (asking that pays off: the test split then says whether the winner carries over).
- `budget`: the tau whose queries per episode best match a target, interpolated (in log query
  rate) between the two grid points around the target and checked by one more validation run.
- `cost`: the tau with the best net return on validation (`core.cost`: the unshaped return
  minus `cost_alpha` x c per expert step, c the expert's own return per step, measured by an
  oracle-alone validation arm in the pilot phase); no band: the cost sets the trade-off, among
  the grid's taus.
- `auto` grids (`thresholds.grids.<method>: auto`): a `pilot` arm (the agent alone, tau = +inf)
  records the method's scores on the same validation episodes, and the grid is the taus whose
  expected queries per episode, read off those scores, span the band from half its low end to
  twice its high end. Handovers change the trajectories, so the grid rows measure real rates,
  and they can differ from the pilot's by a factor: a score that stays high after the expert
  acts re-queries; one the expert's steps take the agent away from queries less. When the whole
  grid misses the band, the factor measured at the grid's end nearest the band rescales the
  pilot's rates to give `refine` taus across the band.
- `random` is not tuned: its tau is calibrated so that its expected queries per episode match
  the chosen tau of the method it is paired with (paper 4.3), then checked by a validation run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from core import cost, metrics, results
from core.arms import Arm, grid_arms
from core.atomic import atomic_write
from core.rollout import LoopConfig
from envs.spec import EnvSpec
from orchestrator.evaluation import Artifacts, EvalWorker, Shard, make_shards, shard_groups
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.interrupts import Interrupted, tune_fit
from orchestrator.progress import meter

AUTO = "auto"
SPLIT = "validation"
PHASE_ORDER = ("pilot", "grid", "refine", "check")  # the phases, in the order they run
GRID_COLUMNS = ("name", "arm", "phase", "tau")  # then the metrics of `grid_row`


class ThresholdError(ValueError):
    """No tau satisfies the selection rule, or the grid is malformed."""


@dataclass(frozen=True)
class GridPoint:
    """One validation arm and what it is for: the arm `name` it tunes, in which phase."""

    name: str  # the test arm this point tunes (e.g. "ensemble", "epinet_unregularized")
    phase: str  # pilot | grid | refine | check
    arm: Arm


def points(name: str, phase: str, template: Arm, taus: Sequence[float]) -> list[GridPoint]:
    """The grid points of one phase: arms `<name>-<phase>NN` at `taus`."""
    return [GridPoint(name, phase, a) for a in grid_arms(template.at(name, 0.0), phase, list(taus))]


@dataclass(frozen=True)
class Validation:
    """Where validation arms run: the workers' arguments and the split's episodes."""

    artifacts: Artifacts
    loop: LoopConfig
    env_spec: EnvSpec
    study: str
    root: Path  # the validation datasets' folder
    n_episodes: int
    seed_start: int
    shard_episodes: int
    share: bool = True

    def worker(self) -> EvalWorker:
        """This process's worker (models stay loaded across the trials it runs)."""
        key = json.dumps(
            [self.artifacts.key(), self.loop.model_dump(), self.env_spec.to_dict(), self.study]
        ) + str(self.root)
        if key not in _WORKERS:
            _WORKERS.clear()
            _WORKERS[key] = EvalWorker(
                self.artifacts, self.loop, self.env_spec, self.study, str(self.root)
            )
        return _WORKERS[key]

    def shards(self, points_: Sequence[GridPoint]) -> list[Shard]:
        """The validation shards of these points' arms."""
        arms = [p.arm for p in points_]
        return make_shards(arms, SPLIT, self.n_episodes, self.seed_start, self.shard_episodes)

    def groups(self, points_: Sequence[GridPoint]) -> list[list[Shard]]:
        """The shards that one trial runs together (one agent-alone pass each)."""
        return shard_groups(self.shards(points_), self.loop, self.share)

    def run_group(self, group: Sequence[Shard]) -> dict[str, Any]:
        """Run (or reuse) one group's validation shards; the work's summary."""
        return self.worker().run_and_write(group)


_WORKERS: dict[str, EvalWorker] = {}  # per trial process


def arm_rows(root: Path, arm_id: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The validation step and episode rows of one arm (its partition alone)."""
    steps = results.read_dataset(root, "steps", arm=arm_id, split=SPLIT).to_pandas()
    episodes = results.read_dataset(root, "episodes", arm=arm_id, split=SPLIT).to_pandas()
    return steps, episodes


def grid_row(root: Path, point: GridPoint) -> dict[str, Any]:
    """The grid-table row of one point, from its arm's validation rows on disk."""
    steps, episodes = arm_rows(root, point.arm.id)
    if steps.empty:
        raise ThresholdError(f"arm {point.arm.id} has no validation rows in {root}")
    row = metrics.threshold_table(steps, episodes).iloc[0].to_dict()
    return {**row, "name": point.name, "phase": point.phase}


def _trainable(config: dict[str, Any], validation: Validation, groups: dict[str, list[Shard]]):
    from ray import tune

    group = groups[config["group"]]
    summary = validation.run_group(group)
    stats = summary.get("stats", {})
    tune.report(
        {
            "arms": len(group),
            "episodes": summary["episodes"],
            "env_steps": stats.get("env_steps", 0),
            "suffix_episodes": stats.get("suffix_episodes", 0),
            "done": 1,
        }
    )


def group_name(group: Sequence[Shard]) -> str:
    """A trial's name: the acting agent and the seed range of its shards."""
    return f"{group[0].arm.agent}-{group[0].name}"


def run_grid(
    points_: Sequence[GridPoint],
    validation: Validation,
    name: str,
    progress: Callable[[str], None] = print,
) -> pd.DataFrame:
    """One Tune trial per shard group (an agent's arms on one seed range); the grid rows,
    read back from disk."""
    from ray import tune

    from orchestrator.training import legacy_tune_output
    from orchestrator.tune_progress import MeterCallback, bind

    by_id = {p.arm.id: p for p in points_}
    if len(by_id) != len(points_):
        raise ThresholdError(f"grid arm ids repeat: {[p.arm.id for p in points_]}")
    groups: dict[str, list[Shard]] = {}
    for group in validation.groups(points_):
        key = group_name(group)
        key = key if key not in groups else f"{key}-{len(groups)}"
        groups[key] = group
    trainable = tune.with_resources(
        tune.with_parameters(_trainable, validation=validation, groups=groups), {"cpu": 1}
    )
    tuner = tune.Tuner(
        trainable,
        param_space={"group": tune.grid_search(list(groups))},
        tune_config=tune.TuneConfig(
            reuse_actors=True,
            trial_name_creator=lambda t: str(t.config["group"]),
            trial_dirname_creator=lambda t: f"{t.config['group']}_{t.trial_id}",
        ),
        run_config=tune.RunConfig(
            name=name,
            storage_path=str(Path(validation.root).parent / "tune"),
            progress_reporter=tune.CLIReporter(
                metric_columns={
                    "arms": "arms",
                    "episodes": "episodes",
                    "env_steps": "env steps",
                    "suffix_episodes": "suffixes",
                },
                parameter_columns={"group": "agent-seeds"},
                max_report_frequency=30,
            ),
            callbacks=[MeterCallback(f"thresholds-{name}")],
            verbose=1,
        ),
    )

    # A trial runs one seed range of each of its agent's arms: an arm is done over its ranges.
    per_arm = sum(len(g) for g in groups.values()) / max(len(points_), 1)

    def arms_done(result: dict[str, Any]) -> float:
        return float(result.get("arms", 0)) / per_arm if result.get("done") else 0.0

    with (
        meter(progress, f"thresholds {name}", len(points_), "arms") as arms,
        bind(f"thresholds-{name}", arms, arms_done),
        legacy_tune_output(),
    ):
        grid = tune_fit(tuner)

    def group_of(result: Any) -> str:
        return str(result.config["group"]) if result.config else "(not started)"

    failed = [group_of(r) for r in grid if r.error is not None]
    if failed:
        raise ThresholdError(f"threshold trials failed for {sorted(failed)}")
    done = sum(1 for r in grid if (r.metrics or {}).get("done"))
    if done < len(groups):  # Tune returns normally after its first SIGINT: never take that for done
        raise Interrupted(
            f"the {name} grid stopped with {len(groups) - done} of {len(groups)} trials unrun"
        )
    return pd.DataFrame([grid_row(validation.root, p) for p in points_])


def select_paper(table: pd.DataFrame, band: tuple[float, float]) -> pd.Series:
    """Best querying accuracy among the arms whose queries per episode fall in `band`."""
    name = table["name"].iloc[0]
    inside = table[table["queries_per_episode"].between(*band)]
    if inside.empty:
        seen = ", ".join(
            f"tau={r.tau:g}: {r.queries_per_episode:.3f}" for r in table.itertuples(index=False)
        )
        raise ThresholdError(
            f"no tau of {name!r} gives queries per episode in [{band[0]}, {band[1]}] "
            f"({seen}); widen thresholds.grids.{name}"
        )
    best = inside.sort_values(["querying_accuracy", "tau"], ascending=[False, False])
    return best.iloc[0]


def wilson_low(successes: float, n: float, z: float = 1.96) -> float:
    """The lower end of the Wilson score interval of a proportion (0 when n is 0)."""
    if n <= 0:
        return 0.0
    p = successes / n
    centre = p + z * z / (2 * n)
    margin = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (centre - margin) / (1 + z * z / n)


def select_lcb(table: pd.DataFrame, band: tuple[float, float]) -> pd.Series:
    """The paper's band, but ranked by the lower 95% (Wilson) bound of querying accuracy: a tau
    whose accuracy rests on few queries no longer wins by chance."""
    inside = table[table["queries_per_episode"].between(*band)].copy()
    if inside.empty:
        return select_paper(table, band)  # raises, with the paper rule's message
    n = inside["n_queries"].to_numpy(float)
    correct = inside["querying_accuracy"].to_numpy(float) * n
    inside["accuracy_lcb"] = [wilson_low(c, k) for c, k in zip(correct, n, strict=True)]
    return inside.sort_values(["accuracy_lcb", "tau"], ascending=[False, False]).iloc[0]


def select_success(table: pd.DataFrame, band: tuple[float, float]) -> pd.Series:
    """The paper's band, ranked by validation success (for a study that asks to win episodes,
    not to flag mistakes); ties go to the fewer expert steps."""
    inside = table[table["queries_per_episode"].between(*band)].copy()
    if inside.empty:
        return select_paper(table, band)  # raises, with the paper rule's message
    burden = "expert_steps_per_episode" if "expert_steps_per_episode" in inside else "tau"
    order = ["success_rate", burden, "tau"]
    ascending = [False, burden != "tau", False]
    return inside.sort_values(order, ascending=ascending).iloc[0]


def expert_reward_per_step(row: pd.Series) -> float:
    """c: an oracle-alone validation arm's raw return per step (its grid row)."""
    return float(row[metrics.RAW_RETURN_PER_EPISODE] / max(row["mean_length"], 1e-9))


def select_cost(table: pd.DataFrame, alpha: float, c: float) -> pd.Series:
    """The best validation net return at `alpha` (`core.cost.net_return`); ties go to the
    fewer expert steps, then the higher tau."""
    scored = table.copy()
    scored["net_return"] = cost.net_return(
        scored[metrics.RAW_RETURN_PER_EPISODE], scored["expert_steps_per_episode"], c, alpha
    )
    order = ["net_return", "expert_steps_per_episode", "tau"]
    return scored.sort_values(order, ascending=[False, True, False]).iloc[0]


BAND_RULES: dict[str, Callable[[pd.DataFrame, tuple[float, float]], pd.Series]] = {
    "paper": select_paper,
    "lcb": select_lcb,
    "success": select_success,
}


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


def pilot_scores(root: Path, arm_id: str) -> tuple[np.ndarray, int]:
    """The per-step scores and the episode count of one arm's validation rows on disk."""
    steps, episodes = arm_rows(root, arm_id)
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


def expected_rate(scores: np.ndarray, n_episodes: int, tau: float) -> float:
    """Queries per episode that `scores` (agent alone) give at `tau`: steps scoring above it."""
    return float(np.count_nonzero(scores > tau)) / n_episodes


def tau_for_rate(scores: np.ndarray, n_episodes: int, rate: float) -> float:
    """The tau at which `scores` would give `rate` queries per episode (all steps at most)."""
    above = min(rate * n_episodes / scores.size, 1.0)
    return float(np.quantile(scores, 1.0 - above))


def extend_taus(
    table: pd.DataFrame, scores: np.ndarray, n_episodes: int, band: tuple[float, float]
) -> list[float]:
    """Taus across the band for an auto grid that lies wholly on one side of it; else none.

    At the grid's tau nearest the band, measured/expected queries per episode is the factor by
    which hand-overs change the pilot's rate; the band's rates over that factor, read off the
    pilot's scores, give the new taus (a measured rate of 0 counts as half a query in all).
    """
    lo, hi = band
    scores = np.asarray(scores, dtype=float)
    scores = scores[np.isfinite(scores)]
    t = table.sort_values("tau")
    q = t["queries_per_episode"].to_numpy(float)
    if scores.size == 0 or n_episodes < 1 or not len(q) or ((q >= lo) & (q <= hi)).any():
        return []
    if (q < lo).all():
        edge = 0  # the lowest tau queries most, and still too little
    elif (q > hi).all():
        edge = len(q) - 1  # the highest tau queries least, and still too much
    else:
        return []  # the grid steps over the band: `refine_taus` interpolates inside it
    tau = float(t["tau"].iloc[edge])
    expected = expected_rate(scores, n_episodes, tau)
    if expected <= 0:
        return []
    factor = max(q[edge], 0.5 / n_episodes) / expected
    rates = [(lo + f * (hi - lo)) / factor for f in (0.1, 0.3, 0.5, 0.7, 0.9)]
    taus = {float(f"{tau_for_rate(scores, n_episodes, r):.4g}") for r in rates}
    return sorted(taus - set(t["tau"].astype(float)))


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


def save(paths_grid: Path, paths_selected: Path, table: pd.DataFrame, selected: dict) -> None:
    """Write the grid (the chosen arms marked) and the chosen arm of each name."""
    table = table.copy()
    chosen = {v["arm"] for v in selected.values()}
    table["selected"] = table["arm"].isin(chosen)
    atomic_write(paths_grid, lambda f: table.to_parquet(f, index=False))
    atomic_write(paths_selected, json.dumps(selected, indent=2, sort_keys=True))


def load_selected(path: Path) -> dict[str, dict[str, Any]]:
    """The chosen arms written by `save`: name -> {"arm": id, "tau": tau}."""
    return read_json(path, MAX_RECORD_BYTES, "selection file")


RunPhase = Callable[[Sequence[GridPoint], str], pd.DataFrame]


def run_thresholds(
    tuned: Sequence[Arm],
    randoms: Sequence[tuple[Arm, str]],
    grids: dict[str, list[float] | str],
    rule: str,
    band: tuple[float, float],
    target: float,
    run: RunPhase,
    scores: Callable[[str], tuple[np.ndarray, int]] | None = None,
    expert: Arm | None = None,
    alpha: float = 0.5,
) -> tuple[pd.DataFrame, dict[str, dict[str, Any]]]:
    """(Pilot,) grid, select, then check the calibrated taus (budget rule and random) by a run.

    `tuned` holds one template arm per tuned name (its id is the name, its tau is ignored; its
    grid is `grids[id]`, else `grids[method]`); `randoms` holds random's template arms, each
    with the tuned name whose chosen query rate it matches; `run(points, phase)` evaluates grid
    points on validation and returns their rows; `scores(arm_id)` reads a pilot arm's
    (scores, episodes) back from disk. Every name's phase runs in one Tune grid. The `cost`
    rule needs `expert`, the oracle-alone template arm (tau -inf), run in the pilot phase.
    """
    if not tuned and not randoms:
        raise ThresholdError("no methods to select thresholds for")
    lookup = {t.id: grids.get(t.id) or grids.get(t.method or "") for t in tuned}
    search = _Search(tuned, lookup, rule, band, run)
    pilot = _pilot(search, scores, expert)
    grid = _grid(search, pilot)
    selected, checks = _select(search, grid, target, alpha, pilot.reward_per_step)
    grid, checks = _match_randoms(randoms, selected, grid, checks, run)
    if checks:
        grid = pd.concat([grid, run(checks, "check")], ignore_index=True)
    return grid, selected


@dataclass(frozen=True)
class _Search:
    """What every phase of one search reads: the tuned names' template arms and tau grids (the
    pilot fills in the auto ones), the selection rule, the band and the phase runner."""

    tuned: Sequence[Arm]
    lookup: dict[str, list[float] | str | None]  # name -> its taus
    rule: str
    band: tuple[float, float]
    run: RunPhase


@dataclass(frozen=True)
class _Pilot:
    """What the pilot phase found: its rows, each auto name's scores, the expert's arm."""

    rows: pd.DataFrame
    piloted: dict[str, tuple[np.ndarray, int]]  # auto name -> (scores, episodes)
    expert: GridPoint | None  # the cost rule's oracle-alone point
    reward_per_step: float  # the expert's return per step (0 without the cost rule)


def _pilot(
    search: _Search, scores: Callable[[str], tuple[np.ndarray, int]] | None, expert: Arm | None
) -> _Pilot:
    """Run the auto-grid names at tau inf and the cost rule's expert; fill in their grids."""
    tuned, lookup, rule, band = search.tuned, search.lookup, search.rule, search.band
    auto = [p for t in tuned if lookup[t.id] == AUTO for p in points(t.id, "pilot", t, [math.inf])]
    if rule == "cost" and expert is None:
        raise ThresholdError("the cost rule needs the oracle-alone arm (its return per step)")
    experts = points(expert.id, "pilot", expert, [-math.inf]) if rule == "cost" and expert else []
    pilots = pd.DataFrame(columns=list(GRID_COLUMNS))
    piloted: dict[str, tuple[np.ndarray, int]] = {}
    if auto or experts:
        if auto and scores is None:
            raise ThresholdError(f"auto tau grids for {[p.name for p in auto]} need pilot scores")
        pilots = search.run([*auto, *experts], "pilot")
        piloted = {p.name: scores(p.arm.id) for p in auto if scores}
        lookup.update({name: auto_grid(*pilot, band) for name, pilot in piloted.items()})
    c = 0.0
    if experts:
        c = expert_reward_per_step(pilots[pilots.arm == experts[0].arm.id].iloc[0])
    return _Pilot(pilots, piloted, experts[0] if experts else None, c)


def _grid(search: _Search, pilot: _Pilot) -> pd.DataFrame:
    """Run every name's tau grid, then (band rules) the taus that refine it around the band."""
    tuned, lookup, rule, band = search.tuned, search.lookup, search.rule, search.band
    grid_points = []
    for template in tuned:
        taus = lookup[template.id]
        if not taus or taus == AUTO:
            raise ThresholdError(f"no tau grid for {template.id!r}")
        grid_points += points(template.id, "grid", template, taus)
    grid = (
        search.run(grid_points, "grid") if grid_points else pd.DataFrame(columns=list(GRID_COLUMNS))
    )
    if pilot.expert is not None:  # its row stays in the grid table, as the cost rule's evidence
        rows = pilot.rows
        grid = pd.concat([rows[rows.arm == pilot.expert.arm.id], grid], ignore_index=True)
    if rule in BAND_RULES and grid_points:
        extra = []
        for t in tuned:
            table = grid[grid.name == t.id]
            taus = refine_taus(table, band)
            if not taus and t.id in pilot.piloted:
                taus = extend_taus(table, *pilot.piloted[t.id], band)
            extra += points(t.id, "refine", t, taus)
        if extra:
            grid = pd.concat([grid, search.run(extra, "refine")], ignore_index=True)
    return grid


def _select(
    search: _Search, grid: pd.DataFrame, target: float, alpha: float, c: float
) -> tuple[dict[str, dict[str, Any]], list[GridPoint]]:
    """Each name's chosen (arm, tau), and the check points of taus the grid did not run."""
    rule, band = search.rule, search.band
    selected: dict[str, dict[str, Any]] = {}
    checks = []
    for t in search.tuned:
        table = grid[grid.name == t.id]
        if rule in BAND_RULES or rule == "cost":
            row = select_cost(table, alpha, c) if rule == "cost" else BAND_RULES[rule](table, band)
            selected[t.id] = {"arm": str(row["arm"]), "tau": float(row["tau"])}
        else:
            tau = interpolate_budget(table, target)
            hit = table[table["tau"] == tau]
            if len(hit):
                selected[t.id] = {"arm": str(hit["arm"].iloc[0]), "tau": tau}
            else:
                checks += points(t.id, "check", t, [tau])
                selected[t.id] = {"arm": checks[-1].arm.id, "tau": tau}
    return selected, checks


def _match_randoms(
    randoms: Sequence[tuple[Arm, str]],
    selected: dict[str, dict[str, Any]],
    grid: pd.DataFrame,
    checks: list[GridPoint],
    run: RunPhase,
) -> tuple[pd.DataFrame, list[GridPoint]]:
    """Select each random arm's tau (its paired name's query rate); return the grid (with any
    checks that calibration needed run first) and the checks still to run."""
    pending = [(r, m) for r, m in randoms]
    unknown = [m for _, m in pending if m not in selected]
    if unknown:
        raise ThresholdError(f"random is paired with {unknown}, which were not tuned")
    late = {m for _, m in pending if grid[grid.arm == selected[m]["arm"]].empty}
    if late:  # the paired taus were themselves checks: calibrate after those runs
        first = run([c for c in checks if c.name in late], "check")
        checks = [c for c in checks if c.name not in late]
        grid = pd.concat([grid, first], ignore_index=True)
    for random_arm, matches in pending:
        matched = grid[grid.arm == selected[matches]["arm"]]
        tau_random = calibrate_random(matched.iloc[0])
        checks += points(random_arm.id, "check", random_arm, [tau_random])
        selected[random_arm.id] = {"arm": checks[-1].arm.id, "tau": tau_random}
    return grid, checks
