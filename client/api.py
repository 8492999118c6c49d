"""``TrackClient``: a Python client of the ``/v1/track`` WebSocket protocol.

>>> async with TrackClient(url, frame={"encoding": "jpeg"}, mode="lossless") as c:  # doctest: +SKIP
...     await c.send(jpeg_bytes, timestamp_ms=0)
...     async for event in c.events():
...         ...

The client owns everything needed to continue after a dropped connection, so no server has to
remember a session: it keeps the frames that have no reply yet (at most ``window`` of them),
the latest calibration the server sent and the last :class:`ResumeState`. On an unexpected
close it reconnects (possibly to another replica behind a balancer), sends a hello with
``resume`` (the server then sends no stream header and codes an intra frame first) and, in
lossless mode, resends the unanswered frames. The ``.fba`` bytes are appended to ``fba`` as
they arrive, so the file is always a valid stream prefix and is closed by the end chunk.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from ssl import SSLContext
from typing import Any, BinaryIO

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from service.web.protocol import (
    CalibrationReply,
    CloseCode,
    EndReply,
    ErrorReply,
    FbaOptions,
    FrameFormat,
    FrameReply,
    Hello,
    Mode,
    Outputs,
    Ready,
    ResumeState,
    pack_frame,
)

__all__ = [
    "RoomSummary",
    "watch_room","TrackClient", "FrameEvent", "SessionClosed", "ClientStats"]

#: Close codes after which the client reconnects and resumes (``None``: no close frame, the
#: connection was lost). Every other code ends the session for good.
_RECONNECTABLE = frozenset(
    {
        None,
        1001,  # going away
        1006,  # abnormal closure
        CloseCode.INTERNAL_ERROR,
        CloseCode.SERVICE_RESTART,
        CloseCode.TRY_AGAIN_LATER,
        CloseCode.NOT_READING,
    }
)


class SessionClosed(Exception):
    """The server closed the session for good; ``code`` and ``reason`` say why."""

    def __init__(self, code: int | None, reason: str) -> None:
        super().__init__(f"session closed ({code}): {reason}")
        self.code = code
        self.reason = reason


@dataclass(frozen=True)
class FrameEvent:
    """One processed frame: the server's reply and its FBA chunk."""

    reply: FrameReply
    chunk: bytes


@dataclass
class ClientStats:
    """Counters for progress displays."""

    n_sent: int = 0
    n_replies: int = 0
    n_errors: int = 0
    n_dropped: int = 0
    n_reconnects: int = 0
    status: str = "-"
    latencies_ms: list[float] = field(default_factory=list)  # round trip, send → reply
    t_start: float = field(default_factory=time.perf_counter)


Event = FrameEvent | ErrorReply | CalibrationReply | EndReply


class TrackClient:
    """Stream frames to the tracking service and receive results.

    Parameters
    ----------
    url : str
        ``ws://host:port/v1/track``.
    frame : FrameFormat or mapping
        Frame encoding and size (``{"encoding": "jpeg"}``, ``{"encoding": "grey", "width":
        640, "height": 480}``).
    mode : {"live", "lossless"}
    fps : float
        Source frame rate (for the FBA header).
    outputs, fba : mapping, optional
        :class:`Outputs` and :class:`FbaOptions` fields.
    api_key : str, optional
    calibration : mapping, optional
        A saved calibration to start from.
    fba_file : binary file, optional
        Receives the FBA stream (header, chunks, end) as it arrives.
    window : int
        Lossless mode: most frames sent without a reply; :meth:`send` waits beyond it.
    max_reconnects : int
        Reconnection attempts per drop (0: none).
    reconnect_delay_s : float
        First delay between attempts (doubles up to 2 s).
    open_timeout_s : float
        Connect + handshake limit.
    compress : bool
        Offer permessage-deflate. Off by default: JPEG/PNG frames do not compress, and
        deflating every frame costs more CPU (about 1.6 ms per 640x480 JPEG) than the service
        spends tracking it. Worth it only for raw frames over a slow link.
    room : str, optional
        Publish the session's FBA stream to this room (watchers: :func:`watch_room`).
    ssl : ssl.SSLContext, optional
        For ``wss://`` URLs with a private CA or self-signed certificate (default: the
        system's CAs).
    """

    def __init__(
        self,
        url: str,
        *,
        frame: FrameFormat | Mapping[str, Any],
        mode: Mode | str = Mode.LOSSLESS,
        fps: float = 25.0,
        outputs: Mapping[str, Any] | None = None,
        fba: Mapping[str, Any] | None = None,
        api_key: str | None = None,
        calibration: Mapping[str, Any] | None = None,
        fba_file: BinaryIO | None = None,
        window: int = 8,
        max_reconnects: int = 5,
        reconnect_delay_s: float = 0.2,
        open_timeout_s: float = 10.0,
        compress: bool = False,
        room: str | None = None,
        ssl: SSLContext | None = None,
    ) -> None:
        self.url = url
        self.ssl = ssl
        self.hello = Hello(
            frame=frame if isinstance(frame, FrameFormat) else FrameFormat(**frame),
            fps=fps,
            mode=Mode(mode),
            outputs=Outputs(**(outputs or {})),
            fba=FbaOptions(**(fba or {})),
            api_key=api_key,
            calibration=dict(calibration) if calibration else None,
            room=room,
        )
        self.fba_file = fba_file
        self.window = max(1, window)
        self.max_reconnects = max_reconnects
        self.reconnect_delay_s = reconnect_delay_s
        self.open_timeout_s = open_timeout_s
        self.compress = compress
        self.stats = ClientStats()
        self.ready: Ready | None = None
        self.calibration: dict[str, Any] | None = self.hello.calibration
        self.resume_state: ResumeState | None = None
        self.end_reply: EndReply | None = None
        self._ws: ClientConnection | None = None
        # seq -> [message, time sent, connection generation it was sent on]
        self._unacked: OrderedDict[int, list[Any]] = OrderedDict()
        self._gen = 0
        self._space = asyncio.Condition()
        self._connected = asyncio.Event()
        self._events: asyncio.Queue[Event | SessionClosed | None] = asyncio.Queue(maxsize=256)
        self._reader: asyncio.Task[None] | None = None
        self._next_seq = 0
        self._ending = False
        self._closed: SessionClosed | None = None
        self._pending_chunk: FrameReply | None = None
        self._tail = b""  # closes the FBA file after the last chunk written (see FrameReply)
        self._file_open = False  # the file has a header and no end code yet

    # -- context manager ------------------------------------------------------------------

    async def __aenter__(self) -> TrackClient:
        await self._open(resume=False)
        self._reader = asyncio.create_task(self._read_loop())
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the connection without waiting for the end (see :meth:`end`)."""
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(BaseException):
                await self._reader
            self._reader = None
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()
            self._ws = None

    def close_fba_file(self) -> None:
        """End the FBA file at the last frame received (when the session cannot go on).

        Appends the last frame's tail and the end code, so the file stays a valid stream.
        """
        if self.fba_file is not None and self._file_open:
            self.fba_file.write(self._tail + b"\x00\x00\x01\xb1")
            self.fba_file.flush()
            self._file_open = False

    # -- sending --------------------------------------------------------------------------

    async def send(self, payload: bytes, timestamp_ms: int, *, flags: int = 0) -> int:
        """Send one encoded frame; returns its ``seq``.

        In lossless mode this waits while ``window`` frames have no reply, and frames are
        resent after a reconnection. Raises :class:`SessionClosed` when the session is over.
        """
        lossless = self.hello.mode is Mode.LOSSLESS
        seq = self._next_seq
        self._next_seq += 1
        message = pack_frame(seq, int(timestamp_ms), payload, flags)
        if lossless:
            async with self._space:
                await self._space.wait_for(
                    lambda: len(self._unacked) < self.window or self._closed is not None
                )
        self._raise_if_closed()
        entry: list[Any] = [message, time.perf_counter(), -1]
        self._unacked[seq] = entry
        if not lossless and len(self._unacked) > 4 * self.window:  # live: forget dropped ones
            self._unacked.popitem(last=False)
        while True:
            await self._connected.wait()
            self._raise_if_closed()
            if entry[2] == self._gen:
                break  # the reconnection already resent it
            try:
                assert self._ws is not None
                entry[2] = self._gen
                await self._ws.send(message)
                break
            except ConnectionClosed:
                if lossless:
                    break  # it is in _unacked: the reconnection resends it
                await asyncio.sleep(0.01)
        self.stats.n_sent += 1
        return seq

    async def reset(self) -> None:
        """Ask the server to forget the face and re-detect from the next frame."""
        await self._connected.wait()
        assert self._ws is not None
        await self._ws.send(json.dumps({"type": "reset"}))

    async def end(self, timeout_s: float = 60.0) -> EndReply:
        """Finish the session: the server processes what it has, sends the end chunk, closes.

        Events not yet consumed stay available from :meth:`events`.
        """
        self._ending = True
        async with asyncio.timeout(timeout_s):
            while self.end_reply is None:
                self._raise_if_closed()
                await self._connected.wait()
                try:
                    assert self._ws is not None
                    await self._ws.send(json.dumps({"type": "end"}))
                except ConnectionClosed:
                    await asyncio.sleep(0.05)
                    continue
                while self.end_reply is None and self._connected.is_set():
                    if self._closed is not None and self.end_reply is None:
                        raise self._closed
                    await asyncio.sleep(0.01)
        return self.end_reply

    # -- receiving ------------------------------------------------------------------------

    async def events(self) -> AsyncIterator[Event]:
        """Yield replies in arrival order until the end (or raise :class:`SessionClosed`)."""
        while True:
            item = await self._events.get()
            if item is None:
                return
            if isinstance(item, SessionClosed):
                raise item
            yield item
            if isinstance(item, EndReply):
                return

    # -- internals ------------------------------------------------------------------------

    def _raise_if_closed(self) -> None:
        if self._closed is not None:
            raise self._closed

    async def _open(self, *, resume: bool) -> None:
        hello = self.hello
        if resume:
            hello = hello.model_copy(
                update={"resume": self.resume_state, "calibration": self.calibration}
            )
        ws = await connect(
            self.url,
            open_timeout=self.open_timeout_s,
            max_size=64 * 1024 * 1024,
            max_queue=64,
            ping_interval=None,
            compression="deflate" if self.compress else None,
            **({"ssl": self.ssl} if self.ssl is not None else {}),
        )
        try:
            await ws.send(hello.model_dump_json(by_alias=True, exclude_none=True))
            first = await ws.recv()
            if isinstance(first, bytes):
                raise SessionClosed(None, "server sent binary before ready")
            obj = json.loads(first)
            if obj.get("type") != "ready":
                with contextlib.suppress(ConnectionClosed):
                    await ws.recv()
                code = ws.close_code
                raise SessionClosed(code, obj.get("reason") or ws.close_reason or str(obj))
            ready = Ready.model_validate(obj)
            if ready.fba_header_bytes:
                header = await ws.recv()
                assert isinstance(header, bytes) and len(header) == ready.fba_header_bytes
                if self.fba_file is not None and not resume:
                    self.fba_file.write(header)
                    self._file_open = True
                    self._tail = b"\x7f"  # stuffing after the (aligned) header
        except ConnectionClosed as exc:
            raise SessionClosed(exc.rcvd.code if exc.rcvd else None, str(exc)) from None
        except BaseException:
            await ws.close()
            raise
        self.ready = ready
        self._ws = ws
        if resume and self.fba_file is not None and self._file_open:
            # close the old stream prefix at its last frame; the resumed chunks follow
            self.fba_file.write(self._tail)
            self._tail = b""
        if self.resume_state is None:  # from now on a reconnection appends to this stream
            self.resume_state = ResumeState(
                session_id=ready.session_id, n_frames=0, n_dropped=0, last_seq=-1
            )
        if resume and self.hello.mode is Mode.LOSSLESS:
            self._gen += 1
            for entry in list(self._unacked.values()):
                entry[2] = self._gen
                await ws.send(entry[0])
        elif resume:
            self._gen += 1
            self._unacked.clear()
        self._connected.set()

    async def _reconnect(self, code: int | None, reason: str) -> None:
        self._connected.clear()
        if code not in _RECONNECTABLE or self.max_reconnects == 0:
            raise SessionClosed(code, reason)
        delay = self.reconnect_delay_s
        last: BaseException | None = None
        for _ in range(self.max_reconnects):
            await asyncio.sleep(delay)
            delay = min(2.0, delay * 2)
            try:
                await self._open(resume=True)
            except SessionClosed as exc:
                if exc.code not in _RECONNECTABLE:
                    raise
                last = exc
                continue
            except (
                OSError,
                InvalidHandshake,
                InvalidStatus,
                TimeoutError,
                ConnectionClosed,
            ) as exc:
                last = exc
                continue
            self.stats.n_reconnects += 1
            return
        raise SessionClosed(code, f"could not reconnect after {self.max_reconnects} tries: {last}")

    async def _read_loop(self) -> None:
        try:
            while True:
                ws = self._ws
                assert ws is not None
                try:
                    msg = await ws.recv()
                except ConnectionClosed as exc:
                    code = exc.rcvd.code if exc.rcvd is not None else None
                    reason = exc.rcvd.reason if exc.rcvd is not None else "connection lost"
                    if self.end_reply is not None:
                        await self._events.put(None)
                        return
                    await self._reconnect(code, reason)
                    continue
                await self._handle(msg)
        except SessionClosed as exc:
            self.close_fba_file()
            self._closed = exc
            self._connected.set()
            async with self._space:
                self._space.notify_all()
            await self._events.put(exc)

    async def _handle(self, msg: str | bytes) -> None:
        if isinstance(msg, bytes):
            pending = self._pending_chunk
            self._pending_chunk = None
            if self.fba_file is not None:
                self.fba_file.write(msg)
            if pending is not None:
                await self._deliver(pending, msg)
            return
        if msg.startswith('{"type":"frame"'):  # the server writes the type first: parse once
            kind, obj = "frame", None
        else:
            obj = json.loads(msg)
            kind = obj.get("type")
        if kind == "frame":
            reply = (FrameReply.model_validate_json(msg) if obj is None
                     else FrameReply.model_validate(obj))
            if reply.fba_bytes:
                self._pending_chunk = reply  # its chunk is the next (binary) message
            else:
                await self._deliver(reply, b"")
        elif kind == "error":
            err = ErrorReply.model_validate(obj)
            self.stats.n_errors += 1
            if err.seq is not None:
                await self._ack(err.seq)
            await self._events.put(err)
        elif kind == "calibration":
            cal = CalibrationReply.model_validate(obj)
            self.calibration = cal.calibration
            await self._events.put(cal)
        elif kind == "end":
            end = EndReply.model_validate(obj)
            if end.fba_bytes:
                chunk = await self._ws.recv()  # type: ignore[union-attr]
                if self.fba_file is not None and isinstance(chunk, bytes):
                    self.fba_file.write(chunk)
                    self.fba_file.flush()
            self.end_reply = end
            self._file_open = False
            await self._events.put(end)

    async def _deliver(self, reply: FrameReply, chunk: bytes) -> None:
        sent = self._unacked.get(reply.seq)
        if sent is not None:
            self.stats.latencies_ms.append((time.perf_counter() - sent[1]) * 1000.0)
        await self._ack(reply.seq)
        if reply.fba_tail:
            self._tail = bytes.fromhex(reply.fba_tail)
        self.resume_state = reply.resume
        self.stats.n_replies += 1
        self.stats.n_dropped = reply.n_dropped
        self.stats.status = reply.status
        await self._events.put(FrameEvent(reply, chunk))

    async def _ack(self, seq: int) -> None:
        if self.hello.mode is Mode.LIVE:
            # every frame sent before this one that has no reply was dropped by the server
            while self._unacked and next(iter(self._unacked)) <= seq:
                self._unacked.popitem(last=False)
        else:
            self._unacked.pop(seq, None)
        async with self._space:
            self._space.notify_all()


@dataclass
class RoomSummary:
    """What :func:`watch_room` saw.

    Attributes
    ----------
    messages : list of dict
        Every text message, in order (``room``, ``publisher``, ``snapshot``, ``frame``, ...).
    n_bytes : int
        FBA bytes received (header, chunks, end chunk).
    close_code : int or None
        The server's close code (1000 after the publisher's end).
    arrivals : list of float
        ``time.perf_counter()`` when each ``frame`` message arrived (for latency checks).
    """

    messages: list[dict[str, Any]] = field(default_factory=list)
    n_bytes: int = 0
    close_code: int | None = None
    arrivals: list[float] = field(default_factory=list)

    @property
    def frames(self) -> list[dict[str, Any]]:
        """The ``frame`` messages."""
        return [m for m in self.messages if m.get("type") == "frame"]


async def watch_room(
    url: str,
    *,
    api_key: str | None = None,
    fba_file: BinaryIO | None = None,
    ssl: SSLContext | None = None,
    open_timeout_s: float = 10.0,
) -> RoomSummary:
    """Watch a room until its publisher ends (or the server closes the socket).

    Parameters
    ----------
    url : str
        ``ws://host:port/v1/rooms/ROOM``.
    api_key : str, optional
    fba_file : binary file, optional
        Receives every binary message: together they are one valid FBA stream.
    ssl : ssl.SSLContext, optional
    open_timeout_s : float

    Returns
    -------
    RoomSummary

    Notes
    -----
    When the socket closes without the room's ``end`` (the server shut down: 1012), the
    stream written to ``fba_file`` is closed at its last complete chunk (its ``fba_tail`` and
    the end code), so the file stays valid.
    """
    out = RoomSummary()
    tail = b""  # closes the stream after the last binary message received
    next_tail = b""
    ended = False
    async with connect(
        url,
        open_timeout=open_timeout_s,
        max_size=64 * 1024 * 1024,
        ping_interval=None,
        compression=None,
        **({"ssl": ssl} if ssl is not None else {}),
    ) as ws:
        await ws.send(json.dumps({"type": "watch", "protocol": 1, "api_key": api_key}))
        try:
            async for msg in ws:
                if isinstance(msg, bytes):
                    out.n_bytes += len(msg)
                    tail = next_tail
                    if fba_file is not None:
                        fba_file.write(msg)
                    continue
                obj = json.loads(msg)
                out.messages.append(obj)
                kind = obj.get("type")
                if kind == "frame":
                    out.arrivals.append(time.perf_counter())
                    next_tail = bytes.fromhex(obj.get("fba_tail", ""))
                elif kind == "publisher":
                    next_tail = b"\x7f"  # after the (aligned) header
                elif kind == "end":
                    ended = True
        except ConnectionClosed:
            pass
        out.close_code = ws.close_code
    if not ended and tail and fba_file is not None:
        fba_file.write(tail + b"\x00\x00\x01\xb1")
    return out
