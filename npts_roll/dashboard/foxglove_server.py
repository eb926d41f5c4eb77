"""The read-only server side of the Foxglove WebSocket protocol, on ``websockets``.

Protocol: https://github.com/foxglove/ws-protocol (docs/spec.md), subprotocol
``foxglove.websocket.v1`` (Lichtblick, the ``@foxglove/ws-protocol`` client, the Foxglove app's
classic connection), and ``foxglove.sdk.v1``, the same protocol under the name foxglove-sdk and
foxglove_bridge 3 use (https://github.com/orgs/foxglove/discussions/1131). What this server says:
``serverInfo`` (capabilities ``[]``), ``advertise`` of every channel, ``status``, and binary
Message Data (opcode 0x01: u32 LE subscription id, u64 LE log time [ns], payload). What it hears:
``subscribe`` and ``unsubscribe``; anything else (client publishing, services, parameters,
connection graph, assets, junk) is answered with an error ``status`` and not acted on.

Why not foxglove-sdk's own server: it has no hook to check ``Host``, ``Origin`` or a credential
before the handshake, and a front proxy to it would leave its inner port open to every local
process and every page of a local browser.

Bounded by construction, whatever a client does:

* each client's data messages wait in a queue of at most :data:`CLIENT_QUEUE_BYTES`; when it is
  full the oldest are dropped and counted for that client (:meth:`FoxgloveServer.clients`); the
  other clients and the caller of :meth:`FoxgloveServer.log` never wait;
* replies to the client's own requests (status) wait in a queue of :data:`CONTROL_QUEUE` frames: a
  client that sends requests without reading the answers is closed when it is full;
* a client that takes no frame for ``client_timeout_s`` (a stalled tab, a half-open TCP connection)
  is closed, and so is one that does not answer a ping in that time;
* a connection that has not finished its TLS handshake, or then its WebSocket handshake, in
  :data:`OPEN_TIMEOUT_S` each is closed (at least ``client_timeout_s``: a short stall timeout must
  not cut a handshake that a busy vehicle computer or a tablet on a weak link takes a few seconds
  over; websockets applies the limit to each handshake in turn);
* a frame from a client is at most :data:`MAX_FRAME_BYTES`, at most ``max_clients`` at once.

Threads: :meth:`FoxgloveServer.log` may be called from any thread; the server runs its own
asyncio loop in a thread of its own, started by :meth:`start` and ended by :meth:`stop`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import ssl
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from http import HTTPStatus
from typing import Any, Final

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from ..core.errors import OutputError
from .listener import MAX_CONNECTIONS, MAX_PER_PEER, GuardedLoop, GuardedServer

SUBPROTOCOLS: Final = ("foxglove.websocket.v1", "foxglove.sdk.v1")
#: Data bytes queued per client before its oldest data messages are dropped (some seconds of
#: every topic at 1 kHz).
CLIENT_QUEUE_BYTES: Final = 4 * 1024 * 1024
#: Replies (status frames) queued per client before it is closed for not reading them.
CONTROL_QUEUE: Final = 256
#: Largest frame a client may send [bytes]: a subscribe of every channel is a few kB.
MAX_FRAME_BYTES: Final = 64 * 1024
#: Default seconds a client may take no frame before it is closed.
CLIENT_TIMEOUT_S: Final = 15.0
#: Seconds a connection may take over its TLS handshake, and then over its WebSocket handshake
#: (websockets' own default).
OPEN_TIMEOUT_S: Final = 10.0
MAX_CLIENTS: Final = 16
_DATA_HEADER: Final = struct.Struct("<BIQ")
_U32_MAX: Final = 2**32 - 1
#: Requests of capabilities this server does not offer (spec: "Sent by client").
_NOT_OFFERED: Final[Mapping[str, str]] = {
    "advertise": "clientPublish", "unadvertise": "clientPublish", "getParameters": "parameters",
    "setParameters": "parameters", "subscribeParameterUpdates": "parametersSubscribe",
    "unsubscribeParameterUpdates": "parametersSubscribe", "subscribeConnectionGraph": "connectionGraph",
    "unsubscribeConnectionGraph": "connectionGraph", "fetchAsset": "assets",
}


@dataclass(frozen=True)
class Channel:
    """One advertised channel: its topic, message encoding and schema."""

    id: int
    topic: str
    encoding: str
    schema_name: str
    schema: str
    schema_encoding: str

    def advertised(self) -> dict[str, Any]:
        return {"id": self.id, "topic": self.topic, "encoding": self.encoding, "schemaName": self.schema_name,
                "schema": self.schema, "schemaEncoding": self.schema_encoding}


@dataclass(frozen=True)
class Admission:
    """What a client was let in on: its credential's name (``session``, ``token``, ...), a
    check that turns False when the credential is revoked or ends, and the paired device."""

    credential: str
    still_valid: Callable[[], bool]
    device: str = ""
    session_id: str = ""


#: (request headers, request target, peer "host:port") -> a refusal (status, reason) or the
#: admission of the client.
Admit = Callable[[Headers, str, str], "tuple[HTTPStatus, str] | Admission"]
#: How often the credential of every live connection is checked [s] (a revocation also checks at once).
REVALIDATE_S: Final = 0.2


class _Client:
    """One connection's queues, subscriptions and counters."""

    def __init__(self, ws: ServerConnection, peer: str, admission: Admission, loop: asyncio.AbstractEventLoop,
                 queue_bytes: int) -> None:
        self.ws = ws
        self.peer = peer
        self.admission = admission
        self.credential = admission.credential
        self.since_s = time.time()
        self.subprotocol = str(ws.subprotocol)
        self._loop = loop
        self._limit = queue_bytes
        self._lock = threading.Lock()
        self._data: deque[bytes] = deque()
        self._data_bytes = 0
        self._control: deque[str] = deque()
        self._woken = False
        self.wake = asyncio.Event()
        self.subscriptions: dict[int, int] = {}  # subscription id -> channel id
        self.dropped = 0
        self.sent = 0
        self.sending_since: float | None = None  # monotonic time of a send not yet done
        self.closed = False

    def push_data(self, frame: bytes) -> None:
        with self._lock:
            self._data.append(frame)
            self._data_bytes += len(frame)
            while self._data_bytes > self._limit and len(self._data) > 1:
                self._data_bytes -= len(self._data.popleft())
                self.dropped += 1
            if self._woken:
                return
            self._woken = True
        self._loop.call_soon_threadsafe(self.wake.set)

    def push_control(self, text: str) -> bool:
        """Queue a reply; False when the client has left CONTROL_QUEUE replies unread."""
        with self._lock:
            if len(self._control) >= CONTROL_QUEUE:
                return False
            self._control.append(text)
            if self._woken:
                return True
            self._woken = True
        self.wake.set()  # called on the loop's thread
        return True

    def next_frame(self) -> str | bytes | None:
        with self._lock:
            if self._control:
                return self._control.popleft()
            if self._data:
                frame = self._data.popleft()
                self._data_bytes -= len(frame)
                return frame
            self._woken = False
            self.wake.clear()
            return None

    def info(self) -> dict[str, Any]:
        with self._lock:
            queued = self._data_bytes
        return {"address": self.peer, "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.since_s)),
                "connected_s": round(time.time() - self.since_s, 1), "subprotocol": self.subprotocol,
                "credential": self.credential, "device": self.admission.device,
                "session": self.admission.session_id, "subscriptions": len(self.subscriptions), "sent": self.sent,
                "dropped": self.dropped, "queued_bytes": queued}


class FoxgloveServer:
    """A read-only Foxglove WebSocket server of a fixed set of channels.

    ``admit`` decides on every handshake before anything is sent (see :data:`Admit`); ``ssl``
    makes it ``wss://``. :meth:`log` sends one message of a channel to every client subscribed.
    """

    def __init__(self, *, name: str, channels: Sequence[Channel], host: str, port: int, admit: Admit,
                 ssl_context: ssl.SSLContext | None = None, max_clients: int = MAX_CLIENTS,
                 client_timeout_s: float = CLIENT_TIMEOUT_S, queue_bytes: int = CLIENT_QUEUE_BYTES,
                 log: Callable[[str], None] | None = None, session_id: str | None = None,
                 max_connections: int = MAX_CONNECTIONS, max_per_peer: int = MAX_PER_PEER) -> None:
        self.name = name
        self.channels = {c.id: c for c in channels}
        self.host = host
        self._port = port
        self._admit = admit
        self._ssl = ssl_context
        self.max_clients = max_clients
        self.client_timeout_s = client_timeout_s
        self.max_connections = max_connections
        self.max_per_peer = max_per_peer
        self._guard: GuardedServer | None = None
        self._queue_bytes = queue_bytes
        self._log = log or (lambda line: print(f"npts-roll dashboard: {line}", file=sys.stderr, flush=True))
        self._session_id = session_id or str(time.time_ns())
        self._clients: dict[ServerConnection, _Client] = {}
        self._clients_lock = threading.Lock()  # clients() is asked from other threads
        # channel id -> {client: subscription id}; replaced, never mutated, so log() reads it unlocked
        self._subscribers: dict[int, dict[_Client, int]] = {}
        self._sub_lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Server | None = None
        self._thread: threading.Thread | None = None
        self.refused = 0

    # --- lifetime --------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        if self._server is None:
            return self._port
        return int(next(iter(self._server.sockets)).getsockname()[1])

    def start(self) -> None:
        started: Future[None] = Future()
        self._thread = threading.Thread(target=self._run, args=(started,), name="npts_roll_dashboard_ws", daemon=True)
        self._thread.start()
        try:
            started.result(timeout=30)
        except OSError as exc:
            self._thread.join(timeout=5)
            raise OutputError(f"--foxglove-port {self._port} on {self.host}: {exc.strerror or exc}; pick another") from None

    def _run(self, started: Future[None]) -> None:
        loop = GuardedLoop(max_connections=self.max_connections, max_per_peer=self.max_per_peer,
                           head_deadline_s=max(OPEN_TIMEOUT_S, self.client_timeout_s), log=self._log)
        self._loop = loop
        try:
            loop.run_until_complete(self._serve(started))
        finally:
            loop.close()

    async def _serve(self, started: Future[None]) -> None:
        try:
            # Pings at the client timeout: a client gone without a FIN (out of range) is closed
            # when it does not answer one (websockets keepalive, RFC 6455 sec. 5.5.2).
            server = await serve(
                self._handler, self.host, self._port, ssl=self._ssl, subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
                process_request=self._process_request, max_size=MAX_FRAME_BYTES, max_queue=16,
                ping_interval=self.client_timeout_s / 2, ping_timeout=self.client_timeout_s,
                close_timeout=2, open_timeout=max(OPEN_TIMEOUT_S, self.client_timeout_s), compression=None,
                server_header="npts-roll-dashboard")
        except OSError as exc:
            started.set_exception(exc)
            return
        self._server = server
        self._guard = self._loop.guarded if isinstance(self._loop, GuardedLoop) else None
        self._stopping = asyncio.Event()
        started.set_result(None)
        watchdog = asyncio.create_task(self._watchdog())
        revalidator = asyncio.create_task(self._revalidate_often())
        await self._stopping.wait()
        watchdog.cancel()
        revalidator.cancel()
        server.close()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(server.wait_closed(), 5)

    def stop(self) -> None:
        loop = self._loop
        if loop is not None and self._thread is not None and self._thread.is_alive():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._stopping.set)
            self._thread.join(timeout=10)
        self._thread = None
        self._server = None

    # --- handshake -------------------------------------------------------------------------------

    def _process_request(self, connection: ServerConnection, request: Request) -> Response | None:
        peer = _peer(connection)
        try:
            verdict = self._admit(request.headers, request.path, peer)
        except LookupError:  # a header given twice (websockets' MultipleValuesError)
            self.refused += 1
            return connection.respond(HTTPStatus.BAD_REQUEST, "a header is given more than once\n")
        if isinstance(verdict, tuple):
            self.refused += 1
            status, reason = verdict
            return connection.respond(status, reason + "\n")
        if len(self._clients) >= self.max_clients:
            self.refused += 1
            self._log(f"refused a WebSocket from {peer}: already {len(self._clients)} clients (--max-clients)")
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, "too many clients\n")
        connection.npts_admission = verdict  # type: ignore[attr-defined]
        if self._guard is not None:
            self._guard.admit(connection)
        return None

    async def _handler(self, ws: ServerConnection) -> None:
        assert self._loop is not None
        if len(self._clients) >= self.max_clients:  # two handshakes that passed at once
            await ws.close(1013, "too many clients")
            return
        admission = getattr(ws, "npts_admission", None)
        if not isinstance(admission, Admission) or not admission.still_valid():  # revoked during the handshake
            ws.transport.abort()
            return
        client = _Client(ws, _peer(ws), admission, self._loop, self._queue_bytes)
        with self._clients_lock:
            self._clients[ws] = client
        writer = asyncio.create_task(self._writer(client))
        try:
            client.push_control(json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [],
                                            "metadata": {}, "sessionId": self._session_id}))
            client.push_control(json.dumps({"op": "advertise",
                                            "channels": [c.advertised() for c in self.channels.values()]}))
            async for message in ws:
                if not self._on_request(client, message):
                    break
        except ConnectionClosed:
            pass
        finally:
            client.closed = True
            self._unsubscribe_all(client)
            with self._clients_lock:
                del self._clients[ws]
            writer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await writer
            if ws.state.name != "CLOSED":
                ws.transport.abort()

    async def _writer(self, client: _Client) -> None:
        ws = client.ws
        try:
            while True:
                await client.wake.wait()
                while (frame := client.next_frame()) is not None:
                    client.sending_since = time.monotonic()
                    await ws.send(frame)
                    client.sending_since = None
                    client.sent += 1
        except ConnectionClosed:
            pass

    def revalidate(self) -> None:
        """Close, at once, every connection whose credential no longer holds (a rotation, a
        revoked session, an expired one); callable from any thread."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._cut_revoked)

    def _cut_revoked(self) -> None:
        for client in list(self._clients.values()):
            if not client.closed and not client.admission.still_valid():
                client.closed = True
                # abort, not close: no byte queued for it is sent after the revocation.
                client.ws.transport.abort()
                self._log(f"closed the WebSocket of {client.peer} ({client.credential}"
                          + (f" of {client.admission.device!r}" if client.admission.device else "")
                          + "): its credential was revoked or ended")

    async def _revalidate_often(self) -> None:
        """Sessions end by the clock too: check every REVALIDATE_S."""
        while True:
            await asyncio.sleep(REVALIDATE_S)
            self._cut_revoked()

    async def _watchdog(self) -> None:
        """Close clients that have not taken a frame for the client timeout."""
        while True:
            await asyncio.sleep(min(1.0, self.client_timeout_s / 4))
            now = time.monotonic()
            for client in list(self._clients.values()):
                since = client.sending_since
                if since is not None and now - since > self.client_timeout_s:
                    self._log(f"closed the WebSocket of {client.peer}: it took no data for "
                              f"{now - since:.0f} s (--client-timeout); {client.dropped} messages dropped")
                    client.sending_since = None
                    client.ws.transport.abort()

    # --- requests --------------------------------------------------------------------------------

    def _status(self, client: _Client, level: int, message: str) -> bool:
        if client.push_control(json.dumps({"op": "status", "level": level, "message": message})):
            return True
        self._log(f"closed the WebSocket of {client.peer}: {CONTROL_QUEUE} replies unread")
        return False

    def _on_request(self, client: _Client, message: str | bytes) -> bool:
        """Act on one frame of a client; False when the client is to be closed."""
        if isinstance(message, bytes):
            op = message[:1].hex() or "empty"
            return self._status(client, 2, f"binary op 0x{op} refused: this server is read-only "
                                "(capabilities [])")
        try:
            request = json.loads(message)
        except RecursionError:  # a paired client's deeply nested JSON: refused, no traceback
            return self._status(client, 2, "JSON nested too deeply: a request is a flat JSON object with an 'op'")
        except ValueError:
            return self._status(client, 2, "not JSON: a request is a JSON object with an 'op'")
        if not isinstance(request, dict) or not isinstance(request.get("op"), str):
            return self._status(client, 2, "a request is a JSON object with an 'op'")
        op = request["op"]
        if op == "subscribe":
            return self._subscribe(client, request.get("subscriptions"))
        if op == "unsubscribe":
            return self._unsubscribe(client, request.get("subscriptionIds"))
        if op in _NOT_OFFERED:
            return self._status(client, 2, f"{op} refused: this server is read-only (no {_NOT_OFFERED[op]} "
                                "capability)")
        return self._status(client, 2, f"unknown op {op[:40]!r}")

    def _subscribe(self, client: _Client, subscriptions: Any) -> bool:
        if not isinstance(subscriptions, list):
            return self._status(client, 2, "subscribe: 'subscriptions' is a list of {id, channelId}")
        problems: list[str] = []
        for sub in subscriptions:
            sub_id = sub.get("id") if isinstance(sub, dict) else None
            channel_id = sub.get("channelId") if isinstance(sub, dict) else None
            if not (isinstance(sub_id, int) and isinstance(channel_id, int) and _u32(sub_id) and _u32(channel_id)):
                problems.append(f"{str(sub)[:60]} is not {{id, channelId}} of two u32")
            elif channel_id not in self.channels:
                problems.append(f"channel {channel_id} is not advertised")
            elif sub_id in client.subscriptions:
                problems.append(f"subscription id {sub_id} is in use")
            elif channel_id in client.subscriptions.values():
                problems.append(f"channel {channel_id} is subscribed already")
            else:
                client.subscriptions[sub_id] = channel_id
                with self._sub_lock:
                    subscribers = dict(self._subscribers.get(channel_id, {}))
                    subscribers[client] = sub_id
                    self._subscribers[channel_id] = subscribers
        if problems:
            return self._status(client, 2, "subscribe: " + "; ".join(problems[:5]))
        return True

    def _unsubscribe(self, client: _Client, ids: Any) -> bool:
        if not isinstance(ids, list):
            return self._status(client, 2, "unsubscribe: 'subscriptionIds' is a list of numbers")
        unknown = []
        for sub_id in ids:
            channel_id = client.subscriptions.pop(sub_id, None) if _u32(sub_id) else None
            if channel_id is None:
                unknown.append(str(sub_id)[:20])
                continue
            self._drop_subscriber(channel_id, client)
        if unknown:
            return self._status(client, 1, f"unsubscribe: no subscription {', '.join(unknown[:5])}")
        return True

    def _drop_subscriber(self, channel_id: int, client: _Client) -> None:
        with self._sub_lock:
            subscribers = dict(self._subscribers.get(channel_id, {}))
            subscribers.pop(client, None)
            self._subscribers[channel_id] = subscribers

    def _unsubscribe_all(self, client: _Client) -> None:
        for channel_id in client.subscriptions.values():
            self._drop_subscriber(channel_id, client)
        client.subscriptions.clear()

    # --- data ------------------------------------------------------------------------------------

    def has_subscribers(self, channel_id: int) -> bool:
        return bool(self._subscribers.get(channel_id))

    def log(self, channel_id: int, payload: bytes, log_time_ns: int) -> None:
        """Send ``payload`` on a channel to its subscribers, stamped ``log_time_ns``; never waits."""
        subscribers = self._subscribers.get(channel_id)
        if not subscribers:
            return
        for client, sub_id in subscribers.items():
            client.push_data(_DATA_HEADER.pack(1, sub_id, log_time_ns & 0xFFFF_FFFF_FFFF_FFFF) + payload)

    def clients(self) -> list[dict[str, Any]]:
        """Who is connected: address, since, subprotocol, credential, sent and dropped messages."""
        with self._clients_lock:
            clients = list(self._clients.values())
        return [c.info() for c in clients]


def _u32(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= _U32_MAX


def _peer(connection: ServerConnection) -> str:
    address = connection.remote_address
    if not address:
        return "?"
    host, port = address[0], address[1]
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"
