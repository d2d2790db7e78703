"""A person as the expert (`hilq console`): the metrics of the human arms and their oracle twins,
in metrics.parquet's long format, recomputed from the console's rows like every other table."""

from __future__ import annotations

import numpy as np
import pandas as pd

from core import metrics

TWIN_SUFFIX = ".oracle"  # `<human arm>.oracle`: the same episodes with the oracle as expert
# Long format, as metrics.parquet: the summary's metrics (expert steps per episode among them)
# plus what the expert did.
EXPERT_METRICS = tuple(m.name for m in metrics.EXPERT_DEFS)
# A human arm's success minus its oracle twin's, on the same episodes (paired bootstrap).
PAIRED_SUCCESS = "success_minus_oracle_same_episodes"


def expert_rows(steps: pd.DataFrame, n_resamples: int, seed: int) -> pd.DataFrame:
    """What each arm's expert did (EXPERT_METRICS), in metrics.parquet's long format."""
    experts = metrics.expert_table(steps, n_resamples=n_resamples, seed=seed)
    rows = []
    for e in experts.itertuples(index=False):
        agent = str(steps.loc[steps.arm == e.arm, "agent"].iloc[0])
        for name in EXPERT_METRICS:
            value = getattr(e, name)
            lo, hi = np.nan, np.nan
            if name == metrics.AGREEMENT_WITH_ORACLE:
                lo, hi = e.agreement_ci_low, e.agreement_ci_high
            rows.append(
                [e.arm, e.method, agent, e.tau, name, value, lo, hi, e.expert_steps, e.n_episodes]
            )
    return pd.DataFrame(rows, columns=list(metrics.SUMMARY_COLUMNS))


def _long(frames: list[pd.DataFrame]) -> pd.DataFrame:
    out = pd.concat([f for f in frames if len(f)], ignore_index=True)
    return out.astype({"tau": "float64", "value": "float64", "n": "int64"})


def console_metrics(
    steps: pd.DataFrame, episodes: pd.DataFrame, n_resamples: int, seed: int
) -> pd.DataFrame:
    """Every console arm's metrics in metrics.parquet's long format (with the expert's own)."""
    summary = metrics.summary_table(steps, episodes, n_resamples=n_resamples, seed=seed)
    paired = pd.DataFrame(
        paired_rows(steps, episodes, n_resamples, seed), columns=list(metrics.SUMMARY_COLUMNS)
    )
    return _long([summary, expert_rows(steps, n_resamples, seed), paired])


def with_expert_rows(
    summary: pd.DataFrame, steps: pd.DataFrame, n_resamples: int, seed: int
) -> pd.DataFrame:
    """A study's summary rows plus its arms' expert rows (the report's test-split comparison)."""
    return _long([summary, expert_rows(steps, n_resamples, seed)])


def paired_rows(
    steps: pd.DataFrame, episodes: pd.DataFrame, n_resamples: int, seed: int
) -> list[list]:
    """Success of each human arm minus its oracle twin's, over the episodes both played."""
    rows = []
    arms = set(episodes.arm)
    for arm in sorted(a for a in arms if a + TWIN_SUFFIX in arms):
        mine = episodes[episodes.arm == arm].set_index("episode_id").success
        twin = episodes[episodes.arm == arm + TWIN_SUFFIX].set_index("episode_id").success
        both = mine.index.intersection(twin.index).sort_values()
        if both.empty:
            continue
        value, lo, hi = metrics.paired_difference(
            mine[both].to_numpy(), twin[both].to_numpy(), n_resamples=n_resamples, seed=seed
        )
        f, n = steps[steps.arm == arm].iloc[0], len(both)
        rows.append([arm, f.method, f.agent, f.tau, PAIRED_SUCCESS, value, lo, hi, n, n])
    return rows
