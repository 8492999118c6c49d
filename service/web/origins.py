"""Browser Origin rules: CORS for the HTTP endpoints, Origin checks for WebSocket handshakes.

One pure-ASGI middleware (:class:`OriginGuard`), so both kinds of request follow the same
rule (``FACETRACK_ALLOWED_ORIGINS``, docs/protocol.md "Browsers"):

- a request without an ``Origin`` header (the Python client, curl) passes untouched;
- a request from the service's own origin (``Origin`` host equals the ``Host`` header: the
  page the service serves) passes untouched;
- otherwise the Origin must be in the allowed set (empty set or ``*``: any Origin). An
  allowed cross-origin HTTP request gets ``Access-Control-Allow-Origin``; a preflight
  (``OPTIONS`` with ``Access-Control-Request-Method``) is answered here with 204;
- a refused WebSocket handshake gets HTTP 403 (the socket never opens), a refused HTTP
  request or preflight 403 with a JSON ``detail``.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any
from urllib.parse import urlsplit

__all__ = ["OriginGuard", "ALLOW_HEADERS", "ALLOW_METHODS"]

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: What a cross-origin page may send (the upload's key, bearer tokens, JSON/multipart).
ALLOW_HEADERS = "X-API-Key, Authorization, Content-Type"
ALLOW_METHODS = "GET, POST, OPTIONS"
_MAX_AGE = "600"


def _same_origin(origin: str, host: str | None) -> bool:
    if not host:
        return False
    try:
        return urlsplit(origin).netloc.lower() == host.lower()
    except ValueError:
        return False


class OriginGuard:
    """ASGI middleware applying the Origin/CORS rules.

    Parameters
    ----------
    app : ASGI app
    allowed : frozenset of str
        Allowed origins, lower case, without a trailing slash; empty or ``{"*"}``: any.
    """

    def __init__(self, app: ASGIApp, allowed: frozenset[str]) -> None:
        self.app = app
        self.allowed = allowed
        self.any = not allowed or "*" in allowed

    def permits(self, origin: str, host: str | None) -> bool:
        """Whether a request with this Origin (and Host) may go on."""
        return self.any or origin.rstrip("/").lower() in self.allowed or _same_origin(origin, host)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Apply the rules to one HTTP request or WebSocket handshake."""
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        origin = host = None
        acrm = False
        for k, v in scope.get("headers", ()):
            if k == b"origin":
                origin = v.decode("latin-1")
            elif k == b"host":
                host = v.decode("latin-1")
            elif k == b"access-control-request-method":
                acrm = True
        if origin is None:
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            if self.permits(origin, host):
                return await self.app(scope, receive, send)
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": "origin not allowed"})
            return None
        if not self.permits(origin, host):
            return await _respond(send, 403, {"detail": f"origin {origin} is not allowed"})
        if _same_origin(origin, host):
            return await self.app(scope, receive, send)
        cors = [
            (b"access-control-allow-origin", origin.encode("latin-1")),
            (b"vary", b"Origin"),
        ]
        if scope["method"] == "OPTIONS" and acrm:  # preflight
            extra = [
                (b"access-control-allow-methods", ALLOW_METHODS.encode()),
                (b"access-control-allow-headers", ALLOW_HEADERS.encode()),
                (b"access-control-max-age", _MAX_AGE.encode()),
                (b"content-length", b"0"),
            ]
            await send({"type": "http.response.start", "status": 204, "headers": cors + extra})
            await send({"type": "http.response.body", "body": b""})
            return None

        async def send_with_cors(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = dict(message)
                message["headers"] = list(message.get("headers", ())) + cors
            await send(message)

        return await self.app(scope, receive, send_with_cors)


async def _respond(send: Send, status: int, body: dict[str, Any]) -> None:
    data = json.dumps(body).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(data)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": data})
