"""The cost-aware metric: the net return's terms are the mean of the per-episode net returns,
so its interval is that of a per-episode mean (whose coverage `test_coverage` simulates)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from core import cost, metrics
from core.replicated import Term, hierarchical


def _per_episode(rng: np.random.Generator, arm: str, n: int) -> pd.DataFrame:
    success = rng.random(n) < 0.6
    return pd.DataFrame(
        {
            "arm": arm,
            "episode_id": np.arange(n, dtype=np.int64),
            "steps": rng.integers(3, 30, n).astype(np.float64),
            "queries": rng.integers(0, 3, n).astype(np.float64),
            "wrong": 0.0,
            "not_optimal": 0.0,
            "avoided": 0.0,
            "success": success.astype(np.float64),
            "expert_steps": rng.integers(0, 5, n).astype(np.float64),
            "raw_return": np.where(success, 1.0, -1.0),
        }
    )


@pytest.mark.parametrize("alpha", [None, 0.0, 0.3, 1.0])
def test_the_net_return_is_the_mean_of_per_episode_net_returns(alpha):
    rng = np.random.default_rng(5)
    per_ep = pd.concat([_per_episode(rng, f"m.r{r}" if r else "m", 200) for r in range(3)])
    arms = {r: {"m": f"m.r{r}" if r else "m"} for r in range(3)}
    c = 0.07
    got = hierarchical(per_ep, arms, {"s": cost.net_return_terms("m", c, alpha)}, n_resamples=300,
                       seed=2).iloc[0]  # fmt: skip
    # The same per-episode values as one term: its interval is a mean's.
    weight = c / 2 if alpha is None else alpha * c
    flat = per_ep.assign(raw_return=per_ep["raw_return"] - weight * per_ep["expert_steps"])
    one = {"s": (Term(1.0, "m", metrics.RAW_RETURN_PER_EPISODE),)}
    want = hierarchical(flat, arms, one, n_resamples=300, seed=2).iloc[0]
    for key in ("value", "ci_low", "ci_high"):
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-12), key
    points = cost.net_return(per_ep["raw_return"], per_ep["expert_steps"], c, alpha)
    by_rep = [points[per_ep["arm"].to_numpy() == a].mean() for a in ("m", "m.r1", "m.r2")]
    assert got["value"] == pytest.approx(np.mean(by_rep))


def test_the_area_is_the_mean_over_alpha():
    raw, steps, c = np.array([1.0, -1.0]), np.array([2.0, 0.0]), 0.1
    alphas = np.linspace(0, 1, 1001)
    curve = np.array([cost.net_return(raw, steps, c, a) for a in alphas])
    np.testing.assert_allclose(
        np.trapezoid(curve, alphas, axis=0), cost.net_return(raw, steps, c, None)
    )


def test_the_expert_reward_per_step_and_its_guard():
    per_ep = _per_episode(np.random.default_rng(0), "oracle_alone", 50)
    c = cost.expert_reward_per_step(per_ep, "oracle_alone")
    assert c == pytest.approx(per_ep["raw_return"].sum() / per_ep["steps"].sum())
    assert math.isnan(cost.expert_reward_per_step(per_ep, "nobody"))
    with pytest.raises(ValueError, match="finite"):
        cost.net_return_terms("m", math.nan)
    assert len(cost.net_return_terms("m", 0.0)) == 1  # a free expert: the return alone
