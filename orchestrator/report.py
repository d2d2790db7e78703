"""The report stage: the paper's tables and figures, and more, recomputed from the Parquet rows.

Every number in `report.md` comes from `core.metrics` applied to the study's datasets
(`evaluate/` for the test split, `thresholds/` for the validation grid), and is also saved in
`metrics.parquet`; `hilq report STUDY_DIR` regenerates the same files from the same rows. Rows
and metrics are keyed by arm id (`core.arms`): a method's test arm has the method's name.

The report is written into a hidden sibling folder and swapped into place only once complete, so
a report that fails (corrupt or foreign data: `StudyDataError`, naming the file) leaves the
previous one as it was. The checks that `hilq status` runs on a study's files live here too.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa

from core import metrics, replicated, results
from core.arms import AGENT_ALONE, ENSEMBLE_WITH_ACTOR, ORACLE_ALONE, UNREG_ALONE, UNREG_EPINET
from core.atomic import atomic_write, fsync_dir
from estimators import methods
from orchestrator import report_payoff as payoff
from orchestrator import report_replicates as rr
from orchestrator.config import StudyConfig, error_lines, short_text
from orchestrator.paths import DONE_FILE, StudyError, StudyPaths

MAX_CONFIG_ERRORS = 10  # a foreign config.json fails on every field: the first few say enough
# What the report reads from the two optional tables (a foreign file lacks some).
GRID_COLUMNS = (
    "name",
    "arm",
    "tau",
    "phase",
    "selected",
    "queries_per_episode",
    "querying_accuracy",
    "success_rate",
    "terminal_avoidance",
)
CURVE_COLUMNS = ("trial", "env_steps", "success_rate", "return_mean")

# The paper's own figures (Table 1 and Table 2), printed beside ours for reference.
PAPER_TABLE1 = {
    "random": {
        "querying_accuracy": 0.6913,
        "terminal_avoidance": 0.0085,
        "success_rate": 0.725,
        "queries_per_episode": 0.27,
    },
    "ensemble": {
        "querying_accuracy": 0.8576,
        "terminal_avoidance": 0.0315,
        "success_rate": 0.7240,
        "queries_per_episode": 0.29,
    },
    "epinet": {
        "querying_accuracy": 0.9567,
        "terminal_avoidance": 0.0412,
        "success_rate": 0.7570,
        "queries_per_episode": 0.32,
    },
}
PAPER_TABLE2 = {
    AGENT_ALONE: 0.744,
    "epinet": 0.757,
    UNREG_ALONE: 0.811,
    UNREG_EPINET: 0.639,
}
METHOD_LABELS = {  # each method's label is its declaration's (`MethodSpec.label`)
    **{name: spec.title for name, spec in sorted(methods().items())},
    AGENT_ALONE: "Agent alone",
    ORACLE_ALONE: "A* oracle alone",
    UNREG_ALONE: "Unregularised agent alone",
    UNREG_EPINET: "Unregularised agent + epinet + oracle",
}
REPLICATE_LABELS = {**METHOD_LABELS, ENSEMBLE_WITH_ACTOR: "Ensemble incl. acting agent"}
TEST_ROLES = {
    "confirmatory": "a confirmatory range, on which no method, rule or config was chosen",
    "development": "a development range: methods, rules or configs may have been chosen after "
    "seeing its results, so its verdicts are exploratory",
}


class StudyDataError(StudyError):
    """A study file that is corrupt or foreign (the message names the file and the reason)."""


# ---------------------------------------------------------------------------------------------
# Reading a study's files, every problem a StudyDataError


def read_study_config(root: Path) -> StudyConfig:
    """The config saved in a study folder; a missing, corrupt or foreign one names the file."""
    from pydantic import ValidationError

    path = StudyPaths(root).config
    if not path.exists():
        raise StudyError(f"{root} is not a study folder (no {path.name})")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise StudyDataError(f"{path}: cannot be read: {err.strerror or err}") from err
    except (ValueError, RecursionError) as err:  # JSONDecodeError and UnicodeDecodeError
        why = "empty file" if not path.stat().st_size else short_text(str(err))
        raise StudyDataError(f"{path}: corrupt study config (not JSON: {why})") from err
    if not isinstance(data, dict):
        raise StudyDataError(f"{path}: corrupt study config (not a JSON object)")
    try:
        return StudyConfig.model_validate(data)
    except ValidationError as err:
        lines = [f"{path}: not a valid study config:", *error_lines(err, "  ", MAX_CONFIG_ERRORS)]
        raise StudyDataError("\n".join(lines)) from err


def read_marker(path: Path) -> dict[str, Any]:
    """A stage's `_DONE` marker; an unreadable one is "corrupt marker: <path> (<why>)"."""
    try:
        text = path.read_text(encoding="utf-8")
        info = json.loads(text)
    except OSError as err:
        raise StudyDataError(f"corrupt marker: {path} ({err.strerror or err})") from err
    except (ValueError, RecursionError) as err:  # JSONDecodeError and UnicodeDecodeError
        why = "empty file" if not path.stat().st_size else f"not JSON: {short_text(str(err))}"
        raise StudyDataError(f"corrupt marker: {path} ({why})") from err
    if not isinstance(info, dict):
        raise StudyDataError(f"corrupt marker: {path} (not a JSON object)")
    return info


@dataclass
class ShardCheck:
    """Every entry of one folder's `steps`/`episodes` datasets, each checked on its own."""

    found: dict[str, int] = field(default_factory=dict)  # kind -> entries seen
    bad: list[str] = field(default_factory=list)  # one message per bad entry, naming it

    @property
    def total(self) -> int:
        """How many entries were checked."""
        return sum(self.found.values())


def _visible(folder: Path) -> list[Path]:
    # As core.results: hidden entries are in-flight or abandoned temporary files, never shards.
    return sorted(p for p in folder.iterdir() if not p.name.startswith("."))


def _partition_entries(base: Path, bad: list[str]) -> list[Path]:
    """The candidate shard files under `<base>/arm=*/split=*/`; stray entries go to `bad`."""
    files: list[Path] = []
    for a_dir in _visible(base):
        if not (a_dir.is_dir() and a_dir.name.startswith("arm=")):
            bad.append(f"{a_dir}: not an 'arm=...' partition folder")
            continue
        for s_dir in _visible(a_dir):
            split = s_dir.name.removeprefix("split=")
            if not (s_dir.is_dir() and s_dir.name.startswith("split=")):
                bad.append(f"{s_dir}: not a 'split=...' partition folder")
            elif split not in results.SPLITS:
                bad.append(f"{s_dir}: split {split!r} not in {results.SPLITS}")
            else:
                files += _visible(s_dir)
    return files


def check_shards(data: Path) -> ShardCheck:
    """Validate every shard of the datasets under `data` with `core.results.read_shard`.

    Unlike `read_dataset`, which stops at the first problem, this goes on and lists them all.
    """
    check = ShardCheck()
    for kind in results.KINDS:
        base = data / kind
        if not base.exists():
            continue
        if not base.is_dir():
            check.found[kind] = 1
            check.bad.append(f"{base}: not a folder")
            continue
        bad: list[str] = []  # stray folders first, then the shards that fail
        try:
            files = _partition_entries(base, bad)
        except OSError as err:
            files, bad = [], [*bad, f"{base}: cannot be listed: {err.strerror or err}"]
        check.found[kind] = len(bad) + len(files)
        for f in files:
            if not (f.is_file() and f.suffix == ".parquet"):
                bad.append(f"{f}: not a .parquet shard file")
                continue
            try:
                results.read_shard(f, kind)
            except (results.ResultsError, pa.ArrowException, OSError) as err:
                # read_shard's messages name the file; a bare OSError may not.
                bad.append(str(err) if str(f) in str(err) else f"{f}: {err}")
        check.bad += bad
    return check


def cell(row: pd.Series) -> str:
    """Value with its 95% CI (the value alone without one)."""
    if math.isnan(row.ci_low):
        return metrics.format_value(row.metric, row.value)
    return metrics.format_interval(row.metric, row.value, row.ci_low, row.ci_high)


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def read_test_data(root: Path, cfg: StudyConfig) -> tuple[pa.Table, pa.Table]:
    """The test `steps` and `episodes` of a finished evaluation, each shard validated, read once
    (the tables and figures all use these rows); any problem names the file."""
    paths = StudyPaths(root)
    marker = paths.stage("evaluate") / DONE_FILE
    if not marker.exists():
        # Its datasets may be partial: a report of them would look complete and not be.
        raise StudyDataError(
            f"{root}: the evaluate stage is not done (no {marker}): `hilq run` finishes it"
        )
    read_marker(marker)
    data = paths.test_data
    try:
        steps = results.read_dataset(data, "steps", split="test")
        episodes = results.read_dataset(data, "episodes", split="test")
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    if steps.num_rows == 0:
        raise StudyDataError(f"{data}: no test episodes in the steps dataset")
    for kind, table in (("steps", steps), ("episodes", episodes)):
        foreign = sorted(set(table.column("study").to_pylist()) - {cfg.study})
        if foreign:
            raise StudyDataError(_foreign_study_shard(data, kind, cfg.study, foreign))
    try:
        results.check_episodes_match_steps(steps, episodes)
    except results.ResultsError as err:
        raise StudyDataError(f"{data}: the steps and episodes datasets disagree: {err}") from err
    return steps, episodes


def _foreign_study_shard(data: Path, kind: str, study: str, foreign: list[str]) -> str:
    """The message for rows of another study: names the first shard that holds them."""
    for path in results.list_shards(data, kind, split="test"):
        studies = set(results.read_shard(path, kind).column("study").to_pylist())
        if studies - {study}:
            return f"{path}: rows of study {sorted(studies - {study})}, not of {study!r}"
    return f"{data / kind}: rows of study {foreign}, not of {study!r}"


def read_optional_table(path: Path, columns: tuple[str, ...]) -> pd.DataFrame | None:
    """A stage's optional Parquet table (None when absent); unreadable or foreign names it."""
    if not path.exists():
        return None
    try:
        frame = pd.read_parquet(path)
    except (pa.ArrowException, OSError, ValueError) as err:
        raise StudyDataError(f"{path}: unreadable Parquet file: {short_text(str(err))}") from err
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise StudyDataError(f"{path}: foreign file (missing column(s) {missing})")
    return frame


def compute_metrics(steps: pd.DataFrame, episodes: pd.DataFrame, cfg: StudyConfig) -> pd.DataFrame:
    """The test-split summary of every arm (one row per arm and metric), from the rows."""
    return metrics.summary_table(
        steps, episodes, n_resamples=cfg.report.bootstrap, seed=cfg.report.seed
    )


def _by_arm(summary: pd.DataFrame) -> dict[tuple[str, str], Any]:
    """Summary rows by (arm id, metric)."""
    return {(r.arm, r.metric): r for r in summary.itertuples(index=False)}


def table1(summary: pd.DataFrame, methods: list[str]) -> str:
    """The paper's Table 1: four metrics per method, with 95% CIs and the paper's figures."""
    by = _by_arm(summary)
    header = ["Metric", *[METHOD_LABELS.get(m, m) for m in methods]]
    rows = []
    for metric in rr.METRICS:
        row = [metrics.metric_def(metric).label]
        for m in methods:
            text = cell(by[(m, metric)]) if (m, metric) in by else "n/a"
            paper = PAPER_TABLE1.get(m, {}).get(metric)
            if paper is not None:
                text += f" (paper {metrics.format_value(metric, paper)})"
            row.append(text)
        rows.append(row)
    return _table(header, rows)


def reference_rows(summary: pd.DataFrame, ceiling: float) -> str:
    """Success of the agent alone, the oracle alone and the exact ceiling."""
    by = _by_arm(summary)
    rows = []
    for arm in (AGENT_ALONE, ORACLE_ALONE):
        if (arm, "success_rate") in by:
            rows.append([METHOD_LABELS[arm], cell(by[(arm, "success_rate")])])
    ceiling_text = metrics.format_value(metrics.SUCCESS_RATE, ceiling)
    rows.append(["Exact ceiling (value iteration, expected over all starts)", ceiling_text])
    return _table(["Reference", "Success rate"], rows)


def table2(summary: pd.DataFrame) -> str:
    """The paper's Table 2: base and base + epinet + oracle, regularised and unregularised."""
    by = _by_arm(summary)
    rows = []
    for arm, label in (
        (UNREG_ALONE, "Base model with no regularization"),
        (UNREG_EPINET, "Base model with no regularization + Epinet + Oracle"),
        (AGENT_ALONE, "Base model"),
        ("epinet", "Base model + Epinet + Oracle"),
    ):
        if (arm, "success_rate") in by:
            paper = metrics.format_value(metrics.SUCCESS_RATE, PAPER_TABLE2[arm])
            rows.append([label, cell(by[(arm, "success_rate")]), paper])
    return _table(["Configuration", "Success rate (95% CI)", "Paper"], rows)


def ranking_table(summary: pd.DataFrame, methods: list[str]) -> str:
    """Threshold-free quality of each score: AUROC / AUPRC for two labels."""
    by = _by_arm(summary)
    names = (
        metrics.AUROC_NOT_OPTIMAL,
        metrics.AUPRC_NOT_OPTIMAL,
        metrics.AUROC_WOULD_TERMINATE,
        metrics.AUPRC_WOULD_TERMINATE,
    )
    rows = [
        [METHOD_LABELS.get(m, m), *[cell(by[(m, n)]) if (m, n) in by else "n/a" for n in names]]
        for m in methods
    ]
    return _table(["Method", *[metrics.metric_def(n).label for n in names]], rows)


def thresholds_table(grid: pd.DataFrame | None) -> str:
    """The chosen tau of each method with its validation query rate and accuracy."""
    if grid is None:
        return "(no thresholds stage output)"
    chosen = grid[grid["selected"]]
    rows = [
        [
            METHOD_LABELS.get(r.name, r.name),
            f"{r.tau:.4g}",
            r.arm,
            metrics.format_value(metrics.QUERIES_PER_EPISODE, r.queries_per_episode),
            metrics.format_value(metrics.QUERYING_ACCURACY, r.querying_accuracy),
            r.phase,
        ]
        for r in chosen.sort_values("name").itertuples(index=False)
    ]
    header = ["Method", "tau", "Validation arm", "Queries/episode (val.)", "Accuracy (val.)"]
    return _table([*header, "from"], rows)


def rescue_table(episodes: pd.DataFrame, methods: list[str]) -> str:
    """Beyond the paper: of the episodes where a query avoided a terminal action, how many won?"""
    rows = []
    for m in methods:
        e = episodes[episodes["arm"] == m]
        saved = e[e["terminal_avoided"]]
        won = saved["success"].mean() if len(saved) else None  # "n/a": none avoided
        share = metrics.format_value(metrics.SUCCESS_RATE, won)
        causes = saved["termination"].value_counts().to_dict()
        rows.append([METHOD_LABELS.get(m, m), str(len(saved)), share, str(causes or "-")])
    return _table(
        ["Method", "Episodes with an avoided terminal action", "...then won", "Ends"], rows
    )


def _save(fig: Any, path: Path) -> None:
    """Publish one figure as PNG, like every other file of the report."""
    import matplotlib.pyplot as plt

    try:
        atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=110))
    finally:
        plt.close(fig)  # pyplot keeps every open figure alive, a failed one too


def write_figures(
    out: Path,
    steps: pd.DataFrame,
    grid: pd.DataFrame | None,
    curves: pd.DataFrame | None,
    methods: list[str],
) -> list[str]:
    """Uncertainty histograms, success/avoidance vs query rate, learning curves (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    if methods:  # a study whose test rows hold no method arm (only references) has no scores
        fig, axes = plt.subplots(1, len(methods), figsize=(4 * len(methods), 3.2), squeeze=False)
        for ax, m in zip(axes[0], methods, strict=True):
            s = steps.loc[steps["arm"] == m, "score"].to_numpy()
            s = s[np.isfinite(s)]
            ax.hist(s, bins=10, color="tab:blue")
            ax.set_title(f"{METHOD_LABELS.get(m, m)} (n={len(s)})")
            ax.set_xlabel("uncertainty score")
        axes[0][0].set_ylabel("steps")
        fig.tight_layout()
        _save(fig, out / "uncertainty_histograms.png")
        made.append("uncertainty_histograms.png")

    if grid is not None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for m, g in grid[grid["phase"].isin(["grid", "refine"])].groupby("name"):
            g = g.sort_values("queries_per_episode")
            label = METHOD_LABELS.get(str(m), str(m))
            axes[0].plot(g["queries_per_episode"], g["success_rate"], "o-", label=label)
            axes[1].plot(g["queries_per_episode"], g["terminal_avoidance"], "o-", label=label)
        for ax, name in zip(axes, ("success rate", "terminal-state avoidance"), strict=True):
            ax.set_xlabel("queries per episode (validation)")
            ax.set_ylabel(name)
            ax.set_xscale("symlog", linthresh=0.1)
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        _save(fig, out / "tau_sweep.png")
        made.append("tau_sweep.png")

    if curves is not None:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        for trial, c in curves.groupby("trial"):
            axes[0].plot(c["env_steps"], c["success_rate"], label=str(trial))
            axes[1].plot(c["env_steps"], c["return_mean"], label=str(trial))
        axes[0].set_ylabel("training success rate (sampled, regularised env)")
        axes[1].set_ylabel("episode return (shaped)")
        for ax in axes:
            ax.set_xlabel("env steps")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        _save(fig, out / "learning_curves.png")
        made.append("learning_curves.png")
    return made


def _sibling(folder: Path, what: str) -> Path:
    """A hidden name beside `folder`, unique per process and call (as `atomic_write`'s)."""
    return folder.with_name(f".{folder.name}.{os.getpid()}.{uuid.uuid4().hex}.{what}")


def _swap_in(new: Path, final: Path) -> None:
    """Put the complete folder `new` at `final`: the old one aside, the new one in, old removed."""
    # POSIX has no atomic exchange of two folders (renameat2 is Linux-only, and not on NFS):
    # between the two renames `final` is missing for an instant, but never half-written.
    old = None
    if final.exists() or final.is_symlink():
        old = _sibling(final, "old")
        final.rename(old)
    try:
        new.rename(final)
    except BaseException:
        if old is not None:
            old.rename(final)  # the previous report back in place
        raise
    fsync_dir(final.parent)
    if old is not None:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()


def write_report(root: Path, cfg: StudyConfig) -> Path:
    """Write `report/report.md`, `report/metrics.parquet` and the figures; returns report.md.

    Everything is written into a hidden sibling folder first, so a failure (a StudyDataError
    for corrupt or foreign data) leaves no partial `report/` and keeps the previous one.
    """
    paths = StudyPaths(root)
    final = paths.report_md.parent
    staging = _sibling(final, "tmp")
    staging.mkdir(parents=True)
    try:
        _write_report_into(staging, root, cfg)
        marker = final / DONE_FILE
        if marker.is_file():
            try:
                read_marker(marker)
            except StudyDataError:
                pass  # a corrupt marker says nothing: not carried over (status says so)
            else:
                # The report stage stays done: `hilq report` regenerates its outputs only.
                atomic_write(staging / DONE_FILE, marker.read_bytes())
        _swap_in(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return paths.report_md


def _human_expert_part(
    root: Path, cfg: StudyConfig, steps: pd.DataFrame, summary: pd.DataFrame, out: Path
) -> list[str]:
    """The human-expert section and `console_metrics.parquet`, if `hilq console` was used."""
    from orchestrator.console import report_section as rs

    try:
        console = rs.read_console_data(root, cfg.study)
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    if console is None:
        return []
    c_steps, c_episodes = console[0].to_pandas(), console[1].to_pandas()
    n, seed = cfg.report.bootstrap, cfg.report.seed
    human = rs.console_metrics(c_steps, c_episodes, n, seed)
    atomic_write(out / "console_metrics.parquet", lambda f: human.to_parquet(f, index=False))
    # The same methods' test arms: their summary rows as computed, plus what their expert did.
    methods = set(c_steps.method)
    oracle = rs.with_expert_rows(
        summary[summary.arm.isin(methods)], steps[steps.arm.isin(methods)], n, seed
    )
    return [
        "## A person as the expert (`hilq console`)",
        "",
        rs.human_section(root, human, oracle, cell, METHOD_LABELS),
        "",
    ]


def read_validation_per_episode(root: Path, arm_ids: list[str]) -> pd.DataFrame:
    """Per-episode sums of those chosen validation arms that have rows (`thresholds/`), episode
    ids negated (-1 - id); a corrupt shard names the file."""
    data = StudyPaths(root).validation_data
    try:
        steps = results.read_dataset(data, "steps", arm=arm_ids, split="validation")
        episodes = results.read_dataset(data, "episodes", arm=arm_ids, split="validation")
    except results.ResultsError as err:
        raise StudyDataError(str(err)) from err
    out = replicated.per_episode(steps.to_pandas(), episodes.to_pandas())
    # Episode ids count from 0 within each split: key validation episodes apart from the test
    # ones (-1, -2, ...), so that a statistic over both resamples the two splits independently.
    return out.assign(episode_id=-1 - out["episode_id"])


def _replicates_part(
    out: Path,
    root: Path,
    cfg: StudyConfig,
    summary: pd.DataFrame,
    grid: pd.DataFrame | None,
    arms: dict[int, dict[str, str]],
    per_ep: pd.DataFrame,
) -> list[str]:
    """The claims table, Table 1 and Table 2 pooled over replicates, per-replicate rows,
    paired differences and threshold carry-over (`arms`: `rr.arm_map`; `per_ep`:
    `replicated.per_episode`); `pooled.parquet` and `claims.parquet` hold their numbers."""
    names = rr.names_in(arms, cfg.methods)
    pairs = rr.difference_pairs([m for m in cfg.methods if m in names], names)
    n, seed = cfg.report.bootstrap, cfg.report.seed
    pooled = rr.pooled_statistics(per_ep, arms, [*names, *rr.reference_names(arms)], pairs, n, seed)
    paper = {f"{m}:{k}": v for m, row in PAPER_TABLE1.items() for k, v in row.items()}
    claims = rr.claims(pooled, names, paper, n)
    metric = rr.RULE_METRIC[cfg.thresholds.rule]
    carried, carry_arms = rr.carry_over_arms(grid, arms)
    carry, lacking = None, []
    if carried:
        chosen = sorted({a for m in carry_arms.values() for k, a in m.items()
                         if k.startswith(rr.VALIDATION_PREFIX)})  # fmt: skip
        validation = read_validation_per_episode(root, chosen)
        lacking = sorted(set(chosen) - set(validation["arm"]))
    if carried and not lacking:
        both = pd.concat([per_ep, validation], ignore_index=True)
        stat = rr.carry_over_stat(carried, metric)
        carry = replicated.hierarchical(both, carry_arms, stat, n_resamples=n, seed=seed).iloc[0]
    saved = pooled.rows if carry is None else pd.concat([pooled.rows, carry.to_frame().T])
    atomic_write(out / "pooled.parquet", lambda f: saved.to_parquet(f, index=False))
    atomic_write(out / "claims.parquet", lambda f: claims.to_parquet(f, index=False))
    labels = REPLICATE_LABELS
    reps = ", ".join(f"{r}: `{summary_agent(summary, m)}`" for r, m in arms.items())
    if lacking:
        carry_text = f"No carry-over: the chosen arms {lacking} have no validation rows."
    elif carry is None:
        carry_text = "(no thresholds stage output)"
    else:
        percent = metrics.metric_def(metric).unit == metrics.PERCENT  # a difference in points
        carry_text = (
            f"Mean (validation - test) {metric.replace('_', ' ')} over the "
            f"{len(carried)} tuned arms of each replicate ({', '.join(carried)}), the metric "
            f"rule `{cfg.thresholds.rule}` chose tau by: "
            f"{rr.ci_text(metric, carry, signed=percent)}"
            f"{' points' if percent else ''} (95% CI, "
            f"{rr.p_clause(carry.p_value)}; the validation and test episodes resampled apart). "
            "Positive: validation promised more than the test gave (the winner's curse of "
            "picking the best tau on the validation episodes)."
        )
    return [
        "## The paper's claims",
        "",
        f"{len(arms)} replicate(s) (acting agent {reps}; `{cfg.replicates.mode}`). Each claim "
        "is a paired difference on the same test episodes within a replicate, averaged over "
        "the replicates. Its 95% CI adds two parts in quadrature: the spread of the replicate "
        "values (Student's t, R - 1 degrees of freedom) and the part of the episode error all "
        "replicates share (they ran the same test seeds: the covariance of two replicates' "
        f"values under a bootstrap that resamples the episodes once for all of them; {n} "
        "resamples; normal quantile). p is the claim's two-sided p on that interval (p < 0.05 "
        'exactly when the CI excludes the null); a claim over several comparisons ("the '
        'highest") is supported only if each comparison is, and refuted if one is refuted '
        "after Holm's correction over them. The table is one family: a verdict is supported / "
        "refuted when its Holm-adjusted p (in brackets) is below 0.05 on / against the claim's "
        "side, else inconclusive; a claim resting on one replicate, or undefined in some "
        "replicate, is inconclusive, and one on fewer than "
        f"{replicated.MIN_FIRM_REPLICATES} replicates is provisional. Numbers in "
        "`claims.parquet`, `pooled.parquet`.",
        "",
        rr.claims_table(claims, _table, labels),
        "",
        "## Table 1 over replicates (test split)",
        "",
        "Mean over replicates of each replicate's figure [95% CI, as above].",
        "",
        rr.pooled_table1(pooled, [*names, *rr.reference_names(arms)], labels, paper, _table),
        "",
        "Querying accuracy per replicate:",
        "",
        rr.per_replicate_table(
            summary, arms, [*names, AGENT_ALONE], metrics.QUERYING_ACCURACY, labels, _table
        ),
        "",
        "Success rate per replicate:",
        "",
        rr.per_replicate_table(
            summary, arms, [*names, AGENT_ALONE], metrics.SUCCESS_RATE, labels, _table
        ),
        "",
        "## Table 2 over replicates (test split)",
        "",
        "Each replicate's unregularised agent is its own training run (`train.unregularized`).",
        "",
        rr.table2_pooled(pooled, PAPER_TABLE2, _table),
        "",
        "## Paired differences (test split, points)",
        "",
        rr.differences_table(pooled, pairs, labels, _table),
        "",
        "## Do the chosen thresholds carry over?",
        "",
        f"Rule `{cfg.thresholds.rule}`, {cfg.thresholds.episodes} validation episodes per tau. "
        + carry_text,
        "",
        rr.carry_over_table(grid, summary, labels, _table, metric),
        "",
    ]


def summary_agent(summary: pd.DataFrame, arms: dict[str, str]) -> str:
    """The acting agent of one replicate's arms (its agent-alone arm's `agent`)."""
    hit = summary[summary["arm"] == arms.get(AGENT_ALONE, "")]
    return str(hit["agent"].iloc[0]) if len(hit) else "?"


def _payoff_part(
    out: Path,
    cfg: StudyConfig,
    summary: pd.DataFrame,
    grid: pd.DataFrame | None,
    arms: dict[int, dict[str, str]],
    per_ep: pd.DataFrame,
) -> tuple[list[str], list[str]]:
    """The "does asking pay off?" section and its figure (`report_payoff`); `payoff.parquet`
    holds its numbers."""
    names = payoff.payoff_names(arms, cfg.methods)
    if not names:
        return [], []
    n, seed = cfg.report.bootstrap, cfg.report.seed
    pooled = rr.pooled_statistics(
        per_ep, arms, names, payoff.payoff_pairs(names), n, seed, payoff.PAYOFF_METRICS
    )
    atomic_write(out / "payoff.parquet", lambda f: pooled.rows.to_parquet(f, index=False))
    labels = REPLICATE_LABELS
    band = cfg.thresholds.query_band
    figure = payoff.payoff_figure(out, grid, labels, _save, band)
    rules = "; ".join(f"`{k}`: {v.label()}" for k, v in cfg.evaluation.handovers.items()) or "none"
    lines = [
        "## Does asking pay off? Every method under every hand-over rule",
        "",
        f"Default hand-over: {cfg.evaluation.loop().handover_rule().label()}; more rules: "
        f"{rules}. Pooled over replicates [95% CI, as for the claims]. A switch is a query "
        "(the expert takes control); expert steps are the steps it acts (the burden). The "
        "success difference is paired on the same test episodes; p is its two-sided p on the "
        "same interval (below 0.05 exactly when the CI excludes 0), Holm-adjusted over the "
        "rows in brackets; episodes won / lost count the episodes one of the two won and the "
        "other lost, summed over replicates (a description: replicates share episodes and "
        "sampling seeds, so those pairs are not independent). "
        "*: the score reads the agent's intended action, so it can learn the oracle's "
        "tie-breaking: read the tie-aware column for it. Numbers in `payoff.parquet`.",
        "",
        payoff.payoff_table(pooled, per_ep, arms, names, labels, _table),
        "",
        f"Against the goals ({payoff.band_text(band)} switches per episode, tie-aware accuracy "
        ">= 90%, terminal-state avoidance above the paper's 4.12%, success +5 points over the "
        "agent alone):",
        "",
        *payoff.goal_lines(pooled, names, band),
        "",
    ]
    return lines, [figure] if figure else []


def _write_report_into(out: Path, root: Path, cfg: StudyConfig) -> None:
    """Every file of the report, into the folder `out`; every input is read before any write."""
    from envs.oracle import exact_success_rate

    paths = StudyPaths(root)
    steps_table, episodes_table = read_test_data(root, cfg)
    grid = read_optional_table(paths.threshold_grid, GRID_COLUMNS)
    curves = read_optional_table(paths.learning_curves, CURVE_COLUMNS)
    steps, episodes = steps_table.to_pandas(), episodes_table.to_pandas()
    summary = compute_metrics(steps, episodes, cfg)
    saved = rr.with_replicate_columns(summary)
    atomic_write(out / paths.metrics.name, lambda f: saved.to_parquet(f, index=False))
    present = set(summary["arm"])
    methods = [m for m in cfg.methods if m in present]
    arms = rr.arm_map(sorted(present))
    per_ep = replicated.per_episode(steps, episodes)  # shared by the two pooled parts
    replicate_part = _replicates_part(out, root, cfg, summary, grid, arms, per_ep)
    payoff_part, payoff_figures = _payoff_part(out, cfg, summary, grid, arms, per_ep)
    figures = write_figures(out, steps, grid, curves, methods) + payoff_figures
    rescued = [n for n in payoff.payoff_names(arms, cfg.methods) if n in present]
    human = _human_expert_part(root, cfg, steps, summary, out)
    ceiling = exact_success_rate(**cfg.train.env_kwargs)
    n_test = int(summary.loc[summary.metric == "success_rate", "n_episodes"].max())
    first = "; replicate 0, the base agent" if cfg.replicates.count > 1 else ""
    handover = cfg.evaluation.loop().handover_rule().label()
    parts: list[str] = [
        f"# HILQ study `{cfg.study}`",
        "",
        f"{n_test} test episodes per method (seeds [{cfg.seeds.test}, "
        f"{cfg.seeds.test + cfg.evaluation.episodes}): {TEST_ROLES[cfg.seeds.test_role]}), expert: "
        f"`{cfg.evaluation.oracle}`, handover: {handover}, GRU "
        f"reset on handover: {cfg.evaluation.handover_reset}. Brackets: bootstrap 95% CIs over "
        f"episodes ({cfg.report.bootstrap} resamples). Every number is recomputed from the "
        "`evaluate/` Parquet rows by `core.metrics` (also in `metrics.parquet`).",
        "",
        *replicate_part,
        *payoff_part,
        f"## Table 1: uncertainty-aware querying (test split{first})",
        "",
        table1(summary, methods),
        "",
        reference_rows(summary, ceiling),
        "",
        "## Table 2: regularisation and oracle queries",
        "",
        table2(summary),
        "",
        "## Threshold-free ranking quality of the scores",
        "",
        "Over all test steps, queried or not (shadow labels: the oracle's optimal set and "
        "`would_terminate` of the intended action).",
        "",
        ranking_table(summary, methods),
        "",
        "## Chosen thresholds (validation split)",
        "",
        f"Rule: `{cfg.thresholds.rule}`.",
        "",
        thresholds_table(grid),
        "",
        "## Beyond the paper: do rescues save the episode?",
        "",
        "Replicate 0, each method under each hand-over rule.",
        "",
        rescue_table(episodes, rescued or methods),
        "",
        *human,
        "## Figures",
        "",
        *[f"![{name}]({name})" for name in figures],
        "",
    ]
    atomic_write(out / paths.report_md.name, "\n".join(parts))
