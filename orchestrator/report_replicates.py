"""The report over replicates: the claims table, pooled Table 1, paired differences, carry-over.

Replicate r's arms are `core.arms.replicate_arm(name, r)`, so every table here is keyed by
(name, replicate) read back from the rows' arm ids. Statistics are `core.replicated`'s: the
mean over replicates of each replicate's ratio, with a replicate-then-episode bootstrap CI;
differences are taken within a replicate on the same test episodes (paired), then pooled.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from core import metrics, replicated, sequential
from core.arms import (
    AGENT_ALONE,
    ENSEMBLE_WITH_ACTOR,
    HANDOVER_SEP,
    ORACLE_ALONE,
    UNREG_ALONE,
    UNREG_EPINET,
    split_replicate,
)
from orchestrator.config import CLAIM_KEYS, EquivalenceMargins

METRICS = (
    metrics.QUERYING_ACCURACY,
    metrics.QUERYING_NOT_OPTIMAL,
    metrics.TERMINAL_AVOIDANCE,
    metrics.SUCCESS_RATE,
    metrics.QUERIES_PER_EPISODE,
)
# "Queries do not hurt the regularised agent": refuted only if success falls by more than this.
NON_INFERIORITY_MARGIN = 0.01


def arm_map(arm_ids: list[str]) -> dict[int, dict[str, str]]:
    """replicate -> {name: arm id} for the arms present."""
    out: dict[int, dict[str, str]] = {}
    for arm in sorted(arm_ids):
        name, r = split_replicate(arm)
        out.setdefault(r, {})[name] = arm
    return dict(sorted(out.items()))


def with_replicate_columns(summary: pd.DataFrame) -> pd.DataFrame:
    """`summary` with each row's arm `name` and `replicate` (metrics.parquet keeps both)."""
    split = [split_replicate(a) for a in summary["arm"]]
    out = summary.copy()
    out.insert(1, "name", [s[0] for s in split])
    out.insert(2, "replicate", np.array([s[1] for s in split], dtype=np.int64))
    return out


def where_present(arms: Mapping[int, Mapping[str, str]], names: list[str]) -> dict:
    """The replicates that have every one of `names`."""
    return {r: m for r, m in arms.items() if all(n in m for n in names)}


@dataclass(frozen=True)
class Pooled:
    """The hierarchical statistics of one study: per-stat rows, and how many replicates."""

    rows: pd.DataFrame  # core.replicated.HIERARCHICAL_COLUMNS, one row per stat key

    def get(self, key: str) -> pd.Series | None:
        """The row of one stat key, or None."""
        hit = self.rows[self.rows["stat"] == key]
        return None if hit.empty else hit.iloc[0]


def pooled_statistics(
    per_ep: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    pairs: list[tuple[str, str, str]],
    n_resamples: int,
    seed: int,
    metric_names: Sequence[str] = METRICS,
) -> Pooled:
    """Pooled rates (`metric_names`) of `names` and differences `pairs`, each over the
    replicates that have all of its arms (the unregularised agent may be in replicate 0 only)."""
    frames = []
    for name in names:
        present = where_present(arms, [name])
        if present:
            stats = replicated.pooled_stats([name], metric_names)
            frames.append(
                replicated.hierarchical(per_ep, present, stats, n_resamples=n_resamples, seed=seed)
            )
    for a, b, metric in pairs:
        present = where_present(arms, [a, b])
        if present:
            stats = replicated.difference_stats([(a, b, metric)])
            frames.append(
                replicated.hierarchical(per_ep, present, stats, n_resamples=n_resamples, seed=seed)
            )
    rows = (
        pd.concat(frames, ignore_index=True)
        if frames
        else pd.DataFrame(columns=replicated.HIERARCHICAL_COLUMNS)
    )
    return Pooled(rows)


def difference_pairs(methods: list[str], names: list[str]) -> list[tuple[str, str, str]]:
    """The paired differences the report and the claims read."""
    pairs = []
    scored = [m for m in methods if m != "random"]
    if ENSEMBLE_WITH_ACTOR in names:
        scored.append(ENSEMBLE_WITH_ACTOR)
    for metric in (metrics.QUERYING_ACCURACY, metrics.TERMINAL_AVOIDANCE, metrics.SUCCESS_RATE):
        if "random" in methods:
            pairs += [(m, "random", metric) for m in scored]
        if "epinet" in methods and "ensemble" in methods:
            pairs.append(("epinet", "ensemble", metric))
        if "ensemble" in methods and ENSEMBLE_WITH_ACTOR in names:
            pairs.append((ENSEMBLE_WITH_ACTOR, "ensemble", metric))
    ranked = [*methods, *([ENSEMBLE_WITH_ACTOR] if ENSEMBLE_WITH_ACTOR in names else [])]
    pairs += [(m, AGENT_ALONE, metrics.SUCCESS_RATE) for m in ranked]
    if "epinet" in methods:
        pairs += [("epinet", m, metrics.SUCCESS_RATE) for m in ranked if m != "epinet"]
        pairs.append((UNREG_EPINET, UNREG_ALONE, metrics.SUCCESS_RATE))
    return list(dict.fromkeys(pairs))


def _diff_key(a: str, b: str, metric: str) -> str:
    return f"{a}-{b}:{metric}"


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

    def __post_init__(self) -> None:
        if self.key not in CLAIM_KEYS:
            raise ValueError(f"claim key {self.key!r} is not in config.CLAIM_KEYS")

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
                out.append(Claim(f"{label}: {la} > {lb}", (_diff_key(a, b, metric),), "greater",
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
                tuple(_diff_key("epinet", m, success) for m in rivals),
                "greater",
                "+3.20 pts over the next (random)",
                key="success_highest",
                paper_effects=tuple(gap("epinet", m, success) for m in rivals),
            )
        )
    alone = _diff_key("epinet", AGENT_ALONE, success)
    margin = metrics.format_value(success, NON_INFERIORITY_MARGIN, points=True, decimals=0)
    reg, unreg = PAPER_QUERIES_EFFECT_REGULARISED, PAPER_QUERIES_EFFECT_UNREGULARISED
    out += [
        Claim("Success: Epinet + oracle > agent alone", (alone,), "greater", pts(success, reg),
              key="success_over_alone", paper_effects=(reg,)),
        Claim(
            "Table 2: oracle queries hurt the unregularised agent",
            (_diff_key(UNREG_EPINET, UNREG_ALONE, success),),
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


def pooled_looks(
    per_ep: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    pairs: list[tuple[str, str, str]],
    n_resamples: int,
    seed: int,
    looks: Sequence[int],
    metric_names: Sequence[str] = METRICS,
) -> list[Pooled]:
    """`pooled_statistics` of the first looks[k] replicates for each k, one bootstrap per
    statistic for all looks (`core.replicated.hierarchical_looks`): the numbers each look's
    report gave, recomputed from the rows."""
    frames: list[list[pd.DataFrame]] = [[] for _ in looks]

    def add(stats: replicated.Stats, present: Mapping[int, Mapping[str, str]]) -> None:
        counts = [sum(1 for r in present if r < n) for n in looks]
        wanted = sorted({c for c in counts if c > 0})
        if not wanted:
            return
        rows = replicated.hierarchical_looks(
            per_ep, present, stats, wanted, n_resamples=n_resamples, seed=seed
        )
        by_count = dict(zip(wanted, rows, strict=True))
        for k, c in enumerate(counts):
            if c:
                frames[k].append(by_count[c])

    for name in names:
        present = where_present(arms, [name])
        if present:
            add(replicated.pooled_stats([name], metric_names), present)
    for a, b, metric in pairs:
        present = where_present(arms, [a, b])
        if present:
            add(replicated.difference_stats([(a, b, metric)]), present)
    empty = pd.DataFrame(columns=replicated.HIERARCHICAL_COLUMNS)
    return [Pooled(pd.concat(f, ignore_index=True) if f else empty) for f in frames]


def _sequential(
    found: list[_Found],
    looks: Looks,
    methods: list[str],
    paper: Mapping[str, float],
    n_resamples: int,
    equivalence: EquivalenceMargins,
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
    equivalence: EquivalenceMargins,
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


def claims(
    pooled: Pooled,
    methods: list[str],
    paper: Mapping[str, float],
    n_resamples: int,
    equivalence: EquivalenceMargins | None = None,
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
    equivalence = equivalence if equivalence is not None else EquivalenceMargins()
    found = _found(pooled, methods, paper, n_resamples, equivalence)
    tests = [f.test for f in found]
    eq_tests = [f.equivalence for f in found]
    if looks is None:  # one look: the Holm family at full alpha
        fixed = replicated.with_equivalence(replicated.decide(tests), eq_tests)
        decided = [(d, p, math.nan, math.nan) for d, p in fixed]
    else:
        decided = _sequential(found, looks, methods, paper, n_resamples, equivalence)
    records = []
    for f, (decision, p_eq, at, nominal) in zip(found, decided, strict=True):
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
            not decision.reason
            and _finite(effect, ci_low, ci_high)
            and not ci_low <= effect <= ci_high
        )
        records.append(
            {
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
        )
    frame = pd.DataFrame.from_records(records, columns=list(CLAIM_COLUMNS))
    floats = ["value", "ci_low", "ci_high", "p_value", "p_holm", "null", "paper_effect"]
    floats += ["largest_allowed", "equivalence_margin", "ci90_low", "ci90_high"]
    floats += ["p_equivalence", "p_equivalence_holm", "var_replicates", "var_shared"]
    floats += ["var_episodes", "decided_at", "nominal_level"]
    return frame.astype({**dict.fromkeys(floats, "float64"), "paper_size_refuted": bool})


DEGENERATE_MARK = "†"  # beside an interval whose replicate values are degenerate
DEGENERATE_NOTE = (
    f"{DEGENERATE_MARK}: degenerate replicate values (all equal, or every replicate at the "
    "metric's bound): the interval rests on the episodes' floor alone, and no verdict on it."
)


def ci_text(metric: str, row: pd.Series, signed: bool = False) -> str:
    """value [low, high] (`signed`: a difference, in points); "n/a" where the value is
    undefined (no queries in some replicate); marked where its replicate values are
    degenerate (`core.replicated.degenerate`)."""
    text = metrics.format_interval(
        metric, row.value, row.ci_low, row.ci_high, points=signed, signed=signed
    )
    flag = getattr(row, "degenerate", "")
    return f"{text} {DEGENERATE_MARK}" if isinstance(flag, str) and flag else text


Table = Callable[[list[str], list[list[str]]], str]


def p_text(p: float) -> str:
    """A p-value as the report prints it."""
    if not np.isfinite(p):
        return "n/a"
    return "< 1e-15" if p <= 1e-15 else f"{p:.2g}"


def p_clause(p: float) -> str:
    """ "p = 0.03" or "p < 1e-15" (in a sentence)."""
    text = p_text(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def verdict_text(verdict: str, provisional: bool, reason: str) -> str:
    """The verdict cell: bold verdict, then why it is inconclusive or provisional."""
    text = f"**{verdict}**"
    if reason:
        text += f" ({reason})"
    elif provisional:
        text += f" (provisional: fewer than {replicated.MIN_FIRM_REPLICATES} replicates)"
    return text


def rules_out(r: object) -> tuple[str, str, str]:
    """A claim's (paper's size, largest effect allowed, equivalence) cells."""
    _, _, metric = str(r.stat).partition(":")

    def pts(x: float, signed: bool = True) -> str:
        return metrics.format_value(metric, x, points=True, signed=signed, decimals=2)

    if r.reason or not np.isfinite(r.paper_effect) or not np.isfinite(r.ci_low):
        size = "n/a"
    else:
        size = "**refuted**" if r.paper_size_refuted else "within our CI"
    allowed = f"{pts(r.largest_allowed)} pts" if np.isfinite(r.largest_allowed) else "n/a"
    margin = f"±{pts(r.equivalence_margin, signed=False)} pts"
    if r.reason or not np.isfinite(r.ci90_low):
        equivalence = f"{margin}: n/a"
    else:
        interval = f"[{pts(r.ci90_low)}, {pts(r.ci90_high)}]"
        p = f"{p_text(r.p_equivalence)} ({p_text(r.p_equivalence_holm)})"
        equivalence = f"{margin}: 90% CI {interval}, p {p}"
    return size, allowed, equivalence


def claims_table(frame: pd.DataFrame, table: Table, labels: Mapping[str, str]) -> str:
    """The claims as markdown; a claim over several comparisons names the one that decided."""
    rows = []
    for r in frame.itertuples(index=False):
        pair, _, metric = r.stat.partition(":")
        a, _, b = pair.partition("-")
        shown = metrics.format_interval(
            metric,
            r.value,
            r.ci_low,
            r.ci_high,
            points=True,
            signed=True,
            decimals=2,
            suffix=" pts",
        )
        if r.n_comparisons > 1:
            shown += f" (decided by {labels.get(a, a)} - {labels.get(b, b)})"
        sequential_row = np.isfinite(r.nominal_level) or np.isfinite(r.decided_at)
        if sequential_row:  # the threshold its look's spent error sets, where it was decided
            p_cell = f"{p_text(r.p_value)} (< {p_text(r.nominal_level)})"
            at = f" (decided at {r.decided_at:.0f})" if np.isfinite(r.decided_at) else ""
        else:
            p_cell, at = f"{p_text(r.p_value)} ({p_text(r.p_holm)})", ""
        rows.append(
            [
                r.claim,
                r.paper,
                shown,
                p_cell,
                f"{r.n_replicates}{at}",
                verdict_text(r.verdict, bool(r.provisional), r.reason),
                *rules_out(r),
            ]
        )
    sequential_table = bool(
        len(frame) and (frame["nominal_level"].notna() | frame["decided_at"].notna()).any()
    )
    header = [
        "Claim of the paper",
        "Paper",
        "Ours: paired difference (95% CI)",
        "p (its look's threshold)" if sequential_table else "p (Holm over the claims)",
        "Replicates",
        "Verdict",
        "The paper's size",
        "Largest effect allowed",
        "Equivalence margin: TOST (Holm)",
    ]
    return table(header, rows)


LOOK_COLUMNS = ("claim", "key", "look", "replicates", "value", "ci_low", "ci_high", "p_value")


def look_rows(looks: Looks, methods: list[str], paper: Mapping[str, float], n: int) -> pd.DataFrame:
    """Each claim's interval at each look (`looks.parquet`): the comparison each look's
    claims row shows, as `claims` picks it at that look."""
    records = []
    for k, (pooled, reps) in enumerate(zip(looks.pooled, looks.replicates, strict=True)):
        for f in _found(pooled, methods, paper, n, EquivalenceMargins()):
            row = f.rows[f.shown]
            records.append(
                {"claim": f.claim.text, "key": f.claim.key, "look": k, "replicates": reps,
                 "value": row.value, "ci_low": row.ci_low, "ci_high": row.ci_high,
                 "p_value": float(row.p_value)}
            )  # fmt: skip
    return pd.DataFrame.from_records(records, columns=list(LOOK_COLUMNS))


def looks_table(rows: pd.DataFrame, claims_frame: pd.DataFrame, table: Table) -> str:
    """The claims' 95% intervals at each look (points), and where each was decided."""
    reps = sorted(set(rows["replicates"]))
    header = ["Claim", *[f"R = {r}" for r in reps], "Verdict"]
    body = []
    for c in claims_frame.itertuples(index=False):
        cells = []
        metric = c.stat.partition(":")[2]
        for r in reps:
            hit = rows[(rows["key"] == c.key) & (rows["replicates"] == r)]
            if hit.empty:
                cells.append("n/a")
                continue
            h = hit.iloc[0]
            cells.append(
                metrics.format_interval(
                    metric, h.value, h.ci_low, h.ci_high, points=True, signed=True, decimals=2
                )
            )
        at = f" at R = {c.decided_at:.0f}" if np.isfinite(c.decided_at) else ""
        body.append([c.claim, *cells, f"{c.verdict}{at}"])
    return table(header, body)


def pooled_table1(
    pooled: Pooled,
    names: list[str],
    labels: Mapping[str, str],
    paper: Mapping[str, float],
    table: Table,
) -> str:
    """Table 1 pooled over replicates: mean [hierarchical 95% CI] per metric and name."""
    header = ["Metric", *[labels.get(n, n) for n in names]]
    rows = []
    for metric in METRICS:
        row = [metric.replace("_", " ")]
        for n in names:
            hit = pooled.get(f"{n}:{metric}")
            text = ci_text(metric, hit) if hit is not None else "n/a"
            if f"{n}:{metric}" in paper:
                text += f" (paper {metrics.format_value(metric, paper[f'{n}:{metric}'])})"
            row.append(text)
        rows.append(row)
    return table(header, rows)


def per_replicate_table(
    summary: pd.DataFrame,
    arms: Mapping[int, Mapping[str, str]],
    names: list[str],
    metric: str,
    labels: Mapping[str, str],
    table: Table,
) -> str:
    """One row per replicate (its acting agent), one column per name: the metric's value."""
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    rows = []
    for r, m in arms.items():
        agent = by.get((m.get(AGENT_ALONE, ""), metrics.SUCCESS_RATE))
        cells = [str(r), agent.agent if agent is not None else "?"]
        for n in names:
            hit = by.get((m.get(n, ""), metric))
            cells.append(metrics.format_value(metric, hit.value) if hit is not None else "n/a")
        rows.append(cells)
    return table(["Replicate", "Acting agent", *[labels.get(n, n) for n in names]], rows)


def differences_table(
    pooled: Pooled, pairs: list[tuple[str, str, str]], labels: Mapping[str, str], table: Table
) -> str:
    """Every paired difference (points, 95% CI, p against 0), pooled over the replicates that
    have both; p < 0.05 exactly where the interval excludes 0 (not corrected: a reference
    list, not a family of claims)."""
    rows = []
    for a, b, metric in pairs:
        hit = pooled.get(_diff_key(a, b, metric))
        if hit is None:
            continue
        rows.append(
            [
                f"{labels.get(a, a)} - {labels.get(b, b)}",
                metric.replace("_", " "),
                ci_text(metric, hit, signed=True),
                p_text(hit.p_value),
                str(int(hit.n_replicates)),
                " / ".join(
                    metrics.format_value(metric, v, points=True, signed=True)
                    for v in hit.per_replicate
                ),
            ]
        )
    header = ["Difference", "Metric", "Points (95% CI)", "p", "Replicates", "Per replicate"]
    return table(header, rows)


# Table 2 of the paper: (arm name, configuration) in the paper's order.
TABLE2_ROWS = (
    (UNREG_ALONE, "Base model with no regularization"),
    (UNREG_EPINET, "Base model with no regularization + Epinet + Oracle"),
    (AGENT_ALONE, "Base model"),
    ("epinet", "Base model + Epinet + Oracle"),
)


def table2_pooled(pooled: Pooled, paper: Mapping[str, float], table: Table) -> str:
    """The paper's Table 2 over replicates: success of each configuration [95% CI], how many
    replicates (agents) it rests on, and the two paired effects of the oracle's queries."""
    success = metrics.SUCCESS_RATE
    rows = []
    for name, label in TABLE2_ROWS:
        hit = pooled.get(f"{name}:{success}")
        if hit is None:
            continue
        rows.append(
            [label, ci_text(success, hit), str(int(hit.n_replicates)),
             metrics.format_value(success, paper.get(name))]
        )  # fmt: skip
    for a, b, label in (
        (UNREG_EPINET, UNREG_ALONE, "Queries' effect, unregularised (paired)"),
        ("epinet", AGENT_ALONE, "Queries' effect, regularised (paired)"),
    ):
        hit = pooled.get(_diff_key(a, b, success))
        if hit is not None:
            gap = metrics.format_value(
                success, paper.get(a, np.nan) - paper.get(b, np.nan), points=True, signed=True
            )
            rows.append(
                [label, f"{ci_text(success, hit, signed=True)} pts, "
                 f"{p_clause(hit.p_value)}", str(int(hit.n_replicates)), f"{gap} pts"]
            )  # fmt: skip
    return table(["Configuration (Table 2)", "Success rate (95% CI)", "Replicates", "Paper"], rows)


# The metric each threshold rule chose tau by (the carry-over is measured in it).
RULE_METRIC = {
    "paper": metrics.QUERYING_ACCURACY,
    "lcb": metrics.QUERYING_ACCURACY,
    "success": metrics.SUCCESS_RATE,
    "budget": metrics.QUERIES_PER_EPISODE,
}
VALIDATION_PREFIX = "validation:"  # the name of a chosen arm's validation rows in a carry-over


def carry_over_arms(
    grid: pd.DataFrame | None, arms: Mapping[int, Mapping[str, str]]
) -> tuple[list[str], dict[int, dict[str, str]]]:
    """The tuned names chosen in every replicate (random's check arms aside) and, per
    replicate, the arm map with each name's chosen validation arm as `validation:<name>`."""
    if grid is None or "selected" not in grid:
        return [], {}
    chosen = grid[grid["selected"]]
    by_rep: dict[int, dict[str, str]] = {}
    for name_id, arm in zip(chosen["name"].astype(str), chosen["arm"].astype(str), strict=True):
        name, r = split_replicate(name_id)
        if name != "random" and r in arms and name in arms[r]:
            by_rep.setdefault(r, {})[name] = arm
    if not by_rep:
        return [], {}
    common = sorted(set.intersection(*(set(m) for m in by_rep.values())))
    out = {
        r: {**arms[r], **{f"{VALIDATION_PREFIX}{n}": by_rep[r][n] for n in common}}
        for r in sorted(by_rep)
    }
    return common, out


def carry_over_stat(names: list[str], metric: str) -> dict[str, tuple[replicated.Term, ...]]:
    """The mean over the tuned names of (validation - test) `metric` at the chosen taus."""
    w = 1.0 / len(names)
    terms = [replicated.Term(w, f"{VALIDATION_PREFIX}{n}", metric) for n in names]
    terms += [replicated.Term(-w, n, metric) for n in names]
    return {f"carry_over:{metric}": tuple(terms)}


def carry_over_table(
    grid: pd.DataFrame | None,
    summary: pd.DataFrame,
    labels: Mapping[str, str],
    table: Table,
    metric: str = metrics.QUERYING_ACCURACY,
) -> str:
    """At each chosen tau: validation against test in the rule's metric, with the query counts
    and query rates behind them."""
    if grid is None or "selected" not in grid:
        return "(no thresholds stage output)"
    by = {(r.arm, r.metric): r for r in summary.itertuples(index=False)}
    qpe = metrics.QUERIES_PER_EPISODE
    rows = []
    for r in grid[grid["selected"]].sort_values("name").itertuples(index=False):
        name, rep = split_replicate(str(r.name))
        if name == "random":
            continue
        base, _, rule = name.partition(HANDOVER_SEP)
        label = labels.get(base, base) + (f" + {rule}" if rule else "")
        test = by.get((str(r.name), metric))
        test_acc = by.get((str(r.name), metrics.QUERYING_ACCURACY))
        test_q = by.get((str(r.name), metrics.QUERIES_PER_EPISODE))
        n_val = int(getattr(r, "n_queries", -1))  # -1: a grid written without query counts
        val = float(getattr(r, metric))
        rows.append(
            [
                label,
                str(rep),
                f"{r.tau:.4g}",
                metrics.format_value(metric, val),
                metrics.format_value(metric, test.value) if test is not None else "n/a",
                f"{n_val} / {test_acc.n}" if test_acc is not None else "n/a",
                f"{metrics.format_value(qpe, r.queries_per_episode)} / "
                f"{metrics.format_value(qpe, test_q.value)}"
                if test_q is not None
                else "n/a",
            ]
        )
    header = [
        "Method",
        "Replicate",
        "tau",
        f"{metric.replace('_', ' ')}: validation",
        "test",
        "Queries val. / test",
        "Queries/episode val. / test",
    ]
    return table(header, rows)


def names_in(arms: Mapping[int, Mapping[str, str]], methods: list[str]) -> list[str]:
    """Methods (and the ensemble with its actor) present in the rows, in config order."""
    seen = {n for m in arms.values() for n in m}
    out = [m for m in methods if m in seen]
    if ENSEMBLE_WITH_ACTOR in seen:
        out.append(ENSEMBLE_WITH_ACTOR)
    return out


def reference_names(arms: Mapping[int, Mapping[str, str]]) -> list[str]:
    """The reference arms present (agent alone, oracle alone, unregularised)."""
    seen = {n for m in arms.values() for n in m}
    return [n for n in (AGENT_ALONE, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET) if n in seen]
