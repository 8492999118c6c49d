"""Rooms: a session publishes its FBA stream to a room, watchers receive it.

The fan-out lives in the event loop of the worker process, which sees every reply and FBA
chunk anyway; the compute processes know nothing of rooms. One :class:`RoomHub` per app
(``app.state.rooms``) holds the rooms that have a publisher or a watcher in this process.
A publisher's connection makes three calls: :meth:`RoomHub.publish` after its Ready,
:meth:`Publication.frame` after each frame reply and :meth:`Publication.leave` when it ends,
plus :meth:`Publication.take_intra_request` before each frame. None of them waits: each
watcher has its own bounded queue and sender task, so a slow watcher never slows the
publisher or the other watchers (docs/protocol.md, "Rooms").

Each watcher gets a valid FBA stream of its own: the stream header, then chunks from an
intra frame on. A watcher that starts late, or one that fell behind and lost queued frames,
is spliced in at the next intra frame exactly as a resumed session is: the tail byte of the
last chunk it got (the pending bits + stuffing, ``7f`` right after the header) followed by
the intra chunk without its first byte, which starts with the plane start code.

With a :class:`~service.web.relay.RoomRelay` (Redis pub/sub) the same events also cross
replicas: a room whose publisher is on another replica is fed from the relay.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from starlette.websockets import WebSocket

from .protocol import CloseCode

__all__ = ["FBA_HEADER", "PublisherInfo", "Publication", "Room", "RoomHub", "Watcher"]

log = logging.getLogger("facetrack.rooms")

#: The FBA stream header every watcher gets first (``fba_object_start_code``).
FBA_HEADER = b"\x00\x00\x01\xba"
#: ``visual_object_sequence_end_code``.
END_CODE = b"\x00\x00\x01\xb1"
#: Stuffing at an aligned position: the "tail" of a stream that holds only its header.
ALIGNED_TAIL = b"\x7f"


@dataclass(frozen=True)
class PublisherInfo:
    """Who publishes in a room (what the ``publisher`` message says)."""

    room: str
    session_id: str
    fps: float
    fapu: dict[str, float]

    def message(self) -> str:
        """The ``publisher`` message (JSON text)."""
        return json.dumps(
            {
                "type": "publisher",
                "room": self.room,
                "session_id": self.session_id,
                "fps": self.fps,
                "fapu": self.fapu,
                "fba_header_bytes": len(FBA_HEADER),
            }
        )


@dataclass
class _Item:
    """One queued message (text + optional binary) for a watcher."""

    text: str
    data: bytes = b""
    tail: bytes | None = None  # the watcher's stream tail once this item is sent
    is_frame: bool = False
    is_end: bool = False


class Watcher:
    """One watcher's queue, stream splice state and sender.

    Parameters
    ----------
    room : str
    max_queue : int
        Frames queued before the watcher counts as too slow: its queued frames are dropped
        and it is spliced back in at the next intra frame.
    """

    def __init__(self, room: str, max_queue: int) -> None:
        self.room = room
        self.max_queue = max_queue
        self.queue: deque[_Item] = deque()
        self.wakeup = asyncio.Event()
        self.live = asyncio.Event()  # set once a publisher message was queued
        self.publisher_sid: str | None = None
        self.synced = False  # the last queued chunk continues the watcher's stream
        self.tail = ALIGNED_TAIL  # tail of the watcher's stream after the last queued item
        self.sent_tail = ALIGNED_TAIL  # ... after the last item sent
        self.n_queued_frames = 0
        self.n_dropped = 0
        self.ended = False

    # -- producer side (never awaits) ------------------------------------------------------

    def _push(self, item: _Item) -> None:
        self.queue.append(item)
        if item.tail is not None:
            self.tail = item.tail
        if item.is_frame:
            self.n_queued_frames += 1
        self.wakeup.set()

    def start(self, info: PublisherInfo, snapshot: str | None) -> None:
        """A publisher is live: its message and the stream header (then the snapshot)."""
        if self.ended:
            return
        self.publisher_sid = info.session_id
        self.synced = False
        self._push(_Item(info.message(), FBA_HEADER, tail=ALIGNED_TAIL))
        if snapshot is not None:
            self._push(_Item(snapshot))
        self.live.set()

    def snapshot(self, text: str) -> None:
        """Queue the publisher's snapshot message."""
        if not self.ended and self.publisher_sid is not None:
            self._push(_Item(text))

    def frame(self, meta: dict[str, Any], chunk: bytes, intra: bool, tail: bytes) -> bool:
        """Queue one frame; returns True when this watcher now waits for an intra frame."""
        if self.ended or self.publisher_sid is None:
            return False
        if not self.synced:
            if not intra:
                return True
            data = self.tail + chunk[1:]  # splice: the stream so far, closed, + PSC + intra
            self.synced = True
        else:
            data = chunk
        if self.n_queued_frames >= self.max_queue:  # too slow: drop what waits, resync
            self._drop_queued_frames()
            return True
        text = json.dumps(
            {
                "type": "frame",
                "seq": meta["seq"],
                "timestamp_ms": meta["timestamp_ms"],
                "status": meta["status"],
                "fba_bytes": len(data),
                "intra": intra,
                "fba_tail": tail.hex(),
            }
        )
        self._push(_Item(text, data, tail=tail, is_frame=True))
        return False

    def _drop_queued_frames(self) -> None:
        kept: deque[_Item] = deque()
        for item in self.queue:
            if item.is_frame:
                self.n_dropped += 1
            else:
                kept.append(item)
        self.queue = kept
        self.n_queued_frames = 0
        self.synced = False
        self.tail = self.sent_tail
        for item in kept:
            if item.tail is not None:
                self.tail = item.tail

    def end(self) -> None:
        """The publisher left: the end message and the end chunk, then close 1000."""
        if self.ended:
            return
        self.ended = True
        data = self.tail + END_CODE if self.publisher_sid is not None else b""
        text = json.dumps(
            {"type": "end", "room": self.room, "fba_bytes": len(data), "n_dropped": self.n_dropped}
        )
        self._push(_Item(text, data, is_end=True))

    # -- consumer side ---------------------------------------------------------------------

    async def run(self, ws: WebSocket, send_timeout_s: float, idle_timeout_s: float) -> int:
        """Send the queue to the socket until the end; returns the close code to use."""
        loop = asyncio.get_running_loop()
        waiting_since = loop.time()
        while True:
            while not self.queue:
                self.wakeup.clear()
                if self.live.is_set():
                    await self.wakeup.wait()
                    continue
                left = idle_timeout_s - (loop.time() - waiting_since)
                if left <= 0:
                    return CloseCode.IDLE_TIMEOUT
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(left):
                        await self.wakeup.wait()
            item = self.queue.popleft()
            if item.is_frame:
                self.n_queued_frames -= 1
            try:
                async with asyncio.timeout(send_timeout_s):
                    await ws.send_text(item.text)
                    if item.data:
                        await ws.send_bytes(item.data)
            except TimeoutError:
                return CloseCode.NOT_READING
            if item.tail is not None:
                self.sent_tail = item.tail
            if item.is_end:
                return CloseCode.NORMAL


class RoomRelay(Protocol):
    """What the hub tells a cross-replica relay (see ``service.web.relay``)."""

    async def claim(self, room: str, session_id: str) -> bool: ...
    def published(self, room: str, info: PublisherInfo) -> None: ...
    def snapshot(self, room: str, text: str) -> None: ...
    def frame(self, room: str, meta: dict[str, Any], chunk: bytes, intra: bool,
              tail: bytes) -> None: ...  # fmt: skip
    def ended(self, room: str, session_id: str) -> None: ...
    def want_intra(self, room: str) -> None: ...
    def watch(self, room: str) -> None: ...
    async def catch_up(self, room: str) -> None: ...
    def unwatch(self, room: str) -> None: ...


@dataclass
class Room:
    """A room's publisher (local or relayed), snapshot and local watchers."""

    name: str
    publisher: PublisherInfo | None = None
    local: bool = False  # the publisher is a session of this process
    snapshot: str | None = None
    watchers: set[Watcher] = field(default_factory=set)
    intra_wanted: bool = False

    def go_live(self, info: PublisherInfo, *, local: bool) -> None:
        """A publisher is live: tell every watcher."""
        self.publisher, self.local, self.snapshot = info, local, None
        for w in self.watchers:
            w.start(info, None)

    def set_snapshot(self, text: str) -> None:
        """Keep the first snapshot and pass it on."""
        if self.snapshot is None:
            self.snapshot = text
            for w in self.watchers:
                w.snapshot(text)

    def frame(self, meta: dict[str, Any], chunk: bytes, intra: bool, tail: bytes) -> bool:
        """Fan one frame out; returns True when a watcher asks for an intra frame."""
        want = False
        for w in self.watchers:
            want |= w.frame(meta, chunk, intra, tail)
        return want

    def end(self) -> None:
        """The publisher left: every watcher gets its end."""
        for w in self.watchers:
            w.end()
        self.publisher, self.local, self.snapshot = None, False, None


#: Tracked frames among which the room's snapshot is chosen (the most neutral, frontal one).
SNAPSHOT_WINDOW = 25


class Publication:
    """A publishing session's handle on its room (all calls are synchronous and cheap)."""

    def __init__(self, hub: RoomHub, room: Room, info: PublisherInfo) -> None:
        self.hub = hub
        self.room = room
        self.info = info
        self.closed = False
        self._best: tuple[float, str] | None = None
        self._n_offered = 0

    def offer_snapshot(self, score: float, make: Callable[[], str]) -> None:
        """Offer a tracked frame as the snapshot (the lowest score of the first offers wins).

        The best of the first :data:`SNAPSHOT_WINDOW` offers is sent; ``make`` builds its
        message, only when it is the best so far. ``score``: how far from neutral and frontal
        the face is (sum of |action units| + 2 x sum of |rotation| in radians).
        """
        if self.room.snapshot is not None:
            return
        if self._best is None or score < self._best[0]:
            self._best = (score, make())
        self._n_offered += 1
        if self._n_offered >= SNAPSHOT_WINDOW:
            self.snapshot(self._best[1])
            self._best = None

    @property
    def needs_snapshot(self) -> bool:
        """Whether the room still waits for a snapshot of the publisher."""
        return self.room.snapshot is None

    def take_intra_request(self) -> bool:
        """Whether the next frame should be intra (a watcher joined or resynchronises)."""
        want, self.room.intra_wanted = self.room.intra_wanted, False
        return want

    def snapshot(self, text: str) -> None:
        """Store the snapshot message (once) and pass it on."""
        if self.room.snapshot is None:
            self.room.set_snapshot(text)
            if self.hub.relay is not None:
                self.hub.relay.snapshot(self.room.name, text)

    def frame(self, meta: dict[str, Any], chunk: bytes, intra: bool, tail: bytes) -> None:
        """Fan one frame out to the room's watchers (local and relayed)."""
        if self.room.frame(meta, chunk, intra, tail):
            self.room.intra_wanted = True
        if self.hub.relay is not None:
            self.hub.relay.frame(self.room.name, meta, chunk, intra, tail)

    def leave(self) -> None:
        """The publisher ended (any way): watchers get the end and close 1000."""
        if self.closed:
            return
        self.closed = True
        self.room.end()
        if self.hub.relay is not None:
            self.hub.relay.ended(self.room.name, self.info.session_id)
        self.hub._forget(self.room)


class RoomHub:
    """The rooms of one worker process (publishers and watchers of this process).

    Parameters
    ----------
    max_watcher_queue : int
        Frames queued per watcher before it is resynchronised (see :class:`Watcher`).
    relay : RoomRelay, optional
        Cross-replica relay; None: rooms are local to this process.
    """

    def __init__(self, max_watcher_queue: int, relay: RoomRelay | None = None) -> None:
        self.max_watcher_queue = max_watcher_queue
        self.relay = relay
        self.rooms: dict[str, Room] = {}
        self.claims: dict[str, str] = {}  # room -> session id between claim and publish
        self.n_watchers = 0

    def _room(self, name: str) -> Room:
        room = self.rooms.get(name)
        if room is None:
            room = self.rooms[name] = Room(name)
        return room

    def _forget(self, room: Room) -> None:
        if room.publisher is None and not room.watchers and self.rooms.get(room.name) is room:
            del self.rooms[room.name]

    def busy(self, name: str) -> bool:
        """Whether the room has a publisher (here, or on another replica as far as known)."""
        room = self.rooms.get(name)
        return room is not None and room.publisher is not None

    async def claim(self, name: str, session_id: str) -> bool:
        """Reserve the room for a publisher; False when it is busy (here or elsewhere)."""
        if self.busy(name) or name in self.claims:
            return False
        self.claims[name] = session_id
        if self.relay is not None and not await self.relay.claim(name, session_id):
            del self.claims[name]
            return False
        return True

    def release(self, name: str, session_id: str) -> None:
        """Give up a claim that was not published (the session failed to start)."""
        if self.claims.get(name) == session_id:
            del self.claims[name]
            if self.relay is not None:
                self.relay.ended(name, session_id)

    def publish(self, info: PublisherInfo) -> Publication:
        """Make ``info`` the room's live publisher (after :meth:`claim`)."""
        self.claims.pop(info.room, None)
        room = self._room(info.room)
        room.go_live(info, local=True)
        room.intra_wanted = False  # the stream starts intra anyway
        if self.relay is not None:
            self.relay.published(info.room, info)
        return Publication(self, room, info)

    async def attach(self, name: str) -> Watcher:
        """Add a watcher; it gets the room state now and the stream from the next intra.

        With a relay, the first watcher of a room that has no publisher here subscribes to
        the room's events and reads a remote publisher's info first, so the state it gets is
        ``live`` when someone publishes on another replica.
        """
        room = self._room(name)
        w = Watcher(name, self.max_watcher_queue)
        first_watcher = not room.watchers
        room.watchers.add(w)
        self.n_watchers += 1
        if self.relay is not None and first_watcher and not room.local:
            self.relay.watch(name)
            with contextlib.suppress(Exception):
                async with asyncio.timeout(2.0):
                    await self.relay.catch_up(name)
        state = "live" if room.publisher is not None else "waiting"
        w.queue.appendleft(_Item(json.dumps({"type": "room", "room": name, "state": state})))
        if room.publisher is not None and w.publisher_sid is None:
            w.start(room.publisher, room.snapshot)
            self.request_intra(room)
        return w

    def detach(self, w: Watcher) -> None:
        """Remove a watcher (its socket closed)."""
        room = self.rooms.get(w.room)
        if room is None or w not in room.watchers:
            return
        room.watchers.discard(w)
        self.n_watchers -= 1
        if self.relay is not None and not room.watchers and not room.local:
            self.relay.unwatch(room.name)
        self._forget(room)

    def request_intra(self, room: Room) -> None:
        """Ask the room's publisher (here or on another replica) for an intra frame."""
        if room.local:
            room.intra_wanted = True
        elif self.relay is not None and room.publisher is not None:
            self.relay.want_intra(room.name)

    # -- what a relay feeds in (a publisher on another replica) ----------------------------

    def remote_published(
        self, info: PublisherInfo, snapshot: str | None = None, *, late: bool = True
    ) -> None:
        """A publisher on another replica is live (relay).

        ``late``: it was already streaming, so the watchers here need an intra frame.
        """
        room = self.rooms.get(info.room)
        if room is None or room.local:
            return
        if room.publisher is not None and room.publisher.session_id == info.session_id:
            return  # already known (the info key and the channel both told us)
        room.go_live(info, local=False)
        if snapshot is not None:
            room.set_snapshot(snapshot)
        if late and self.relay is not None and room.watchers:
            self.relay.want_intra(info.room)

    def remote_snapshot(self, name: str, text: str) -> None:
        """A remote publisher's snapshot (relay)."""
        room = self.rooms.get(name)
        if room is not None and not room.local and room.publisher is not None:
            room.set_snapshot(text)

    def remote_frame(self, name: str, session_id: str, meta: dict[str, Any], chunk: bytes,
                     intra: bool, tail: bytes) -> None:  # fmt: skip
        """A remote publisher's frame (relay)."""
        room = self.rooms.get(name)
        if room is None or room.local or room.publisher is None:
            return
        if room.publisher.session_id != session_id:
            return
        if room.frame(meta, chunk, intra, tail) and self.relay is not None:
            self.relay.want_intra(name)

    def remote_ended(self, name: str, session_id: str | None) -> None:
        """A remote publisher left (relay; ``None``: whoever it was)."""
        room = self.rooms.get(name)
        if room is None or room.local or room.publisher is None:
            return
        if session_id is not None and room.publisher.session_id != session_id:
            return
        room.end()
        self._forget(room)

    def remote_want_intra(self, name: str) -> None:
        """A watcher on another replica asks for an intra frame (relay)."""
        room = self.rooms.get(name)
        if room is not None and room.local:
            room.intra_wanted = True


async def serve_watcher(
    ws: WebSocket, name: str, hub: RoomHub, settings: Any, metrics: Any
) -> None:
    """Serve one ``/v1/rooms/{room}`` WebSocket (accepted) to its end."""
    from pydantic import ValidationError

    from .protocol import PROTOCOL_VERSION, ROOM_PATTERN, Watch

    async def refuse(code: int, reason: str, label: str) -> None:
        metrics.watchers_refused.labels(reason=label).inc()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(1.0):
                await ws.send_text(json.dumps({"type": "close", "code": code, "reason": reason}))
        await _close(ws, code, reason)

    try:
        async with asyncio.timeout(settings.idle_timeout_s):
            msg = await ws.receive()
    except TimeoutError:
        return await refuse(CloseCode.IDLE_TIMEOUT, "no watch message received", "idle")
    if msg["type"] == "websocket.disconnect":
        return
    if msg.get("text") is None:
        return await refuse(
            CloseCode.BAD_HELLO, "the first message must be the JSON watch message", "bad_watch"
        )
    try:
        watch = Watch.model_validate_json(msg["text"])
    except ValidationError as exc:
        detail = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'watch'}: {e['msg']}" for e in exc.errors()
        )
        return await refuse(CloseCode.BAD_HELLO, f"bad watch message: {detail}", "bad_watch")
    if watch.protocol != PROTOCOL_VERSION:
        return await refuse(
            CloseCode.UNSUPPORTED_VERSION,
            f"protocol {watch.protocol} not supported; this server speaks {PROTOCOL_VERSION}",
            "version",
        )
    if settings.api_keys and watch.api_key not in settings.api_keys:
        return await refuse(CloseCode.UNAUTHORIZED, "missing or unknown api_key", "unauthorized")
    if not re.match(ROOM_PATTERN, name):
        return await refuse(
            CloseCode.BAD_HELLO, "bad room name: 1-64 of [A-Za-z0-9_-]", "bad_room"
        )
    if hub.n_watchers >= settings.max_watchers:
        return await refuse(
            CloseCode.TRY_AGAIN_LATER, f"server has {settings.max_watchers} watchers", "busy"
        )
    w = await hub.attach(name)
    metrics.watchers_active.inc()
    sender = asyncio.create_task(w.run(ws, settings.send_timeout_s, settings.idle_timeout_s))
    receiver = asyncio.create_task(_drain(ws))
    try:
        done, _ = await asyncio.wait({sender, receiver}, return_when=asyncio.FIRST_COMPLETED)
        if sender in done and sender.exception() is None:
            code = sender.result()
            reasons = {
                CloseCode.NORMAL: "publisher ended",
                CloseCode.IDLE_TIMEOUT: f"no publisher for {settings.idle_timeout_s:g} s",
                CloseCode.NOT_READING: "watcher is not reading",
            }
            if code == CloseCode.NOT_READING:
                metrics.watchers_refused.labels(reason="not_reading").inc()
            await _close(ws, code, reasons.get(code, ""))
        if w.n_dropped:
            metrics.watcher_drops.inc(w.n_dropped)
    finally:
        for t in (sender, receiver):
            t.cancel()
        for t in (sender, receiver):
            with contextlib.suppress(BaseException):
                await t
        hub.detach(w)
        metrics.watchers_active.dec()


async def _drain(ws: WebSocket) -> None:
    """Read (and ignore) what a watcher sends until it disconnects."""
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return


async def _close(ws: WebSocket, code: int, reason: str) -> None:
    with contextlib.suppress(Exception):
        async with asyncio.timeout(1.0):
            await ws.close(code=code, reason=reason.encode()[:120].decode(errors="ignore"))
