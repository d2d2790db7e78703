"""`hilq console` in headless Chromium: a scripted person answers every query of one episode."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from selenium import webdriver
from selenium.common.exceptions import TimeoutException
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

from core import results

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
CHROME_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-dev-shm-usage",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1200,900",
]
ACTION_CODES = {"left": 0, "right": 1, "forward": 2}
KEY_NAMES = {Keys.ARROW_RIGHT: "right", Keys.ARROW_UP: "forward"}
READY_TIMEOUT_S = 120.0  # the server answering /api/state
FIRST_QUERY_TIMEOUT_S = 120.0  # the study's agent loaded and its first step taken
ANSWER_TIMEOUT_S = 20.0  # one answer taken and the next state shown
POLL_S = 0.05

# One consistent look at the page (a single script, so no render lands between two reads).
SNAPSHOT_JS = """
const b = document.body;
const btn = document.getElementById("btn-left");
return {
  status: b.dataset.status || "",
  queryId: b.dataset.queryId || "",
  connected: b.dataset.connected || "",
  progress: document.getElementById("progress").textContent,
  room: document.getElementById("room").getAttribute("src") || "",
  view: document.getElementById("view").getAttribute("src") || "",
  enabled: !btn.disabled,
};
"""


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def log_tail(log: Path, n: int = 4000) -> str:
    """The end of the console's output, for a failure message."""
    try:
        return log.read_text(errors="replace")[-n:]
    except OSError:
        return "(no output)"


def wait_ready(url: str, proc: subprocess.Popen[bytes], log: Path) -> None:
    """Poll `url` until it answers 200, failing if the process exits or READY_TIMEOUT_S passes."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"console exited with {proc.returncode} before serving:\n{log_tail(log)}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except (urllib.error.URLError, OSError):
            pass
        time.sleep(POLL_S)
    pytest.fail(f"console did not answer {url} within {READY_TIMEOUT_S} s:\n{log_tail(log)}")


def make_driver(profile: Path) -> webdriver.Chrome:
    """Headless Debian Chromium, driven by Debian's chromedriver."""
    missing = [str(p) for p in (CHROMIUM, CHROMEDRIVER) if not p.exists()]
    if missing:
        pytest.fail(
            f"missing {', '.join(missing)}: `make test` installs them "
            "(apt-get install chromium chromium-driver)"
        )
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in [*CHROME_ARGS, f"--user-data-dir={profile}"]:
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)


def snapshot(driver: webdriver.Chrome) -> dict[str, Any]:
    """The page's status, pending query, progress text, image sources and input state."""
    return driver.execute_script(SNAPSHOT_JS)


def wait_for(driver: webdriver.Chrome, timeout: float, what: str, cond) -> dict[str, Any]:
    """Wait until `cond(snapshot)` holds; return that snapshot."""
    found: dict[str, Any] = {}

    def check(d: webdriver.Chrome) -> bool:
        found.update(snapshot(d))
        return bool(cond(found))

    try:
        WebDriverWait(driver, timeout, poll_frequency=POLL_S).until(check)
    except TimeoutException:
        pytest.fail(f"page: no {what} within {timeout} s; last seen {found}")
    return dict(found)


def drive(driver: webdriver.Chrome, url: str, screenshot: Path) -> list[str]:
    """Answer every query until the page shows "done"; return the actions sent, in order."""
    driver.get(url)
    wait_for(
        driver,
        FIRST_QUERY_TIMEOUT_S,
        "first query",
        lambda s: s["status"] == "query" or s["status"] == "done",
    )
    body = driver.find_element(By.TAG_NAME, "body")
    sent: list[str] = []
    progress_seen = False
    while True:
        # The next pending query with input on (or the end); the page turns input on per query.
        s = wait_for(
            driver,
            ANSWER_TIMEOUT_S,
            f"query to answer after {len(sent)} answers",
            lambda s: s["status"] == "done" or (s["status"] == "query" and s["enabled"]),
        )
        if s["status"] == "done":
            break
        assert s["room"].startswith("data:image/png"), s["room"][:60]
        assert s["view"].startswith("data:image/png"), s["view"][:60]
        progress_seen = progress_seen or "Episode 1 of 1" in s["progress"]
        query_id = s["queryId"]
        assert query_id != "", s
        if not sent:
            driver.save_screenshot(str(screenshot))
            driver.find_element(By.ID, "btn-left").click()
            sent.append("left")
        else:
            key = Keys.ARROW_RIGHT if len(sent) == 1 else Keys.ARROW_UP
            body.send_keys(key)
            sent.append(KEY_NAMES[key])
        wait_for(
            driver,
            ANSWER_TIMEOUT_S,
            f"new state after answering query {query_id}",
            lambda s, q=query_id: s["status"] != "query" or s["queryId"] != q,
        )
    assert sent, "the episode ended without a single query (tau = -inf queries every step)"
    assert progress_seen, "the page never showed 'Episode 1 of 1' during a query"
    return sent


def test_console_in_browser(smoke_study: Path, tmp_path: Path) -> None:
    """One episode at tau = -inf answered through the page lands in the console's Parquet rows."""
    study = tmp_path / "smoke"
    shutil.copytree(smoke_study, study)
    port = free_port()
    log = tmp_path / "console.log"
    cmd = [
        sys.executable,
        "-m",
        "orchestrator",
        "console",
        str(study),
        "--method",
        "entropy",
        "--episodes",
        "1",
        "--tau=-inf",
        "--port",
        str(port),
        "--exit-when-done",
    ]
    driver: webdriver.Chrome | None = None
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
        try:
            base = f"http://127.0.0.1:{port}"
            wait_ready(f"{base}/api/state", proc, log)
            driver = make_driver(tmp_path / "chrome")
            screenshot = tmp_path / "console.png"
            sent = drive(driver, f"{base}/", screenshot)
            assert screenshot.read_bytes().startswith(b"\x89PNG")
            try:
                rc = proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                pytest.fail(f"console still running 60 s after done:\n{log_tail(log)}")
            assert rc == 0, log_tail(log)
        finally:
            if driver is not None:
                driver.quit()
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=30)

    root = study / "console"
    arm = "human-entropy"  # (its twin `human-entropy.oracle` replays the episode with A*)
    steps = results.read_dataset(root, "steps", arm=arm, split="console").to_pandas()
    episodes = results.read_dataset(root, "episodes", arm=arm, split="console").to_pandas()
    steps = steps.sort_values("t").reset_index(drop=True)
    assert len(episodes) == 1
    assert episodes["arm"].iloc[0] == "human-entropy"
    assert episodes["expert"].iloc[0] == "human"
    assert set(steps["arm"]) == {"human-entropy"}
    assert steps["queried"].all() and steps["expert_acting"].all()  # tau = -inf: every step
    assert steps["executed_action"].tolist() == [ACTION_CODES[a] for a in sent]
    assert steps["answer_latency_s"].notna().all() and (steps["answer_latency_s"] > 0).all()
    assert steps["oracle_action"].isin([0, 1, 2]).all()
    assert episodes["n_queries"].iloc[0] == len(steps)
