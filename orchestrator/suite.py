"""A suite: several studies (environments x shifts) run one after another, and one report that
opens with the paper's claims in every study's every test condition.

Each study stays a study of its own (its folder, lock, resume and report, as `hilq run` makes
it); the suite adds nothing to their rows. Its report reads each study's saved claims (its
`claims_by_condition.parquet`, or `claims.parquet` where it has no conditions), so every number
in it is one a study's own report printed, recomputable from that study's rows.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
from pydantic import Field, field_validator

from core import replicated
from core.atomic import atomic_write
from core.claims import CLAIM_COLUMNS
from orchestrator.config import StudyConfig, _Strict, short_text
from orchestrator.lock import lock_path
from orchestrator.paths import (
    CONFIG_FILE,
    DONE_FILE,
    SUITE_FILE,
    StudyError,
    StudyPaths,
    refuse_suite_folder,
)
from orchestrator.report.common import table
from orchestrator.report.sections import conditions, header
from orchestrator.report.writer import ReportWriter

MAX_STUDIES = 32  # each one is a whole study: more is a cluster's work, split into suites
FILE = conditions.FILE  # the suite's table, as a study's: one row per (study, condition, claim)
VERDICTS = replicated.VERDICTS


class SuiteConfig(_Strict):
    """A suite file: its name, where its studies go, and the study configs it runs."""

    suite: str = Field(
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        max_length=64,
        description="suite name (the folder of its report under storage)",
    )
    storage: str = Field("results", description="folder holding the studies and the suite")
    studies: list[str] = Field(
        min_length=1,
        max_length=MAX_STUDIES,
        description="study YAML files, relative to the suite file's folder, run in this order",
    )

    @field_validator("studies")
    @classmethod
    def _distinct(cls, studies: list[str]) -> list[str]:
        """A study listed twice would run once and be counted twice."""
        repeated = sorted({s for s in studies if studies.count(s) > 1})
        if repeated:
            raise ValueError(f"studies listed more than once: {repeated}")
        return studies


@dataclass(frozen=True)
class Suite:
    """A validated suite and its studies' validated configs (in the suite's order)."""

    cfg: SuiteConfig
    studies: list[StudyConfig]
    files: list[Path]  # where each study's config was read


def check_suite(cfg: SuiteConfig, studies: Sequence[StudyConfig], files: Sequence[Path]) -> Suite:
    """Refuse what would make two studies (or the suite's report) share a folder."""
    names = [s.study for s in studies]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"studies named alike (one folder each): {twice}")
    if cfg.suite in names:
        raise ValueError(f"suite {cfg.suite!r} is also a study's name: its report needs a folder")
    return Suite(cfg, list(studies), list(files))


def check_folders(suite: Suite, base: Path) -> None:
    """Refuse, before anything is run or written, a suite whose report folder `<base>/<suite>`
    is a study's, or a study of it whose folder is another suite's."""
    folder = base / suite.cfg.suite
    if (folder / CONFIG_FILE).exists() or lock_path(folder).exists():
        raise StudyError(
            f"{folder} is the folder of study {suite.cfg.suite!r}: suite {suite.cfg.suite!r} would "
            "write its report into it; give the suite (or the study) another name"
        )
    for cfg in suite.studies:
        refuse_suite_folder(base / cfg.study)


def suite_storage(suite: Suite, storage: str | None = None) -> Path:
    """The folder holding the suite's studies and report: `storage`, else the suite's own
    (each study's `storage` gives way to it)."""
    from orchestrator.study import resolve_storage

    return resolve_storage(storage or suite.cfg.storage)


def run_suite(
    suite: Suite,
    *,
    storage: str | None = None,
    address: str | None = None,
    stages: Sequence[str] | None = None,
    progress: Callable[[str], None] = print,
) -> Path:
    """Run (or resume) every study in order, then write the suite's report; returns its path."""
    from orchestrator.study import run_study

    base = suite_storage(suite, storage)
    check_folders(suite, base)
    for k, (cfg, file) in enumerate(zip(suite.studies, suite.files, strict=True), start=1):
        progress(f"suite {suite.cfg.suite}: study {k}/{len(suite.studies)}: {cfg.study} ({file})")
        run_study(cfg, storage=str(base), address=address, stages=stages, progress=progress)
    return write_suite_report(suite, base)


def _read_claims(path: Path, root: Path) -> pd.DataFrame:
    """A study report's claims table; missing or unreadable names the file and the fix."""
    import pyarrow as pa

    fix = f"`hilq report {root}` writes it again from the study's rows"
    if not path.exists():
        raise StudyError(f"{path}: missing from the study's finished report: {fix}")
    try:
        return pd.read_parquet(path)
    except (pa.ArrowException, OSError, ValueError) as err:
        why = short_text(str(err))
        raise StudyError(f"{path}: unreadable Parquet file ({why}): {fix}") from err


def study_claims(root: Path) -> tuple[StudyConfig, pd.DataFrame]:
    """A finished study's config and claims, one row per (condition, claim); refuses a study
    whose report stage is not done (its claims are what the report saved), and a report whose
    claims lack some of the study's conditions (a lost or older file)."""
    from orchestrator.report import read_study_config

    cfg = read_study_config(root)
    report = StudyPaths(root).stage("report")
    if not (report / DONE_FILE).exists():
        raise StudyError(f"study {cfg.study} in {root} has no finished report: run it first")
    if cfg.evaluation.conditions:
        frame = _read_claims(report / FILE, root)
    else:  # a study without conditions: its claims are training env's alone
        frame = _read_claims(report / "claims.parquet", root)
        frame = frame.assign(condition=conditions.TRAINING)
    missing = [c for c in ("condition", *CLAIM_COLUMNS) if c not in frame.columns]
    if missing:
        raise StudyError(f"{report}: claims lack the columns {missing} (an older report?)")
    wanted = [conditions.TRAINING, *cfg.evaluation.conditions]
    absent = [c for c in wanted if c not in set(frame["condition"])]
    if len(frame) and absent:  # a study whose methods test no claim has no rows at all
        raise StudyError(
            f"{report / FILE}: no claims of condition(s) {absent} of study {cfg.study}: "
            f"`hilq report {root}` writes them again from the study's rows"
        )
    return cfg, frame[["condition", *CLAIM_COLUMNS]]


def column_name(study: str, condition: str) -> str:
    """A (study, condition) column of the suite's table."""
    return f"{study}/{condition}"


def tally(verdicts: Sequence[str]) -> str:
    """How often a claim was supported, refuted and undecided over the columns testing it."""
    counts = {v: sum(1 for x in verdicts if x == v) for v in VERDICTS}
    return ", ".join(f"{n} {v}" for v, n in counts.items())


def suite_table(frame: pd.DataFrame, columns: list[str]) -> str:
    """Claims as rows, (study, condition) columns, and each claim's tally across them."""
    rows = []
    for claim, group in frame.groupby("claim", sort=False):
        by = {r.column: r for r in group.itertuples(index=False)}
        cells = [conditions.cell(by[c]) if c in by else "n/a" for c in columns]
        paper = str(group["paper"].iloc[0])
        rows.append([str(claim), paper, *cells, tally(list(group["verdict"]))])
    heads = ["Claim of the paper", "Paper", *[f"`{c}`" for c in columns], "Across conditions"]
    return table(heads, rows)


def env_line(cfg: StudyConfig) -> str:
    """A study as the legend names it: its training env and each test condition's env."""
    specs = {name: cfg.condition_spec(name) for name in cfg.evaluation.conditions}
    shifts = [f"`{n}`: {header.env_text(s.env_id, s.to_dict())}" for n, s in specs.items()]
    trained = header.env_text(cfg.train.env, cfg.train.env_kwargs)
    return f"trained and tested on {trained}" + (f"; shifts {'; '.join(shifts)}" if shifts else "")


def write_suite_report(suite: Suite, base: Path) -> Path:
    """`<base>/<suite>/report.md` and `claims_by_condition.parquet` from the studies' claims."""
    check_folders(suite, base)
    found = [study_claims(base / s.study) for s in suite.studies]
    frames, columns, legend = [], [], []
    for cfg, frame in found:
        order = [conditions.TRAINING, *cfg.evaluation.conditions]
        frame = frame.assign(study=cfg.study, env=cfg.train.env)
        frame["column"] = [column_name(cfg.study, c) for c in frame["condition"]]
        frames.append(frame)
        columns += [column_name(cfg.study, c) for c in order if c in set(frame["condition"])]
        reps = cfg.replicates.count
        legend.append(
            f"- `{cfg.study}`: {env_line(cfg)}; {reps} replicate{'s' * (reps != 1)}, "
            f"{cfg.evaluation.episodes} test episodes per arm and condition "
            f"(`{cfg.study}/report/report.md`)."
        )
    frame = pd.concat(frames, ignore_index=True)
    folder = base / suite.cfg.suite
    folder.mkdir(parents=True, exist_ok=True)
    # First: the folder is marked a suite's (no study may take it) before its report lands.
    resolved = {
        "suite": suite.cfg.model_dump(mode="json"),
        "studies": {s.study: str(base / s.study) for s in suite.studies},
    }
    atomic_write(folder / SUITE_FILE, json.dumps(resolved, indent=2, sort_keys=True) + "\n")
    out = ReportWriter(folder)
    saved = frame[["study", "env", "condition", *CLAIM_COLUMNS]]
    out.table(FILE, saved)
    lines = [
        f"# HILQ suite `{suite.cfg.suite}`: the paper's claims by environment and condition",
        "",
        f"{len(suite.studies)} studies, each trained on its own environment and tested there "
        "(`<study>/train`) and under each of its shifts (`<study>/<condition>`), with the taus "
        "chosen on its training env's validation episodes:",
        "",
        *legend,
        "",
        "Each cell: the paired difference in points [95% CI] and the verdict, as the study's "
        "own report prints it (Holm over the claims within each study and condition; * "
        f"provisional: fewer than {replicated.MIN_FIRM_REPLICATES} replicates). Across "
        "conditions: how many columns support, refute or leave undecided each claim; no "
        f"correction is made across studies. The numbers: `{FILE}`.",
        "",
        suite_table(frame, columns) if len(frame) else conditions.NO_CLAIMS,
        "",
    ]
    out.text("report.md", "\n".join(lines))
    return folder / "report.md"
