"""The dashboard's link on loopback: only its own pages, both Foxglove subprotocols, bounded clients.

A real :class:`Dashboard` on free loopback ports; real clients (``websockets``, raw sockets for the
requests no well-behaved client would send). Host and Origin: a DNS-rebinding page sends
``Host: evil.example`` (RFC 9110 sec. 7.2); a page of another origin sends its ``Origin`` on a
WebSocket handshake and on a cross-origin fetch (RFC 6454 sec. 7, RFC 6455 sec. 4.1). Protocol:
https://github.com/foxglove/ws-protocol docs/spec.md.
"""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from npts_roll.dashboard.foxglove_server import CLIENT_QUEUE_BYTES, MAX_FRAME_BYTES, OPEN_TIMEOUT_S
from npts_roll.dashboard.server import Dashboard, Link
from npts_roll.io import topics

NS = "/amb_3"
STATE_TOPIC = f"{NS}/npts/state"


@pytest.fixture
def dashboard() -> Iterator[Dashboard]:
    d = Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0,
                  link=Link(client_timeout_s=3.0, max_clients=6, allow_origins=("https://ops.example:8443",)))
    d.start()
    try:
        yield d
    finally:
        d.stop()


def ws_client(d: Dashboard, subprotocol: str = "foxglove.websocket.v1", **kw: Any) -> ClientConnection:
    return connect(f"ws://127.0.0.1:{d.foxglove_port}", subprotocols=[subprotocol], open_timeout=30, **kw)  # type: ignore[list-item]


def raw_http(port: int, request: bytes) -> bytes:
    """Send ``request`` as it is; everything the server answers until it closes (or 10 s)."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request)
        chunks = []
        with contextlib.suppress(TimeoutError):
            while chunk := sock.recv(65536):
                chunks.append(chunk)
    return b"".join(chunks)


def handshake(d: Dashboard, host: str, origin: str | None = None) -> bytes:
    lines = [b"GET / HTTP/1.1", b"Host: " + host.encode(), b"Upgrade: websocket", b"Connection: Upgrade",
             b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", b"Sec-WebSocket-Version: 13",
             b"Sec-WebSocket-Protocol: foxglove.websocket.v1"]
    if origin is not None:
        lines.append(b"Origin: " + origin.encode())
    with socket.create_connection(("127.0.0.1", d.foxglove_port), timeout=10) as sock:
        sock.sendall(b"\r\n".join(lines) + b"\r\n\r\n")
        sock.settimeout(3)
        chunks = []
        with contextlib.suppress(TimeoutError, ConnectionResetError):
            while chunk := sock.recv(65536):
                chunks.append(chunk)
    return b"".join(chunks)


def control(ws: ClientConnection, op: str, timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str) and json.loads(frame).get("op") == op:
            return json.loads(frame)  # type: ignore[no-any-return]


def subscribe(ws: ClientConnection, topic: str, sub_id: int = 7) -> None:
    channels = {ch["topic"]: ch["id"] for ch in control(ws, "advertise")["channels"]}
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": channels[topic]}]}))


def wait_until(condition: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what}")
        time.sleep(0.05)


def state_frames(ws: ClientConnection, timeout_s: float) -> list[bytes]:
    out = []
    with contextlib.suppress(TimeoutError):
        while True:
            frame = ws.recv(timeout=timeout_s)
            if isinstance(frame, bytes) and frame[:1] == b"\x01":
                out.append(frame[13:])
    return out


# --- Host and Origin -----------------------------------------------------------------------------


@pytest.mark.parametrize("path", [b"/", b"/config.json", b"/app.js", b"/diagnostics"])
def test_a_rebound_host_name_gets_403_and_nothing_else_over_http(dashboard: Dashboard, path: bytes,
                                                                 capfd: pytest.CaptureFixture[str]) -> None:
    answer = raw_http(dashboard.port, b"GET " + path + b" HTTP/1.1\r\nHost: evil.example:" +
                      str(dashboard.port).encode() + b"\r\nConnection: close\r\n\r\n")
    assert answer.startswith((b"HTTP/1.0 403", b"HTTP/1.1 403")), answer[:100]
    assert b"foxglove_port" not in answer and b"<html" not in answer and b"use strict" not in answer
    assert "refused GET" in capfd.readouterr().err
    # The same request under the dashboard's own name is answered.
    own = raw_http(dashboard.port, b"GET " + path + b" HTTP/1.1\r\nHost: localhost:" + str(dashboard.port).encode() +
                   b"\r\nConnection: close\r\n\r\n")
    assert own.startswith((b"HTTP/1.0 200", b"HTTP/1.1 200")), own[:100]


def test_no_host_or_a_malformed_one_is_refused(dashboard: Dashboard) -> None:
    for request in (b"GET /config.json HTTP/1.0\r\n\r\n", b"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1:x\r\n\r\n",
                    b"GET /config.json HTTP/1.1\r\nHost: user@127.0.0.1\r\n\r\n"):
        assert raw_http(dashboard.port, request).startswith((b"HTTP/1.0 403", b"HTTP/1.1 403")), request


def test_a_fetch_from_another_origin_is_refused_and_the_pages_own_and_allowed_ones_are_not(
        dashboard: Dashboard) -> None:
    port = dashboard.port
    base = b"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1:" + str(port).encode() + b"\r\nConnection: close\r\n"
    for origin in (b"http://evil.example", b"http://127.0.0.1:1", b"https://127.0.0.1:" + str(port).encode(),
                   b"null", b"http://localhost.evil.example:" + str(port).encode()):
        assert raw_http(port, base + b"Origin: " + origin + b"\r\n\r\n").startswith((b"HTTP/1.0 403", b"HTTP/1.1 403")), origin
    # A cross-site <script src> sends no Origin, but Chromium says where it comes from.
    assert raw_http(port, base + b"Sec-Fetch-Site: cross-site\r\n\r\n").startswith((b"HTTP/1.0 403", b"HTTP/1.1 403"))
    for origin in (b"http://127.0.0.1:" + str(port).encode(), b"http://localhost:" + str(port).encode(),
                   b"https://ops.example:8443"):
        assert raw_http(port, base + b"Origin: " + origin + b"\r\n\r\n").startswith((b"HTTP/1.0 200", b"HTTP/1.1 200")), origin


def test_a_websocket_from_another_origin_or_host_is_refused_before_any_data(dashboard: Dashboard) -> None:
    d = dashboard
    page = f"http://127.0.0.1:{d.port}"
    for host, origin in ((f"evil.example:{d.foxglove_port}", page), (f"127.0.0.1:{d.foxglove_port}", "http://evil.example"),
                         (f"127.0.0.1:{d.foxglove_port}", f"http://127.0.0.1:{d.foxglove_port + 1}"),
                         (f"127.0.0.1:{d.foxglove_port}", "null")):
        answer = handshake(d, host, origin)
        assert answer.startswith(b"HTTP/1.1 403"), (host, origin, answer[:80])
        assert b"serverInfo" not in answer and b"advertise" not in answer
    with pytest.raises(InvalidStatus) as refused:
        ws_client(d, additional_headers={"Origin": "http://evil.example"})
    assert refused.value.response.status_code == 403
    # Two Origins, the allowed one first: neither is taken.
    with pytest.raises(InvalidStatus) as twice:
        ws_client(d, additional_headers=[("Origin", page), ("Origin", "http://evil.example")])
    assert twice.value.response.status_code == 400
    # The page's own origin, an allowed one, and a client that sends none (a script, Lichtblick).
    for origin in (page, f"http://localhost:{d.port}", "https://ops.example:8443", None):
        answer = handshake(d, f"localhost:{d.foxglove_port}", origin)
        assert answer.startswith(b"HTTP/1.1 101"), (origin, answer[:80])
        assert b"serverInfo" in answer
    assert d.diagnostics()["refused_websockets"] >= 5


# --- the protocol --------------------------------------------------------------------------------


@pytest.mark.parametrize("subprotocol", ["foxglove.websocket.v1", "foxglove.sdk.v1"])
def test_both_subprotocols_get_the_handshake_and_data(dashboard: Dashboard, subprotocol: str) -> None:
    with ws_client(dashboard, subprotocol) as ws:
        assert ws.subprotocol == subprotocol
        info = control(ws, "serverInfo")
        assert info["capabilities"] == [] and "/amb_3/roll_node" in info["name"]
        subscribe(ws, STATE_TOPIC)
        wait_until(lambda: STATE_TOPIC in dashboard.wanted_topics(), 10, "the subscription")
        dashboard.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00" + b"\x05" * 12, 77)
        frame = ws.recv(timeout=10)
        assert isinstance(frame, bytes)
        assert struct.unpack_from("<BIQ", frame) == (1, 7, 77) and frame[13:] == b"\x00\x01\x00\x00" + b"\x05" * 12


def test_no_subprotocol_or_another_is_refused(dashboard: Dashboard) -> None:
    with pytest.raises(InvalidStatus) as refused:
        connect(f"ws://127.0.0.1:{dashboard.foxglove_port}", open_timeout=30)
    assert refused.value.response.status_code == 400
    with pytest.raises(InvalidStatus):
        ws_client(dashboard, "rosbridge")


def test_a_close_frame_is_answered_and_unsubscribes(dashboard: Dashboard) -> None:
    with ws_client(dashboard) as ws:
        subscribe(ws, STATE_TOPIC)
        wait_until(lambda: STATE_TOPIC in dashboard.wanted_topics(), 10, "the subscription")
        ws.close(1000, "bye")
        # The server's own close frame came back (the client saw a clean 1000, not 1006).
        assert ws.protocol.close_rcvd is not None and ws.protocol.close_rcvd.code == 1000
    wait_until(lambda: not dashboard.wanted_topics() and not dashboard.diagnostics()["clients"], 10,
               "the client's subscription and entry gone")


def test_client_publishing_services_and_parameters_are_refused_with_a_status(dashboard: Dashboard) -> None:
    with ws_client(dashboard) as ws:
        control(ws, "advertise")
        for request in ({"op": "advertise", "channels": [{"id": 1, "topic": "/cmd", "encoding": "json", "schemaName": "x"}]},
                        {"op": "getParameters", "parameterNames": []},
                        {"op": "setParameters", "parameters": [{"name": "/roll_node/x", "value": 1}]},
                        {"op": "subscribeConnectionGraph"}, {"op": "fetchAsset", "uri": "file:///etc/passwd", "requestId": 1}):
            ws.send(json.dumps(request))
            status = control(ws, "status")
            assert status["level"] == 2 and "read-only" in status["message"], status
        ws.send(b"\x02\x01\x00\x00\x00\x01\x00\x00\x00\x00\x00\x00\x00")  # a service call request
        assert "read-only" in control(ws, "status")["message"]


# --- bounded, whatever a client does ---------------------------------------------------------------


def test_a_client_that_never_reads_is_bounded_counted_and_closed_and_the_others_are_served(
        dashboard: Dashboard) -> None:
    d = dashboard
    # The stalled client's library stops reading its socket once 2 frames wait unread.
    with ws_client(d, max_queue=2) as stalled, ws_client(d) as good:
        subscribe(stalled, STATE_TOPIC, 1)
        subscribe(good, STATE_TOPIC, 2)
        wait_until(lambda: sum(c["subscriptions"] for c in d.diagnostics()["clients"]) == 2, 10, "two subscriptions")
        received: list[bytes] = []
        reader = threading.Thread(target=lambda: received.extend(state_frames(good, 2.0)))
        reader.start()
        payload = b"\x00\x01\x00\x00" + b"\x11" * 8_000
        peak_queued, stalled_info = 0, {"dropped": 0, "sent": 0}
        # 4000 messages at about 1 kHz, 32 MB: more than the kernel's socket buffers and the
        # stalled client's queue, at a pace the reading client keeps up with.
        for i in range(4000):
            d.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, payload, i)
            if i % 10 == 0:
                clients = d.diagnostics()["clients"]
                peak_queued = max([peak_queued] + [c["queued_bytes"] for c in clients])
                stalled_info = max([stalled_info, *clients], key=lambda c: c["dropped"])
                time.sleep(0.01)
        assert peak_queued <= CLIENT_QUEUE_BYTES
        reader.join()
        assert len(received) == 4000  # the reading client lost nothing
        # Taking no frame for the client timeout (3 s), the stalled client is closed.
        wait_until(lambda: len(d.diagnostics()["clients"]) == 1, 20, "the stalled client closed")
        assert stalled_info["dropped"] > 0 and stalled_info["sent"] + stalled_info["dropped"] <= 4000 + 2


def test_hostile_clients_leave_the_dashboard_serving_others(dashboard: Dashboard) -> None:
    d = dashboard
    with ws_client(d) as good:
        subscribe(good, STATE_TOPIC)
        # An oversized frame: the sender is closed with 1009 (message too big).
        with ws_client(d) as big:
            big.send("x" * (MAX_FRAME_BYTES + 1))
            with pytest.raises(ConnectionClosed):
                while True:
                    big.recv(timeout=10)
            assert big.protocol.close_rcvd is not None and big.protocol.close_rcvd.code == 1009
        # Garbage, unknown channels and ids that are not numbers: a status each, connection kept.
        with ws_client(d) as junk:
            control(junk, "advertise")
            for frame in ("{", "[]", '{"op": 5}',
                          json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 10**6}]}),
                          json.dumps({"op": "subscribe", "subscriptions": [{"id": True, "channelId": 1}]}),
                          json.dumps({"op": "subscribe", "subscriptions": [{"id": -1, "channelId": 1}]}),
                          json.dumps({"op": "subscribe", "subscriptions": "all"})):
                junk.send(frame)
                assert control(junk, "status")["level"] == 2, frame
        # Half-open TCP: connections that stop mid-handshake or right after it, never closed.
        half = [socket.create_connection(("127.0.0.1", d.foxglove_port), timeout=10) for _ in range(3)]
        half[0].sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        # More clients than --max-clients: the extra ones get 503, not a crash.
        with contextlib.ExitStack() as stack:
            with pytest.raises(InvalidStatus) as refused:
                for _ in range(10):
                    stack.enter_context(ws_client(d))
            assert refused.value.response.status_code == 503
            assert len(d.diagnostics()["clients"]) == d.link.max_clients
        wait_until(lambda: STATE_TOPIC in d.wanted_topics(), 10, "the good client's subscription")
        d.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00ok", 5)
        assert state_frames(good, 2.0) == [b"\x00\x01\x00\x00ok"]
        for sock in half:
            sock.close()
    # And a newcomer gets the whole handshake.
    with ws_client(d) as late:
        assert control(late, "serverInfo")["capabilities"] == []


def test_a_dashboard_off_loopback_without_tls_and_pairing_is_refused_unless_insecure() -> None:
    from npts_roll.core.errors import ParameterError

    with pytest.raises(ParameterError, match="needs TLS and pairing"):
        Dashboard(host="0.0.0.0", port=0, foxglove_port=0)
    # Nothing is bound by the constructor: this one is never started.
    assert Dashboard(host="0.0.0.0", port=0, foxglove_port=0, link=Link(insecure=True)).link.insecure


def test_a_handshake_left_half_way_is_closed_after_the_open_timeout_not_the_shorter_stall_timeout(
        dashboard: Dashboard) -> None:
    # The fixture's stall timeout is 3 s; a handshake gets OPEN_TIMEOUT_S (10 s) so that a busy
    # computer or a slow link does not lose it, and is then closed so that it cannot hold a socket.
    assert dashboard.link.client_timeout_s < OPEN_TIMEOUT_S
    with socket.create_connection(("127.0.0.1", dashboard.foxglove_port), timeout=OPEN_TIMEOUT_S + 10) as sock:
        sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n")
        opened = time.monotonic()
        assert sock.recv(65536) == b""  # closed by the server, with no byte of an answer
        held_s = time.monotonic() - opened
    assert OPEN_TIMEOUT_S - 0.5 <= held_s <= OPEN_TIMEOUT_S + 8, held_s
