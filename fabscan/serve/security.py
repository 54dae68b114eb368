"""The server's door: the access token, the allowed hosts and origins, and the request size limit, as one
ASGI middleware in front of every route (pages, files, the API and the WebSockets alike).

- **Token.** On a non-local bind every request must carry the token printed at start: the ``token`` query
  parameter, an ``Authorization: Bearer`` or ``X-FabScan-Token`` header, or the ``fabscan_token`` cookie
  (set on the first request that brought it, so that the page's images and downloads carry it too).
  Without it: 401 (a WebSocket is closed with 1008 before it is accepted). Compared in constant time.
- **Hosts.** On a local bind (127.0.0.1, localhost, ::1) the ``Host`` header must name the loopback
  too, so that a web page elsewhere cannot reach the server through DNS rebinding.
- **Origins.** A request that changes something (not GET/HEAD) must carry the ``X-FabScan`` header
  (a page of another origin cannot send it without a CORS preflight, which this server never grants); a
  WebSocket's ``Origin``, when given, must be this server's.
- **Size.** A request body over ``max_body`` bytes is refused with 413 (by its Content-Length, or when the
  bytes read pass it).

Every refusal is a JSON message ``{"error": "..."}``.
"""

from __future__ import annotations

import json
import secrets
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs

from starlette.exceptions import HTTPException

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")
COOKIE = "fabscan_token"
SAFE_METHODS = ("GET", "HEAD")


def is_local(host: str) -> bool:
    """True for a loopback bind address (no token needed there)."""
    return host in LOCAL_HOSTS or host.startswith("127.")


def new_token() -> str:
    """A fresh access token (URL-safe, 192 bits)."""
    return secrets.token_urlsafe(24)


class TooLarge(HTTPException):
    """A request body that passed the limit while it was read."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body is over the limit of {limit:,} bytes")


class Guard:
    """ASGI middleware: see the module docstring. ``token`` None: no token needed (a local bind)."""

    def __init__(self, app: Any, *, token: str | None, local: bool, max_body: int) -> None:
        self.app, self.token, self.local, self.max_body = app, token, local, int(max_body)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        ws = scope["type"] == "websocket"
        problem, status = self._check(scope, headers, ws)
        if problem is not None:
            return await (_refuse_ws(receive, send, problem) if ws else _json(send, status, problem))
        set_cookie = self.token is not None and self._query_token(scope) == self.token and \
            _cookies(headers).get(COOKIE) != self.token
        if ws:
            return await self.app(scope, receive, send)
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            return await _json(send, 413, f"the request body is over the limit of {self.max_body:,} bytes")
        seen = 0

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_body:
                    raise TooLarge(self.max_body)
            return msg

        started = False

        async def send_with_cookie(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
                if set_cookie:
                    cookie = f"{COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                    msg = {**msg, "headers": list(msg.get("headers", [])) + [(b"set-cookie", cookie.encode())]}
            await send(msg)

        try:
            await self.app(scope, limited_receive, send_with_cookie)
        except TooLarge:
            if not started:
                await _json(send, 413, f"the request body is over the limit of {self.max_body:,} bytes")

    def _query_token(self, scope) -> str | None:
        q = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        return q.get("token", [None])[0]

    def _check(self, scope, headers: dict[str, str], ws: bool) -> tuple[str | None, int]:
        host = headers.get("host", "")
        if self.local and _hostname(host) not in LOCAL_HOSTS and not _hostname(host).startswith("127."):
            return f"this server answers only to localhost, not to host '{host[:80]}'", 403
        if self.token is not None:
            given = [self._query_token(scope), headers.get("x-fabscan-token"), _cookies(headers).get(COOKIE)]
            auth = headers.get("authorization", "")
            if auth.lower().startswith("bearer "):
                given.append(auth[7:].strip())
            if not any(g is not None and secrets.compare_digest(g.encode(), self.token.encode()) for g in given):
                return "a token is needed: open the address `fabscan serve` printed (it ends in ?token=...)", 401
        origin = headers.get("origin")
        if ws:
            if origin is not None and _origin_host(origin) != host:
                return f"WebSocket from another origin ({origin[:80]}) refused", 403
        elif scope.get("method", "GET") not in SAFE_METHODS:
            if "x-fabscan" not in headers:
                return "a request that changes something must come from the page (X-FabScan header missing)", 403
            if origin is not None and _origin_host(origin) != host:
                return f"request from another origin ({origin[:80]}) refused", 403
        return None, 200


def _hostname(host: str) -> str:
    if host.startswith("["):
        return host[1:].partition("]")[0]
    return host.rpartition(":")[0] if host.count(":") == 1 else host


def _origin_host(origin: str) -> str:
    return origin.partition("://")[2].rstrip("/")


def _cookies(headers: dict[str, str]) -> dict[str, str]:
    c = SimpleCookie()
    try:
        c.load(headers.get("cookie", ""))
    except Exception:  # a malformed Cookie header counts as none
        return {}
    return {k: m.value for k, m in c.items()}


async def _json(send, status: int, message: str) -> None:
    body = json.dumps({"error": message}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


async def _refuse_ws(receive, send, message: str) -> None:
    # closing before accepting makes the server answer the handshake with 403; the reason says why
    await receive()  # websocket.connect
    await send({"type": "websocket.close", "code": 1008, "reason": message[:120]})
