"""An independent recomputation of a study's pooled intervals from its Parquet rows.

Written apart from `core`'s statistics, with numpy, pandas and scipy only (`core.results` just
reads the shards): per (arm, episode) sums straight from the `steps` and `episodes` columns,
one episode-id resample per draw shared by every replicate and arm, and then two intervals:

- the report's method, rebuilt from scratch (replicates' spread with Student's t, the shared
  episode part, the floor at the whole episode part): the report must match it within
  Monte Carlo error (different resamples), except where the report clipped to the metric's
  range;
- the plain two-level bootstrap (R replicates drawn with replacement in each shared draw,
  percentile bounds). It is not a lower bound on a correct interval: it counts each
  replicate's own episode noise twice (in every draw's spread of drawn replicates and in
  the shared draw), so where the replicates' spread is about their own noise it is wider
  than the report's; its width is predicted from the report's variance parts, and printed
  beside the observed one. A report that stayed wider than it on every row covered 98.3%
  on average (up to 99.7%) against 97.1% (`python -m tests.core.coverage_sim 1000 floors`).

`python -m tests.orchestrator.recompute_intervals STUDY_DIR` prints the comparison.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from core import results
from core.arms import split_replicate

# metric -> (numerator, denominator or None for "per episode") from the per-episode sums below
DEFINITIONS = {
    "querying_accuracy": ("wrong", "queries"),
    "querying_not_optimal": ("not_optimal", "queries"),
    "terminal_avoidance": ("avoided", None),
    "success_rate": ("success", None),
    "queries_per_episode": ("queries", None),
}


def episode_sums(root: Path, condition: str | None = None) -> pd.DataFrame:
    """(arm, episode_id) -> the sums each metric needs, from the test rows (of a condition)."""
    split = results.condition_split(condition)
    steps = results.read_dataset(root / "evaluate", "steps", split=split).to_pandas()
    eps = results.read_dataset(root / "evaluate", "episodes", split=split).to_pandas()
    steps = steps.assign(
        arm=steps["arm"].astype(str),
        wrong=steps["queried"] & (steps["agent_action"] != steps["oracle_action"]),
        not_optimal=steps["queried"] & ~steps["agent_action_optimal"],
        avoided=steps["queried"] & steps["agent_would_terminate"],
    )
    sums = steps.groupby(["arm", "episode_id"]).agg(
        queries=("queried", "sum"),
        wrong=("wrong", "sum"),
        not_optimal=("not_optimal", "sum"),
        avoided=("avoided", "max"),
    )
    won = eps.assign(arm=eps["arm"].astype(str)).set_index(["arm", "episode_id"])["success"]
    return sums.join(won.rename("success")).astype(float).reset_index()


def stat_terms(stat: str) -> tuple[list[tuple[float, str]], str]:
    """([(sign, name)], metric) of a pooled stat key: `a:metric` or `a-b:metric`."""
    names, metric = stat.rsplit(":", 1)
    a, sep, b = names.partition("-")
    return ([(1.0, a), (-1.0, b)] if sep else [(1.0, a)]), metric


def replicate_draws(
    sums: pd.DataFrame, stat: str, n_resamples: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray] | None:
    """(per-replicate values on all episodes (R,), per-replicate values under shared episode
    resamples (n_resamples, R)) of one pooled stat, over the replicates that have all of its
    arms; None if a metric is unknown."""
    terms, metric = stat_terms(stat)
    if metric not in DEFINITIONS:
        return None
    num, den = DEFINITIONS[metric]
    by_rep: dict[int, dict[str, str]] = {}
    for arm in sums["arm"].unique():
        name, r = split_replicate(arm)
        by_rep.setdefault(r, {})[name] = arm
    reps = [m for _, m in sorted(by_rep.items()) if all(n in m for _, n in terms)]
    if not reps:
        return None
    ids = np.sort(sums["episode_id"].unique())
    table = sums.set_index(["arm", "episode_id"])
    # per replicate, per term: numerator and denominator per episode (0 where not run)
    parts = []
    for m in reps:
        cols = []
        for _, name in terms:
            rows = table.loc[m[name]].reindex(ids)
            cols.append(rows[num].to_numpy())
            cols.append(rows[den].to_numpy() if den else rows[num].notna().to_numpy(float))
        parts.append(np.nan_to_num(np.column_stack(cols)))

    def value(s: np.ndarray) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            signs = [sign for sign, _ in terms]
            return sum(sign * s[..., 2 * j] / s[..., 2 * j + 1] for j, sign in enumerate(signs))

    rng = np.random.default_rng(seed)
    counts = np.stack([np.bincount(rng.integers(0, ids.size, ids.size), minlength=ids.size)
                       for _ in range(n_resamples)]).astype(float)  # fmt: skip
    full = np.array([value(p.sum(axis=0)) for p in parts])
    draws = np.column_stack([value(counts @ p) for p in parts])
    return full, draws


def two_level_interval(draws: np.ndarray, seed: int = 0) -> tuple[float, float]:
    """The plain two-level bootstrap: each shared episode draw, R replicates drawn with
    replacement, percentile bounds."""
    rng = np.random.default_rng(seed + 1)
    r = draws.shape[1]
    picks = rng.integers(0, r, (draws.shape[0], r))
    means = np.take_along_axis(draws, picks, axis=1).mean(axis=1)
    low, high = np.nanquantile(means, [0.025, 0.975])
    return float(low), float(high)


def decomposed_half_width(full: np.ndarray, draws: np.ndarray) -> tuple[float, float]:
    """(half-width, the two-level bootstrap's predicted normal half-width) from the variance
    parts, computed here from scratch: the replicates' spread s^2/R (Student's t, R - 1
    degrees of freedom), the shared part (mean off-diagonal covariance of the replicates'
    draws, normal), floored at the whole episode part (1'C1/R^2, normal). The two-level
    bootstrap's variance is var_episodes + (R-1)/R (s^2/R + var_episodes - var_shared): it
    counts each replicate's own episode noise twice, in C's diagonal and in the drawn
    replicates' spread."""
    r = full.size
    ok = np.isfinite(draws).all(axis=1)
    c = np.atleast_2d(np.cov(draws[ok], rowvar=False))
    episodes = max(c.sum() / r**2, 0.0)
    shared = max((c.sum() - np.trace(c)) / (r * (r - 1)), 0.0)
    spread = np.var(full, ddof=1) / r
    z, t = stats.norm.ppf(0.975), stats.t.ppf(0.975, r - 1)
    half = max(np.sqrt(t**2 * spread + z**2 * shared), z * np.sqrt(episodes))
    two_level = z * np.sqrt(episodes + (r - 1) / r * (spread + episodes - shared))
    return float(half), float(two_level)


def compare(root: Path, n_resamples: int = 1000, condition: str | None = None) -> pd.DataFrame:
    """Per pooled stat with R >= 2: the report's interval beside the independent
    recomputation of the same method, and beside the plain two-level bootstrap (of a test
    condition: its own report's, from its own rows)."""
    report = root / "report" if condition is None else root / "report" / "conditions" / condition
    pooled = pd.read_parquet(report / "pooled.parquet")
    sums = episode_sums(root, condition)
    rows = []
    for row in pooled.itertuples(index=False):
        if int(row.n_replicates) < 2 or not np.isfinite(row.ci_low):
            continue
        got = replicate_draws(sums, str(row.stat), n_resamples)
        if got is None:
            continue
        full, draws = got
        half, predicted = decomposed_half_width(full, draws)
        low, high = two_level_interval(draws)
        width = row.ci_high - row.ci_low
        # unclipped, the report's interval is value +- half; clipped to the range, lopsided
        clipped = bool(abs((row.value - row.ci_low) - (row.ci_high - row.value)) > 1e-9)
        rows.append(
            {
                "stat": row.stat,
                "n_replicates": full.size,
                "value": row.value,
                "recomputed": float(np.mean(full)),  # the mean of the replicates' values
                "report_low": row.ci_low,
                "report_high": row.ci_high,
                "same_method_ratio": width / (2 * half) if half > 0 else float(width == 0),
                "two_level_low": low,
                "two_level_high": high,
                "width_ratio": width / (high - low) if high > low else float(width == 0),
                "predicted_two_level": (high - low) / (2 * predicted) if predicted > 0 else np.nan,
                "clipped": clipped,
                "replicates_agree": bool(np.ptp(np.asarray(row.per_replicate, float)) == 0),
            }
        )
    return pd.DataFrame(rows)


if __name__ == "__main__":
    out = compare(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 1000)
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(out.to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    same = out[~out.clipped].same_method_ratio
    print(
        f"{len(out)} pooled statistics. Report / the same method recomputed here: min "
        f"{same.min():.3f}, max {same.max():.3f} ({len(same)} not clipped to the metric's "
        f"range). Report / plain two-level bootstrap: min {out.width_ratio.min():.2f}, median "
        f"{out.width_ratio.median():.2f}, {int((out.width_ratio < 1).sum())} below 1; that "
        f"bootstrap's width / its predicted normal width: median "
        f"{out.predicted_two_level.median():.2f}"
    )
