"""Balanced accept for ``compute=inline``: one acceptor, W workers that track their own sessions.

``facetrack serve --compute inline`` runs W uvicorn workers (one per CPU by default), each
tracking its sessions' ordinary frames in its own event loop (no process hop per frame; the
expensive frames still go to its niced detection process). Workers sharing one listening
socket do not balance: the kernel gives a connection to whichever worker is waiting in
``epoll`` first, so a burst of joins on an idle server lands at random, and tracking sessions
last. Here the parent process binds the socket and accepts; each accepted socket is handed
(``SCM_RIGHTS`` over a Unix socket pair) to the worker holding the fewest open connections,
counting the ones still on their way to it. Only the hand-off is per connection; frames never
pass through the parent.

Each worker reports, in a shared array, whether it has started, how many connections it has
open (as uvicorn's set of them changes) and how many it has received; connections wait in the
listen backlog until every worker has started (later, while one is being replaced, until
one has), and go only to started workers. A worker that
exits is replaced (its connections die with it: clients see the socket close and resume, as
after a replica restart). SIGTERM or SIGINT stops accepting and shuts
the workers down gracefully (uvicorn's own shutdown in each).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import multiprocessing
import os
import selectors
import signal
import socket
import sys
import time
from typing import Any

import uvicorn
from uvicorn.config import STARTUP_FAILURE

__all__ = ["serve_balanced"]

log = logging.getLogger("facetrack.balancer")

#: How often a worker rewrites its open-connection count (it also writes it at every change).
REPORT_S = 0.5
_MAX_FDS = 64  # per hand-off message read


def _bind(host: str, port: int, backlog: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(backlog)
    sock.setblocking(False)
    return sock


class _Worker:
    """One worker process, its hand-off socket and what the parent has sent it."""

    def __init__(self, ctx: Any, index: int, slots: Any, config_kwargs: dict[str, Any]) -> None:
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.index = index
        slots[3 * index] = slots[3 * index + 1] = slots[3 * index + 2] = 0
        self.proc = ctx.Process(
            target=_worker_main, args=(index, theirs, slots, config_kwargs),
            name=f"facetrack-worker-{index}", daemon=False,
        )  # fmt: skip
        self.proc.start()
        theirs.close()
        self.chan = ours
        self.handed = 0

    def load(self, slots: Any) -> int:
        """Open connections plus those sent and not yet received."""
        i = self.index
        return slots[3 * i] + self.handed - slots[3 * i + 1]

    def ready(self, slots: Any) -> bool:
        """Started (model loaded, app up) and alive."""
        return bool(slots[3 * self.index + 2]) and self.proc.is_alive()

    def hand(self, conn: socket.socket) -> bool:
        try:
            socket.send_fds(self.chan, [b"c"], [conn.fileno()])
        except OSError:
            return False
        self.handed += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.chan.close()


def serve_balanced(
    config_kwargs: dict[str, Any], workers: int, host: str, port: int, backlog: int = 2048
) -> int:
    """Run the acceptor and ``workers`` uvicorn workers until SIGTERM/SIGINT; returns 0.

    ``config_kwargs`` are :class:`uvicorn.Config` arguments (the app, protocols, limits);
    each worker builds its own Config from them.
    """
    logging.basicConfig(level=logging.INFO, format="%(levelname)s:     %(message)s")
    ctx = multiprocessing.get_context("spawn")
    listen = _bind(host, port, backlog)
    slots = ctx.Array("q", 3 * workers, lock=False)  # per worker: open, received, started
    pool = [_Worker(ctx, i, slots, config_kwargs) for i in range(workers)]
    stop = False
    serving = False

    def on_signal(signum: int, frame: Any) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    log.info("facetrack serve: %d inline workers on %s:%d (balanced accept, pid %d)",
             workers, host, listen.getsockname()[1], os.getpid())  # fmt: skip
    sel = selectors.DefaultSelector()
    sel.register(listen, selectors.EVENT_READ)
    try:
        while not stop:
            for w in pool:
                if not w.proc.is_alive():
                    log.warning("worker %d exited (%s); starting a new one", w.index,
                                w.proc.exitcode)
                    w.close()
                    pool[w.index] = _Worker(ctx, w.index, slots, config_kwargs)
            ready = [w for w in pool if w.ready(slots)]
            if not ready or (not serving and len(ready) < len(pool)):
                # connections wait in the backlog until every worker has started (at the
                # start: so the first sessions spread too), later until one has
                time.sleep(0.05)
                continue
            serving = True
            if not sel.select(timeout=0.5):
                continue
            while True:
                try:
                    conn, _ = listen.accept()
                except (BlockingIOError, InterruptedError):
                    break
                except OSError as exc:  # EMFILE and the like: back off, keep serving
                    log.warning("accept failed: %s", exc)
                    time.sleep(0.05)
                    break
                with conn:  # to the started worker with the fewest; the parent's copy closes
                    for w in sorted(ready, key=lambda w: w.load(slots)):
                        if w.hand(conn):
                            break
    finally:
        sel.close()
        listen.close()
        for w in pool:
            if w.proc.is_alive():
                os.kill(w.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + float(config_kwargs.get("timeout_graceful_shutdown") or 5) + 5
        for w in pool:
            w.proc.join(max(0.1, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(1)
            w.close()
    return 0


def _worker_main(index: int, chan: socket.socket, slots: Any, config_kwargs: dict[str, Any]
                 ) -> None:
    _HandoffServer(uvicorn.Config(**config_kwargs), chan, slots, index).run()


class _CountingSet(set):
    """A set that calls ``changed()`` after every add and removal (uvicorn's connections)."""

    def __init__(self, changed: Any) -> None:
        super().__init__()
        self._changed = changed

    def add(self, item: Any) -> None:
        super().add(item)
        self._changed()

    def discard(self, item: Any) -> None:
        super().discard(item)
        self._changed()

    def remove(self, item: Any) -> None:
        super().remove(item)
        self._changed()


class _HandoffServer(uvicorn.Server):
    """A uvicorn server whose connections come from the acceptor, not from a socket."""

    def __init__(self, config: Any, chan: socket.socket, slots: Any, index: int) -> None:
        super().__init__(config)
        self._chan = chan
        self._slots = slots
        self._index = index
        self._protocol: Any = None
        self._adopting = 0  # received, connection_made not yet run
        self._adoptions: set[asyncio.Task[None]] = set()
        # uvicorn's set of open connections, counted into the shared array as it changes
        self.server_state.connections = _CountingSet(self._count)

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await self.lifespan.startup()
        if self.lifespan.should_exit:
            sys.exit(STARTUP_FAILURE)
        config = self.config

        def create_protocol(_loop: asyncio.AbstractEventLoop | None = None) -> Any:
            return config.http_protocol_class(  # type: ignore[call-arg]
                config=config, server_state=self.server_state,
                app_state=self.lifespan.state, _loop=_loop,
            )  # fmt: skip

        self._protocol = create_protocol
        self.servers = []
        self._chan.setblocking(False)
        asyncio.get_running_loop().add_reader(self._chan.fileno(), self._take)
        self._report()
        self.started = True
        self._slots[3 * self._index + 2] = 1  # the acceptor may hand connections now

    def _count(self) -> None:
        self._slots[3 * self._index] = len(self.server_state.connections) + self._adopting

    def _report(self) -> None:
        self._count()  # a safety net: every change is counted as it happens
        if not self.should_exit:
            asyncio.get_running_loop().call_later(REPORT_S, self._report)

    def _take(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                msg, fds, _, _ = socket.recv_fds(self._chan, 16, _MAX_FDS)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                msg, fds = b"", []
            if not msg and not fds:  # the acceptor is gone: shut down
                loop.remove_reader(self._chan.fileno())
                self.should_exit = True
                return
            self._adopting += len(fds)
            self._count()  # before "received": the acceptor counts them all the while
            self._slots[3 * self._index + 1] += len(fds)
            for fd in fds:
                sock = socket.socket(fileno=fd)
                sock.setblocking(False)
                if sock.family in (socket.AF_INET, socket.AF_INET6):
                    # as uvloop does for the sockets it accepts: replies go out at once
                    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                task = loop.create_task(self._adopt(sock))
                self._adoptions.add(task)  # held until done (the loop keeps weak references)
                task.add_done_callback(self._adoptions.discard)

    async def _adopt(self, sock: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        try:
            await loop.connect_accepted_socket(self._protocol, sock, ssl=self.config.ssl)
        except Exception as exc:  # a TLS handshake that failed, a reset: that one only
            log.debug("connection not adopted: %s", exc)
            sock.close()
        finally:
            self._adopting -= 1
            self._count()
