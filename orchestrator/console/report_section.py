"""The report's human-expert section: `hilq console` rows, recomputed like every other table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa

from core import metrics, results
from orchestrator.console.manifest import TWIN_SUFFIX, fingerprint
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.paths import StudyPaths

# Long format, as metrics.parquet: the summary's metrics (expert steps per episode among them)
# plus what the expert did.
EXPERT_METRICS = tuple(m.name for m in metrics.EXPERT_DEFS)
# A human arm's success minus its oracle twin's, on the same episodes (paired bootstrap).
PAIRED_SUCCESS = "success_minus_oracle_same_episodes"


def read_console_data(root: Path, study: str) -> tuple[pa.Table, pa.Table] | None:
    """The console's `steps` and `episodes` (validated, one study), or None if none were played.

    Raises `results.ResultsError` (naming the file) for corrupt or foreign rows.
    """
    data = StudyPaths(root).console_data
    if not (data / "steps").is_dir():
        return None
    steps = results.read_dataset(data, "steps", split="console")
    episodes = results.read_dataset(data, "episodes", split="console")
    if steps.num_rows == 0:
        return None
    foreign = sorted(set(steps.column("study").to_pylist()) - {study})
    if foreign:
        raise results.ResultsError(f"{data}: console rows of study {foreign}, not of {study!r}")
    results.check_episodes_match_steps(steps, episodes)
    return steps, episodes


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
        _paired_rows(steps, episodes, n_resamples, seed), columns=list(metrics.SUMMARY_COLUMNS)
    )
    return _long([summary, expert_rows(steps, n_resamples, seed), paired])


def with_expert_rows(
    summary: pd.DataFrame, steps: pd.DataFrame, n_resamples: int, seed: int
) -> pd.DataFrame:
    """A study's summary rows plus its arms' expert rows (the report's test-split comparison)."""
    return _long([summary, expert_rows(steps, n_resamples, seed)])


def _paired_rows(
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


def _stale_arms(root: Path, arms: list[str]) -> list[str]:
    """Human arms whose manifest names other trained artefacts than the study's current ones."""
    paths, stale = StudyPaths(root), []
    for arm in arms:
        path = paths.console_manifest(arm)
        try:
            manifest = read_json(path, MAX_RECORD_BYTES, "console manifest")
            if manifest["artefacts"] != fingerprint(paths, manifest["stages"]):
                stale.append(arm)
        except (OSError, ValueError, KeyError):  # no, or a foreign, manifest: cannot tell
            stale.append(arm)
    return stale


def human_section(
    root: Path, console: pd.DataFrame, test: pd.DataFrame, cell, labels: dict[str, str]
) -> str:
    """The markdown section: each console arm beside its method with the A* oracle (test)."""
    by = {(r.arm, r.metric): r for r in console.itertuples(index=False)}
    by_test = {(r.arm, r.metric): r for r in test.itertuples(index=False)}
    shown = [
        "querying_accuracy",
        "terminal_avoidance",
        "success_rate",
        "queries_per_episode",
        "expert_steps_per_episode",
        "agreement_with_oracle",
    ]
    header = [
        "Arm",
        "Expert",
        "Episodes",
        "Querying accuracy",
        "Terminal-state avoidance",
        "Success rate",
        "Queries/episode",
        "Expert steps/episode",
        "Agreement with A*",
        "Median answer latency",
    ]
    lines, compared, paired = [], set(), []
    arms = sorted(a for a in console.arm.unique() if not a.endswith(TWIN_SUFFIX))
    for arm in arms:
        method = str(console.loc[console.arm == arm, "method"].iloc[0])
        n_ep = int(by[(arm, "success_rate")].n_episodes)
        latency = by[(arm, metrics.MEDIAN_LATENCY_S)].value
        lines.append(
            [f"`{arm}`", "person", str(n_ep)]
            + [cell(by[(arm, m)]) if (arm, m) in by else "n/a" for m in shown]
            + [metrics.format_value(metrics.MEDIAN_LATENCY_S, latency)]
        )
        twin = arm + TWIN_SUFFIX
        if (twin, "success_rate") in by:
            lines.append(
                ["the same episodes", "A* oracle", str(int(by[(twin, "success_rate")].n_episodes))]
                + [cell(by[(twin, m)]) if (twin, m) in by else "n/a" for m in shown]
                + ["-"]
            )
        if (arm, PAIRED_SUCCESS) in by:
            r = by[(arm, PAIRED_SUCCESS)]
            diff = metrics.format_interval(
                metrics.SUCCESS_RATE,
                r.value,
                r.ci_low,
                r.ci_high,
                points=True,
                signed=True,
                suffix=" points",
            )
            paired.append(f"- `{arm}`: {diff} over {r.n} episodes")
        if (method, "success_rate") in by_test and method not in compared:
            compared.add(method)
            n_test = int(by_test[(method, "success_rate")].n_episodes)
            lines.append(
                [f"{labels.get(method, method)} (test split)", "A* oracle", str(n_test)]
                + [cell(by_test[(method, m)]) if (method, m) in by_test else "n/a" for m in shown]
                + ["-"]
            )
    table = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    table += ["| " + " | ".join(r) + " |" for r in lines]
    parts = [
        "Episodes a person played with `hilq console` (split `console`, seeds of their own): "
        "the person acted on the queried steps, the A* oracle's answer was recorded as a shadow "
        "label and never shown. Querying accuracy and terminal-state avoidance judge the agent's "
        "intended action, so they compare directly with the oracle rows (other episodes); "
        "success depends on the person's answers. Agreement: the person's action equals A*'s "
        "single pick (A* may have several optimal actions). Under each person's arm: the same "
        "episodes with A* as the expert.",
        "",
        "\n".join(table),
    ]
    if paired:
        parts += [
            "",
            "Success with the person minus success with the A* oracle on the same episodes "
            "(each console episode is replayed with A* as the expert: same seed, agent and tau; "
            "paired bootstrap 95% CI):",
            "",
            *paired,
        ]
    stale = _stale_arms(root, arms)
    if stale:
        parts += [
            "",
            f"Note: {', '.join(f'`{a}`' for a in stale)}: not played against the study's "
            "current trained artefacts (a stage was rerun since, or the arm's manifest in "
            "`console/` is missing).",
        ]
    return "\n".join(parts)
