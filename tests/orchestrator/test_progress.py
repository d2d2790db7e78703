"""What a person sees while a study runs (`orchestrator.progress`): message lines, one counter
per stage (live on a terminal, periodic elsewhere), the study's remaining time, and a log that
keeps everything else the process prints."""

from __future__ import annotations

import io
import os
import sys
import time

import pytest

from orchestrator import progress
from orchestrator.progress import Console, clock, meter


class Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def test_clock_and_amounts_read_as_a_person_writes_them():
    assert clock(5) == "0:05" and clock(65) == "1:05" and clock(3725) == "1:02:05"
    assert clock(float("nan")) == "?" and clock(-1) == "?"
    assert progress.amount(950) == "950" and progress.amount(12_500) == "12.5k"
    assert progress.amount(1_800_000) == "1.80M"


def test_a_plain_stream_gets_a_line_when_due_and_a_last_line():
    out = io.StringIO()
    console = Console(out, interval_s=3600)
    with console.meter("evaluate", 100, "episodes") as m:
        for _ in range(10):
            m.update(add=10, note="shard done")  # notes go to the log only
    lines = out.getvalue().splitlines()
    assert len(lines) == 1, lines  # nothing was due within the hour: only the last line
    assert lines[0].startswith("evaluate: 100/100 episodes in 0:0") and "episodes/s" in lines[0]
    assert "shard done" not in out.getvalue() and "\r" not in out.getvalue()

    out = io.StringIO()
    console = Console(out, interval_s=0.0)  # every update is due
    with console.meter("evaluate", 100, "episodes") as m:
        m.update(add=10)
        m.update(add=30)
    lines = out.getvalue().splitlines()
    assert lines[:2] == ["evaluate: 10/100 episodes (10%)", lines[1]]
    assert lines[1].startswith("evaluate: 40/100 episodes (40%), ") and "ETA" in lines[1]
    assert len(lines) == 3 and lines[2].startswith("evaluate: 40/100 episodes in ")


def test_a_terminal_gets_one_live_line_redrawn_in_place_and_messages_above_it():
    out = Terminal()
    console = Console(out)
    m = console.meter("train", 1000, "env steps")
    m.update(250)
    console("a message")  # clears the live line, prints, redraws
    m.update(500)
    m.close()
    text = out.getvalue()
    assert "\r\x1b[2Ktrain: 250/1000 env steps (25%)" in text
    assert "\r\x1b[2Ka message\n" in text
    assert text.endswith("train: 500/1000 env steps in 0:00\n") or "env steps/s\n" in text
    assert text.count("\n") == 2  # the message and the meter's last line: nothing else stays


def test_the_rate_ignores_work_done_before_the_first_update():
    m = progress.Meter(None, "train", 1000, "env steps")
    m.update(600)  # an earlier run's steps, seen at the first report of a resumed experiment
    assert not (m.rate() > 0)  # no speed from one point
    time.sleep(0.05)
    m.update(700)
    rate = m.rate()
    assert 100 / 1.0 < rate < 100 / 0.04  # 100 steps in about 0.05 s, not 700
    assert m.eta() == pytest.approx(300 / rate, rel=0.05)  # time moves between the calls


def test_a_plain_callable_gets_each_note_as_a_line_as_before():
    lines: list[str] = []
    with meter(lines.append, "hindsight", 20, "episodes") as m:
        m.update(10, note="hindsight: 10/20")
        m.update(20)
        m.detail("log only")
    assert lines == ["hindsight: 10/20"]
    progress.detail(lines.append, "to the callable")
    assert lines[-1] == "to the callable"


def test_the_study_time_left_is_the_eta_plus_later_stages_scaled_by_measured_speed():
    console = Console(io.StringIO())
    console.plan({"train": 100.0, "fit": 60.0, "evaluate": 40.0})
    console.stage_started("train")
    assert console.remaining() == pytest.approx(200.0)  # no rate yet: the stage's estimate
    console.stage_finished(200.0)  # twice as slow as estimated
    console.stage_started("fit")
    assert console.remaining() == pytest.approx(2 * (60 + 40))
    console.stage_finished(10.0)  # too short to say anything about the machine's speed
    console.stage_started("evaluate")
    assert console.remaining() == pytest.approx(80.0)


def test_capture_sends_everything_else_to_the_log_and_keeps_the_console_on_the_terminal(
    tmp_path,
):
    terminal = tmp_path / "terminal.txt"
    with terminal.open("w") as stream:
        console = Console(stream)
        with console.capture(tmp_path / "logs") as log:
            console("a line for the person")
            console.detail("a detail for the log")
            print("python's stdout")
            print("python's stderr", file=sys.stderr)
            sys.stdout.flush()
            sys.stderr.flush()
            os.write(1, b"fd 1 from C or a worker\n")
        print("after the block", file=sys.stderr)
    shown = terminal.read_text()
    kept = log.read_text()
    assert log.parent == tmp_path / "logs" and log.name.startswith("run-")
    assert shown.splitlines() == [f"hilq: full log in {log}", "a line for the person"]
    for text in ("a line for the person", "a detail for the log", "python's stdout"):
        assert text in kept
    assert "python's stderr" in kept and "fd 1 from C or a worker" in kept
    assert "after the block" not in kept  # stdout and stderr are back


def test_capture_logs_the_error_that_ends_the_block(tmp_path):
    console = Console(io.StringIO())
    with pytest.raises(ValueError), console.capture(tmp_path) as log:
        raise ValueError("a stage failed")
    assert "ValueError: a stage failed" in log.read_text()


def test_verbose_shows_details_and_redirects_nothing(tmp_path):
    out = io.StringIO()
    console = Console(out, verbose=True)
    with console.capture(tmp_path) as log:
        console.detail("a detail")
    assert "a detail" in out.getvalue() and "a detail" in log.read_text()
