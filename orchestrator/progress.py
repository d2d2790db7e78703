"""What a person sees while a study runs: a quiet terminal with one progress line per stage.

`Console` is the `progress` callable a CLI run hands to `run_study`: message lines go to the
terminal and to the run's log; `Console.meter(stage, total, unit)` is a stage's counter
(done/total, rate, ETA, and the study's expected remaining time). On a terminal the counter is
one live line, redrawn in place; on anything else (CI, a pipe, a file) it prints a plain line
at most every `interval_s` seconds and when it ends. While `Console.capture(folder)` is on,
everything else the process and its Ray workers print (Ray, Tune's status tables, RLlib's
warnings) goes to `<folder>/run-<time>.log` instead of the terminal, unless `verbose`.

A stage's runner asks `meter(progress, ...)` for its counter: with a plain callable (`print`,
a test's list) it gets one that forwards each update's note as a line, as before.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

# Rough seconds per unit of each stage's work on 2 cores (this project's local studies on a
# 2-core AMD EPYC), for the study's remaining time before a stage has measured its own rate;
# each finished stage rescales the later ones by how far off its own estimate was.
SECONDS_PER_UNIT: dict[str, float] = {
    "train": 1 / 400,  # per env step, all trials together
    "fit": 15.0,  # per fitted file
    "thresholds": 0.004,  # per validation (arm, episode)
    "evaluate": 0.004,  # per test (arm, episode)
    "hindsight": 0.5,  # per test episode replayed from every step
    "report": 40.0,  # per report
}


# A stage shorter than this (estimated or measured) is mostly start-up: it rescales nothing.
MIN_SCALE_S = 30.0


def clock(seconds: float) -> str:
    """`seconds` as m:ss or h:mm:ss ("?" when unknown)."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = round(seconds)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def amount(x: float) -> str:
    """A count, short: 950, 12.5k, 1.80M."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:.2f}M"
    if abs(x) >= 1e4:
        return f"{x / 1e3:.1f}k"
    return f"{x:.0f}" if float(x).is_integer() else f"{x:.1f}"


class Meter:
    """One stage's counter: how much of `total` is done, how fast, and when it will end."""

    def __init__(
        self, console: Console | None, stage: str, total: float, unit: str, done: float = 0.0
    ):
        self.console, self.stage, self.total, self.unit = console, stage, float(total), unit
        self.done = self.start = float(done)
        self.t0 = time.monotonic()
        self._first: tuple[float, float] | None = None  # (time, done) after the first update
        self._printed = self.t0  # when a plain line was last printed
        self.closed = False

    def rate(self) -> float:
        """Units per second since the first update: what came before it (start-up, and work
        an earlier run did that this one resumes) does not count as speed."""
        if self._first is None:
            return math.nan
        t, d = self._first
        elapsed = time.monotonic() - t
        if elapsed <= 0 or self.done <= d:
            return math.nan
        return (self.done - d) / elapsed

    def mean_rate(self) -> float:
        """Units per second over the meter's life (NaN if none was done)."""
        elapsed = time.monotonic() - self.t0
        return (
            (self.done - self.start) / elapsed
            if elapsed > 0 and self.done > self.start
            else math.nan
        )

    def eta(self) -> float:
        """Seconds left at the current rate (NaN before a rate is known)."""
        r = self.rate()
        return max(self.total - self.done, 0.0) / r if r > 0 else math.nan

    def update(self, done: float | None = None, *, add: float = 0.0, note: str = "") -> None:
        """Set (`done`) or advance (`add`) the count; `note` goes to the log (to the callable,
        for a plain meter)."""
        self.done = float(done) if done is not None else self.done + add
        if self._first is None:
            self._first = (time.monotonic(), self.done)
        if self.console is not None:
            self.console.updated(self, note)

    def detail(self, note: str) -> None:
        """A line for the run's log only (nothing for a plain meter)."""
        if self.console is not None and note:
            self.console.detail(note)

    def line(self) -> str:
        """The counter as words: `evaluate: 1200/8000 episodes (15%), 41.2 episodes/s, ETA 2:45`."""
        share = f" ({100 * self.done / self.total:.0f}%)" if self.total > 0 else ""
        rate = self.rate()
        speed = f", {rate:.3g} {self.unit}/s" if math.isfinite(rate) else ""
        eta = f", ETA {clock(self.eta())}" if math.isfinite(rate) and not self.closed else ""
        return (
            f"{self.stage}: {amount(self.done)}/{amount(self.total)} {self.unit}{share}{speed}{eta}"
        )

    def close(self) -> None:
        """The stage's counter is finished: its last line stays."""
        if self.closed:
            return
        self.closed = True
        if self.console is not None:
            self.console.closed(self)

    def __enter__(self) -> Meter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _LinesMeter(Meter):
    """A meter for a plain `progress` callable: each update's note becomes a line of it."""

    def __init__(self, progress: Callable[[str], None], stage: str, total: float, unit: str):
        super().__init__(None, stage, total, unit)
        self.progress = progress

    def update(self, done: float | None = None, *, add: float = 0.0, note: str = "") -> None:
        super().update(done, add=add)
        if note:
            self.progress(note)


def meter(progress: Callable[[str], None], stage: str, total: float, unit: str) -> Meter:
    """A stage's counter from whatever `progress` is: a `Console`'s live one, or one that
    forwards notes to the callable."""
    if isinstance(progress, Console):
        return progress.meter(stage, total, unit)
    return _LinesMeter(progress, stage, total, unit)


def detail(progress: Callable[[str], None], message: str) -> None:
    """A line for the run's log (a `Console`'s), or for the callable itself."""
    if isinstance(progress, Console):
        progress.detail(message)
    else:
        progress(message)


class Console:
    """The run's voice: message lines, stage meters and the study's remaining time, written to
    `stream` (live lines on a terminal) and to the log while `capture` is on."""

    def __init__(
        self,
        stream: IO[str] | None = None,
        *,
        live: bool | None = None,
        verbose: bool = False,
        interval_s: float = 30.0,
    ):
        self.stream = stream if stream is not None else sys.stdout
        self.live = _is_terminal(self.stream) if live is None else live
        self.verbose, self.interval_s = verbose, interval_s
        self.log: IO[str] | None = None
        self.log_path: Path | None = None
        self._meter: Meter | None = None  # the live one
        self._plan: dict[str, float] = {}  # later stages' estimated seconds
        self._scale: list[tuple[float, float]] = []  # (estimated, measured) of finished stages
        self._stage_estimate = math.nan  # the current stage's estimate

    # ------------------------------------------------------------------ lines
    def __call__(self, message: str) -> None:
        """A line for the person (and the log)."""
        self._clear()
        self._write(message + "\n")
        self._log(message)
        self._redraw()

    def detail(self, message: str) -> None:
        """A line for the log only (for the terminal too with `verbose`)."""
        if self.verbose:
            self(message)
        else:
            self._log(message)

    # ------------------------------------------------------------------ meters
    def meter(self, stage: str, total: float, unit: str) -> Meter:
        """A new live counter (the previous one, if still open, is closed)."""
        if self._meter is not None:
            self._meter.close()
        self._meter = Meter(self, stage, total, unit)
        self._redraw()
        return self._meter

    def updated(self, m: Meter, note: str) -> None:
        """A meter moved: log its note, redraw (terminal) or print when due (elsewhere)."""
        if note:
            self.detail(note)
        if m is not self._meter:
            return
        if self.live:
            self._redraw()
        elif time.monotonic() - m._printed >= self.interval_s:
            m._printed = time.monotonic()
            self._write(self._with_study(m) + "\n")

    def closed(self, m: Meter) -> None:
        """A meter ended: its final line, once."""
        elapsed = time.monotonic() - m.t0
        self._clear()
        if m is self._meter:
            self._meter = None
        rate = m.mean_rate()
        speed = f", {rate:.3g} {m.unit}/s" if math.isfinite(rate) else ""
        text = f"{m.stage}: {amount(m.done)}/{amount(m.total)} {m.unit} in {clock(elapsed)}{speed}"
        self._write(text + "\n")
        self._log(text)

    # ------------------------------------------------------------------ the study's time
    def plan(self, estimates: Mapping[str, float]) -> None:
        """The estimated seconds of the stages still to run, in order."""
        self._plan = dict(estimates)

    def stage_started(self, stage: str) -> None:
        """`stage` begins: it leaves the plan of later stages."""
        self._stage_estimate = self._plan.pop(stage, math.nan)

    def stage_finished(self, wall_s: float) -> None:
        """The current stage took `wall_s`: later estimates scale by how far off it was."""
        if math.isfinite(self._stage_estimate) and min(self._stage_estimate, wall_s) > MIN_SCALE_S:
            self._scale.append((self._stage_estimate, wall_s))
        self._stage_estimate = math.nan

    def remaining(self, m: Meter | None = None) -> float:
        """Expected seconds left in the study: the current meter's ETA (or its stage's
        estimate) plus the later stages' estimates, scaled by this machine's measured speed."""
        factor = 1.0
        if self._scale:
            factor = sum(b for _, b in self._scale) / sum(a for a, _ in self._scale)
        later = sum(self._plan.values()) * factor
        now = m.eta() if m is not None else math.nan
        if not math.isfinite(now):
            now = self._stage_estimate * factor if math.isfinite(self._stage_estimate) else 0.0
        return now + later

    def _with_study(self, m: Meter) -> str:
        left = self.remaining(m)
        study = f" | study ~{clock(left)} left" if self._plan and math.isfinite(left) else ""
        return m.line() + study

    # ------------------------------------------------------------------ the log
    @contextlib.contextmanager
    def capture(self, folder: Path) -> Iterator[Path]:
        """Within the block, this console's lines also go to `<folder>/run-<time>.log`, and
        (unless verbose) so does everything else written to this process's stdout and stderr,
        its Ray workers' output included (Ray forwards it to the driver's)."""
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / time.strftime("run-%Y%m%d-%H%M%S.log")
        n = 1
        while path.exists():
            n += 1
            path = folder / time.strftime(f"run-%Y%m%d-%H%M%S-{n}.log")
        log = path.open("a", buffering=1, encoding="utf-8")
        saved: list[tuple[int, int]] = []
        stream, python_streams = self.stream, (sys.stdout, sys.stderr)
        try:
            if not self.verbose:
                sys.stdout.flush()
                sys.stderr.flush()
                own = _fileno(self.stream)
                if own is not None:  # keep writing to the terminal through a copy of its fd
                    self.stream = os.fdopen(os.dup(own), "w", buffering=1, encoding="utf-8")
                for fd in (1, 2):  # C code's, subprocesses' and Ray's forwarded output
                    saved.append((fd, os.dup(fd)))
                    os.dup2(log.fileno(), fd)
                sys.stdout = sys.stderr = log  # Python's, also where these were replaced
            self.log, self.log_path = log, path
            self(f"hilq: full log in {path}")
            yield path
        except BaseException:
            log.write(traceback.format_exc())
            raise
        finally:
            self._clear()
            sys.stdout.flush()
            sys.stderr.flush()
            sys.stdout, sys.stderr = python_streams
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            if self.stream is not stream:
                self.stream.close()
                self.stream = stream
            self.log, self.log_path = None, None
            log.close()

    def _log(self, message: str) -> None:
        if self.log is not None:
            self.log.write(f"{time.strftime('%H:%M:%S')} {message}\n")

    # ------------------------------------------------------------------ the terminal
    def _write(self, text: str) -> None:
        try:
            self.stream.write(text)
            self.stream.flush()
        except (BrokenPipeError, ValueError):  # the reader left: the log still has it all
            pass

    def _clear(self) -> None:
        if self.live and self._meter is not None:
            self._write("\r\x1b[2K")

    def _redraw(self) -> None:
        if self.live and self._meter is not None:
            width = shutil.get_terminal_size((100, 20)).columns
            self._write("\r\x1b[2K" + self._with_study(self._meter)[: max(width - 1, 20)])


def _fileno(stream: Any) -> int | None:
    """The stream's file descriptor, or None (a StringIO, pytest's capture)."""
    try:
        return int(stream.fileno())
    except (AttributeError, OSError, ValueError):
        return None


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
