"""The field's cost-aware metric (YRC-Bench, Danesh et al., TMLR 2025): the return net of a
cost per expert step, and its area over the cost.

An expert step costs `alpha * c`, with `c` the expert's own reward per step (its raw return
per episode over its steps per episode, on the same episodes: the oracle-alone arm), so that
`alpha = 1` charges an expert step what the expert earns with it. Per episode,
`net(alpha) = raw return - alpha * c * expert steps`; it is linear in alpha, so its area over
alpha in [0, 1] is `raw return - (c / 2) * expert steps`. Both are signed sums of two per-episode
ratios, which `core.replicated` gives replicate-level intervals (`c` is held fixed).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from core import metrics
from core.replicated import Term

NET_RETURN = "net_return"  # at one alpha: the stat key `<name>:net_return@<alpha>`
NET_RETURN_AREA = "net_return_area"  # over alpha in [0, 1]: `<name>:net_return_area`


def expert_reward_per_step(per_ep: pd.DataFrame, arm: str) -> float:
    """`c`: the arm's raw return per step (the expert alone's), from per-episode sums; nan
    without the arm's rows or its raw rewards."""
    rows = per_ep[per_ep["arm"] == arm]
    if rows.empty or rows["raw_return"].isna().any():
        return math.nan
    return float(rows["raw_return"].sum() / rows["steps"].sum())


def net_return_terms(name: str, c: float, alpha: float | None = None) -> tuple[Term, ...]:
    """The terms of `name`'s net return at `alpha` (None: its area over [0, 1])."""
    if not math.isfinite(c):
        raise ValueError(f"the expert's reward per step must be finite, got {c}")
    weight = c / 2 if alpha is None else alpha * c
    terms = [Term(1.0, name, metrics.RAW_RETURN_PER_EPISODE)]
    if weight != 0:
        terms.append(Term(-weight, name, metrics.EXPERT_STEPS_PER_EPISODE))
    return tuple(terms)


def net_return_stats(names: list[str], c: float) -> dict[str, tuple[Term, ...]]:
    """The area statistic of each name, keyed `<name>:net_return_area`."""
    return {f"{n}:{NET_RETURN_AREA}": net_return_terms(n, c) for n in names}


def net_return(raw_return: np.ndarray, expert_steps: np.ndarray, c: float, alpha: float | None):
    """Point values of the net return (per-episode means or grid rows) at `alpha` (None: the
    area over [0, 1])."""
    weight = c / 2 if alpha is None else alpha * c
    return np.asarray(raw_return, dtype=np.float64) - weight * np.asarray(expert_steps, float)
