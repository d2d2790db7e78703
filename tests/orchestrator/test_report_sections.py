"""The report's sections: every module of `orchestrator/report/sections/` in SECTIONS once."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

from orchestrator import report
from orchestrator.report import SECTIONS
from orchestrator.report.sections import figures, header

FOLDER = Path(report.__file__).parent / "sections"


def test_every_section_module_is_listed_once_with_a_render_of_data_and_out():
    found = sorted(p.stem for p in FOLDER.glob("*.py") if p.stem != "__init__")
    listed = [m.__name__.rpartition(".")[2] for m in SECTIONS]
    assert sorted(listed) == found and len(set(listed)) == len(listed)
    for name in found:
        render = importlib.import_module(f"orchestrator.report.sections.{name}").render
        assert list(inspect.signature(render).parameters) == ["data", "out"], name


def test_the_header_comes_first_and_the_figures_last():
    # The header writes metrics.parquet first; the figures list what the sections before wrote.
    assert SECTIONS[0] is header and SECTIONS[-1] is figures
