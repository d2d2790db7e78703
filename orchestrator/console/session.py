"""A console session: the study's agent plays episodes, a person answers its queries.

The episodes run through the one rollout loop (`core.rollout.run_episodes`) on a worker thread,
one episode at a time, with a `HumanExpert` in the oracle's place: when the agent queries, the
loop blocks until the page answers. The A* oracle's answer and `would_terminate` of the agent's
intended action are still recorded on every step, as shadow labels the person never sees. Each
finished episode is written at once as its own shard (`console/.../arm=human-<method>/
split=console/seeds-S-S`), so closing the console loses at most the episode in progress and a
rerun continues with the next one.

Each episode is then replayed with the A* oracle as the expert, same seed, same agent, same tau
(arm `<arm>.oracle`): until the first query the two runs are the same steps, so the report can
compare the person with A* on the same episodes (paired), not only with the test split.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from core import results
from core.arms import HUMAN_PREFIX, Arm
from core.atomic import atomic_write
from core.human import TWIN_SUFFIX
from core.rollout import ExpertAnswer, ExpertRequest, run_episodes
from envs.base import ACTION_NAMES
from estimators import method_spec
from orchestrator.files import MAX_RECORD_BYTES, read_json
from orchestrator.paths import StudyError, StudyPaths
from orchestrator.report.human_data import fingerprint

if TYPE_CHECKING:  # imported where used: the study module imports the whole orchestrator
    from orchestrator.config import StudyConfig
    from orchestrator.study import Study

# The action names of MiniGrid's three moves (every built-in env's); a session's page shows
# and takes its own env's `action_names` (`HumanExpert.actions`).
ACTIONS: dict[str, int] = {name: k for k, name in enumerate(ACTION_NAMES)}
SPLIT = "console"
DEFAULT_SEED_START = 2_000_000  # above the shipped configs' test seeds (1,000,000 + 1000)


class ConsoleError(StudyError):
    """The console cannot run as asked (unknown method, missing stage, overlapping seeds...)."""


class ConsoleClosed(RuntimeError):
    """The console shut down while the agent waited for an answer."""


class StaleAnswer(ValueError):
    """An answer for a query that is not the pending one (answered already, or never asked)."""


@dataclass(frozen=True)
class PendingQuery:
    """A query shown to the person: what they see, and when it was shown."""

    id: int
    request: ExpertRequest
    room: str  # PNG data URL
    view: str  # PNG data URL
    shown_at: float  # time.monotonic()


class HumanExpert:
    """The rollout loop's `Expert`, answered from the page: `act` blocks until `answer` comes."""

    def __init__(self, on_change: Callable[[], None], action_names: Sequence[str] = ACTION_NAMES):
        self._on_change = on_change
        self.actions: dict[str, int] = {name: k for k, name in enumerate(action_names)}
        self._cond = threading.Condition()
        self._ids = itertools.count(1)
        self._pending: PendingQuery | None = None
        self._last: ExpertRequest | None = None  # the latest step shown, answered or not
        self._answer: tuple[int, int, float] | None = None  # (query id, action, time)
        self._closed = False

    @property
    def pending(self) -> PendingQuery | None:
        """The query waiting for the person, if any."""
        with self._cond:
            return self._pending

    def queries_in(self, episode_id: int) -> int:
        """Queries of episode `episode_id` shown so far (0 before its first)."""
        with self._cond:
            last = self._last
        return last.queries if last is not None and last.episode_id == episode_id else 0

    def act(self, request: ExpertRequest) -> ExpertAnswer:
        """Show the step to the person and wait for their action (the loop's expert step)."""
        from orchestrator.console.render import png_data_url, room_image, view_image

        room, view = png_data_url(room_image(request.env)), png_data_url(view_image(request.obs))
        with self._cond:
            if self._closed:
                raise ConsoleClosed("the console was closed")
            query = PendingQuery(next(self._ids), request, room, view, time.monotonic())
            self._pending, self._answer, self._last = query, None, request
        self._on_change()
        with self._cond:
            while self._answer is None and not self._closed:
                self._cond.wait()
            if self._answer is None:
                self._pending = None
                raise ConsoleClosed("the console was closed while a query waited")
            _, action, answered_at = self._answer
        return ExpertAnswer(action, answered_at - query.shown_at)

    def answer(self, query_id: int, action: str) -> None:
        """The person's answer to query `query_id`; raise StaleAnswer unless it is pending."""
        if action not in self.actions:
            raise ValueError(f"unknown action {action!r}; one of {list(self.actions)}")
        with self._cond:
            pending = self._pending
            if pending is None or pending.id != query_id:
                now = "no query is pending" if pending is None else f"query {pending.id} is"
                raise StaleAnswer(f"query {query_id} is not pending ({now})")
            self._answer = (query_id, self.actions[action], time.monotonic())
            self._pending = None
            self._cond.notify_all()
        self._on_change()

    def close(self) -> None:
        """Release a waiting `act` (it raises ConsoleClosed)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()


def _tau_text(tau: float) -> str:
    return f"{tau:.4g}" if math.isfinite(tau) else ("inf" if tau > 0 else "-inf")


def _playable_method(study: Study, method: str | None) -> str:
    """The method (or tuned arm name) the person plays: `method`, else the first one not random."""
    methods = list(study.cfg.methods)
    # Any arm name of replicate 0 that picks its own tau: a method, the ensemble with its
    # actor, either under a hand-over rule (`risk+safe`: the person keeps control until
    # safe, as the oracle does in the test arms).
    playable = list(dict.fromkeys([*methods, *study.tuned_names()]))
    method = method or next((m for m in methods if m != "random"), methods[0])
    if method not in playable:
        raise ConsoleError(
            f"method {method!r} is not one of the study's methods or tuned arms {playable}"
        )
    return method


def _needed_stages(
    paths: StudyPaths, template: Arm, method: str, tau: float | None
) -> tuple[list[str], float]:
    """The stages the arm reads (all done, else ConsoleError) and its tau (given, else the
    study's chosen one)."""
    from orchestrator.thresholds import load_selected

    fitted = method_spec(template.method).fit is not None  # it reads a stage-2 file
    needs = ["train", *(["fit"] if fitted else [])]
    if tau is None:
        needs.append("thresholds")
    elif math.isnan(tau):
        raise ConsoleError("tau must be a number or +-inf")
    missing = [s for s in needs if not paths.done(s)]
    if missing:
        why = "" if tau is not None else " (it picks tau; or give --tau)"
        raise ConsoleError(
            f"{paths.root}: stage(s) {missing} not done{why}: `hilq run` finishes them"
        )
    if tau is None:
        tau = float(load_selected(paths.selected)[method]["tau"])
    return needs, tau


def _check_console_seeds(cfg: StudyConfig, seed_start: int, episodes: int) -> None:
    """The console's seeds lie below the seed limit and outside every seed range of the study."""
    from orchestrator.config import SEED_LIMIT

    span = (seed_start, seed_start + episodes)
    if seed_start < 0 or span[1] > SEED_LIMIT:
        raise ConsoleError(f"console seeds {span} must lie in [0, {SEED_LIMIT})")
    for name, (a0, a1) in cfg.seed_spans().items():
        if a0 < span[1] and span[0] < a1:
            raise ConsoleError(
                f"console seeds [{span[0]}, {span[1]}) overlap the study's {name} seeds "
                f"[{a0}, {a1}): choose another --seed-start"
            )


class ConsoleSession:
    """One person's run of `episodes` console episodes of one method, on a worker thread."""

    def __init__(
        self,
        root: Path,
        method: str | None = None,
        episodes: int = 10,
        *,
        seed_start: int = DEFAULT_SEED_START,
        tau: float | None = None,
        arm_id: str | None = None,
        progress: Callable[[str], None] = print,
    ):
        from orchestrator.report import read_study_config
        from orchestrator.study import Study

        self.root, self.progress = Path(root).resolve(), progress
        self.cfg = cfg = read_study_config(self.root)
        self.paths = paths = StudyPaths(self.root)
        study = Study(cfg, self.root, progress)
        method = _playable_method(study, method)
        if episodes < 1:
            raise ConsoleError(f"episodes must be at least 1, got {episodes}")
        template = study.method_arm(study.replicates()[0], method)
        needs, tau = _needed_stages(paths, template, method, tau)
        _check_console_seeds(cfg, seed_start, episodes)
        arm_id = arm_id or f"{HUMAN_PREFIX}{method}"
        try:
            arm = dataclasses.replace(template.at(arm_id, tau), expert="human")
        except ValueError as err:
            raise ConsoleError(str(err)) from err
        self.arm, self.n_episodes, self.seed_start = arm, episodes, seed_start
        self.twin = dataclasses.replace(arm, id=arm.id + TWIN_SUFFIX, expert="oracle")
        self.data = paths.console_data
        self.manifest = {
            "arm": arm.id,
            "method": method,
            "agent": arm.agent,
            "tau": _tau_text(tau),
            "seed_start": seed_start,
            "artefacts": fingerprint(paths, needs),
            "stages": needs,
            "handover_steps": cfg.evaluation.handover_steps,
            **({"handover": dict(arm.handover)} if arm.handover else {}),
        }
        self._check_manifest()
        loop = cfg.evaluation.loop().with_handover(arm.handover)
        self.loop = loop.model_copy(update={"batch_size": 1})
        self.rule = self.loop.handover_rule()
        self.artifacts = study.artifacts()
        self._lock = threading.Lock()
        self._subscribers: list[Callable[[], None]] = []
        self.expert = HumanExpert(self._publish, cfg.env_spec.make().action_names)
        self.status, self.message = "loading", "loading the agent and the estimator"
        self.episode, self.last_episode = 0, None
        self.on_finish: Callable[[], None] | None = None
        self._thread: threading.Thread | None = None
        self._read_written()

    # ------------------------------------------------------------------ setup
    def _check_manifest(self) -> None:
        """A human arm continues only against what it was played with (else: a new --arm)."""
        path = self.paths.console_manifest(self.arm.id)
        if not path.exists():
            atomic_write(path, json.dumps(self.manifest, indent=2, sort_keys=True))
            return
        try:
            saved = read_json(path, MAX_RECORD_BYTES, "console manifest")
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ConsoleError(f"{path} is corrupt ({err}); move it aside to start over") from None
        diff = {k: (saved.get(k), v) for k, v in self.manifest.items() if saved.get(k) != v}
        if diff:
            what = ", ".join(f"{k}: {a!r} then, {b!r} now" for k, (a, b) in sorted(diff.items()))
            raise ConsoleError(
                f"arm {self.arm.id!r} in {self.data} was played with other settings ({what}); "
                "pass --arm NAME to start another human arm"
            )

    def _shard(self, episode: int, arm: Arm | None = None):
        from orchestrator.evaluation import Shard

        return Shard(arm or self.arm, SPLIT, episode, 1, self.seed_start)

    def _read_written(self) -> None:
        """Count the episodes this arm already has (a resumed console continues after them)."""
        from orchestrator.evaluation import shard_done

        self.written = {i for i in range(self.n_episodes) if shard_done(self.data, self._shard(i))}
        self.successes, self.queries = 0, 0
        if self.written:
            eps = results.read_dataset(self.data, "episodes", arm=self.arm.id, split=SPLIT)
            frame = eps.to_pandas()
            frame = frame[frame.episode_id.isin(self.written)]
            self.successes, self.queries = int(frame.success.sum()), int(frame.n_queries.sum())

    # ------------------------------------------------------------------ state
    def subscribe(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Call `callback` (from any thread) whenever the state changes; returns unsubscribe."""
        with self._lock:
            self._subscribers.append(callback)

        def unsubscribe() -> None:
            with self._lock:
                if callback in self._subscribers:
                    self._subscribers.remove(callback)

        return unsubscribe

    def _publish(self) -> None:
        with self._lock:
            callbacks = list(self._subscribers)
        for callback in callbacks:
            callback()

    def _set(self, status: str, message: str) -> None:
        with self._lock:
            self.status, self.message = status, message
        self._publish()

    def state(self) -> dict[str, Any]:
        """Everything the page shows, as JSON-ready data (never the oracle's answer)."""
        pending = self.expert.pending
        with self._lock:
            # The episode in play (not yet in `written`) has its queries counted by the expert.
            playing = self.episode not in self.written
            episode_queries = self.expert.queries_in(self.episode) if playing else 0
            status, message = self.status, self.message
            if pending is not None and status == "agent":
                status, message = "query", "The agent asks: which action should it take?"
            query = None
            if pending is not None:
                r = pending.request
                query = {
                    "id": pending.id,
                    "t": r.t,
                    "score": r.score if math.isfinite(r.score) else None,
                    "score_text": _tau_text(r.score),
                    "tau_text": _tau_text(r.tau),
                    "new_query": r.new_query,
                    "control_step": r.control_step,
                    "release_text": _tau_text(self.rule.release_level(r.tau))
                    if self.rule.rule == "until_safe"
                    else None,
                    "room": pending.room,
                    "view": pending.view,
                }
            return {
                "status": status,
                "message": message,
                "study": self.cfg.study,
                "method": self.arm.method_name,
                "arm": self.arm.id,
                "tau": self.arm.tau if math.isfinite(self.arm.tau) else None,
                "tau_text": _tau_text(self.arm.tau),
                "expert_handover_steps": self.rule.steps if self.rule.rule == "steps" else None,
                "handover": {
                    "rule": self.rule.rule,
                    "label": self.rule.label(),
                    "agree_steps": self.rule.agree_steps,
                    "max_steps": self.rule.max_steps,
                },
                "episode": min(self.episode + 1, self.n_episodes),
                "episodes": self.n_episodes,
                "episodes_done": len(self.written),
                "successes": self.successes,
                "queries": self.queries + episode_queries,
                "episode_queries": episode_queries,
                "query": query,
                "last_episode": self.last_episode,
                "actions": list(self.expert.actions),  # the page's buttons, in order
            }

    def answer(self, query_id: int, action: str) -> None:
        """The person's answer (StaleAnswer unless `query_id` is pending)."""
        self.expert.answer(query_id, action)

    # ------------------------------------------------------------------ running
    def start(self) -> None:
        """Play the episodes on a worker thread (the caller serves the page meanwhile)."""
        self._thread = threading.Thread(target=self._run, name="hilq-console", daemon=True)
        self._thread.start()

    def close(self, timeout: float = 10.0) -> None:
        """Stop: a waiting query is abandoned (its episode is not written) and the thread ends."""
        self.expert.close()
        if self._thread is not None:
            self._thread.join(timeout)

    def _run(self) -> None:
        try:
            self._play()
        except ConsoleClosed:
            self._set("closed", f"closed: {len(self.written)} of {self.n_episodes} episodes kept")
        except Exception as err:  # shown on the page and printed; the CLI exits non-zero
            traceback.print_exc(file=sys.stderr)
            self._set("error", f"the console failed: {type(err).__name__}: {err}")
        if self.on_finish is not None:
            self.on_finish()

    def _replay_with_oracle(self, episode: int, policy, estimator, only_if_missing=False) -> None:
        """The same episode with the A* oracle as the expert (the twin arm), written beside."""
        from orchestrator.evaluation import shard_done, write_result

        shard = self._shard(episode, self.twin)
        if only_if_missing and shard_done(self.data, shard):
            return
        out = run_episodes(
            policy,
            estimator,
            shard.seeds,
            self.twin.tau,
            self.loop,
            self.cfg.env_spec,
            episode_ids=shard.episode_ids,
        )
        write_result(self.data, self.cfg.study, shard, out)

    def _play(self) -> None:
        from orchestrator.evaluation import EvalWorker, write_result

        worker = EvalWorker(
            self.artifacts, self.loop, self.cfg.env_spec, self.cfg.study, str(self.data)
        )
        policy, estimator = worker.policy(self.arm.agent), worker.estimator(self.arm)
        for i in range(self.n_episodes):
            if i in self.written:
                self._replay_with_oracle(i, policy, estimator, only_if_missing=True)
                continue
            shard = self._shard(i)
            with self._lock:
                self.episode = i
            self._set("agent", f"episode {i + 1} of {self.n_episodes}: the agent is playing")
            out = run_episodes(
                policy,
                estimator,
                shard.seeds,
                self.arm.tau,
                self.loop,
                self.cfg.env_spec,
                episode_ids=shard.episode_ids,
                expert=self.expert,
            )
            write_result(self.data, self.cfg.study, shard, out)
            ep = {k: v[0] for k, v in out.episodes.items()}
            with self._lock:
                self.written.add(i)
                self.successes += int(ep["success"])
                self.queries += int(ep["n_queries"])
                self.last_episode = {
                    "episode": i + 1,
                    "termination": str(ep["termination"]),
                    "success": bool(ep["success"]),
                    "queries": int(ep["n_queries"]),
                    "length": int(ep["length"]),
                }
            self._replay_with_oracle(i, policy, estimator)
            expert_steps = int(out.steps["expert_acting"].sum())
            self.progress(
                f"console: episode {i + 1}/{self.n_episodes}: {ep['termination']} after "
                f"{ep['length']} steps, {ep['n_queries']} queries ({expert_steps} expert steps)"
            )
        with self._lock:
            self.episode = self.n_episodes - 1
        self._set(
            "done",
            f"all {self.n_episodes} episodes played: {self.successes} reached the goal, "
            f"{self.queries} queries answered; the rows are in {self.data}",
        )
