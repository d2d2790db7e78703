"""`hilq console` without a browser: the session, its HTTP and websocket API, and its rows."""

from __future__ import annotations

import itertools
import json
import math
import shutil
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from core import results
from envs.oracle import query
from envs.spec import EnvSpec
from orchestrator.console.app import create_app
from orchestrator.console.session import (
    ACTIONS,
    DEFAULT_SEED_START,
    ConsoleError,
    ConsoleSession,
)
from orchestrator.paths import StudyError
from tests.orchestrator.helpers import hilq


@pytest.fixture
def study(smoke_study, tmp_path):
    """A private copy of the session's smoke study (console rows are added to it)."""
    copy = tmp_path / "smoke"
    shutil.copytree(smoke_study, copy)
    return copy


def wait_for(client: TestClient, ready, timeout: float = 60.0) -> dict:
    """Poll /api/state until `ready(state)`; return that state."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = client.get("/api/state").json()
        if ready(state):
            return state
        assert state["status"] != "error", state["message"]
        time.sleep(0.005)
    raise AssertionError(f"timed out; last state {state['status']}: {state['message']}")


def play(client: TestClient, actions: Iterator[str], stop_after: int | None = None) -> list[str]:
    """Answer every query by POST (actions in turn) until done; the actions sent, in order."""
    sent: list[str] = []
    while stop_after is None or len(sent) < stop_after:
        state = wait_for(client, lambda s: s["status"] in ("query", "done"))
        if state["status"] == "done":
            break
        action = next(actions)
        reply = client.post("/api/answer", json={"query": state["query"]["id"], "action": action})
        assert reply.status_code == 200, reply.text
        sent.append(action)
    return sent


def console_rows(study, arm: str = "human-entropy") -> tuple:
    """One console arm's steps and episodes (checked against each other), as DataFrames."""
    steps = results.read_dataset(study / "console", "steps", arm=arm, split="console")
    episodes = results.read_dataset(study / "console", "episodes", arm=arm, split="console")
    results.check_episodes_match_steps(steps, episodes)
    return steps.to_pandas(), episodes.to_pandas()


def test_the_person_s_answers_are_executed_and_the_oracle_s_kept_as_shadow_labels(study):
    session = ConsoleSession(study, "entropy", 2, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(session)) as client:
        session.start()
        first = wait_for(client, lambda s: s["status"] == "query")
        assert first["query"]["room"].startswith("data:image/png;base64,")
        assert first["query"]["view"].startswith("data:image/png;base64,")
        assert "oracle" not in json.dumps({k: v for k, v in first.items() if k != "query"})
        assert first["episodes"] == 2 and first["episode"] == 1
        sent = play(client, itertools.cycle(["forward", "left", "forward", "right"]))
        done = client.get("/api/state").json()
    session.close()
    assert done["status"] == "done" and done["episodes_done"] == 2
    steps, episodes = console_rows(study)
    assert sorted(episodes.seed) == [DEFAULT_SEED_START, DEFAULT_SEED_START + 1]
    assert set(steps.arm) == {"human-entropy"} and set(steps.expert) == {"human"}
    assert set(steps.split) == {"console"} and np.isneginf(steps.tau).all()
    # tau = -inf: every step is a query, so every executed action is the person's, in order.
    assert steps.queried.all() and steps.expert_acting.all()
    assert steps.executed_action.tolist() == [ACTIONS[a] for a in sent]
    assert (steps.answer_latency_s >= 0).all() and (steps.answer_latency_s > 0).any()
    assert episodes.n_queries.sum() == len(sent) == done["queries"]
    # Each episode is replayed with A* as the expert: the same seeds, the same first step.
    twin, twin_episodes = console_rows(study, "human-entropy.oracle")
    assert set(twin.expert) == {"oracle"} and sorted(twin_episodes.seed) == sorted(episodes.seed)
    assert (twin.executed_action == twin.oracle_action).all() and twin.answer_latency_s.isna().all()
    starts = [f[f.t == 0].set_index("episode_id") for f in (steps, twin)]
    for column in ("agent_action", "oracle_action", "score"):
        np.testing.assert_array_equal(starts[0][column], starts[1][column])
    # The shadow labels are the oracle's on the states the person's actions led to.
    env = EnvSpec.of(session.cfg.train.env_kwargs).make()
    oracle = session.cfg.evaluation
    for _, ep in steps.groupby("episode_id"):
        env.reset(seed=int(ep.seed.iloc[0]))
        for row in ep.itertuples():
            answer = query(env, oracle.oracle, horizon=oracle.oracle_horizon)
            assert row.oracle_action == answer.action
            assert row.agent_action_optimal == (row.agent_action in answer.optimal_actions)
            assert row.agent_would_terminate == env.would_terminate(int(row.agent_action))
            env.step(int(row.executed_action))


def test_a_person_holds_control_under_the_until_safe_rule(study):
    # smoke.yaml runs `risk` under `safe` too (until safe: at most 6 expert steps, released
    # after 2 agreeing ones); the console plays that arm, the page says who holds control.
    session = ConsoleSession(study, "risk+safe", 1, tau=-math.inf, progress=lambda _: None)
    assert session.arm.handover["rule"] == "until_safe" and session.arm.method == "risk"
    kinds, control_steps = set(), []
    with TestClient(create_app(session)) as client:
        session.start()
        first = wait_for(client, lambda s: s["status"] == "query")
        assert first["handover"]["rule"] == "until_safe" and first["handover"]["max_steps"] == 6
        assert first["expert_handover_steps"] is None and first["query"]["control_step"] == 1
        assert first["query"]["release_text"] == "-inf"
        for _ in range(12):
            state = wait_for(client, lambda s: s["status"] in ("query", "done"))
            if state["status"] == "done":
                break
            kinds.add(state["query"]["new_query"])
            control_steps.append(state["query"]["control_step"])
            client.post("/api/answer", json={"query": state["query"]["id"], "action": "left"})
    session.close()
    # Turning left in place: the agent (sampling) rarely agrees twice running, so control stays
    # with the person for several steps of one hand-over, and never past the rule's 6.
    assert max(control_steps) >= 2 and max(control_steps) <= 6 and True in kinds
    steps = results.read_dataset(study / "console", "steps", arm="human-risk+safe").to_pandas()
    assert steps.expert_acting.all() and set(steps.expert) == {"human"}
    assert steps.queried.sum() < len(steps)  # continued hand-overs are not new queries


def test_an_answer_that_is_not_for_the_pending_query_is_refused(study):
    session = ConsoleSession(study, "entropy", 1, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(session)) as client:
        session.start()
        state = wait_for(client, lambda s: s["status"] == "query")
        qid = state["query"]["id"]
        assert (
            client.post("/api/answer", json={"query": qid + 1, "action": "left"}).status_code == 409
        )
        assert client.post("/api/answer", json={"query": qid, "action": "jump"}).status_code == 422
        extra = {"query": qid, "action": "left", "oracle": 1}
        assert client.post("/api/answer", json=extra).status_code == 422
        assert client.post("/api/answer", json={"query": qid, "action": "left"}).status_code == 200
        # Answered already: the same id again is stale, whatever the page's key repeat does.
        assert client.post("/api/answer", json={"query": qid, "action": "left"}).status_code == 409
        with client.websocket_connect("/ws") as ws:
            pushed = ws.receive_json()
            assert pushed["type"] == "state"
            while pushed["status"] != "query":
                pushed = ws.receive_json()
            ws.send_text("not json")
            assert ws.receive_json() == {"type": "error", "message": "not JSON"}
            ws.send_json({"type": "answer", "query": pushed["query"]["id"] + 5, "action": "left"})
            assert "not pending" in ws.receive_json()["message"]
            ws.send_json({"type": "answer", "query": pushed["query"]["id"], "action": "right"})
            after = ws.receive_json()
            assert after["type"] == "state"
            assert after["query"] is None or after["query"]["id"] != pushed["query"]["id"]
    session.close()
    assert session.status in ("closed", "done")


def test_another_site_s_page_can_neither_answer_nor_listen(study):
    from starlette.websockets import WebSocketDisconnect

    session = ConsoleSession(study, "entropy", 1, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(session)) as client:
        session.start()
        qid = wait_for(client, lambda s: s["status"] == "query")["query"]["id"]
        evil = {"origin": "http://evil.example"}
        reply = client.post("/api/answer", json={"query": qid, "action": "left"}, headers=evil)
        assert reply.status_code == 403
        with pytest.raises(WebSocketDisconnect) as closed:
            with client.websocket_connect("/ws", headers=evil) as ws:
                ws.receive_json()
        assert closed.value.code == 1008
        own = {"origin": "http://testserver"}  # the page's own origin (TestClient's host)
        reply = client.post("/api/answer", json={"query": qid, "action": "left"}, headers=own)
        assert reply.status_code == 200
    session.close()


def test_a_closed_console_keeps_finished_episodes_and_a_rerun_continues_after_them(study):
    first = ConsoleSession(study, "entropy", 3, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(first)) as client:
        first.start()
        play(client, itertools.repeat("forward"), stop_after=1_000)  # runs until done or cap
    first.close()
    assert first.status == "done"
    steps_before, _ = console_rows(study)
    # Drop episodes 1 and 2 as a console closed during episode 1 would have left the folder.
    for kind in ("steps", "episodes"):
        for seed in (DEFAULT_SEED_START + 1, DEFAULT_SEED_START + 2):
            name = results.shard_name(seed, seed)
            results.shard_path(study / "console", kind, "human-entropy", "console", name).unlink()
    second = ConsoleSession(study, "entropy", 3, tau=-math.inf, progress=lambda _: None)
    assert second.written == {0}
    with TestClient(create_app(second)) as client:
        second.start()
        wait_for(client, lambda s: s["status"] == "query")
        assert client.get("/api/state").json()["episode"] == 2  # episode 1 is not replayed
        play(client, itertools.repeat("forward"))
    second.close()
    steps_after, episodes_after = console_rows(study)
    assert sorted(episodes_after.episode_id) == [0, 1, 2]
    # Same seeds and the same answers: the replayed episodes are identical, episode 0 untouched.
    np.testing.assert_array_equal(
        steps_after.drop(columns="answer_latency_s").to_numpy(),
        steps_before.drop(columns="answer_latency_s").to_numpy(),
    )


def test_a_session_closed_mid_query_writes_nothing_of_that_episode(study):
    session = ConsoleSession(study, "entropy", 2, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(session)) as client:
        session.start()
        play(client, itertools.repeat("left"), stop_after=3)
        wait_for(client, lambda s: s["status"] == "query")
    session.close()
    assert session.status == "closed"
    assert not (study / "console" / "steps").exists()


def test_bad_requests_are_refused_before_anything_runs(study):
    quiet = {"progress": lambda _: None}
    with pytest.raises(ConsoleError, match="not one of the study's methods"):
        ConsoleSession(study, "ensemble_mean", 1, **quiet)
    with pytest.raises(ConsoleError, match="overlap the study's test seeds"):
        ConsoleSession(study, "entropy", 5, seed_start=1_000_010, **quiet)
    ConsoleSession(study, "entropy", 1, tau=0.5, **quiet)  # writes the arm's manifest
    with pytest.raises(ConsoleError, match="--arm NAME"):
        ConsoleSession(study, "entropy", 1, tau=0.7, **quiet)
    ConsoleSession(study, "entropy", 1, tau=0.7, arm_id="human-entropy-b", **quiet)
    shutil.rmtree(study / "thresholds")
    with pytest.raises(ConsoleError, match="give --tau"):
        ConsoleSession(study, "epinet", 1, **quiet)


def test_the_cli_refuses_a_port_in_use_and_a_folder_that_is_not_a_study(study, tmp_path):
    import socket

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = hilq("console", str(study), "--tau=1", "--port", str(port), timeout=300)
    assert run.returncode == 2 and "in use" in run.stderr, run.stderr
    with pytest.raises(StudyError, match="not a study folder"):  # the CLI's exit 2, as above
        ConsoleSession(tmp_path, progress=lambda _: None)


def test_the_report_s_human_row_is_recomputed_from_the_console_rows(study):
    import pandas as pd

    session = ConsoleSession(study, "entropy", 2, tau=-math.inf, progress=lambda _: None)
    with TestClient(create_app(session)) as client:
        session.start()
        play(client, itertools.cycle(["forward", "forward", "right"]))
    session.close()
    run = hilq("report", str(study), timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    steps, _ = console_rows(study)
    q = steps[steps.queried]
    accuracy = (q.agent_action != q.oracle_action).mean()
    acting = steps[steps.expert_acting]
    agreement = (acting.executed_action == acting.oracle_action).mean()
    latency = acting.answer_latency_s.median()
    saved = pd.read_parquet(study / "report" / "console_metrics.parquet")
    value = saved.set_index(["arm", "metric"]).value
    assert value["human-entropy", "querying_accuracy"] == pytest.approx(accuracy)
    assert value["human-entropy", "agreement_with_oracle"] == pytest.approx(agreement)
    assert value["human-entropy", "median_latency_s"] == pytest.approx(latency)
    assert value["human-entropy", "expert_steps_per_episode"] == pytest.approx(len(acting) / 2)
    report = (study / "report" / "report.md").read_text()
    section = report[report.index("## A person as the expert") :]
    row = next(line for line in section.splitlines() if line.startswith("| `human-entropy`"))
    assert f"{100 * accuracy:.1f}%" in row and f"{100 * agreement:.1f}%" in row
    assert f"{latency:.2f} s" in row
    assert "Policy entropy (test split)" in section
    # The person against A* on the same episodes: the paired success difference.
    _, twin_episodes = console_rows(study, "human-entropy.oracle")
    mine = console_rows(study)[1].set_index("episode_id").success.sort_index()
    theirs = twin_episodes.set_index("episode_id").success.sort_index()
    difference = (mine.astype(float) - theirs.astype(float)).mean()
    assert value["human-entropy", "success_minus_oracle_same_episodes"] == pytest.approx(difference)
    assert f"- `human-entropy`: {100 * difference:+.1f} points" in section
    status = hilq("status", str(study), timeout=300)
    # Two episodes, each with its A* replay: 4 steps shards and 4 episodes shards.
    assert "console (human expert) shards written: 4 steps + 4 episodes: 8 valid" in status.stdout
