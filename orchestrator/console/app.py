"""The console's web app (FastAPI): the page, its state as JSON, answers, and a state websocket.

- `GET /`: the page (`page/index.html`; its script and style under `/static/`, no CDN assets).
- `GET /api/state`: the session's state (`ConsoleSession.state`).
- `POST /api/answer` `{"query": id, "action": name}` (one of the env's `action_names`, which
  `state["actions"]` lists): 200, or 409 when the query is not the pending one (answered
  already, or never asked); 422 for a bad body or an action the env does not name;
  403 from another site's page (its `Origin` is not this server's).
- `WS /ws`: the server sends `{"type": "state", ...}` on connect and on every change; the page
  sends `{"type": "answer", "query": id, "action": ...}` and gets `{"type": "error", ...}` back
  for an answer that is refused. A connection from another site's page is closed (1008).
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Mapping
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import FastAPI, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from orchestrator.console.session import ConsoleSession, StaleAnswer

PAGE = Path(__file__).parent / "page"


class Answer(BaseModel):
    """The person's answer to one query."""

    model_config = ConfigDict(extra="forbid")

    query: int = Field(ge=1, description="the pending query's id")
    action: str = Field(description="one of the env's action names (the state's `actions`)")


def _refusal(session: ConsoleSession, text: str) -> str | None:
    """Apply one websocket message; the reason it was refused, or None."""
    try:
        message = json.loads(text)
    except ValueError:
        return "not JSON"
    if not isinstance(message, dict) or message.get("type") != "answer":
        return "expected {'type': 'answer', 'query': id, 'action': ...}"
    try:
        answer = Answer.model_validate({k: v for k, v in message.items() if k != "type"})
    except ValidationError as err:
        return "bad answer: " + "; ".join(e["msg"] for e in err.errors())
    try:
        session.answer(answer.query, answer.action)
    except (StaleAnswer, ValueError) as err:  # not pending, or an action the env lacks
        return str(err)
    return None


def same_origin(headers: Mapping[str, str]) -> bool:
    """Whether a request comes from this console's own page (or from no page at all).

    A websocket is not bound by CORS: without this check any web site open in the person's
    browser could connect to 127.0.0.1 and answer the agent's queries.
    """
    origin = headers.get("origin")
    if origin is None:  # not a browser page: curl, scripts, tests
        return True
    return urlsplit(origin).netloc == headers.get("host", "")


def create_app(session: ConsoleSession) -> FastAPI:
    """The app serving one console session."""
    # No /docs or /redoc: their pages load assets from a CDN, and the console runs offline.
    app = FastAPI(title="HILQ console", docs_url=None, redoc_url=None)
    app.mount("/static", StaticFiles(directory=PAGE), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(PAGE / "index.html", media_type="text/html")

    @app.get("/api/state")
    def state() -> dict:
        """What the page shows now."""
        return session.state()

    @app.post("/api/answer")
    def answer(body: Answer, request: Request) -> dict:
        """Answer the pending query."""
        if not same_origin(request.headers):
            raise HTTPException(status_code=403, detail="answers come from the console's page")
        try:
            session.answer(body.query, body.action)
        except StaleAnswer as err:
            raise HTTPException(status_code=409, detail=str(err)) from None
        except ValueError as err:  # an action the env does not name
            raise HTTPException(status_code=422, detail=str(err)) from None
        return {"accepted": True}

    @app.websocket("/ws")
    async def updates(websocket: WebSocket) -> None:
        if not same_origin(websocket.headers):
            await websocket.close(code=1008, reason="another site's page")  # policy violation
            return
        await websocket.accept()
        loop = asyncio.get_running_loop()
        changed = asyncio.Event()

        def notify() -> None:  # called from the session's thread
            try:
                loop.call_soon_threadsafe(changed.set)
            except RuntimeError:  # the event loop is closed: the server is shutting down
                pass

        async def push() -> None:
            while True:
                changed.clear()
                await websocket.send_json({"type": "state", **session.state()})
                await changed.wait()

        unsubscribe = session.subscribe(notify)
        pusher = asyncio.create_task(push())
        try:
            while True:
                refusal = _refusal(session, await websocket.receive_text())
                if refusal is not None:
                    await websocket.send_json({"type": "error", "message": refusal})
        except WebSocketDisconnect:
            pass  # the page went away; the session goes on and waits for the next one
        finally:
            unsubscribe()
            pusher.cancel()

    return app
