"""Group-sequential error control for a study that adds replicates in rounds.

A study looks at its claims after R_1 < R_2 < ... < R_K replicates (`look_schedule`). At every
look each claim of the family gets its two-sided p-value from the crossed-design interval
(`core.replicated.check_claim`), and `decide_over_looks` turns the looks so far into verdicts.

What is controlled. Under the normal approximation below, the probability that ANY claim whose
null is true reads supported or refuted at ANY look is at most alpha (the family-wise error over
claims and looks; under the global null every supported or refuted verdict is such an error).
Two pieces give it:

- over looks, an alpha-spending boundary (Lan & DeMets 1983): a single claim tested at level a
  crosses by look k with probability a(t_k), t_k = R_k / R_K its information fraction (`spent`:
  O'Brien-Fleming-type by default, a / 2 per side, so nearly nothing is spent early); the
  nominal two-sided threshold c_k of each look is computed exactly for the joint normal of the
  look statistics, Corr(Z_j, Z_k) = sqrt(t_j / t_k) (`boundary`, by recursive numerical
  integration as in Armitage, McPherson & Rowe 1969 and Jennison & Turnbull 2000, ch. 19);
- over claims, Holm's step-down in the graphical form of Maurer & Bretz (2013): at each look,
  the claims not yet decided are taken in order of p; the step with j claims counted uses the
  boundary of level alpha / j, so a claim's look-k threshold is that boundary's c_k; a decided
  claim stays decided and passes its level on to the others (closed testing with Bonferroni
  intersection tests, each a group-sequential test).

What is approximate. The look statistics are not exactly jointly normal with those
correlations: (1) the p-values come from the t-and-normal interval of `core.replicated`
(Student's t with R - 1 degrees of freedom for the replicate spread), and a nominal p threshold
is applied to them (the "significance level" approach, Jennison & Turnbull 2000, sec. 11.4), so
with few replicates the crossing probabilities are those of the t statistics, not of the
normal ones the boundary was solved for; (2) the replicates share their test episodes, so the
information does not grow exactly in proportion to R: the shared episode part of the variance
stays, and the true correlation between looks is higher than sqrt(R_j / R_k), which makes the
boundary conservative; (3) a verdict's direction (supported or refuted) is read from the
estimate's sign after a two-sided rejection; for claims whose null is false this adds the
directional (type III) error, which is not part of the bound. `tests/core/sequential_sim.py`
measures the error over looks in simulated studies with a known truth.

A one-look design (K = 1, t = 1) is exactly `core.replicated.decide`'s Holm.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import ndtr, ndtri

from core.replicated import INCONCLUSIVE, MIN_FIRM_REPLICATES, REFUTED, SUPPORTED, ClaimTest

OBRIEN_FLEMING, POCOCK = "obrien_fleming", "pocock"
SPENDING: tuple[str, ...] = (OBRIEN_FLEMING, POCOCK)
_GRID_R = 32  # Jennison & Turnbull's grid parameter: 12 r - 3 points per look


def look_schedule(start: int, step: int, maximum: int) -> tuple[int, ...]:
    """The replicates at each planned look: start, start + step, ..., and maximum last
    (3, 2, 12 -> 3, 5, 7, 9, 11, 12)."""
    if start < 1 or step < 1 or maximum < start:
        raise ValueError(
            f"need 1 <= start <= maximum and step >= 1, got {start}, {step}, {maximum}"
        )
    looks = list(range(start, maximum + 1, step))
    if looks[-1] != maximum:
        looks.append(maximum)
    return tuple(looks)


def fractions_of(looks: Sequence[int], maximum: int | None = None) -> tuple[float, ...]:
    """Information fractions t_k = R_k / R_K (R_K: `maximum`, default the last look)."""
    top = looks[-1] if maximum is None else maximum
    if not looks or any(b <= a for a, b in itertools.pairwise(looks)):
        raise ValueError(f"looks must be increasing and non-empty, got {list(looks)}")
    if looks[0] < 1 or looks[-1] > top:
        raise ValueError(f"looks {list(looks)} must lie in 1..{top}")
    return tuple(r / top for r in looks)


def spent(t: float, alpha: float, spending: str = OBRIEN_FLEMING) -> float:
    """The two-sided error spent by information fraction t, alpha / 2 on each side as in
    `ldbounds` and `gsDesign`: O'Brien-Fleming-type 2 x (2 - 2 Phi(z_{1-alpha/4} / sqrt(t))),
    Pocock-type alpha log(1 + (e - 1) t) (Lan & DeMets 1983); alpha at t >= 1."""
    if spending not in SPENDING:
        raise ValueError(f"unknown spending {spending!r}; expected one of {SPENDING}")
    if t >= 1.0:
        return alpha
    if t <= 0.0:
        return 0.0
    if spending == OBRIEN_FLEMING:
        return float(4.0 * ndtr(ndtri(alpha / 4) / math.sqrt(t)))
    return float(alpha * math.log1p((math.e - 1.0) * t))


@dataclass(frozen=True)
class Boundary:
    """A two-sided group-sequential boundary: per look, the critical |Z|, the nominal two-sided
    p threshold (reject when p < nominal) and the error spent so far."""

    fractions: tuple[float, ...]
    alpha: float
    spending: str
    z: tuple[float, ...]
    nominal: tuple[float, ...]
    spent: tuple[float, ...]


def _grid(c: float) -> tuple[np.ndarray, np.ndarray]:
    """Jennison & Turnbull's grid on the Z scale, trimmed to (-c, c), with Simpson weights."""
    r = _GRID_R
    i = np.arange(1, 6 * r)
    x = np.where(
        i < r,
        -3.0 - 4.0 * np.log(r / np.maximum(i, 1)),
        np.where(
            i <= 5 * r,
            -3.0 + 3.0 * (i - r) / (2 * r),
            3.0 + 4.0 * np.log(r / np.maximum(6 * r - i, 1)),
        ),
    )
    if math.isfinite(c):
        x = np.concatenate([[-c], x[(x > -c) & (x < c)], [c]])
    z = np.empty(2 * x.size - 1)
    z[0::2], z[1::2] = x, (x[:-1] + x[1:]) / 2
    w = np.empty_like(z)
    w[1::2] = 4.0 * (z[2::2] - z[:-2:2]) / 6.0
    w[0::2] = 0.0
    w[0:-1:2] += (z[2::2] - z[:-2:2]) / 6.0  # each odd point closes the pair to its right...
    w[2::2] += (z[2::2] - z[:-2:2]) / 6.0  # ...and the pair to its left
    return z, w


def _cross(c: float, z: np.ndarray, mass: np.ndarray, t0: float, t1: float) -> float:
    """P(|Z_1| >= c at fraction t1 and the path was on grid point z with weight mass at t0)."""
    sd = math.sqrt(t1 - t0)
    mean = z * math.sqrt(t0)
    edge = c * math.sqrt(t1)
    tails = ndtr((mean - edge) / sd) + ndtr((-edge - mean) / sd)
    return float(mass @ tails)


@lru_cache(maxsize=512)
def _solve(fractions: tuple[float, ...], targets: tuple[float, ...]) -> tuple[float, ...]:
    """Critical |Z| per look such that the first crossing at look k has probability
    targets[k] (the increments of the spending function), under Brownian motion in t."""
    from scipy.optimize import brentq

    out: list[float] = []
    z = w = dens = None
    prev = 0.0
    for k, (t, target) in enumerate(zip(fractions, targets, strict=True)):
        if k == 0:
            c = float(-ndtri(target / 2)) if target > 0 else math.inf
            out.append(c)
            z, w = _grid(c)
            dens = np.exp(-z * z / 2) / math.sqrt(2 * math.pi)
            prev = t
            continue
        mass = w * dens
        if target <= 0:
            c = math.inf
        elif _cross(0.0, z, mass, prev, t) <= target:
            c = 0.0  # more to spend than the paths still in play: reject anything
        else:
            args = (z, mass, prev, t)
            c = brentq(lambda c, a=args, g=target: _cross(c, *a) - g, 0.0, 50.0, xtol=1e-12)
        out.append(float(c))
        if k == len(fractions) - 1:
            break
        # The sub-density of Z at this look on the paths that never crossed.
        znew, wnew = _grid(c)
        sd = math.sqrt(t - prev)
        scale = math.sqrt(t) / sd
        kernel = np.exp(
            -0.5 * ((znew[:, None] * math.sqrt(t) - z[None, :] * math.sqrt(prev)) / sd) ** 2
        )
        dens = kernel @ mass * scale / math.sqrt(2 * math.pi)
        z, w, prev = znew, wnew, t
    return tuple(out)


def boundary(
    fractions: Sequence[float],
    alpha: float = 0.05,
    spending: str = OBRIEN_FLEMING,
    *,
    final: bool = False,
) -> Boundary:
    """The two-sided boundary of level alpha at these information fractions (increasing, in
    (0, 1]); `final`: the last look spends what is left (a study stopped early for a reason
    unrelated to the data, e.g. its compute budget). Cached; about a millisecond per look."""
    t = tuple(float(f) for f in fractions)
    if not t or t[0] <= 0 or t[-1] > 1 or any(b <= a for a, b in itertools.pairwise(t)):
        raise ValueError(f"fractions must increase within (0, 1], got {list(t)}")
    if not 0 < alpha < 1:
        raise ValueError(f"need 0 < alpha < 1, got {alpha}")
    cumulative = [spent(x, alpha, spending) for x in t]
    if final:
        cumulative[-1] = alpha
    increments = tuple(b - a for a, b in zip([0.0, *cumulative[:-1]], cumulative, strict=True))
    z = _solve(t, increments)
    # Look 1's nominal level is its spend exactly (so a one-look design is plain Holm at alpha).
    nominal = tuple(
        increments[0] if k == 0 else (2.0 * float(ndtr(-c)) if math.isfinite(c) else 0.0)
        for k, c in enumerate(z)
    )
    return Boundary(t, alpha, spending, z, nominal, tuple(cumulative))


@dataclass(frozen=True)
class LookDecision:
    """A claim's verdict over the looks: the look it was decided at (or None), what it rested
    on there, and the family level and nominal threshold it was compared with."""

    verdict: str
    look: int | None  # index into the looks; None: not decided
    n_replicates: int  # at the deciding look, else at the latest
    p_value: float  # at the deciding look, else at the latest
    level: float  # alpha / j of the Holm step that decided it (undecided: the latest step's)
    nominal: float  # that level's threshold at that look (reject when p < nominal)
    provisional: bool  # rests on fewer than MIN_FIRM_REPLICATES replicates (as in `decide`)
    reason: str  # why it could not be tested at the latest look ("" if it could)


def decide_over_looks(
    history: Sequence[Sequence[ClaimTest]],
    looks: Sequence[int],
    maximum: int | None = None,
    alpha: float = 0.05,
    spending: str = OBRIEN_FLEMING,
    *,
    final: bool = False,
) -> list[LookDecision]:
    """Verdicts for a family of claims tested at each look (history[k][i]: claim i at look k,
    `looks[k]` replicates, `maximum` the planned last): Holm over the undecided claims at every
    look with the alpha / j boundary's threshold; decided claims stay decided. A claim joins the
    family at the first look where it can be tested (no reason) and is counted from then on.
    `final`: the latest look is the study's last and spends what is left."""
    if len(history) != len(looks) or not history:
        raise ValueError("need one list of claim tests per look")
    m = len(history[0])
    if any(len(tests) != m for tests in history):
        raise ValueError("every look must test the same claims")
    t = fractions_of(looks, maximum)
    bounds: dict[int, Boundary] = {}

    def threshold(j: int, k: int) -> float:
        if j not in bounds:
            bounds[j] = boundary(t, alpha / j, spending, final=final)
        return bounds[j].nominal[k]

    decided: dict[int, tuple[int, float, float]] = {}  # claim -> (look, level, nominal)
    counted: set[int] = set()
    level = nominal = math.nan
    for k, tests in enumerate(history):
        counted |= {i for i, x in enumerate(tests) if not x.reason}
        open_ = sorted(
            (i for i in counted if i not in decided and not tests[i].reason),
            key=lambda i: (tests[i].p_value, i),
        )
        j = len(counted - decided.keys())
        for i in open_:
            level, nominal = alpha / j, threshold(j, k)
            x = tests[i]
            if not (x.p_value < nominal and x.direction != 0):
                break
            decided[i] = (k, level, nominal)
            j -= 1
        else:  # every testable claim decided: what the next one would need
            level, nominal = (alpha / j, threshold(j, k)) if j else (math.nan, math.nan)
    last = history[-1]
    out = []
    for i in range(m):
        if i in decided:
            k, lv, nom = decided[i]
            x = history[k][i]
            v = SUPPORTED if x.direction > 0 else REFUTED
            out.append(
                LookDecision(v, k, x.n_replicates, x.p_value, lv, nom,
                             x.n_replicates < MIN_FIRM_REPLICATES, "")
            )  # fmt: skip
        else:
            x = last[i]
            out.append(
                LookDecision(INCONCLUSIVE, None, x.n_replicates, x.p_value, level, nominal,
                             not x.reason and x.n_replicates < MIN_FIRM_REPLICATES, x.reason)
            )  # fmt: skip
    return out


def all_decided(decisions: Sequence[LookDecision]) -> bool:
    """Whether every claim has a verdict other than inconclusive (the study may stop)."""
    return all(d.verdict != INCONCLUSIVE for d in decisions)
