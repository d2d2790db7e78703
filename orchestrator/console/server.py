"""Serve a console session with uvicorn until it is done (or the person stops it)."""

from __future__ import annotations

import contextlib
import errno
import ipaddress
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

from orchestrator import interrupts
from orchestrator.console.session import ConsoleError, ConsoleSession


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _check_port(host: str, port: int) -> None:
    """Refuse a port that is taken before the agent is loaded (uvicorn would only log it)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind((host, port))
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                raise ConsoleError(
                    f"port {port} on {host} is in use: pick another --port"
                ) from None
            raise ConsoleError(f"cannot serve on {host}:{port}: {err.strerror or err}") from None


def serve(session: ConsoleSession, host: str, port: int, *, exit_when_done: bool = False) -> str:
    """Serve the page at http://host:port/ and play the session; returns its final status.

    Ctrl-C (or SIGTERM) stops the server: the episode in progress is not written, every
    finished one is, and running the same command again continues after them.
    """
    import uvicorn

    from orchestrator.console.app import create_app
    from orchestrator.lock import study_lock

    _check_port(host, port)
    config = uvicorn.Config(
        create_app(session), host=host, port=port, log_level="warning", timeout_graceful_shutdown=2
    )
    server = uvicorn.Server(config)
    if exit_when_done:

        def finished() -> None:
            server.should_exit = True

        session.on_finish = finished
    where = f"http://{host if ':' not in host else f'[{host}]'}:{port}/"

    def stop() -> None:  # a signal before uvicorn takes the signals over
        server.should_exit = True

    # From the first line that says where to open: a signal then stops the server cleanly.
    with study_lock(Path(session.root)), _signals_seen(stop) as seen:
        session.progress(
            f"hilq console: {session.arm.id} (method {session.arm.method_name}, tau "
            f"{session.state()['tau_text']}), {len(session.written)} of {session.n_episodes} "
            f"episodes already played; open {where}  (Ctrl-C stops; rerun to continue)"
        )
        if not _is_loopback(host):
            session.progress(
                f"hilq console: WARNING: serving on {host}: anyone who reaches this port can "
                "answer the agent's queries (there is no login)"
            )
        session.start()
        try:
            server.run()
        finally:
            session.close()
    if seen:  # as `hilq run` does: the shell sees the signal (130 / 143), not a success
        interrupts.record(seen[0])
        raise interrupts.Interrupted(f"the console was stopped by {signal.Signals(seen[0]).name}")
    return session.status


@contextlib.contextmanager
def _signals_seen(stop: Callable[[], None]) -> Iterator[list[int]]:
    """The SIGINT / SIGTERM that stopped the server, in the order they came (one that comes
    before uvicorn takes the signals over calls `stop`).

    uvicorn takes both signals while it serves and, once shut down, raises them again against
    the handlers it found: ours, which remembers them. (With Python's own SIGINT handler there
    instead, asyncio's runner would take that second SIGINT and drop it once its task is done,
    and the console would exit 0.)
    """
    seen: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield seen  # no signal reaches another thread's server
        return

    def remember(signum: int, frame: object) -> None:
        seen.append(signum)
        stop()

    previous = {s: signal.signal(s, remember) for s in interrupts.EXIT_CODES}
    try:
        yield seen
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
