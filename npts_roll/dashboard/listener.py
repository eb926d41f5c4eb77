"""Connections bounded before a byte is read: the dashboard's own accept loop for both its ports.

Each port's listening socket is accepted by :class:`GuardedServer`, never by asyncio's own
server, so that every connection is counted from its ``accept`` on, while it is still in its TLS
handshake or sending its request head, not only once it has been parsed:

* at most ``max_connections`` at once on the port (file descriptors and memory bounded, whatever
  the number of peers); when full, the oldest connection that has not been admitted yet (still in
  its TLS handshake or request head, or idle between requests) is aborted to make room, so a flood
  of slow connections from rotating addresses cannot keep a paired client out; when every slot is
  an admitted client, the newcomer is closed;
* at most ``max_per_peer`` from one peer (an IPv6 peer by its /64), the newcomer closed beyond;
* a connection not admitted within ``head_deadline_s`` of its accept (TLS handshake and request
  head together, however slowly the bytes trickle in) is aborted: the deadline is overall, not
  per read.

A server marks a connection admitted with :meth:`GuardedServer.admit` (the WebSocket handshake
passed its checks, or an HTTP request head arrived and is being answered) and, for HTTP keep-alive,
pending again with :meth:`GuardedServer.pending` when the answer is sent. The object quacks like
the :class:`asyncio.Server` that ``websockets`` and ``aiohttp`` expect (``sockets``, ``close``,
``wait_closed``, ``is_serving``, ...). Counters: ``refused_full``, ``refused_peer``, ``evicted``,
``timed_out``.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import ssl
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

from .pairing import peer_key

#: Default connections at once on one port.
MAX_CONNECTIONS: Final = 256
#: Default connections at once from one peer on one port.
MAX_PER_PEER: Final = 32
#: Default seconds from accept to an admitted request (TLS handshake and request head together).
HEAD_DEADLINE_S: Final = 10.0
#: How often the deadline is checked [s].
SWEEP_S: Final = 0.25


@dataclass(eq=False)
class _Slot:
    peer: str
    key: str
    sock: socket.socket
    since: float
    task: asyncio.Task[None] | None = None
    transport: asyncio.Transport | None = None
    admitted: bool = False
    closed: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def abort(self) -> None:
        self.closed = True
        if self.transport is not None:
            self.transport.abort()
        elif self.task is not None:
            self.task.cancel()  # in its TLS handshake: connect_accepted_socket closes the socket
        with contextlib.suppress(OSError):
            self.sock.close()


class _Tracked(asyncio.Protocol):
    """The server's own protocol, told of its connection's end by ``on_lost`` first (some
    protocols, aiohttp's, have slots: their methods cannot be wrapped in place)."""

    def __init__(self, inner: asyncio.BaseProtocol, on_lost: Callable[[], None]) -> None:
        self._inner = inner
        self._on_lost = on_lost

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._inner.connection_made(transport)

    def data_received(self, data: bytes) -> None:
        self._inner.data_received(data)  # type: ignore[attr-defined]

    def eof_received(self) -> bool | None:
        return self._inner.eof_received()  # type: ignore[attr-defined]

    def pause_writing(self) -> None:
        self._inner.pause_writing()

    def resume_writing(self) -> None:
        self._inner.resume_writing()

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost()
        self._inner.connection_lost(exc)


def _reset(sock: socket.socket) -> None:
    """Close with a RST (SO_LINGER 0): no FIN_WAIT state kept for a refused connection."""
    with contextlib.suppress(OSError):
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    with contextlib.suppress(OSError):
        sock.close()


class GuardedServer:
    """An accept loop on ``sock`` handing each connection, within the limits, to ``protocol_factory``."""

    def __init__(self, loop: asyncio.AbstractEventLoop, protocol_factory: Callable[[], asyncio.BaseProtocol],
                 sock: socket.socket, *, ssl_context: ssl.SSLContext | None = None,
                 max_connections: int = MAX_CONNECTIONS, max_per_peer: int = MAX_PER_PEER,
                 head_deadline_s: float = HEAD_DEADLINE_S, log: Callable[[str], None] | None = None) -> None:
        if max_connections < 1 or max_per_peer < 1 or not head_deadline_s > 0:
            raise ValueError("max_connections and max_per_peer must be at least 1, head_deadline_s positive")
        self._loop = loop
        self._factory = protocol_factory
        self._sock = sock
        self._ssl = ssl_context
        self.max_connections = max_connections
        self.max_per_peer = max_per_peer
        self.head_deadline_s = head_deadline_s
        self._log = log or (lambda line: None)
        sock.setblocking(False)
        #: every open connection, oldest first.
        self._slots: OrderedDict[int, _Slot] = OrderedDict()
        self._by_protocol: dict[int, _Slot] = {}
        self._per_peer: dict[str, int] = {}
        self._serving = False
        self._accepter: asyncio.Task[None] | None = None
        self._sweeper: asyncio.Task[None] | None = None
        self._closed = asyncio.Event()
        self.refused_full = 0
        self.refused_peer = 0
        self.evicted = 0
        self.timed_out = 0
        self._last_log: dict[str, float] = {}

    # --- asyncio.Server's face -------------------------------------------------------------------

    @property
    def sockets(self) -> tuple[socket.socket, ...]:
        return (self._sock,)

    def get_loop(self) -> asyncio.AbstractEventLoop:
        return self._loop

    def is_serving(self) -> bool:
        return self._serving

    async def start_serving(self) -> None:
        if self._serving:
            return
        self._serving = True
        self._accepter = self._loop.create_task(self._accept_loop())
        self._sweeper = self._loop.create_task(self._sweep())

    async def serve_forever(self) -> None:
        await self.start_serving()
        await self._closed.wait()

    def close(self) -> None:
        self._serving = False
        for task in (self._accepter, self._sweeper):
            if task is not None:
                task.cancel()
        with contextlib.suppress(OSError):
            self._sock.close()
        self._closed.set()

    def close_clients(self) -> None:
        for slot in list(self._slots.values()):
            slot.abort()

    def abort_clients(self) -> None:
        self.close_clients()

    async def wait_closed(self) -> None:
        await self._closed.wait()

    # --- the limits -----------------------------------------------------------------------------

    @property
    def open_connections(self) -> int:
        return len(self._slots)

    def admit(self, protocol: object) -> None:
        """``protocol``'s connection passed its checks: no longer evictable, no deadline."""
        slot = self._by_protocol.get(id(protocol))
        if slot is not None:
            slot.admitted = True

    def pending(self, protocol: object) -> None:
        """``protocol``'s connection waits for its next request: evictable, a new deadline."""
        slot = self._by_protocol.get(id(protocol))
        if slot is not None and not slot.closed:
            slot.admitted = False
            slot.since = time.monotonic()
            self._slots.move_to_end(id(slot))

    def _say(self, what: str, line: str) -> None:
        """At most one line per kind every 10 s: a flood of connections is not a flood of lines."""
        now = time.monotonic()
        if now - self._last_log.get(what, -1e9) >= 10.0:
            self._last_log[what] = now
            self._log(line)

    async def _accept_loop(self) -> None:
        while self._serving:
            try:
                conn, address = await self._loop.sock_accept(self._sock)
            except asyncio.CancelledError:
                raise
            except OSError as exc:  # EMFILE and the like: wait, do not spin
                self._say("accept", f"accept on port {self._sock.getsockname()[1]} failed: {exc}")
                await asyncio.sleep(0.1)
                continue
            self._take(conn, address)

    def _take(self, conn: socket.socket, address: Any) -> None:
        host = str(address[0]) if address else "?"
        peer = f"[{host}]:{address[1]}" if ":" in host else f"{host}:{address[1]}"
        key = peer_key(host)
        port = self._sock.getsockname()[1]
        if self._per_peer.get(key, 0) >= self.max_per_peer:
            self.refused_peer += 1
            self._say("peer", f"refused connections from {key} on port {port}: {self.max_per_peer} open already "
                      f"({self.refused_peer} refused so far)")
            _reset(conn)
            return
        if len(self._slots) >= self.max_connections:
            oldest = next((s for s in self._slots.values() if not s.admitted), None)
            if oldest is None:
                self.refused_full += 1
                self._say("full", f"refused a connection on port {port}: {self.max_connections} admitted clients")
                _reset(conn)
                return
            self.evicted += 1
            self._say("evict", f"{self.max_connections} connections open on port {port}: the oldest not yet "
                      f"admitted are closed to make room ({self.evicted} so far)")
            self._release(oldest)
            oldest.abort()
        conn.setblocking(False)
        with contextlib.suppress(OSError):
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        slot = _Slot(peer, key, conn, time.monotonic())
        self._slots[id(slot)] = slot
        self._per_peer[key] = self._per_peer.get(key, 0) + 1
        slot.task = self._loop.create_task(self._serve_one(slot))

    def _release(self, slot: _Slot) -> None:
        if self._slots.pop(id(slot), None) is None:
            return
        for k, v in list(self._by_protocol.items()):
            if v is slot:
                del self._by_protocol[k]
        left = self._per_peer.get(slot.key, 1) - 1
        if left > 0:
            self._per_peer[slot.key] = left
        else:
            self._per_peer.pop(slot.key, None)

    async def _serve_one(self, slot: _Slot) -> None:
        inner = self._factory()
        self._by_protocol[id(inner)] = slot
        protocol = _Tracked(inner, lambda: self._release(slot))
        try:
            transport, _ = await self._loop.connect_accepted_socket(
                lambda: protocol, slot.sock, ssl=self._ssl,
                ssl_handshake_timeout=self.head_deadline_s if self._ssl is not None else None)
        except (OSError, ssl.SSLError, asyncio.CancelledError, TimeoutError, ConnectionError):
            # Plain HTTP on the TLS port, a client that does not trust the CA, a timeout, an eviction.
            self._release(slot)
            with contextlib.suppress(OSError):
                slot.sock.close()
            return
        slot.transport = transport
        if slot.closed:  # evicted while its handshake finished
            transport.abort()

    async def _sweep(self) -> None:
        while True:
            await asyncio.sleep(SWEEP_S)
            now = time.monotonic()
            for slot in list(self._slots.values()):
                if not slot.admitted and now - slot.since > self.head_deadline_s:
                    self.timed_out += 1
                    self._release(slot)
                    slot.abort()


def bind(host: str, port: int, backlog: int = 128) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: any free one), address reuse on."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        if family == socket.AF_INET6:
            sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
        sock.bind((host, port))
        sock.listen(backlog)
    except BaseException:
        sock.close()
        raise
    return sock


class GuardedLoop(asyncio.SelectorEventLoop):
    """An event loop whose ``create_server`` serves through a :class:`GuardedServer`: how a
    library that calls ``loop.create_server`` itself (``websockets.asyncio.server.serve``) is
    given the guard. ``limits``: :class:`GuardedServer`'s keyword arguments."""

    def __init__(self, **limits: Any) -> None:
        super().__init__()
        self._limits = limits
        self.guarded: GuardedServer | None = None

    async def create_server(self, protocol_factory: Callable[[], asyncio.BaseProtocol],  # type: ignore[override]
                            host: str | None = None, port: int | None = None, *,
                            ssl: ssl.SSLContext | None = None, **_: Any) -> GuardedServer:
        server = GuardedServer(self, protocol_factory, bind(host or "127.0.0.1", port or 0), ssl_context=ssl,
                               **self._limits)
        await server.start_serving()
        self.guarded = server
        return server
