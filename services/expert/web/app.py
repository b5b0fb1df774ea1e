"""The console's ASGI app (Starlette, served by uvicorn in a thread of the gateway).

Routes: ``/`` the page, ``/static/*`` its script and style (plain files, no build step),
``/api/state`` the snapshot as JSON, ``/ws`` the WebSocket: the server pushes a snapshot after
every change; the browser sends JSON messages

- ``{"op": "preview", "id": <question>, "text": …}`` → ``{"type": "preview", "id", "text", "result"}``
- ``{"op": "answer", "id": <question>, "text": …}`` → ``{"type": "answered", …}`` or an ``error``
- ``{"op": "remember" | "forget" | "unsettle", "task", "obj", "description"}`` (the correspondence memory)
  → ``{"type": "memory", "op", "task", "obj"}``

A malformed or refused message gets ``{"type": "error", "error": …}`` and the socket stays open; the
error of a memory edit names its ``op``, ``task`` and ``obj`` (the page says it at that row). An
answer is recorded as from ``browser <host>``: the host only, as the port changes on every reconnect.

Access: every request and socket needs the token (``?token=``, an ``Authorization: Bearer``
header, or the cookie the page's first request sets, named for the port); without it, 401. A socket from another
origin is refused (403). Nothing the page shows is inserted as HTML.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import secrets
import threading
from importlib import resources
from typing import Any
from urllib.parse import parse_qs

import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route, WebSocketRoute
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from .console import AnswerRefused, Console

log = logging.getLogger(__name__)
#: the environment variable that gives the gateway its console token (``aba up`` sets it, so that it
#: knows the URL and a restarted gateway keeps it); unset: a random one
TOKEN_ENV = "ABA_EXPERT_TOKEN"
DEFAULT_HTTP = "127.0.0.1:8765"
COOKIE = "aba_console_token"  # + "_<port>": two consoles on one host keep their own cookies
MAX_MESSAGE = 64 * 1024  # bytes of one browser message (uvicorn closes a bigger one's socket: 1009)
MEMORY_POLL_S = 2.0
_STATIC = {"console.js": "text/javascript", "console.css": "text/css"}
MEMORY_OPS = ("remember", "forget", "unsettle")


class ConsoleAddressError(ValueError):
    """The console cannot listen where it was told (a bad address, or the port is taken)."""


def parse_http(value: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``:PORT``, ``PORT``; IPv6 as ``[::1]:PORT``) → (host, port); ValueError names the problem."""
    host, sep, port = value.rpartition(":")
    if not sep:
        host, port = "", value
    host = host.strip("[]") or "127.0.0.1"
    try:
        n = int(port)
    except ValueError:
        raise ValueError(f"--http {value!r}: expected HOST:PORT, e.g. {DEFAULT_HTTP}") from None
    if not 0 <= n <= 65535:
        raise ValueError(f"--http {value!r}: port must be in 0..65535")
    return host, n


def new_token() -> str:
    return secrets.token_urlsafe(24)


def cookie_name(scope: Scope) -> str:
    """The token cookie's name for the port this request came in on (cookies are per host, not port)."""
    server = scope.get("server") or ("", 0)
    return f"{COOKIE}_{server[1]}"


def _given_token(scope: Scope) -> str:
    query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
    if query.get("token"):
        return query["token"][0]
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    for part in headers.get("cookie", "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == cookie_name(scope):
            return value
    return ""


class TokenGate:
    """ASGI middleware: 401 for a request or socket without the right token (module docstring)."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if hmac.compare_digest(_given_token(scope).encode(), self.token.encode()):
            if scope["type"] == "websocket" and not _same_origin(scope):
                await _deny_socket(send, 403, "a socket from another origin")
                return
            await self.app(scope, receive, send)
            return
        if scope["type"] == "http":
            await Response("401: the console needs its token: open the URL the gateway printed (…/?token=…)\n",
                           status_code=401, media_type="text/plain")(scope, receive, send)
        else:
            await _deny_socket(send, 401, "the console needs its token")


def _same_origin(scope: Scope) -> bool:
    headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
    origin = headers.get("origin")
    if origin is None:  # not a browser
        return True
    return origin.split("://", 1)[-1] == headers.get("host", "")


async def _deny_socket(send: Send, status: int, why: str) -> None:
    body = f"{status}: {why}\n".encode()
    await send({"type": "websocket.http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "websocket.http.response.body", "body": body})


def _static(name: str) -> bytes:
    return resources.files("services.expert.web").joinpath("static", name).read_bytes()


def make_app(console: Console, token: str) -> ASGIApp:
    """The console's app behind its token gate."""

    async def page(request: Request) -> Response:
        resp = Response(_static("index.html"), media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-store", "X-Content-Type-Options": "nosniff",
                                 "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
                                                            "connect-src 'self'; script-src 'self'; style-src 'self'"})
        resp.set_cookie(cookie_name(request.scope), token, httponly=True, samesite="strict")
        return resp

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in _STATIC:
            return Response("404: no such file\n", status_code=404, media_type="text/plain")
        return Response(_static(name), media_type=_STATIC[name], headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> Response:
        return JSONResponse(console.snapshot())

    async def socket(ws: WebSocket) -> None:
        await _serve_socket(ws, console)

    app = Starlette(routes=[Route("/", page), Route("/static/{name}", static), Route("/api/state", state),
                            WebSocketRoute("/ws", socket)])
    return TokenGate(app, token)


def _handle(console: Console, msg: Any, who: str) -> dict[str, Any]:
    """One browser message → the reply to that browser (AnswerRefused / ValueError: an error)."""
    if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
        raise ValueError("a message is a JSON object with an 'op'")
    op = msg["op"]
    text = msg.get("text", "")
    if op in ("preview", "answer"):
        qid = msg.get("id")
        if not isinstance(qid, str) or not isinstance(text, str):
            raise ValueError(f"'{op}' needs 'id' and 'text' (strings)")
        if op == "preview":
            return {"type": "preview", "id": qid, "text": text, "result": console.preview(qid, text)}
        sent = console.submit(qid, text, who)
        return {"type": "answered", "id": qid, "text": sent}
    if op in MEMORY_OPS:
        console.memory_edit(op, msg.get("task", ""), msg.get("obj", ""), msg.get("description", ""))
        return {"type": "memory", "op": op, "task": msg.get("task", ""), "obj": msg.get("obj", "")}
    raise ValueError(f"unknown op {op!r} (preview, answer, remember, forget, unsettle)")


def _error(msg: Any, error: str) -> dict[str, Any]:
    """The error reply to ``msg``; that of a memory edit names its row (module docstring)."""
    reply: dict[str, Any] = {"type": "error", "error": error, "id": msg.get("id") if isinstance(msg, dict) else None}
    if isinstance(msg, dict) and msg.get("op") in MEMORY_OPS:
        reply.update({k: msg[k] for k in ("op", "task", "obj") if isinstance(msg.get(k), str)})
    return reply


async def _serve_socket(ws: WebSocket, console: Console) -> None:
    await ws.accept()
    loop = asyncio.get_running_loop()
    dirty = asyncio.Event()
    dirty.set()
    unsubscribe = console.subscribe(lambda: loop.call_soon_threadsafe(dirty.set))
    client = ws.client
    who = f"browser {client.host}" if client else "a browser"  # not its port: a new one at each reconnect

    async def push() -> None:
        memory = None
        while True:
            try:  # the gateway also writes to its memory by itself (after each answer): looked at every 2 s
                await asyncio.wait_for(dirty.wait(), timeout=MEMORY_POLL_S)
            except TimeoutError:
                if await asyncio.to_thread(console.memory_entries) == memory:
                    continue
            dirty.clear()
            snap = await asyncio.to_thread(console.snapshot)
            memory = snap["memory"]
            await ws.send_text(json.dumps({"type": "state", **snap}))

    pusher = asyncio.create_task(push())
    try:
        while True:
            frame = await ws.receive()
            if frame["type"] == "websocket.disconnect":
                break
            raw = frame.get("text")
            msg = None
            try:
                if raw is None:
                    raise ValueError("text frames only (JSON messages)")
                if len(raw) > MAX_MESSAGE:
                    raise ValueError(f"message too long ({len(raw)} > {MAX_MESSAGE} characters)")
                try:
                    msg = json.loads(raw)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"not JSON: {exc}") from None
                reply = await asyncio.to_thread(_handle, console, msg, who)
            except (AnswerRefused, ValueError) as exc:
                reply = _error(msg, str(exc))
            except Exception as exc:  # a bug of ours: that message fails, the console goes on
                log.exception("console message failed")
                reply = _error(msg, f"internal error ({type(exc).__name__}: {exc}); see the gateway's log")
            await ws.send_text(json.dumps(reply))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        unsubscribe()
        pusher.cancel()


class WebServer:
    """uvicorn serving :func:`make_app` on ``host:port`` in a daemon thread."""

    def __init__(self, console: Console, host: str = "127.0.0.1", port: int = 8765, token: str | None = None) -> None:
        self.console, self.token, self.host = console, token or new_token(), host
        config = uvicorn.Config(make_app(console, self.token), host=host, port=port, log_level="warning",
                                ws="websockets-sansio", ws_max_size=MAX_MESSAGE, lifespan="off", access_log=False,
                                timeout_graceful_shutdown=1)
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self.server.run, name="expert-web", daemon=True)

    @property
    def port(self) -> int:
        servers = getattr(self.server, "servers", [])
        for s in servers:
            for sock in s.sockets:
                return int(sock.getsockname()[1])
        return int(self.server.config.port)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={self.token}"

    def start(self, timeout: float = 10.0) -> None:
        """Serve; raises :class:`ConsoleAddressError` when it cannot listen there."""
        self._thread.start()
        for _ in range(int(timeout / 0.05)):
            if self.server.started:
                return
            if not self._thread.is_alive():
                break
            threading.Event().wait(0.05)
        raise ConsoleAddressError(f"the console could not listen on {self.host}:{self.server.config.port} "
                      "(in use, or not an address of this machine)")

    def stop(self) -> None:
        self.server.should_exit = True
        if self._thread.is_alive():  # a gateway whose start failed never started it
            self._thread.join(timeout=3)
        self.server.force_exit = True
