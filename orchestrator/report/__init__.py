"""The report stage: the paper's tables and figures, and more, recomputed from the Parquet rows.

Every number in `report.md` comes from `core.metrics` applied to the study's datasets
(`evaluate/` for the test split, `thresholds/` for the validation grid), and is also saved in
`metrics.parquet`; `hilq report STUDY_DIR` regenerates the same files from the same rows. Rows
and metrics are keyed by arm id (`core.arms`): a method's test arm has the method's name.

The study's data is read once (`data.load`, every input before any write); each section of
`sections/` turns it into markdown lines and writes its own tables and figures through one
`writer.ReportWriter`, into a staging folder swapped in once complete (`writer.staged`), so a
report that fails (corrupt or foreign data: `StudyDataError`, naming the file) leaves the
previous one as it was. Adding a section: one module in `sections/` with
`render(data: StudyData, out: ReportWriter) -> list[str]`, and one line in `SECTIONS`. The
statistics the sections print are `core`'s (`core.pooled`, `core.claims`, `core.human`,
`core.ceiling`, `core.metrics`): a section formats, it does not compute.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from orchestrator.config import StudyConfig
from orchestrator.report.common import (
    METHOD_LABELS,
    PAPER_TABLE1,
    PAPER_TABLE2,
    REPLICATE_LABELS,
    cell,
)
from orchestrator.report.data import (
    CURVE_COLUMNS,
    GRID_COLUMNS,
    ShardCheck,
    StudyData,
    StudyDataError,
    check_help_shards,
    check_shards,
    compute_metrics,
    load,
    missing_shards,
    read_marker,
    read_optional_table,
    read_study_config,
    read_test_data,
    read_validation_per_episode,
)
from orchestrator.report.sections import (
    ceiling,
    claims,
    conditions,
    figures,
    header,
    human,
    payoff,
    ranking,
    replicates,
    rescue,
    table1,
    table2,
    thresholds,
)
from orchestrator.report.writer import ReportWriter, staged

# The report's sections, in the order report.md shows them.
SECTIONS: tuple[ModuleType, ...] = (
    header,
    conditions,  # nothing for a study without test conditions
    claims,
    replicates,  # the pooled tables after the claims
    payoff,
    ceiling,
    table1,
    table2,
    ranking,
    thresholds,
    rescue,
    human,
    figures,  # last: it also lists the figures the sections before it wrote
)

__all__ = [
    "CURVE_COLUMNS",
    "GRID_COLUMNS",
    "METHOD_LABELS",
    "PAPER_TABLE1",
    "PAPER_TABLE2",
    "REPLICATE_LABELS",
    "SECTIONS",
    "ReportWriter",
    "ShardCheck",
    "StudyData",
    "StudyDataError",
    "cell",
    "check_help_shards",
    "check_shards",
    "compute_metrics",
    "load",
    "missing_shards",
    "read_marker",
    "read_optional_table",
    "read_study_config",
    "read_test_data",
    "read_validation_per_episode",
    "write_report",
]


def write_report(root: Path, cfg: StudyConfig) -> Path:
    """Write `report/report.md`, `report/metrics.parquet` and the figures; returns report.md.

    Everything is written into a hidden sibling folder first, so a failure (a StudyDataError
    for corrupt or foreign data) leaves no partial `report/` and keeps the previous one.
    """
    data = load(root, cfg)
    report_md = data.paths.report_md
    with staged(report_md.parent) as out:
        lines = [line for section in SECTIONS for line in section.render(data, out)]
        out.text(report_md.name, "\n".join(lines))
    return report_md
