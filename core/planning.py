"""How many replicates a claim needs: the power of the report's test at R replicates, from a
finished study's variance parts, and what the replicates cost. Maths only, no I/O.

The model is `core.replicated.combine`'s. At the study's R0 replicates the claims table holds

- var_replicates = s^2 / R0, s^2 the sample variance of the R0 replicate values: it estimates
  sigma^2, the variance of one replicate's value (its agent and its own episode noise);
- var_shared = c, the episode error every replicate shares (they run the same test episodes);
- var_episodes = (d + (R0 - 1) c) / R0, d one replicate's whole episode variance.

At R replicates on the same test episodes the mean has variance sigma^2 / R + c: the shared
part does not shrink with R (only more test episodes shrink it). The report decides at level a
when |value - null| > `half_width`(s_R^2 / R, c, (d + (R - 1) c) / R, R, 1 - a): Student's t
with R - 1 degrees of freedom on the replicate part, the normal on the shared part, floored by
the episodes' own noise. With normal replicate values, s_R^2 ~ sigma^2 chi2(R - 1) / (R - 1)
independently of value ~ N(effect, sigma^2 / R + c), so the power is

    E over s_R^2 of Phi((|effect - null| - half_width) / sqrt(sigma^2 / R + c)),

integrated here over `NODES` quantiles of the chi-square (the wrong side's tiny chance of a
decision is not counted as power). As R grows the half-width tends to z sqrt(c) and the
standard deviation to sqrt(c), so no R reaches power P when |effect - null| < (z_{1-a/2} +
z_P) sqrt(c): the shared episodes alone keep the claim undecidable at that effect.

sigma^2 is taken as at least d - c, the replicate values' own episode noise (a few replicates
can agree by chance; `half_width`'s floor makes the same point). The test's level a is the
family's: at worst alpha / m for a claim at Holm's first step of m claims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri
from scipy.stats import chi2

from core.replicated import half_width

NODES = 256  # chi-square quantiles the power integral averages over
MAX_REPLICATES = 10_000  # the search's bound: beyond it a claim reads "more than" this
POWER = 0.80


@dataclass(frozen=True)
class Parts:
    """A statistic's variance parts per replicate, from a claims row: `sigma2` of one
    replicate's value, `shared` (c) and `own` (d, one replicate's episode variance)."""

    sigma2: float
    shared: float
    own: float

    @classmethod
    def of(
        cls, var_replicates: float, var_shared: float, var_episodes: float, n_replicates: int
    ) -> Parts:
        """The parts behind a row's variances at `n_replicates` (NaN where unknown: one
        replicate says nothing of the agent-to-agent variance)."""
        r = int(n_replicates)
        c = max(float(var_shared), 0.0)
        d = max(r * float(var_episodes) - (r - 1) * c, c)
        sigma2 = float(var_replicates) * r if r >= 2 else math.nan
        return cls(max(sigma2, d - c) if math.isfinite(sigma2) else math.nan, c, d)

    @property
    def known(self) -> bool:
        """Whether every part is a finite number."""
        return all(math.isfinite(v) for v in (self.sigma2, self.shared, self.own))

    def at(self, r: int) -> tuple[float, float, float]:
        """The (var_replicates, var_shared, var_episodes) a study with `r` replicates expects."""
        return self.sigma2 / r, self.shared, (self.own + (r - 1) * self.shared) / r


def _nodes(df: int) -> np.ndarray:
    """`NODES` equally likely values of chi2(df) / df (their mean is about 1)."""
    u = (np.arange(NODES) + 0.5) / NODES
    return chi2.ppf(u, df) / df


def power(parts: Parts, r: int, gap: float, alpha: float) -> float:
    """The chance that the report's two-sided level-`alpha` test at `r` replicates decides a
    statistic whose true distance from the claim's null is `gap`, on its side."""
    if r < 2 or not parts.known or not math.isfinite(gap) or gap == 0:
        return 0.0
    _, c, v_e = parts.at(r)
    sd = math.sqrt(parts.sigma2 / r + c)
    halves = np.array(
        [half_width(parts.sigma2 * q / r, c, v_e, r, 1.0 - alpha) for q in _nodes(r - 1)]
    )
    if sd == 0:
        return float(np.mean(halves < abs(gap)))
    return float(np.mean(ndtr((abs(gap) - halves) / sd)))


def power_limit(parts: Parts, gap: float, alpha: float) -> float:
    """The power as the replicates grow without bound: the shared episodes' part remains."""
    if not parts.known or not math.isfinite(gap) or gap == 0:
        return 0.0
    if parts.shared == 0:
        return 1.0
    return float(ndtr(abs(gap) / math.sqrt(parts.shared) - ndtri(1 - alpha / 2)))


def equivalence_power(parts: Parts, r: int, effect: float, margin: float, alpha: float) -> float:
    """The chance that the TOST at level `alpha` (the two-sided 1 - 2 alpha interval inside
    (-margin, +margin)) at `r` replicates shows equivalence of a true `effect`."""
    if r < 2 or not parts.known or not math.isfinite(effect) or abs(effect) >= margin:
        return 0.0
    _, c, v_e = parts.at(r)
    sd = math.sqrt(parts.sigma2 / r + c)
    halves = np.array(
        [half_width(parts.sigma2 * q / r, c, v_e, r, 1.0 - 2 * alpha) for q in _nodes(r - 1)]
    )
    if sd == 0:
        return float(np.mean(np.abs(effect) + halves < margin))
    inside = ndtr((margin - effect - halves) / sd) - ndtr((-margin - effect + halves) / sd)
    return float(np.mean(np.clip(inside, 0.0, 1.0)))


def equivalence_power_limit(parts: Parts, effect: float, margin: float, alpha: float) -> float:
    """The TOST's power as the replicates grow without bound."""
    if not parts.known or not math.isfinite(effect) or abs(effect) >= margin:
        return 0.0
    if parts.shared == 0:
        return 1.0
    z, s = float(ndtri(1 - alpha)), math.sqrt(parts.shared)
    return float(max(ndtr((margin - effect) / s - z) - ndtr((-margin - effect) / s + z), 0.0))


@dataclass(frozen=True)
class Need:
    """The replicates a claim needs: `replicates` (None: none suffices, `reason` says why)
    and the power there."""

    replicates: int | None
    power: float
    reason: str = ""


def _search(power_at, limit: float, target: float, max_replicates: int, what: str) -> Need:
    """The fewest R in [2, max_replicates] with power_at(R) >= target (power grows with R)."""
    if power_at(2) >= target:
        return Need(2, power_at(2))
    if limit < target:
        return Need(None, limit, what)
    top = power_at(max_replicates)
    if top < target:
        return Need(None, top, f"more than {max_replicates} replicates (power {top:.0%} there)")
    low, high = 2, max_replicates  # power_at(low) < target <= power_at(high)
    while high - low > 1:
        mid = (low + high) // 2
        if power_at(mid) >= target:
            high = mid
        else:
            low = mid
    return Need(high, power_at(high))


def replicates_needed(
    parts: Parts,
    gap: float,
    alpha: float,
    target: float = POWER,
) -> Need:
    """The fewest replicates for `target` power to decide a claim at distance `gap` from its
    null with a two-sided level-`alpha` test, or why none suffices."""
    if not parts.known:
        return Need(None, math.nan, "one replicate: the agent-to-agent variance is unknown")
    if not math.isfinite(gap):
        return Need(None, math.nan, "no effect to plan for (undefined)")
    if gap == 0:
        return Need(None, 0.0, "the effect is the claim's null: no test decides it")
    limit = power_limit(parts, gap, alpha)
    why = (
        f"not reachable: the shared test episodes' error alone caps the power at {limit:.0%} "
        "for this effect, whatever R; more test episodes, not replicates, would decide it"
    )
    return _search(lambda r: power(parts, r, gap, alpha), limit, target, MAX_REPLICATES, why)


def replicates_for_equivalence(
    parts: Parts,
    effect: float,
    margin: float,
    alpha: float,
    target: float = POWER,
) -> Need:
    """The fewest replicates for `target` power to show equivalence within (-margin, margin)
    of a true `effect` (TOST at `alpha`), or why none suffices."""
    if not parts.known:
        return Need(None, math.nan, "one replicate: the agent-to-agent variance is unknown")
    if not math.isfinite(effect) or abs(effect) >= margin:
        return Need(None, 0.0, "the effect is not inside the equivalence margins")
    limit = equivalence_power_limit(parts, effect, margin, alpha)
    why = (
        f"not reachable: the shared test episodes' error alone caps the power at {limit:.0%} "
        "within these margins, whatever R; more test episodes would decide it"
    )

    def at(r: int) -> float:
        return equivalence_power(parts, r, effect, margin, alpha)

    return _search(at, limit, target, MAX_REPLICATES, why)


# ---------------------------------------------------------------------------------------------
# What replicates cost


def agents_to_train(
    mode: str, members: int, unregularized: int, current: int, target: int
) -> tuple[int, int]:
    """(regularised, unregularised) agents to train for `target` replicates beyond those of a
    study with `current`. Rotation: replicate r acts with regularised agent r, so R replicates
    need R of them (the study has members + 1) and, with Table 2 (`unregularized` > 0), an
    unregularised agent each. Independent: each replicate trains a whole set (base, members,
    its unregularised agent)."""
    if target <= current:
        return 0, 0
    if mode == "rotation":
        reg = max(target - (members + 1), 0)
        unreg = max(target - unregularized, 0) if unregularized > 0 else 0
        return reg, unreg
    if mode == "independent":
        extra = target - current
        return extra * (1 + members), extra * unregularized
    raise ValueError(f"unknown replicate mode {mode!r}")


def wall_hours(agents: int, hours_per_agent: float, parallel: int) -> float:
    """The wall time of training `agents` trials, `parallel` at a time."""
    if agents <= 0:
        return 0.0
    return math.ceil(agents / max(parallel, 1)) * hours_per_agent
