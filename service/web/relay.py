"""Rooms across replicas: a relay through Redis pub/sub (``FACETRACK_ROOMS_REDIS_URL``).

Every replica keeps its own :class:`~service.web.rooms.RoomHub`; the relay carries a room's
events from the replica of its publisher to the replicas of its watchers, so a load balancer
may put them anywhere (no sticky routing, no routing by room).

Redis keys and channels of room ``R`` (all under ``facetrack:room:R``):

``…:owner``
    The publishing session's id, ``SET NX`` with a TTL that its replica refreshes every
    ``ttl / 3``: the cross-replica "busy" check (close 4010), and the liveness of a remote
    publisher (a replica that died stops refreshing it; its watchers get the end when it
    expires).
``…:info``
    The ``publisher`` message and the snapshot (JSON, same TTL), for watchers that come late.
``…`` (channel)
    The events, in order: publisher (P), snapshot (S), frame (F: meta, intra, tail and the
    chunk), end (E). Each frame carries its number in the stream, so a watcher replica that
    misses one (a full outbox) restarts its watchers at the next intra frame.
``…:ctl`` (channel)
    ``intra``: a watcher elsewhere asks the publisher for an intra frame.

Nothing here blocks the publisher: events go to a bounded outbox that one writer task sends
(pipelined); one reader task owns the pub/sub connection.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import struct
import time
from collections import deque
from typing import Any

from .rooms import PublisherInfo, RoomHub

__all__ = ["RedisRelay"]

log = logging.getLogger("facetrack.relay")

_PREFIX = "facetrack:room:"
_HEAD = struct.Struct("!cI")  # kind, length of the JSON part; the binary part follows
_MAX_OUTBOX = 2000  # events waiting for Redis before the oldest are dropped


def _channel(room: str) -> str:
    return _PREFIX + room


def _pack(kind: bytes, meta: dict[str, Any], payload: bytes = b"") -> bytes:
    text = json.dumps(meta, separators=(",", ":")).encode()
    return _HEAD.pack(kind, len(text)) + text + payload


def _unpack(data: bytes) -> tuple[bytes, dict[str, Any], bytes]:
    kind, n = _HEAD.unpack_from(data)
    start = _HEAD.size
    return kind, json.loads(data[start : start + n]), data[start + n :]


class RedisRelay:
    """The hub's relay (see :class:`~service.web.rooms.RoomRelay`) over Redis pub/sub.

    Parameters
    ----------
    url : str
        ``redis://host:port/db``.
    hub : RoomHub
    settings : WebSettings
    metrics : Metrics, optional
        Observes ``facetrack_room_relay_seconds`` (publish on one replica to dispatch here).
    ttl_s : float
        Lifetime of the owner/info keys; refreshed every third of it.
    """

    def __init__(
        self, url: str, hub: RoomHub, settings: Any, metrics: Any = None, ttl_s: float = 6.0
    ) -> None:
        import redis.asyncio as aioredis

        self.hub = hub
        self.metrics = metrics
        self.settings = settings
        self.ttl_ms = int(ttl_s * 1000)
        self.redis = aioredis.from_url(url)
        self.pubsub = self.redis.pubsub()
        self.outbox: deque[tuple[str, bytes]] = deque()
        self.outbox_event = asyncio.Event()
        self.n_dropped = 0
        self.subscriptions: set[str] = set()
        self.sub_wanted: dict[str, bool] = {}  # channel -> subscribe (True) / unsubscribe
        self.owned: dict[str, str] = {}  # room -> session id published from here
        self.counters: dict[str, int] = {}  # room -> frames sent (publisher side)
        self.remote_n: dict[str, int] = {}  # room -> last frame number seen (watcher side)
        self.remote_seen: dict[str, float] = {}  # room -> last event time (watcher side)
        self.latencies_ms: deque[float] = deque(maxlen=1000)  # publish -> here, frames
        self._tasks: list[asyncio.Task[None]] = []

    # -- lifecycle -------------------------------------------------------------------------

    async def start(self) -> None:
        """Start the reader, writer and keeper tasks.

        Redis need not be up yet (a pod may start before it): until it answers, rooms work
        within this replica, and the tasks keep retrying.
        """
        try:
            async with asyncio.timeout(5.0):
                await self.redis.ping()
        except Exception as exc:
            log.warning("room relay: Redis does not answer yet (%s); retrying", exc)
        self._tasks = [
            asyncio.create_task(self._reader(), name="relay-reader"),
            asyncio.create_task(self._writer(), name="relay-writer"),
            asyncio.create_task(self._keeper(), name="relay-keeper"),
        ]

    async def stop(self) -> None:
        """End the tasks and close the connections (owned rooms: their end is sent)."""
        for room, sid in list(self.owned.items()):
            self.ended(room, sid)
        with contextlib.suppress(Exception):
            async with asyncio.timeout(2.0):
                while self.outbox:
                    await asyncio.sleep(0.01)
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(BaseException):
                await t
        with contextlib.suppress(Exception):
            await self.pubsub.aclose()
        with contextlib.suppress(Exception):
            await self.redis.aclose()

    def _send(self, room: str, data: bytes, channel: str | None = None) -> None:
        if len(self.outbox) >= _MAX_OUTBOX:
            self.outbox.popleft()
            self.n_dropped += 1
        self.outbox.append((channel or _channel(room), data))
        self.outbox_event.set()

    def _subscribe(self, channel: str, on: bool) -> None:
        self.sub_wanted[channel] = on

    # -- what the hub tells (publisher side) -----------------------------------------------

    async def claim(self, room: str, session_id: str) -> bool:
        """``SET owner NX``; a resuming publisher (same session id) takes its room back."""
        key = _channel(room) + ":owner"
        try:
            if await self.redis.set(key, session_id, nx=True, px=self.ttl_ms):
                return True
            owner = await self.redis.get(key)
        except Exception as exc:  # no Redis: only this replica's rooms can be checked
            log.warning("room relay: cannot claim room %s in Redis (%s)", room, exc)
            return True
        if owner is not None and owner.decode() == session_id:
            await self.redis.set(key, session_id, px=self.ttl_ms)
            return True
        return False

    def published(self, room: str, info: PublisherInfo) -> None:
        """A session here went live in ``room``."""
        self.owned[room] = info.session_id
        self.counters[room] = 0
        self._subscribe(_channel(room) + ":ctl", True)
        self._send(room, _pack(b"P", self._info_json(info, None)))
        asyncio.get_running_loop().create_task(self._store_info(room, info, None))

    def snapshot(self, room: str, text: str) -> None:
        """The local publisher's snapshot."""
        sid = self.owned.get(room)
        if sid is None:
            return
        self._send(room, _pack(b"S", {"sid": sid, "snapshot": text}))
        info = self.hub.rooms[room].publisher if room in self.hub.rooms else None
        if info is not None:
            asyncio.get_running_loop().create_task(self._store_info(room, info, text))

    def frame(self, room: str, meta: dict[str, Any], chunk: bytes, intra: bool,
              tail: bytes) -> None:  # fmt: skip
        """One frame of the local publisher."""
        sid = self.owned.get(room)
        if sid is None:
            return
        n = self.counters[room] = self.counters.get(room, 0) + 1
        head = {"sid": sid, "n": n, "meta": meta, "intra": intra, "tail": tail.hex(),
                "t": time.time()}  # fmt: skip
        self._send(room, _pack(b"F", head, chunk))

    def ended(self, room: str, session_id: str) -> None:
        """The local publisher (or an unpublished claim) is over: free the room."""
        if self.owned.get(room) == session_id:
            del self.owned[room]
            self.counters.pop(room, None)
            self._subscribe(_channel(room) + ":ctl", False)
            self._send(room, _pack(b"E", {"sid": session_id}))
        asyncio.get_running_loop().create_task(self._release(room, session_id))

    # -- what the hub tells (watcher side) -------------------------------------------------

    def want_intra(self, room: str) -> None:
        """Ask the remote publisher for an intra frame."""
        self._send(room, b"intra", channel=_channel(room) + ":ctl")

    def watch(self, room: str) -> None:
        """The first local watcher of a room without a local publisher."""
        self._subscribe(_channel(room), True)
        self.remote_seen[room] = time.monotonic()

    def unwatch(self, room: str) -> None:
        """The last local watcher left."""
        self._subscribe(_channel(room), False)
        self.remote_n.pop(room, None)
        self.remote_seen.pop(room, None)

    # -- tasks -----------------------------------------------------------------------------

    @staticmethod
    def _info_json(info: PublisherInfo, snapshot: str | None) -> dict[str, Any]:
        return {"room": info.room, "sid": info.session_id, "fps": info.fps, "fapu": info.fapu,
                "snapshot": snapshot}  # fmt: skip

    async def _store_info(self, room: str, info: PublisherInfo, snapshot: str | None) -> None:
        with contextlib.suppress(Exception):
            data = json.dumps(self._info_json(info, snapshot))
            await self.redis.set(_channel(room) + ":info", data, px=self.ttl_ms)

    async def _release(self, room: str, session_id: str) -> None:
        key = _channel(room) + ":owner"
        with contextlib.suppress(Exception):
            owner = await self.redis.get(key)
            if owner is not None and owner.decode() == session_id and room not in self.owned:
                await self.redis.delete(key, _channel(room) + ":info")

    async def catch_up(self, room: str) -> None:
        """A watcher came: wait for the subscription, then read a live publisher's info."""
        channel = _channel(room)
        for _ in range(100):
            if channel in self.subscriptions or not self.sub_wanted.get(channel, False):
                break
            await asyncio.sleep(0.01)
        with contextlib.suppress(Exception):
            raw = await self.redis.get(channel + ":info")
            if raw is not None:
                self._remote_publisher(room, json.loads(raw), late=True)

    def _remote_publisher(self, room: str, d: dict[str, Any], *, late: bool) -> None:
        room_now = self.hub.rooms.get(room)
        if room_now is not None and room_now.publisher is not None:
            if room_now.publisher.session_id == d["sid"]:
                return  # the info key and the channel both told us
        info = PublisherInfo(room, d["sid"], float(d["fps"]), dict(d["fapu"]))
        self.remote_n[room] = 0
        self.remote_seen[room] = time.monotonic()
        self.hub.remote_published(info, d.get("snapshot"), late=late)

    async def _writer(self) -> None:
        while True:
            await self.outbox_event.wait()
            self.outbox_event.clear()
            while self.outbox:
                batch = list(self.outbox)
                self.outbox.clear()
                try:
                    async with self.redis.pipeline(transaction=False) as pipe:
                        for channel, data in batch:
                            pipe.publish(channel, data)
                        await pipe.execute()
                except Exception as exc:  # Redis gone: the events are lost (watchers resync)
                    self.n_dropped += len(batch)
                    log.warning("room relay: publish failed: %s", exc)
                    await asyncio.sleep(0.5)

    async def _reader(self) -> None:
        ps = self.pubsub
        base = False  # a pub/sub connection only reads once it has a subscription
        while True:
            try:
                if not base:
                    await ps.subscribe(_PREFIX + "_")
                    base = True
                    for channel in self.subscriptions:  # after a lost connection
                        await ps.subscribe(channel)
                for channel, on in list(self.sub_wanted.items()):
                    del self.sub_wanted[channel]
                    if on and channel not in self.subscriptions:
                        await ps.subscribe(channel)
                        self.subscriptions.add(channel)
                    elif not on and channel in self.subscriptions:
                        await ps.unsubscribe(channel)
                        self.subscriptions.discard(channel)
                msg = await ps.get_message(ignore_subscribe_messages=True, timeout=0.02)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("room relay: pub/sub failed: %s", exc)
                await asyncio.sleep(0.5)
                continue
            if msg is None or msg.get("type") != "message":
                continue
            try:
                self._dispatch(msg["channel"].decode(), msg["data"])
            except Exception:  # one bad event must not stop the relay
                log.exception("room relay: bad event")

    def _dispatch(self, channel: str, data: bytes) -> None:
        hub = self.hub
        if channel.endswith(":ctl"):
            room = channel[len(_PREFIX) : -len(":ctl")]
            if data == b"intra" and room in self.owned:
                hub.remote_want_intra(room)
            return
        room = channel[len(_PREFIX) :]
        kind, d, payload = _unpack(data)
        self.remote_seen[room] = time.monotonic()
        if kind == b"P":
            self._remote_publisher(room, d, late=False)
        elif kind == b"S":
            hub.remote_snapshot(room, d["snapshot"])
        elif kind == b"F":
            r = hub.rooms.get(room)
            if r is None or r.publisher is None or r.publisher.session_id != d["sid"]:
                return
            last = self.remote_n.get(room, 0)
            if last and d["n"] != last + 1:  # a lost event: restart the watchers at an intra
                for w in r.watchers:
                    w.synced = False
            self.remote_n[room] = d["n"]
            delay = time.time() - d["t"]
            self.latencies_ms.append(delay * 1000.0)
            if self.metrics is not None:
                self.metrics.relay_latency.observe(max(delay, 0.0))
            hub.remote_frame(room, d["sid"], d["meta"], payload, bool(d["intra"]),
                             bytes.fromhex(d["tail"]))  # fmt: skip
        elif kind == b"E":
            self.remote_n.pop(room, None)
            hub.remote_ended(room, d["sid"])

    async def _keeper(self) -> None:
        """Refresh owned rooms' keys; end remote rooms whose publisher's replica is gone."""
        period = self.ttl_ms / 3000.0
        while True:
            await asyncio.sleep(period)
            try:
                for room, sid in list(self.owned.items()):
                    await self.redis.set(_channel(room) + ":owner", sid, px=self.ttl_ms)
                    await self.redis.pexpire(_channel(room) + ":info", self.ttl_ms)
                for name, hub_room in list(self.hub.rooms.items()):
                    if hub_room.local or hub_room.publisher is None:
                        continue
                    owner = await self.redis.get(_channel(name) + ":owner")
                    if owner is None or owner.decode() != hub_room.publisher.session_id:
                        log.info("room %s: the remote publisher is gone", name)
                        self.hub.remote_ended(name, hub_room.publisher.session_id)
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                log.warning("room relay: keeper failed: %s", exc)
