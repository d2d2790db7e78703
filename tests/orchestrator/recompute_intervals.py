"""An independent recomputation of a study's pooled intervals from its Parquet rows.

Written apart from `core`'s statistics, with pandas only (`core.results` just reads the
shards): per (arm, episode) sums straight from the `steps` and `episodes` columns, then the
plain two-level bootstrap that respects shared episodes (each draw resamples the episode ids
once for every replicate and arm, and draws R replicates with replacement), percentile bounds.
The report's intervals (`report/pooled.parquet`) must be no narrower than these (they add the
small-R replicate level, Student's t, on top), except where the replicates' values agree
exactly: there the report's replicate spread is 0 and only the shared episode part is left,
while this bootstrap also counts each replicate's own episode noise.

`python -m tests.orchestrator.recompute_intervals STUDY_DIR` prints the comparison.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd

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


def episode_sums(root: Path) -> pd.DataFrame:
    """(arm, episode_id) -> the sums each metric needs, from the test rows."""
    steps = results.read_dataset(root / "evaluate", "steps", split="test").to_pandas()
    eps = results.read_dataset(root / "evaluate", "episodes", split="test").to_pandas()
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


def bootstrap_interval(
    sums: pd.DataFrame, stat: str, n_resamples: int, seed: int = 0
) -> tuple[float, float, int] | None:
    """(low, high, R) of the shared-episode, replicates-resampled percentile interval of one
    pooled stat over the replicates that have all of its arms; None if a metric is unknown."""
    terms, metric = stat_terms(stat)
    if metric not in DEFINITIONS:
        return None
    num, den = DEFINITIONS[metric]
    arms = sums["arm"].unique()
    by_rep: dict[int, dict[str, str]] = {}
    for arm in arms:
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
    rng = np.random.default_rng(seed)
    r = len(reps)
    values = np.empty(n_resamples)
    for k in range(n_resamples):
        counts = np.bincount(rng.integers(0, ids.size, ids.size), minlength=ids.size)
        picks = rng.integers(0, r, r)
        total = 0.0
        for i in picks:
            s = counts @ parts[i]
            total += sum(sign * s[2 * j] / s[2 * j + 1] for j, (sign, _) in enumerate(terms))
        values[k] = total / r
    low, high = np.nanquantile(values, [0.025, 0.975])
    return float(low), float(high), r


def compare(root: Path, n_resamples: int = 1000) -> pd.DataFrame:
    """Per pooled stat with R >= 2: the report's interval beside the independent one."""
    pooled = pd.read_parquet(root / "report" / "pooled.parquet")
    sums = episode_sums(root)
    rows = []
    for row in pooled.itertuples(index=False):
        if int(row.n_replicates) < 2 or not np.isfinite(row.ci_low):
            continue
        got = bootstrap_interval(sums, str(row.stat), n_resamples)
        if got is None:
            continue
        low, high, r = got
        rows.append(
            {
                "stat": row.stat,
                "n_replicates": r,
                "report_low": row.ci_low,
                "report_high": row.ci_high,
                "independent_low": low,
                "independent_high": high,
                "width_ratio": (row.ci_high - row.ci_low) / (high - low) if high > low else np.inf,
                "replicates_agree": bool(np.ptp(np.asarray(row.per_replicate, float)) == 0),
            }
        )
    return pd.DataFrame(rows)


if __name__ == "__main__":
    out = compare(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else 1000)
    with pd.option_context("display.width", 200, "display.max_rows", 500):
        print(out.to_string(index=False, float_format=lambda x: f"{x:.4f}"))
    spread = out[~out.replicates_agree]
    print(
        f"{len(out)} pooled statistics, {len(spread)} with replicates that differ; report / "
        f"independent width there: min {spread.width_ratio.min():.2f}, median "
        f"{spread.width_ratio.median():.2f} (all: min {out.width_ratio.min():.2f})"
    )
