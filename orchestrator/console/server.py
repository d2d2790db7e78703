"""Serve a console session with uvicorn until it is done (or the person stops it)."""

from __future__ import annotations

import errno
import ipaddress
import socket
from pathlib import Path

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
    with study_lock(Path(session.root)):  # no `hilq run` may replace the agent meanwhile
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
    return session.status
