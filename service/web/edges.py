"""HTTP and WebSocket connection edges: uvicorn protocols with the service's limits.

uvicorn's httptools protocol reads a request's headers without a size limit (llhttp hands the
value over in pieces that are concatenated, so a 50 MB header costs seconds of event-loop
time) and keeps a connection that never completes its request open for ever. Its WebSocket
protocol closes a connection with ``transport.close()``, which waits for the write buffer to
drain: a client that stopped reading keeps its descriptor and megabytes of kernel buffers.
``facetrack serve`` runs uvicorn with the two protocol classes here:

:class:`HttpProtocol`
    - the request line and headers may take at most ``max_header_bytes``
      (``FACETRACK_MAX_HEADER_BYTES``, 64 KiB): more is answered ``431`` and the connection
      is closed, after parsing at most one socket read past the limit (what the client
      still sends is read and dropped, unparsed, for at most 2 s so it gets the answer);
    - they must arrive within ``header_timeout_s`` (``FACETRACK_HEADER_TIMEOUT_S``, 10 s)
      of the connection opening or of the previous response's end, else ``408`` and close:
      an idle connection without a request and a slowloris connection both end there.
      (Between requests uvicorn's own keep-alive timeout, 5 s, still applies.)
:class:`WebSocketProtocol`
    - the connection's kernel send buffer is capped at ``ws_send_buffer_bytes``
      (``FACETRACK_WS_SEND_BUFFER_BYTES``, 256 KiB; Linux doubles it): replies are a few kB
      per frame, and a client that stops reading holds at most that much kernel memory
      before its send timeout (4009) starts;
    - when the app closes a session while its client is not reading (close 4009: the write
      buffer is over its high-water mark), or ends it without its close frame getting out,
      the transport is aborted at once (the kernel drops the queued data and sends a reset);
      when the 4009 close frame could still be written (the buffer had just drained under
      the mark), the client has ``NOT_READING_CLOSE_S`` to answer it, then the same reset;
    - when the close frame was sent, the connection is closed when the client answers it or
      after ``close_timeout`` (uvicorn's 10 s); if unsent data remains then, it is aborted.
    - a keepalive ping left unanswered for ``ws_ping_timeout`` (20 s) aborts as well.

The limits are read from the environment (``FACETRACK_*``, :func:`settings_from_env`) once
per process, at the first connection: these classes are built by uvicorn, not by the app.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import socket
import struct
from typing import Any

from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

from .settings import WebSettings, settings_from_env

__all__ = ["HttpProtocol", "WebSocketProtocol", "edge_settings"]

log = logging.getLogger("facetrack.edges")

#: After a 408/431 answer the connection is half-closed and the client's further data is
#: read and dropped for at most this long; then it is aborted.
LINGER_S = 2.0
#: The service's close code for a client that does not read its replies.
NOT_READING = 4009
#: A client closed with 4009 whose close frame could be written gets this long to answer it
#: (not the handshake's ``close_timeout``): it has already shown it does not read.
NOT_READING_CLOSE_S = 0.5


def reset(transport: asyncio.BaseTransport) -> None:
    """Make closing ``transport`` send a reset and drop its unsent data (SO_LINGER 0).

    A plain close leaves a socket with unsent data to the kernel, which goes on offering it
    to a client that does not read (FIN_WAIT1, zero-window probes, for minutes); only unread
    received data would make it reset. Aborting a connection means dropping it now.
    """
    sock = transport.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))


@functools.cache
def edge_settings() -> WebSettings:
    """The settings the edge protocols use (the environment, read once per process)."""
    return settings_from_env()


class HttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header size limit and a header timeout."""

    def __init__(self, config: Any, server_state: Any, app_state: dict[str, Any],
                 _loop: asyncio.AbstractEventLoop | None = None) -> None:  # fmt: skip
        super().__init__(config, server_state, app_state, _loop)
        s = edge_settings()
        self.max_header_bytes = s.max_header_bytes
        self.header_timeout_s = s.header_timeout_s
        self._awaiting_headers = False
        self._header_bytes = 0
        self._header_timer: asyncio.TimerHandle | None = None
        self._discarding = False  # refused: what the client still sends is dropped
        self._lost = False

    # -- the header budget ------------------------------------------------------------------

    def _arm(self) -> None:
        """A request's headers are due: count their bytes and start their clock."""
        self._disarm()
        self._awaiting_headers = True
        self._header_bytes = 0
        self._header_timer = self.loop.call_later(self.header_timeout_s, self._header_timeout)

    def _disarm(self) -> None:
        self._awaiting_headers = False
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _header_timeout(self) -> None:
        self._header_timer = None
        if self._awaiting_headers and not self.transport.is_closing():
            self._reject(408, f"request headers not received within {self.header_timeout_s:g} s")

    def _reject(self, status: int, message: str) -> None:
        """Answer ``status`` with a one-line body and close the connection."""
        self._disarm()
        body = (message + "\n").encode("latin-1", "replace")
        head = [STATUS_LINE[status]]
        for name, value in self.server_state.default_headers:
            head += [name, b": ", value, b"\r\n"]
        head += [
            b"content-type: text/plain; charset=utf-8\r\n",
            b"content-length: " + str(len(body)).encode() + b"\r\n",
            b"connection: close\r\n\r\n",
            body,
        ]
        self.transport.write(b"".join(head))
        # Lingering close (as nginx does): half-close and read and drop what the client still
        # sends, so the answer is not lost to the reset a close with unread data would send;
        # whatever happens, the connection is gone LINGER_S later.
        self._discarding = True
        if self.transport.can_write_eof():
            self.transport.write_eof()
        else:
            self.transport.close()
        self.loop.call_later(LINGER_S, self._linger_over)

    def _linger_over(self) -> None:
        if not self._lost:
            reset(self.transport)
            self.transport.abort()

    # -- uvicorn hooks ----------------------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:  # type: ignore[override]
        """A new connection: its first request's headers are due."""
        super().connection_made(transport)  # type: ignore[arg-type]
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        """Stop the timers; uvicorn's bookkeeping."""
        self._lost = True
        self._disarm()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        """Count header bytes while a request's headers are due; 431 past the limit."""
        if self._discarding or self.transport.is_closing():
            return
        if self._awaiting_headers:
            self._header_bytes += len(data)
        super().data_received(data)
        if (self._awaiting_headers and self._header_bytes > self.max_header_bytes
                and not self.transport.is_closing()):  # fmt: skip
            self._reject(431, f"request headers over {self.max_header_bytes} bytes")

    def on_headers_complete(self) -> None:
        """The headers are in: stop their clock."""
        self._disarm()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        """The next request's headers are due (keep-alive)."""
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm()


class _CorkedTransport:
    """A transport whose writes within one turn of the event loop go out as one write.

    A frame reply is two WebSocket messages (the JSON, then the FBA chunk), each written by
    uvicorn as it is sent: two system calls and two TCP segments per frame. Here the bytes
    written in one turn are joined and written at its end (or before anything that closes or
    measures the transport). Everything else is the wrapped transport's.
    """

    __slots__ = ("_t", "_pending", "_loop")

    def __init__(self, transport: Any) -> None:
        self._t = transport
        self._pending: list[bytes] = []
        self._loop = asyncio.get_running_loop()

    def write(self, data: bytes) -> None:
        if not self._pending:
            self._loop.call_soon(self._flush)
        self._pending.append(data)

    def writelines(self, lines: Any) -> None:
        for data in lines:
            self.write(data)

    def _flush(self) -> None:
        if self._pending:
            data = b"".join(self._pending) if len(self._pending) > 1 else self._pending[0]
            self._pending.clear()
            if not self._t.is_closing():
                self._t.write(data)

    def get_write_buffer_size(self) -> int:
        return self._t.get_write_buffer_size() + sum(len(d) for d in self._pending)

    def close(self) -> None:
        self._flush()
        self._t.close()

    def write_eof(self) -> None:
        self._flush()
        self._t.write_eof()

    def abort(self) -> None:
        self._pending.clear()
        self._t.abort()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._t, name)


class WebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's websockets (sans-I/O) protocol that never lingers on a client not reading."""

    def __init__(self, config: Any, server_state: Any, app_state: dict[str, Any],
                 _loop: asyncio.AbstractEventLoop | None = None) -> None:  # fmt: skip
        super().__init__(config, server_state, app_state, _loop)
        self._lost = False
        self._draining = False
        self.send_buffer_bytes = edge_settings().ws_send_buffer_bytes

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        """Cap the connection's kernel send buffer; join each turn's writes into one.

        A client that stops reading then holds at most this much of the server's memory,
        and its send timeout starts that soon.
        """
        transport = _CorkedTransport(transport)  # type: ignore[assignment]
        super().connection_made(transport)
        sock = transport.get_extra_info("socket")
        if sock is not None and self.send_buffer_bytes:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.send_buffer_bytes)

    def handle_parser_exception(self) -> None:
        """A frame the protocol refuses (1009 over ``max_size``, a protocol error).

        uvicorn writes the close frame and closes the transport at once; while the client is
        still sending its oversized message, that close resets the connection, and a reset
        can discard the close frame before the client reads it. Here the close frame is
        written, the sending side half-closed, and what the client still sends is read and
        dropped until it closes, for at most ``LINGER_S``.
        """
        assert self.conn.close_sent is not None
        code, reason = self.conn.close_sent.code, self.conn.close_sent.reason
        self.queue.put_nowait({"type": "websocket.disconnect", "code": code, "reason": reason})
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        self._draining = True
        with contextlib.suppress(OSError, RuntimeError, NotImplementedError):
            if self.transport.can_write_eof():
                self.transport.write_eof()
        # Held as the close timer: uvicorn closes the transport as soon as the app returns
        # unless a close timer is pending, and a close with the client's data still unread
        # sends a reset, which can discard the close frame before the client reads it.
        if self.close_timer is not None:
            self.close_timer.cancel()
        self.close_timer = self.loop.call_later(LINGER_S, self._drain_over)

    def data_received(self, data: bytes) -> None:
        """Uvicorn's, except after a refused frame: then the data is dropped unread."""
        if self._draining:
            return
        super().data_received(data)

    def _drain_over(self) -> None:
        self.close_timer = None
        if not self._lost:
            self.transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        """Stop the timers; uvicorn's bookkeeping."""
        self._lost = True
        super().connection_lost(exc)

    def _abort(self, why: str) -> None:
        if not self._lost:
            log.info("aborting WebSocket connection %s: %s", self.client, why)
            reset(self.transport)
            self.transport.abort()

    def _close_or_abort(self) -> None:
        """The close handshake's time is up: close, or abort when data is still unsent."""
        self.close_timer = None
        if self._lost:
            return
        if self.transport.get_write_buffer_size() > 0:
            self._abort("close handshake timed out with unsent data")
        else:
            self.transport.close()

    async def send(self, message: Any) -> None:
        """Uvicorn's send; after a close frame, close or abort when the handshake times out.

        A close 4009 (the client is not reading) while the transport's buffer is over its
        high-water mark aborts at once: the close frame could never be written.
        """
        closing = message.get("type") == "websocket.close"
        if (closing and message.get("code") == NOT_READING and self.handshake_complete
                and not self._lost):  # fmt: skip
            if not self.writable.is_set():
                self._abort("close requested while the client is not reading")
                return
            # armed before the send: the app stops waiting for it after a moment (its close
            # frame may wait for a drain that never comes), and the reset must follow anyway
            self.loop.call_later(NOT_READING_CLOSE_S, self._abort,
                                 "client not reading: close frame unanswered")
            await super().send(message)
            return
        await super().send(message)
        if closing and self.close_timer is not None:
            self.close_timer.cancel()
            self.close_timer = self.loop.call_later(self.close_timeout, self._close_or_abort)

    async def run_asgi(self) -> None:
        """Run the app; abort the transport if its close frame could not be written."""
        await super().run_asgi()
        # The app is done with the connection. If its close frame never got out (the client
        # stopped reading, so the app's close could not be written), nothing queued will
        # ever be read: drop it now rather than wait for a buffer that never drains.
        if self.handshake_complete and not self.close_sent and self.initial_response is None:
            self._abort("session over, close frame not written (client not reading)")

    def keepalive_timeout(self) -> None:
        """Uvicorn's keepalive failure (1011), then abort: the client is gone."""
        super().keepalive_timeout()
        self._abort("keepalive ping unanswered")
