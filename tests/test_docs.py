"""The README and docs/: the commands CI runs, links, figures' provenance, and the references
(config fields, CLI options) against the code; `python -m tests.test_docs REV` checks that every
line of REV's README survives in the README or docs/."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
RESULTS = DOCS / "results"
README_MAX_LINES = 400

# Every heading of the README before the rewrite (4612210) and the page that holds it now.
OLD_HEADINGS: dict[str, str] = {
    "HILQ": "README.md",
    "Quick start": "docs/cli.md",
    "What a person sees": "docs/results/local-fresh-clone.md",
    "What a study does": "docs/study.md",
    "The value of asking (`core/hindsight.py`, `core/ceiling.py`, `core/cost.py`, "
    "`help_value`)": "docs/study.md",
    "How the intervals and verdicts are made (`core/replicated.py`)": "docs/statistics.md",
    "Development and confirmation (`seeds.test_role`)": "docs/study.md",
    "A person as the expert: `hilq console`": "docs/console.md",
    "Configs (`tune_configs/`)": "docs/configuration.md",
    "Results": "README.md",
    "The local study from a fresh clone, at this code: `make study`": (
        "docs/results/local-fresh-clone.md"
    ),
    "The local study decided round by round: `hilq run tune_configs/local_decisive.yaml`": (
        "docs/results/local-decisive.md"
    ),
    "Verdicts that hold their confidence: simulated coverage": "docs/results/coverage.md",
    "Local scale, three replicates, confirmatory test seeds: "
    "`hilq run tune_configs/local.yaml`": "docs/results/local-confirmatory.md",
    "Local scale under shift: `hilq run tune_configs/local_shift.yaml`": (
        "docs/results/local-shift.md"
    ),
    "Local scale: LavaGap, Dynamic-Obstacles and the suite: "
    "`hilq suite tune_configs/suites/local.yaml`": "docs/results/suite-local.md",
    "Paper scale, six replicates, confirmatory test seeds: "
    "`hilq run tune_configs/paper.yaml`": "docs/results/paper.md",
    "Asking that pays off, local scale: `hilq run tune_configs/payoff.yaml`": (
        "docs/results/payoff.md"
    ),
    "Training the agent: what it takes to learn": "docs/results/training.md",
    "Training speed: the fast learner": "docs/results/training-speed.md",
    "Environments (`envs/`)": "docs/environments.md",
    "Tests under shift: `evaluation.conditions`": "docs/environments.md",
    "Suites: environments x shifts, `hilq suite`": "docs/environments.md",
    "The paper's room: `HILQ/HazardGrid-7x7-v0`": "docs/environments.md",
    "The oracles: `envs.oracle`": "docs/environments.md",
    "Benchmarks": "docs/results/benchmarks.md",
    "Adding an estimator": "docs/architecture.md",
    "Running on a cluster": "docs/cluster.md",
    "Failure and recovery": "docs/failure-and-recovery.md",
    "Layout": "docs/architecture.md",
    "Architecture: the rooms and the way data flows": "docs/architecture.md",
    "Versions": "docs/architecture.md",
}

# A commit named by its short or full hash (at least one digit, so that words are not hashes).
COMMIT = re.compile(r"\b(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b")
LINK = re.compile(r"\]\(([^)\s]+)\)")
HEADER_FACTS = ("Config", "Command", "Commit", "Machine")


def pages() -> list[Path]:
    """The README and every Markdown page under docs/."""
    return [README, *sorted(DOCS.rglob("*.md"))]


def headings(text: str) -> list[str]:
    """The text of each Markdown heading outside code fences."""
    found, fence = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
        elif not fence and (m := re.match(r"^#{1,6} (.+)$", line)):
            found.append(m.group(1).strip())
    return found


def sections(text: str) -> Iterator[tuple[str, str]]:
    """(heading, body) of each section outside code fences; the text before the first is ''."""
    title, body, fence = "", [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
        if not fence and (m := re.match(r"^#{1,6} (.+)$", line)):
            yield title, "\n".join(body)
            title, body = m.group(1).strip(), []
        else:
            body.append(line)
    yield title, "\n".join(body)


def figure_tables(body: str) -> list[str]:
    """The Markdown tables of a section that show measured figures (percentages or intervals)."""
    tables, current = [], []
    for line in [*body.splitlines(), ""]:
        if line.startswith("|"):
            current.append(line)
            continue
        if current and re.search(r"\d%|\[[-+]?\d", "\n".join(current[2:])):
            tables.append("\n".join(current))
        current = []
    return tables


def header_facts(text: str) -> dict[str, str]:
    """The `- **Fact:** value` lines a results page opens with."""
    found = re.findall(r"^- \*\*(\w+):\*\* (.+(?:\n  .+)*)$", text[:3000], flags=re.M)
    return {fact: " ".join(value.split()) for fact, value in found}


def config_rows() -> list[str]:
    """One reference row per leaf config field: `| path | default | description |`."""
    from pydantic import BaseModel

    from orchestrator.config import StudyConfig

    def walk(model: type[BaseModel], prefix: str) -> Iterator[str]:
        for name, field in model.model_fields.items():
            key = f"{prefix}{name}"
            kind = field.annotation
            if isinstance(kind, type) and issubclass(kind, BaseModel):
                yield from walk(kind, key + ".")
                continue
            default = field.get_default(call_default_factory=True)
            value = "(required)" if field.is_required() else json.dumps(default, default=str)
            what = (field.description or "").replace("|", "\\|")
            yield f"| `{key}` | `{value}` | {what} |"

    return list(walk(StudyConfig, ""))


def cli_options() -> dict[str, list[str]]:
    """Each `hilq` command and its options (positionals by name, flags by their long form)."""
    from orchestrator.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    found = {}
    for name, cmd in sub.choices.items():
        opts = [
            max(a.option_strings, key=len) if a.option_strings else a.dest
            for a in cmd._actions
            if not isinstance(a, argparse._HelpAction)
        ]
        found[name] = opts
    return found


def test_readme_is_short_and_keeps_the_two_commands():
    text = README.read_text()
    assert len(text.splitlines()) <= README_MAX_LINES, len(text.splitlines())
    assert re.search(r"^make study +# .+$", text, flags=re.M), "the quick start's `make study`"
    assert re.search(r"^make test +# .+$", text, flags=re.M), "the quick start's `make test`"


def test_every_command_ci_runs_is_in_the_readme():
    # .ci/run runs the README's test command: each command it runs must be the README's.
    commands = [
        line.strip()
        for line in (ROOT / ".ci" / "run").read_text().splitlines()
        if line.strip() and not line.lstrip().startswith(("#", "set ", "cd "))
    ]
    assert "make test" in commands
    text = README.read_text()
    missing = [c for c in commands if c not in text]
    assert not missing, missing


def test_every_relative_link_resolves():
    # docs/plugins/ is another piece's; until it lands its links are the only ones allowed dangling.
    plugins_pending = not (DOCS / "plugins").is_dir()
    broken = []
    for page in pages():
        for target in LINK.findall(page.read_text()):
            if re.match(r"^[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            if plugins_pending and path.is_relative_to(DOCS / "plugins"):
                continue
            if not path.exists():
                broken.append(f"{page.relative_to(ROOT)}: {target}")
    assert not broken, broken


def test_results_pages_name_their_config_command_commit_and_machine():
    runs = sorted(p for p in RESULTS.glob("*.md") if p.name != "README.md")
    assert len(runs) >= 10
    index = (RESULTS / "README.md").read_text()
    for page in runs:
        facts = header_facts(page.read_text())
        assert set(HEADER_FACTS) <= set(facts), (page.name, facts)
        assert COMMIT.search(facts["Commit"]), (page.name, facts["Commit"])
        assert f"({page.name})" in index, f"docs/results/README.md does not link {page.name}"


def test_every_figure_names_its_commit():
    # A table of measured figures sits in a section (or on a results page) that names a commit.
    unnamed = []
    for page in pages():
        text = page.read_text()
        page_commit = COMMIT.search(header_facts(text).get("Commit", ""))
        for title, body in sections(text):
            if figure_tables(body) and not (page_commit or COMMIT.search(title + body)):
                unnamed.append(f"{page.relative_to(ROOT)}: {title!r}")
    assert not unnamed, unnamed


def test_the_readme_results_link_the_pages_they_come_from():
    body = dict(sections(README.read_text()))["Results"]
    assert "docs/results/README.md" in body
    linked = re.findall(r"\(docs/results/([\w-]+\.md)\)", body)
    assert linked and all((RESULTS / name).exists() for name in linked)
    assert figure_tables(body) and COMMIT.search(body)


def test_every_old_heading_has_a_home():
    lost = [
        f"{title} -> {where}"
        for title, where in OLD_HEADINGS.items()
        if title not in headings((ROOT / where).read_text())
    ]
    assert not lost, lost


def test_the_config_reference_lists_every_field_with_its_default():
    text = (DOCS / "configuration.md").read_text()
    rows = config_rows()
    assert len(rows) > 100
    missing = [row for row in rows if row not in text]
    assert not missing, "docs/configuration.md lacks (or has stale) rows:\n" + "\n".join(missing)


def test_the_cli_reference_has_every_command_and_option():
    text, readme = (DOCS / "cli.md").read_text(), README.read_text()
    missing = []
    for command, options in cli_options().items():
        section = dict(sections(text)).get(f"`hilq {command}`")
        if section is None or not re.search(rf"^hilq {command}\b", readme, flags=re.M):
            missing.append(command)
            continue
        missing += [f"{command} {opt}" for opt in options if f"`{opt}`" not in section]
    assert not missing, missing


def test_a_dangling_link_and_an_unnamed_figure_are_caught(tmp_path):
    # The checks above can fail: a figure table without a commit, and a link to nowhere.
    body = "| a | b |\n|---|---|\n| x | 42.0% [40.1%, 43.9%] |\n"
    assert figure_tables(body) and not COMMIT.search(body)
    assert COMMIT.search("at commit 4612210") and not COMMIT.search("a defaced cafe")
    assert LINK.findall("see [it](nowhere.md)") == ["nowhere.md"]


def moved_lines(rev: str) -> list[str]:
    """Lines of `rev`'s README found nowhere in today's README or docs/ (heading marks, quote
    marks, `docs/` prefixes of links and surrounding blanks normalised)."""
    old = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{rev}:README.md"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout

    def norm(line: str) -> str:
        line = re.sub(r"^(?:#{1,6}|>) ", "", line.strip())
        return re.sub(r"\]\((?:\.\./)*(?:docs/)?", "](", line)

    have = {norm(line) for page in pages() for line in page.read_text().splitlines()}
    return [line for line in old.splitlines() if line.strip() and norm(line) not in have]


def main(argv: list[str]) -> int:
    """Print the old README's headings and where each went, then any line that was lost."""
    rev = argv[0] if argv else "4612210"
    for title, where in OLD_HEADINGS.items():
        print(f"{where:40s} {title}")
    lost = moved_lines(rev)
    print(f"{len(lost)} lines of {rev}'s README found nowhere now")
    for line in lost:
        print("  " + line)
    return 1 if lost else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
