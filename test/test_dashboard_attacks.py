"""The paired link under attack: a paired client keeps its stream while an unpaired peer attacks.

Network mode on loopback (TLS by a local CA made into ``tmp_path``, a pairing token). A paired
WebSocket client (``websockets``, and the npm ``@foxglove/ws-protocol`` client) reads a stream the
test logs at :data:`RATE_HZ`; an attacker with raw sockets (in a process of its own for the flood
of slow connections) tries what the vehicle network allows a stranger: handshakes with kilobytes
of escaped ``Cookie`` (quadratic in Python 3.11's ``http.cookies``, CVE-2024-7592), wrong tokens
from many addresses of 127.0.0.0/8, thousands of slow connections, escape sequences for the
console. Then revocation: a rotation, a per-device revoke and a session's end cut live
connections. Every loop is bounded in count and time.
"""
from __future__ import annotations

import base64
import contextlib
import hashlib
import http.client
import json
import logging
import os
import re
import socket
import ssl
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from dashboard_messages import run_node_client
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from npts_roll.dashboard import pairing, tls
from npts_roll.dashboard.pairing import Pairing
from npts_roll.dashboard.server import Dashboard, Link
from npts_roll.io import topics

NS = "/amb_att"
STATE_TOPIC = f"{NS}/npts/state"
HOSTS = ["127.0.0.1", "localhost"]
#: Messages a second the test logs on the paired client's channel: well within what one client
#: takes on this machine under load, so a second below half of it is the attack's doing.
RATE_HZ = 200
#: A Cookie of escaped quotes: 8 kB just under the cap, the size that costs http.cookies 0.37 s.
EVIL_COOKIE = 'a="' + '\\"' * 3990 + '"'


@dataclass
class Paired:
    d: Dashboard
    token: str
    client_ssl: ssl.SSLContext
    lines: list[str]
    ca: Path | None = None


@pytest.fixture
def paired(tmp_path: Path) -> Iterator[Paired]:
    material = tls.local_tls(tmp_path / "state", HOSTS)
    assert material.ca_cert_path is not None
    token = pairing.new_token()
    lines: list[str] = []
    link = Link(hosts=tuple(HOSTS), ssl_context=tls.server_ssl_context(material), pairing=Pairing(token),
                client_timeout_s=5.0)
    d = Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0, link=link, log=lines.append)
    d.start()
    try:
        yield Paired(d, token, ssl.create_default_context(cafile=material.ca_cert_path), lines, material.ca_cert_path)
    finally:
        d.stop()


def wss(p: Paired, query: str = "", timeout_s: float = 10.0) -> ClientConnection:
    return connect(f"wss://127.0.0.1:{p.d.foxglove_port}/{query}", ssl=p.client_ssl,
                   subprotocols=["foxglove.websocket.v1"], open_timeout=timeout_s)  # type: ignore[list-item]


def subscribe_state(p: Paired, ws: ClientConnection) -> None:
    deadline = time.monotonic() + 20
    while True:
        frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
            channel = next(c["id"] for c in json.loads(frame)["channels"] if c["topic"] == STATE_TOPIC)
            break
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
    while STATE_TOPIC not in p.d.wanted_topics():
        assert time.monotonic() < deadline, "the subscription did not arrive"
        time.sleep(0.02)


@dataclass
class Stream:
    per_second: list[int]


@contextlib.contextmanager
def paired_stream(p: Paired, seconds: float) -> Iterator[Stream]:
    """A paired client reading the state topic while the test logs it at RATE_HZ for ``seconds``;
    on exit, the messages it received in each whole second."""
    stream = Stream([])
    with contextlib.ExitStack() as stack:
        ws = stack.enter_context(wss(p, f"?token={p.token}"))
        subscribe_state(p, ws)
        yield from _stream(p, ws, seconds, stream)


def _stream(p: Paired, ws: ClientConnection, seconds: float, stream: Stream) -> Iterator[Stream]:
    stop = threading.Event()
    arrivals: list[float] = []

    def produce() -> None:
        t0 = time.monotonic()
        n = 0
        while not stop.is_set() and time.monotonic() - t0 < seconds + 5:
            n += 1
            p.d.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00" + n.to_bytes(8, "little"), n)
            delay = t0 + n / RATE_HZ - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def consume() -> None:
        with contextlib.suppress(ConnectionClosed):
            while not stop.is_set():
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(frame, bytes):
                    arrivals.append(time.monotonic())

    threads = [threading.Thread(target=produce, daemon=True), threading.Thread(target=consume, daemon=True)]
    start = time.monotonic()
    for t in threads:
        t.start()
    try:
        yield stream
    finally:
        remaining = start + seconds - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        stop.set()
        for t in threads:
            t.join(timeout=10)
    stream.per_second[:] = [sum(1 for a in arrivals if start + i <= a < start + i + 1) for i in range(int(seconds))]


def raw_tls(p: Paired, port: int, request: bytes, source: str = "127.0.0.1", timeout_s: float = 10.0) -> bytes:
    """One request over a fresh TLS connection from ``source``; the answer's first bytes."""
    with (socket.create_connection(("127.0.0.1", port), timeout=timeout_s, source_address=(source, 0)) as sock,
          p.client_ssl.wrap_socket(sock, server_hostname="127.0.0.1") as tls_sock):
        tls_sock.sendall(request)
        with contextlib.suppress(OSError):
            return tls_sock.recv(200)
    return b""


def ws_request(query: str, headers: str = "") -> bytes:
    key = base64.b64encode(os.urandom(16)).decode()
    return (f"GET /{query} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n{headers}\r\n").encode()


def attack(period_s: float, seconds: float, one: Callable[[int], object], in_flight: int = 16) -> threading.Thread:
    """Call ``one(i)`` every ``period_s`` for ``seconds``, each in a thread of its own (at most
    ``in_flight`` at once), as an attacker who does not wait for answers."""
    slots = threading.BoundedSemaphore(in_flight)

    def attempt(i: int) -> None:
        try:
            with contextlib.suppress(OSError):
                one(i)
        finally:
            slots.release()

    def run() -> None:
        t0 = time.monotonic()
        workers = []
        i = 0
        while time.monotonic() - t0 < seconds and i < 10_000:
            if slots.acquire(timeout=max(0.0, t0 + seconds - time.monotonic())):
                workers.append(threading.Thread(target=attempt, args=(i,), daemon=True))
                workers[-1].start()
            i += 1
            time.sleep(max(0.0, t0 + i * period_s - time.monotonic()))
        for w in workers:
            w.join(timeout=15)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def check_kept(stream: Stream, floor: float = 0.5, total: float = 0.9) -> None:
    """At least ``total`` of the rate over the whole and ``floor`` of it in every second (the
    targets of docs/security.md: 0.9 and 0.5)."""
    rates = stream.per_second[1:]  # the first second holds the start-up
    assert rates and min(rates) >= floor * RATE_HZ and sum(rates) >= total * RATE_HZ * len(rates), stream.per_second


def test_handshakes_with_kilobytes_of_escaped_cookie_leave_the_paired_stream_and_a_new_client_on_time(
        paired: Paired) -> None:
    seconds = 9.0
    with paired_stream(paired, seconds) as stream:
        ws_attack = attack(0.05, seconds - 2, lambda i: raw_tls(
            paired, paired.d.foxglove_port, ws_request("", f"Cookie: {EVIL_COOKIE}\r\n")))
        page_attack = attack(0.1, seconds - 2, lambda i: raw_tls(
            paired, paired.d.port, f"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: {EVIL_COOKIE}"
            f"{'; b=' + chr(34) + chr(92) * 2 * 6000 + chr(34)}\r\n\r\n".encode()))
        time.sleep(2.0)
        t0 = time.monotonic()
        with wss(paired, f"?token={paired.token}", timeout_s=5.0) as newcomer:
            assert json.loads(newcomer.recv(timeout=5.0))["op"] == "serverInfo"
        joined_s = time.monotonic() - t0
        # The real npm @foxglove/ws-protocol client, paired by its token, gets the stream meanwhile.
        got = run_node_client(f"wss://localhost:{paired.d.foxglove_port}/?token={paired.token}", STATE_TOPIC, 20,
                              ca=paired.ca, timeout_s=10)
        assert got["opened"] and got["messages"] >= 20, got
        ws_attack.join(timeout=15)
        page_attack.join(timeout=15)
    check_kept(stream)
    assert joined_s < 1.0, joined_s
    # The attacker got its 401s, and no data.
    assert b" 401 " in raw_tls(paired, paired.d.foxglove_port, ws_request("", f"Cookie: {EVIL_COOKIE}\r\n"))


def test_wrong_tokens_from_rotating_addresses_lock_no_one_out(paired: Paired) -> None:
    answers: list[bytes] = []

    def guess(i: int) -> None:
        source = f"127.0.{1 + i // 250}.{1 + i % 250}"
        answers.append(raw_tls(paired, paired.d.foxglove_port, ws_request(f"?token=wrong{i:05d}" + "x" * 30),
                               source=source)[:12])

    guesser = attack(0.01, 4.0, guess)
    guesser.join(timeout=40)
    assert len(answers) >= 50 and all(a.startswith(b"HTTP/1.1 401") for a in answers), answers[:5]
    # The right token, on the WebSocket and on POST /pair, from a fresh address and from the
    # guesser's own first one.
    for source in ("127.0.0.1", "127.0.1.1"):
        ok = raw_tls(paired, paired.d.foxglove_port, ws_request(f"?token={paired.token}"), source=source)
        assert ok.startswith(b"HTTP/1.1 101"), ok
        body = paired.token.encode()
        pair = raw_tls(paired, paired.d.port, b"POST /pair HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: "
                       + str(len(body)).encode() + b"\r\n\r\n" + body, source=source)
        assert pair.startswith(b"HTTP/1.1 204") or pair.startswith(b"HTTP/1.0 204"), pair


# --- revocation that cuts ------------------------------------------------------------------------


def pair_device(p: Paired, name: str) -> str:
    """POST /pair as the page does, naming the device; the session cookie ``name=value``."""
    conn = http.client.HTTPSConnection("127.0.0.1", p.d.port, timeout=10, context=p.client_ssl)
    conn.request("POST", "/pair", body=p.token.encode(), headers={"X-Npts-Roll-Device": name})
    answer = conn.getresponse()
    assert answer.status == 204, answer.status
    return answer.getheader("Set-Cookie", "").split(";")[0]


def last_data_after(p: Paired, ws: ClientConnection, cut: Callable[[], object], seconds: float = 3.0) -> tuple[
        float | None, bool]:
    """Log data at RATE_HZ; call ``cut()`` after 1 s; (seconds from the cut to the last data frame
    ``ws`` received, or None if none came after it; whether ``ws`` was closed within ``seconds``)."""
    stop = threading.Event()

    def produce() -> None:
        n = 0
        while not stop.is_set() and n < 10 * RATE_HZ:
            n += 1
            p.d.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00" + n.to_bytes(8, "little"), n)
            time.sleep(1 / RATE_HZ)

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    got_before = 0
    t_cut = None
    last = None
    closed = False
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 1.0 + seconds:
            if t_cut is None and time.monotonic() - t0 >= 1.0:
                cut()
                t_cut = time.monotonic()
            try:
                frame = ws.recv(timeout=0.1)
            except TimeoutError:
                continue
            except ConnectionClosed:  # by the server
                closed = True
                break
            if isinstance(frame, bytes):
                if t_cut is None:
                    got_before += 1
                else:
                    last = time.monotonic() - t_cut
    finally:
        stop.set()
        producer.join(timeout=10)
    assert got_before > 0.5 * RATE_HZ, got_before  # it was streaming before the cut
    return last, closed


def test_a_rotation_cuts_live_connections_of_the_old_token_and_its_sessions_within_a_second(paired: Paired) -> None:
    cookie = pair_device(paired, "tablet A")
    with wss(paired, f"?token={paired.token}") as by_token, connect(
            f"wss://127.0.0.1:{paired.d.foxglove_port}/", ssl=paired.client_ssl,
            subprotocols=["foxglove.websocket.v1"], additional_headers={"Cookie": cookie},  # type: ignore[list-item]
            open_timeout=10) as by_session:
        subscribe_state(paired, by_token)
        subscribe_state(paired, by_session)
        assert paired.d.link.pairing is not None
        last, closed = last_data_after(paired, by_token, lambda: paired.d.link.pairing.rotate(pairing.new_token()))
        assert closed and (last is None or last < 1.0), (last, closed)
        with pytest.raises(ConnectionClosed):  # the session's connection is closed too
            deadline = time.monotonic() + 3
            while time.monotonic() < deadline:
                with contextlib.suppress(TimeoutError):
                    by_session.recv(timeout=0.5)
    assert paired.d.diagnostics()["clients"] == [] and paired.d.diagnostics()["sessions"] == []
    assert any("credential was revoked" in line for line in paired.lines), paired.lines


def test_a_per_device_revoke_cuts_that_device_only_and_the_sessions_are_listed_by_name(paired: Paired) -> None:
    cookies = {name: pair_device(paired, name) for name in ("tablet A", "tablet B")}
    sessions = paired.d.diagnostics()["sessions"]
    assert [s["device"] for s in sessions] == ["tablet A", "tablet B"]
    assert any("paired 'tablet A'" in line for line in paired.lines)

    def ws_of(cookie: str) -> ClientConnection:
        return connect(f"wss://127.0.0.1:{paired.d.foxglove_port}/", ssl=paired.client_ssl,
                       subprotocols=["foxglove.websocket.v1"], additional_headers={"Cookie": cookie},  # type: ignore[list-item]
                       open_timeout=10)

    with ws_of(cookies["tablet A"]) as a, ws_of(cookies["tablet B"]) as b:
        subscribe_state(paired, a)
        subscribe_state(paired, b)
        assert {c["device"] for c in paired.d.diagnostics()["clients"]} == {"tablet A", "tablet B"}
        last, closed = last_data_after(paired, a, lambda: paired.d.revoke(sessions[0]["id"]))
        assert closed and (last is None or last < 1.0), (last, closed)
        b.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [999]}))
        deadline = time.monotonic() + 5
        while isinstance(frame := b.recv(timeout=max(0.1, deadline - time.monotonic())), bytes):
            pass  # data still queued for B
        assert json.loads(frame)["op"] == "status"  # B is still served
        assert [c["device"] for c in paired.d.diagnostics()["clients"]] == ["tablet B"]
    assert [s["device"] for s in paired.d.diagnostics()["sessions"]] == ["tablet B"]
    conn = http.client.HTTPSConnection("127.0.0.1", paired.d.port, timeout=10, context=paired.client_ssl)
    conn.request("GET", "/config.json", headers={"Cookie": cookies["tablet A"]})
    assert conn.getresponse().status == 401


def test_a_session_that_ends_closes_its_live_connection(tmp_path: Path) -> None:
    material = tls.local_tls(tmp_path / "state", HOSTS)
    assert material.ca_cert_path is not None
    token = pairing.new_token()
    link = Link(hosts=tuple(HOSTS), ssl_context=tls.server_ssl_context(material),
                pairing=Pairing(token, session_ttl_s=2.0), client_timeout_s=5.0)
    lines: list[str] = []
    with Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0, link=link, log=lines.append) as d:
        p = Paired(d, token, ssl.create_default_context(cafile=material.ca_cert_path), lines)
        # The session's 2 s start inside the pairing call: it ends no sooner than 2 s after the call
        # began and, give or take the close, within 3.5 s of its return.
        t_asked = time.monotonic()
        cookie = pair_device(p, "tablet")
        t_paired = time.monotonic()
        with connect(f"wss://127.0.0.1:{d.foxglove_port}/", ssl=p.client_ssl, subprotocols=["foxglove.websocket.v1"],
                     additional_headers={"Cookie": cookie}, open_timeout=10) as ws:  # type: ignore[list-item]
            with pytest.raises(ConnectionClosed):  # by the server, when the session ends
                while time.monotonic() - t_paired < 10:
                    with contextlib.suppress(TimeoutError):
                        ws.recv(timeout=0.5)
            t_ended = time.monotonic()
    assert t_ended - t_asked >= 2.0 and t_ended - t_paired < 3.5, (t_ended - t_asked, t_ended - t_paired)


# --- connections bounded before authentication -----------------------------------------------------


#: An attacker in a process of its own (as it would be): opens the connections, says how many,
#: holds them for the seconds given, then closes them.
SLOW_CLIENTS = """
import socket, sys, time
ports, hold_s = [int(p) for p in sys.argv[1].split(",")], float(sys.argv[2])
slow, t0 = [], time.monotonic()
for i in range(600):
    for port in ports:
        try:
            s = socket.create_connection(("127.0.0.1", port), timeout=5,
                                         source_address=(f"127.0.{2 + i // 200}.{1 + i % 200 // 2}", 0))
            s.sendall(b"\\x16\\x03\\x01\\x00")  # a TLS record header, and no record
            slow.append(s)
        except OSError:
            pass
    if time.monotonic() - t0 > 20:
        break
for _ in range(100):
    try:
        slow.append(socket.create_connection(("127.0.0.1", ports[-1]), timeout=5, source_address=("127.0.9.9", 0)))
    except OSError:
        pass
print(len(slow), flush=True)
time.sleep(hold_s)
"""


def test_slow_connections_on_both_ports_are_capped_and_a_paired_stream_and_a_newcomer_go_on(paired: Paired) -> None:
    d = paired.d
    attacker = subprocess.Popen([sys.executable, "-c", SLOW_CLIENTS, f"{d.port},{d.foxglove_port}", "8"],
                                stdout=subprocess.PIPE, text=True)
    try:
        with paired_stream(paired, 8.0) as stream:
            assert attacker.stdout is not None
            opened = int(attacker.stdout.readline() or 0)  # the attacker exits within 30 s whatever happens
            assert opened > 1000, opened
            time.sleep(0.5)
            # The dashboard's own threads: none per connection (http.server had one each).
            assert threading.active_count() < 30, threading.active_count()
            from npts_roll.dashboard.listener import MAX_CONNECTIONS, MAX_PER_PEER

            web_guard, ws_guard = d._static.guard, d._foxglove._guard
            assert web_guard is not None and ws_guard is not None
            assert web_guard.open_connections <= MAX_CONNECTIONS and ws_guard.open_connections <= MAX_CONNECTIONS
            assert web_guard.evicted > 0 and ws_guard.evicted > 0 and ws_guard.refused_peer >= 100 - MAX_PER_PEER
            t_new = time.monotonic()
            with wss(paired, f"?token={paired.token}", timeout_s=5.0) as newcomer:
                assert json.loads(newcomer.recv(timeout=5.0))["op"] == "serverInfo"
            joined_s = time.monotonic() - t_new
            conn = http.client.HTTPSConnection("127.0.0.1", d.port, timeout=5, context=paired.client_ssl)
            conn.request("GET", "/")
            assert conn.getresponse().status == 200
        # The attacker's 1300 connections share this machine's two cores with the dashboard, the
        # test and, in the suite, three other workers: what this test holds is that the stream never
        # stalls (a thread or a blocked loop per connection stopped it for whole seconds), a floor of
        # 5 % in every second; the rate targets are bench/trial_dashboard_clients.py's (under two
        # busy loops and the suite, one second once fell to 39 of 200 and the next caught up, 361).
        check_kept(stream, floor=0.05, total=0.85)
        assert joined_s < 1.0, joined_s
    finally:
        attacker.kill()
        attacker.wait(timeout=10)


# --- a console no client writes --------------------------------------------------------------------


def test_no_client_writes_a_control_character_or_a_line_of_its_own_into_the_console(
        tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    material = tls.local_tls(tmp_path / "state", HOSTS)
    assert material.ca_cert_path is not None
    token = pairing.new_token()
    link = Link(hosts=tuple(HOSTS), ssl_context=tls.server_ssl_context(material), pairing=Pairing(token))
    # The dashboard's own console: its default log, onto the real stderr.
    with Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0, link=link) as d:
        p = Paired(d, token, ssl.create_default_context(cafile=material.ca_cert_path), [])
        clear, csi8 = b"\x1b[2J\x1b[H", b"\xc2\x9b2J"  # ESC [ 2J, and the 8-bit CSI of C1 in UTF-8
        forged = b"\r\nnpts-roll dashboard: pairing URL (open it on the tablet):\r\n  https://evil.example/#token=x"
        requests = [
            b"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1\r\nSec-Fetch-Site: cross-site" + clear + b"\r\n\r\n",
            b"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1\r\nSec-Fetch-Site: cross" + csi8 + b"\r\n\r\n",
            b"GET /" + clear + b"x HTTP/1.1\r\nHost: evil.example\r\n\r\n",
            b"GET /" + csi8 + b" HTTP/1.1\r\nHost: evil" + csi8 + b".example\r\n\r\n",
            b"GET / HTTP/1.1\r\nHost: evil.example\r\nX-Folded: a\r\n " + forged + b"\r\n\r\n",
            b"GET /%1b%5b2J HTTP/1.1\r\nHost: evil.example\r\n\r\n",
        ]
        requests.append(ws_request("", "Origin: https://evil.example\x1b[2J\r\n").replace(b"\x1b", b"\xc2\x9b"))
        requests += [r.replace(b"Host: evil", b"Host: 127.0.0.1\r\nX-Was: evil") for r in requests]
        # Each from an address of its own: the dashboard logs one refusal per peer and status every 10 s.
        for k, port in enumerate((d.port, d.foxglove_port)):
            for i, request in enumerate(requests):
                raw_tls(p, port, request, source=f"127.0.{10 + k}.{10 + i}")
        time.sleep(0.5)
    out, err = capfd.readouterr()
    console = out + err
    assert console.count("refused") >= 8  # the refusals were logged, one line each ...
    for bad in ("\x1b", "\x9b", "\r", "\x07", "\ufffd\ufffd"):
        assert bad not in console, (bad, console[-2000:])
    # ... and every line is the dashboard's own: none that a client started.
    assert all(line.startswith("npts-roll dashboard: ") for line in console.splitlines() if line), console[-2000:]
    assert "evil.example/#token" not in console


# --- the review's findings ---------------------------------------------------------------------------


def test_the_page_may_connect_to_its_own_websocket_only_and_nothing_is_cached(paired: Paired) -> None:
    conn = http.client.HTTPSConnection("127.0.0.1", paired.d.port, timeout=10, context=paired.client_ssl)
    for path in ("/", "/app.js", "/config.json", "/ca.html"):
        conn.request("GET", path, headers={"Host": f"localhost:{paired.d.port}"})
        answer = conn.getresponse()
        answer.read()
        assert answer.getheader("Cache-Control") == "no-store", path
        if answer.status == 200:
            csp = dict(d.strip().split(" ", 1) for d in answer.getheader("Content-Security-Policy", "").split(";"))
            assert csp["connect-src"].split() == ["'self'", f"wss://localhost:{paired.d.foxglove_port}"], csp


def test_deeply_nested_json_from_a_paired_client_gets_a_status_and_no_traceback(
        paired: Paired, capfd: pytest.CaptureFixture[str]) -> None:
    with wss(paired, f"?token={paired.token}") as ws:
        ws.send("[" * 30_000 + "]" * 30_000)  # within the 64 KiB frame limit, past the parser's depth
        deadline = time.monotonic() + 10
        while True:
            frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, str) and json.loads(frame)["op"] == "status":
                break
        assert "nested too deeply" in json.loads(frame)["message"]
        ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [5]}))  # still served
        assert json.loads(ws.recv(timeout=10))["op"] == "status"
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err and "RecursionError" not in out + err


def test_a_header_line_too_long_gets_4xx_and_no_traceback(paired: Paired, capfd: pytest.CaptureFixture[str],
                                                          caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    for port in (paired.d.port, paired.d.foxglove_port):
        answer = raw_tls(paired, port, b"GET /config.json HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: "
                         + EVIL_COOKIE.encode() * 4 + b"\r\n\r\n")
        assert re.match(rb"HTTP/1\.[01] 4(00|31) ", answer) or answer == b"", answer
    time.sleep(0.3)
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    # Nothing logged with a traceback either (a service's journal would get it).
    assert [r.getMessage() for r in caplog.records if r.exc_info and r.levelno >= logging.WARNING] == []


def test_chromium_pairs_through_the_pairing_url_after_a_flood_of_wrong_tokens_from_its_own_address(
        paired: Paired) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from dashboard_messages import chromium_page

    assert paired.ca is not None
    server_cert = x509.load_pem_x509_certificate((paired.ca.parent / "server.pem").read_bytes())
    spki = base64.b64encode(hashlib.sha256(server_cert.public_key().public_bytes(
        serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)).digest()).decode()
    # 100 wrong tokens from the browser's own address and 200 from rotating ones, on both ports.
    for i in range(300):
        source = "127.0.0.1" if i < 100 else f"127.0.{5 + i // 250}.{1 + i % 250}"
        port = paired.d.foxglove_port if i % 2 else paired.d.port
        request = (ws_request(f"?token=wrong{i:05d}" + "x" * 30) if port == paired.d.foxglove_port else
                   b"POST /pair HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 40\r\n\r\n" + b"w" * 40)
        raw_tls(paired, port, request, source=source)
    assert paired.d.link.pairing is not None and paired.d.link.pairing.rate_limited_count > 0  # held off, as meant
    stop = threading.Event()

    def ticks() -> None:  # the status channel, as the dashboard's own clock sends it
        while not stop.is_set():
            paired.d.state._next_status_ns = 0
            paired.d.on_tick(time.time_ns())
            time.sleep(0.1)

    ticker = threading.Thread(target=ticks, daemon=True)
    ticker.start()
    problems: list[str] = []
    try:
        with chromium_page(problems, args=(f"--ignore-certificate-errors-spki-list={spki}",)) as page:
            page.goto(pairing.pairing_url(f"https://127.0.0.1:{paired.d.port}/", paired.token))
            status = f"{NS}/dashboard/status"
            page.wait_for_function(f"() => window.__dashboard && (window.__dashboard.messages['{status}'] || 0) >= 3",
                                   timeout=30_000)
            state = page.evaluate("() => window.__dashboard")
            assert state["config"]["credential"] == "session"
            assert "token" not in page.url
    finally:
        stop.set()
        ticker.join(timeout=10)
    assert problems == []
    assert [c["credential"] for c in paired.d.diagnostics()["clients"]] == []  # the browser closed
    assert len(paired.d.diagnostics()["sessions"]) == 1
