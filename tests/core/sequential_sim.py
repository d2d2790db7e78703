"""Simulated sequential studies with a known truth, for the error control of `core.sequential`.

A study trains up to R_max agents (replicates); every agent runs every method (arm) on the same
test episodes, as in HILQ. Agents share nothing but the population they come from; episodes
share their difficulty across agents and arms (`tests.core.coverage_sim`'s hard and easy
episodes), an agent's level moves all its arms, and each method's effect varies from agent to
agent. The family is ten claims, paired differences between the methods on success and on
querying accuracy, so the claims are correlated as in a real study (shared arms, episodes and
agents). Under the global null every method has the same population level (every true
difference is 0).

At each look R_k of the schedule the real code runs: `core.replicated.hierarchical_looks` (one
bootstrap for all looks; the numbers `hierarchical` gives each look's replicates),
`check_claim` per claim, then `core.sequential.decide_over_looks` (alpha spending x Holm) or,
for comparison, the naive design: `core.replicated.decide` (plain Holm at full alpha) at every
look, a claim decided as soon as any look decides it.

`python -m tests.core.sequential_sim null N EPISODES` prints the family-wise error over looks
(with its Monte Carlo standard error) of both designs; `python -m tests.core.sequential_sim
power N` the power and average replicates of adaptive designs against fixed-R designs for one
true +1-point success effect.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import metrics
from core.replicated import (
    INCONCLUSIVE,
    check_claim,
    decide,
    difference_stats,
    hierarchical_looks,
)
from core.sequential import OBRIEN_FLEMING, POCOCK, decide_over_looks, look_schedule

SUCCESS, ACCURACY = metrics.SUCCESS_RATE, metrics.QUERYING_ACCURACY
METHODS = ("m0", "m1", "m2", "m3", "m4")
# Ten claims: five on success, five on querying accuracy, overlapping in their arms.
FAMILY: tuple[tuple[str, str, str], ...] = (
    ("m0", "m1", SUCCESS),
    ("m0", "m2", SUCCESS),
    ("m0", "m3", SUCCESS),
    ("m0", "m4", SUCCESS),
    ("m1", "m2", SUCCESS),
    ("m0", "m1", ACCURACY),
    ("m0", "m2", ACCURACY),
    ("m1", "m2", ACCURACY),
    ("m3", "m4", ACCURACY),
    ("m1", "m3", ACCURACY),
)


@dataclass(frozen=True)
class Design:
    """One simulated sequential study: episodes, agents, methods' effects and the looks."""

    n_episodes: int = 300
    looks: tuple[int, ...] = look_schedule(3, 2, 12)
    success: float = 0.75  # every method's population success (global null)
    accuracy: float = 0.35  # every method's population querying accuracy
    effects: tuple[float, ...] = (0.0,) * len(METHODS)  # true success gain of each method
    agent_spread: float = 0.05  # half-width of an agent's level (uniform), all its arms
    effect_spread: float = 0.03  # half-width of a method's agent-to-agent effect (uniform)
    accuracy_spread: float = 0.12  # half-width of a method's agent-to-agent accuracy (uniform)
    hard_share: float = 0.25
    hard_shift: float = 0.3
    coupling: float = 0.85  # share of episodes where two arms of an agent see the same uniform
    queries: float = 1.0  # queries per episode (Poisson)
    family: tuple[tuple[str, str, str], ...] = FAMILY


def simulate(d: Design, rng: np.random.Generator) -> tuple[pd.DataFrame, dict]:
    """One study's per-episode rows of every agent and method, and its arm map."""
    n, r, k = d.n_episodes, d.looks[-1], len(METHODS)
    hard = rng.random(n) < d.hard_share  # shared by every agent and arm
    easy = d.hard_share / (1 - d.hard_share)
    shift = np.where(hard, -d.hard_shift, d.hard_shift * easy)  # mean 0 over episodes
    level = rng.uniform(-d.agent_spread, d.agent_spread, (r, 1, 1))
    gain = np.asarray(d.effects)[None, :, None]
    own = rng.uniform(-d.effect_spread, d.effect_spread, (r, k, 1))
    p = np.clip(d.success + level + gain + own + shift[None, None, :], 0, 1)  # (r, k, n)
    u = rng.random((r, 1, n))
    u = np.where(rng.random((r, k, n)) < d.coupling, u, rng.random((r, k, n)))
    success = (u < p).astype(np.float64)
    w = d.accuracy + level + rng.uniform(-d.accuracy_spread, d.accuracy_spread, (r, k, 1))
    w = np.clip(w + 0.5 * shift[None, None, :], 0, 1)
    queries = rng.poisson(d.queries, (r, k, n)).astype(np.float64)
    wrong = rng.binomial(queries.astype(np.int64), w).astype(np.float64)
    arms = np.array([f"{m}.r{a}" for a in range(r) for m in METHODS])
    zeros = np.zeros(r * k * n)
    frame = pd.DataFrame(
        {
            "arm": np.repeat(arms, n),
            "episode_id": np.tile(np.arange(n, dtype=np.int64), r * k),
            "steps": queries.ravel() + 1,
            "queries": queries.ravel(),
            "wrong": wrong.ravel(),
            "not_optimal": wrong.ravel(),
            "avoided": zeros,
            "success": success.ravel(),
            "expert_steps": queries.ravel(),
            "raw_return": zeros,
        }
    )
    return frame, {a: {m: f"{m}.r{a}" for m in METHODS} for a in range(r)}


def look_tests(d: Design, rng: np.random.Generator, n_resamples: int, seed: int) -> list[list]:
    """One simulated study's claim tests at each look (`check_claim` on each look's rows)."""
    per_ep, arm_of = simulate(d, rng)
    stats = difference_stats(d.family)
    rows = hierarchical_looks(per_ep, arm_of, stats, d.looks, n_resamples=n_resamples, seed=seed)
    return [
        [check_claim(r, "greater", n_resamples=n_resamples) for r in frame.itertuples()]
        for frame in rows
    ]


def any_verdict_sequential(history: list[list], looks: tuple[int, ...], spending: str) -> int:
    """The look at which the sequential design first reads a claim supported or refuted (-1)."""
    got = decide_over_looks(history, looks, spending=spending)
    decided = [x.look for x in got if x.look is not None]
    return min(decided) if decided else -1


def any_verdict_naive(history: list[list]) -> int:
    """The first look at which plain Holm at full alpha reads a claim supported or refuted."""
    for k, tests in enumerate(history):
        if any(x.verdict != INCONCLUSIVE for x in decide(tests)):
            return k
    return -1


@dataclass(frozen=True)
class ErrorRates:
    """Family-wise error over looks of each design, with Monte Carlo standard errors."""

    n_studies: int
    sequential: float
    naive: float
    fixed: float  # one look at the last R (plain Holm): a fixed-R design
    naive_by_look: tuple[float, ...]  # cumulative error of the naive design by look

    def se(self, p: float) -> float:
        """The Monte Carlo standard error of a share p of n_studies."""
        return math.sqrt(max(p * (1 - p), 1e-12) / self.n_studies)


def error_rates(
    d: Design,
    n_studies: int,
    n_resamples: int = 200,
    seed: int = 0,
    spending: str = OBRIEN_FLEMING,
) -> ErrorRates:
    """Simulate `n_studies` studies under `d` and count those where any claim was decided."""
    rng = np.random.default_rng(seed)
    seq = naive = fixed = 0
    first = np.zeros(len(d.looks))
    for s in range(n_studies):
        history = look_tests(d, rng, n_resamples, seed * 1_000_003 + s)
        seq += any_verdict_sequential(history, d.looks, spending) >= 0
        k = any_verdict_naive(history)
        naive += k >= 0
        if k >= 0:
            first[k] += 1
        fixed += any(x.verdict != INCONCLUSIVE for x in decide(history[-1]))
    by_look = tuple(float(v) for v in np.cumsum(first) / n_studies)
    return ErrorRates(n_studies, seq / n_studies, naive / n_studies, fixed / n_studies, by_look)


# One claim with a true +1-point success effect at 1000 test episodes: the variance parts
# chosen so that a fixed design has about the power (21% at R = 3, 63% at 6, 96% at 12).
POWER = Design(
    n_episodes=1000,
    success=0.9,
    effects=(0.01, 0.0, 0.0, 0.0, 0.0),
    agent_spread=0.03,
    effect_spread=0.009,
    hard_share=0.1,
    hard_shift=0.1,
    coupling=0.9,
    family=(("m0", "m1", SUCCESS),),
)


def power_tests(d: Design, n_studies: int, n_resamples: int = 300, seed: int = 0) -> list[dict]:
    """Per simulated study of `d` (one claim), its `check_claim` test at every R = 2..max."""
    rng = np.random.default_rng(seed)
    every = tuple(range(2, d.looks[-1] + 1))
    out = []
    for s in range(n_studies):
        per_ep, arm_of = simulate(d, rng)
        stats = difference_stats(d.family)
        rows = hierarchical_looks(
            per_ep, arm_of, stats, every, n_resamples=n_resamples, seed=seed * 1_000_003 + s
        )
        out.append(
            {
                r: [check_claim(next(f.itertuples()), "greater")]
                for r, f in zip(every, rows, strict=True)
            }
        )
    return out


def power(
    studies: list[dict], looks: tuple[int, ...], spending: str = OBRIEN_FLEMING
) -> tuple[np.ndarray, float, float]:
    """Fixed-R power at each R (index R; first R replicates, one look at full alpha) and the
    adaptive design's power and average replicates (it stops when its claim is decided)."""
    top = max(studies[0])
    fixed = np.zeros(top + 1)
    hits = used = 0.0
    for tests in studies:
        for r, t in tests.items():
            fixed[r] += decide(t)[0].verdict == "supported"
        got = decide_over_looks([tests[r] for r in looks], looks, spending=spending)[0]
        hits += got.verdict == "supported"
        used += looks[got.look] if got.look is not None else looks[-1]
    n = len(studies)
    return fixed / n, hits / n, used / n


def equal_power_r(fixed: np.ndarray, target: float) -> float:
    """The (interpolated) R at which the fixed design's power reaches `target`."""
    for r in range(2, fixed.size):
        if fixed[r] >= target:
            lo = fixed[r - 1] if r > 2 else 0.0
            return r - 1 + (target - lo) / max(fixed[r] - lo, 1e-12)
    return math.inf


def null(n_studies: int, n_episodes: int, seed: int = 11) -> None:
    """Print the family-wise error over looks under the global null, for each design."""
    d = Design(n_episodes=n_episodes)
    e = error_rates(d, n_studies, seed=seed)
    print(f"global null, 10 claims (5 success, 5 accuracy), {n_episodes} episodes, looks "
          f"{d.looks}, {n_studies} studies:")  # fmt: skip
    for label, v in (("sequential (O'Brien-Fleming x Holm)", e.sequential),
                     ("naive (Holm at full alpha at every look)", e.naive),
                     ("fixed R = 12 (one look)", e.fixed)):  # fmt: skip
        print(f"  {label:<42} {100 * v:5.2f}% +- {100 * e.se(v):.2f}")
    print("  naive, cumulative by look: " + ", ".join(f"{100 * v:.1f}%" for v in e.naive_by_look))


SCHEDULES = ((3, 2, 12), (3, 1, 12), (4, 2, 16), (3, 2, 20), (4, 2, 20), (5, 1, 20))


def power_table(n_studies: int) -> None:
    """Print fixed-R power up to R = 20 and each adaptive schedule's power and average R."""
    d = Design(**{**POWER.__dict__, "looks": (20,)})
    studies = power_tests(d, n_studies)
    fixed = power(studies, (20,))[0]
    print(f"one claim, +1 point success at 1000 episodes, {n_studies} studies")
    print("  fixed-R power: " + ", ".join(f"R={r} {100 * fixed[r]:.0f}%" for r in range(3, 21)))
    for spending in (OBRIEN_FLEMING, POCOCK):
        for start, step, top in SCHEDULES:
            _, got, used = power(studies, look_schedule(start, step, top), spending)
            r_eq = equal_power_r(fixed, got)
            print(f"  adaptive {spending:<14} looks {start}, +{step}, .. {top:2d}: power "
                  f"{100 * got:5.1f}%, average R {used:5.2f}; fixed R of equal power "
                  f"{r_eq:5.2f}; ratio {used / r_eq:.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    # null N EPISODES | power N
    if sys.argv[1:2] == ["power"]:
        power_table(int(sys.argv[2]))
    else:
        null(int(sys.argv[2]) if len(sys.argv) > 2 else 1000,
             int(sys.argv[3]) if len(sys.argv) > 3 else 300)  # fmt: skip
