"""The paper's claims, tested on a study's pooled statistics (`core.pooled`): as one Holm
family at a fixed design, or over a sequential study's looks (`core.sequential`), each with
what it rules out (the paper's size, the largest effect allowed, equivalence within a margin).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pandas as pd

from core import metrics, replicated, sequential
from core.arms import AGENT_ALONE, UNREG_ALONE, UNREG_EPINET
from core.pooled import Pooled, diff_key


class Margins(Protocol):
    """Each claim's equivalence margin (the study config's `report.equivalence`)."""

    def margin(self, key: str, metric: str) -> float:
        """The equivalence margin of claim `key` about `metric`."""
        ...


# "Queries do not hurt the regularised agent": refuted only if success falls by more than this.
NON_INFERIORITY_MARGIN = 0.01
# The methods of the paper's Table 1: "Epinet's success is the highest" is about these only.
PAPER_METHODS = ("random", "ensemble", "epinet")
# The paper's Table 2 effects of the oracle's queries on success (0.639 - 0.811, 0.757 - 0.744).
PAPER_QUERIES_EFFECT_UNREGULARISED = -0.172
PAPER_QUERIES_EFFECT_REGULARISED = 0.013
CLAIM_COLUMNS = (
    "claim",
    "stat",
    "n_comparisons",
    "paper",
    "value",
    "ci_low",
    "ci_high",
    "p_value",
    "p_holm",
    "n_replicates",
    "verdict",
    "provisional",
    "reason",
    # what an undecided claim rules out (the claim's units: those of value, a fraction)
    "key",
    "kind",
    "null",
    "paper_effect",
    "paper_size_refuted",
    "largest_allowed",
    "equivalence_margin",
    "ci90_low",
    "ci90_high",
    "p_equivalence",
    "p_equivalence_holm",
    # the variance parts of the row's interval (`hilq plan` reads them)
    "var_replicates",
    "var_shared",
    "var_episodes",
    # a sequential study's looks (`core.sequential`): where a verdict was reached, and the
    # nominal p threshold it met (undecided: the one the next step would need); NaN if fixed
    "decided_at",
    "nominal_level",
)
_METRIC_KEYS = {
    metrics.QUERYING_ACCURACY: "accuracy",
    metrics.TERMINAL_AVOIDANCE: "avoidance",
}
_PAIRS = (
    ("epinet", "ensemble", "Epinet", "Deep ensemble"),
    ("ensemble", "random", "Deep ensemble", "Random"),
    ("epinet", "random", "Epinet", "Random"),
)


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims: the comparisons it rests on (all must hold), its direction,
    the paper's figure (`paper` as printed; `paper_effects`, one per comparison, in the
    statistic's units) and its key."""

    text: str
    stats: tuple[str, ...]  # pooled stat keys; several: "A beats each of them"
    kind: str  # core.replicated.CLAIMS
    paper: str
    margin: float = 0.0  # the non-inferiority margin of a "not_less" claim
    key: str = ""
    paper_effects: tuple[float, ...] = ()

    @property
    def metric(self) -> str:
        """The metric the claim's comparisons are about."""
        return self.stats[0].partition(":")[2]

    @property
    def null(self) -> float:
        """The value the claim's test is against (-margin for non-inferiority)."""
        return -self.margin if self.kind == "not_less" else 0.0


def paper_claims(methods: list[str], paper: Mapping[str, float]) -> list[Claim]:
    """The paper's claims that this study's methods can test, as the paper states them."""
    out = []

    def pts(metric: str, x: float) -> str:
        return f"{metrics.format_value(metric, x, points=True, signed=True, decimals=2)} pts"

    def gap(a: str, b: str, metric: str) -> float:
        return paper.get(f"{a}:{metric}", np.nan) - paper.get(f"{b}:{metric}", np.nan)

    for metric, label in (
        (metrics.QUERYING_ACCURACY, "Querying accuracy"),
        (metrics.TERMINAL_AVOIDANCE, "Terminal-state avoidance"),
    ):
        for a, b, la, lb in _PAIRS:
            if a in methods and b in methods:
                g = gap(a, b, metric)
                out.append(Claim(f"{label}: {la} > {lb}", (diff_key(a, b, metric),), "greater",
                                 pts(metric, g), key=f"{_METRIC_KEYS[metric]}_{a}_{b}",
                                 paper_effects=(g,)))  # fmt: skip
    if "epinet" not in methods:
        return out
    success = metrics.SUCCESS_RATE
    rivals = [m for m in PAPER_METHODS if m != "epinet" and m in methods]
    if rivals:
        out.append(
            Claim(
                f"Success: Epinet's is the highest (vs {', '.join(rivals)})",
                tuple(diff_key("epinet", m, success) for m in rivals),
                "greater",
                "+3.20 pts over the next (random)",
                key="success_highest",
                paper_effects=tuple(gap("epinet", m, success) for m in rivals),
            )
        )
    alone = diff_key("epinet", AGENT_ALONE, success)
    margin = metrics.format_value(success, NON_INFERIORITY_MARGIN, points=True, decimals=0)
    reg, unreg = PAPER_QUERIES_EFFECT_REGULARISED, PAPER_QUERIES_EFFECT_UNREGULARISED
    out += [
        Claim("Success: Epinet + oracle > agent alone", (alone,), "greater", pts(success, reg),
              key="success_over_alone", paper_effects=(reg,)),
        Claim(
            "Table 2: oracle queries hurt the unregularised agent",
            (diff_key(UNREG_EPINET, UNREG_ALONE, success),),
            "less",
            pts(success, unreg),
            key="table2_unregularised_hurt",
            paper_effects=(unreg,),
        ),
        Claim(
            f"Table 2: ... not the regularised one ({margin}-pt margin)",
            (alone,),
            "not_less",
            pts(success, reg),
            NON_INFERIORITY_MARGIN,
            key="table2_regularised_not_hurt",
            paper_effects=(reg,),
        ),
    ]  # fmt: skip
    return out


def _finite(*xs: float) -> bool:
    return all(np.isfinite(x) for x in xs)


@dataclass(frozen=True)
class Looks:
    """A sequential study's looks so far: the pooled statistics at each (the last is the
    current one), the replicates at each, and how the family's error is spent over them."""

    pooled: tuple[Pooled, ...]
    replicates: tuple[int, ...]
    maximum: int
    spending: str
    final: bool  # the latest look is the study's last (it spends what is left)


def _sequential(
    found: list[_Found],
    looks: Looks,
    methods: list[str],
    paper: Mapping[str, float],
    n_resamples: int,
    equivalence: Margins,
) -> list[tuple[replicated.Decision, float, float, float]]:
    """Per claim (as `found` at the latest look): its decision over the looks, the adjusted
    equivalence p (NaN: the sequential family has none), the replicates it was decided at and
    the nominal threshold. Directional claims and equivalence are two families, each spending
    its error over the looks (`core.sequential.decide_over_looks`)."""
    keys = [f.claim.key for f in found]
    missing = replicated.ClaimTest(math.nan, 0, "not testable at this look", 0)
    history, eq_history = [], []
    for pooled in looks.pooled:
        at = {f.claim.key: f for f in _found(pooled, methods, paper, n_resamples, equivalence)}
        history.append([at[k].test if k in at else missing for k in keys])
        eq_history.append([at[k].equivalence if k in at else missing for k in keys])
    design = (looks.replicates, looks.maximum, 0.05, looks.spending)
    directional = sequential.decide_over_looks(history, *design, final=looks.final)
    equivalent = sequential.decide_over_looks(eq_history, *design, final=looks.final)
    out = []
    for d, e in zip(directional, equivalent, strict=True):
        verdict, at, nominal = d.verdict, d.look, d.nominal
        inside = e.verdict == replicated.SUPPORTED  # its TOST decided: within the margins
        if verdict == replicated.INCONCLUSIVE and not d.reason and inside:
            verdict, at, nominal = replicated.EQUIVALENT, e.look, e.nominal
        decided_at = float(looks.replicates[at]) if at is not None else math.nan
        decision = replicated.Decision(verdict, math.nan, d.provisional, d.reason)
        out.append((decision, math.nan, decided_at, nominal))
    return out


@dataclass(frozen=True)
class _Found:
    """A claim testable on a study's pooled rows, tested both ways."""

    claim: Claim
    rows: list[pd.Series]  # one per comparison it rests on
    shown: int  # the comparison that decides it
    shown_equivalent: int  # the least equivalent comparison
    margin: float
    test: replicated.ClaimTest
    equivalence: replicated.ClaimTest


def _found(
    pooled: Pooled,
    methods: list[str],
    paper: Mapping[str, float],
    n_resamples: int,
    equivalence: Margins,
) -> list[_Found]:
    """The claims `pooled` can test, each with its directional and its equivalence test."""
    out = []
    for claim in paper_claims(methods, paper):
        rows = [pooled.get(key) for key in claim.stats]
        if any(r is None for r in rows):
            continue
        each = [
            replicated.check_claim(r, claim.kind, margin=claim.margin, n_resamples=n_resamples)
            for r in rows
        ]
        test, k = replicated.all_of(each)
        margin = equivalence.margin(claim.key, claim.metric)
        eq_each = [replicated.check_equivalence(r, margin, n_resamples=n_resamples) for r in rows]
        eq_test, j = replicated.all_equivalent(eq_each)
        out.append(_Found(claim, rows, k, j, margin, test, eq_test))
    return out


def _record(
    f: _Found, decision: replicated.Decision, p_eq: float, at: float, nominal: float
) -> dict[str, object]:
    """One claim's row of CLAIM_COLUMNS: the comparison shown, its verdict and what it rules
    out."""
    claim, rows, k, j, margin = f.claim, f.rows, f.shown, f.shown_equivalent, f.margin
    test, eq_test = f.test, f.equivalence
    shown = j if decision.verdict == replicated.EQUIVALENT else k
    row = rows[shown]
    lo, hi = replicated.RANGES[claim.metric]
    low90, high90 = replicated.interval_at(
        row, replicated.EQUIVALENCE_CONFIDENCE, (lo - hi, hi - lo)
    )
    effect = claim.paper_effects[shown] if claim.paper_effects else np.nan
    ci_low, ci_high = float(row.ci_low), float(row.ci_high)
    refuted = (
        not decision.reason and _finite(effect, ci_low, ci_high) and not ci_low <= effect <= ci_high
    )
    return {
        "claim": claim.text,
        "stat": row.stat,
        "n_comparisons": len(claim.stats),
        "paper": claim.paper,
        "value": row.value,
        "ci_low": ci_low,
        "ci_high": ci_high,
        "p_value": test.p_value,
        "p_holm": decision.p_adjusted,
        "n_replicates": int(row.n_replicates),
        "verdict": decision.verdict,
        "provisional": decision.provisional,
        "reason": decision.reason,
        "key": claim.key,
        "kind": claim.kind,
        "null": claim.null,
        "paper_effect": effect,
        "paper_size_refuted": bool(refuted),
        "largest_allowed": ci_low if claim.kind == "less" else ci_high,
        "equivalence_margin": margin,
        "ci90_low": low90,
        "ci90_high": high90,
        "p_equivalence": eq_test.p_value,
        "p_equivalence_holm": p_eq,
        "var_replicates": float(row.var_replicates),
        "var_shared": float(row.var_shared),
        "var_episodes": float(row.var_episodes),
        "decided_at": at,
        "nominal_level": nominal,
    }


def claims(
    pooled: Pooled,
    methods: list[str],
    paper: Mapping[str, float],
    n_resamples: int,
    equivalence: Margins,
    looks: Looks | None = None,
) -> pd.DataFrame:
    """The paper's claims with our paired differences, tested as one Holm-corrected family,
    and what each rules out: each claim's row shows the comparison that decided it (for
    "highest": the weakest one when supported, the refuting one when refuted, the least
    equivalent one when equivalent).

    Beside the verdict: the paper's effect in the statistic's units (`paper_effect`) and
    whether our 95% interval excludes it (`paper_size_refuted`; per claim, uncorrected, like
    the interval shown; False where either is undefined or the claim has a reason); the
    largest effect in the claim's direction the interval allows (`largest_allowed`: ci_high
    for "greater" and "not_less", ci_low for "less"); the equivalence margin, the 90%
    interval the equivalence test reads, its TOST p and that p Holm-adjusted over the claims
    (`core.replicated.with_equivalence`: the fourth verdict, **equivalent**)."""
    found = _found(pooled, methods, paper, n_resamples, equivalence)
    tests = [f.test for f in found]
    eq_tests = [f.equivalence for f in found]
    if looks is None:  # one look: the Holm family at full alpha
        fixed = replicated.with_equivalence(replicated.decide(tests), eq_tests)
        decided = [(d, p, math.nan, math.nan) for d, p in fixed]
    else:
        decided = _sequential(found, looks, methods, paper, n_resamples, equivalence)
    records = [_record(f, *d) for f, d in zip(found, decided, strict=True)]
    frame = pd.DataFrame.from_records(records, columns=list(CLAIM_COLUMNS))
    floats = ["value", "ci_low", "ci_high", "p_value", "p_holm", "null", "paper_effect"]
    floats += ["largest_allowed", "equivalence_margin", "ci90_low", "ci90_high"]
    floats += ["p_equivalence", "p_equivalence_holm", "var_replicates", "var_shared"]
    floats += ["var_episodes", "decided_at", "nominal_level"]
    return frame.astype({**dict.fromkeys(floats, "float64"), "paper_size_refuted": bool})


LOOK_COLUMNS = ("claim", "key", "look", "replicates", "value", "ci_low", "ci_high", "p_value")


def look_rows(
    looks: Looks, methods: list[str], paper: Mapping[str, float], n: int, equivalence: Margins
) -> pd.DataFrame:
    """Each claim's interval at each look (`looks.parquet`): the comparison each look's
    claims row shows, as `claims` picks it at that look."""
    records = []
    for k, (pooled, reps) in enumerate(zip(looks.pooled, looks.replicates, strict=True)):
        for f in _found(pooled, methods, paper, n, equivalence):
            row = f.rows[f.shown]
            records.append(
                {"claim": f.claim.text, "key": f.claim.key, "look": k, "replicates": reps,
                 "value": row.value, "ci_low": row.ci_low, "ci_high": row.ci_high,
                 "p_value": float(row.p_value)}
            )  # fmt: skip
    return pd.DataFrame.from_records(records, columns=list(LOOK_COLUMNS))
