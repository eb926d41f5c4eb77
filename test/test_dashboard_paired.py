"""The dashboard in network mode: TLS by its local CA and pairing, as a tablet and a script meet it.

Network mode is forced on a loopback address (``--require-pairing``, or a :class:`Link` with a
pairing and a TLS context): every packet stays on 127.0.0.1. Real parts: the local CA and server
certificate made into ``tmp_path`` (:mod:`npts_roll.dashboard.tls`), real TLS handshakes
(``ssl``), the npm ``@foxglove/ws-protocol`` client through ``node``, and the ``npts-roll
dashboard`` command itself.
"""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import re
import signal
import socket
import ssl
import struct
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from dashboard_messages import run_node_client
from ros_harness import NodeProcess
from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from npts_roll.dashboard import pairing, tls
from npts_roll.dashboard.pairing import Pairing
from npts_roll.dashboard.server import Dashboard, Link
from npts_roll.io import topics

NS = "/amb_9"
STATE_TOPIC = f"{NS}/npts/state"
STATUS_TOPIC = f"{NS}/dashboard/status"
HOSTS = ["127.0.0.1", "localhost"]


@dataclass
class Paired:
    d: Dashboard
    token: str
    ca: Path
    client_ssl: ssl.SSLContext


@pytest.fixture
def paired(tmp_path: Path) -> Iterator[Paired]:
    material = tls.local_tls(tmp_path / "state", HOSTS)
    assert material.ca_cert_path is not None
    token = pairing.new_token()
    link = Link(hosts=tuple(HOSTS), ssl_context=tls.server_ssl_context(material), pairing=Pairing(token),
                ca_pem=material.ca_cert_path.read_bytes(), ca_fingerprint_sha256=material.ca_fingerprint_sha256,
                client_timeout_s=5.0)
    d = Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0, link=link)
    d.start()
    try:
        yield Paired(d, token, material.ca_cert_path, ssl.create_default_context(cafile=material.ca_cert_path))
    finally:
        d.stop()


def https(p: Paired, method: str, path: str, body: bytes | None = None,
          headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
    conn = http.client.HTTPSConnection("127.0.0.1", p.d.port, timeout=10, context=p.client_ssl)
    conn.request(method, path, body=body, headers=headers or {})
    return conn.getresponse()


def wss(p: Paired, query: str = "", **kw: Any) -> ClientConnection:
    return connect(f"wss://127.0.0.1:{p.d.foxglove_port}/{query}", ssl=p.client_ssl,
                   subprotocols=["foxglove.websocket.v1"], open_timeout=30, **kw)  # type: ignore[list-item]


def first_data(p: Paired, ws: ClientConnection) -> bytes:
    """Subscribe to the node's state topic, log one message, return the payload received."""
    deadline = time.monotonic() + 20
    while True:
        frame = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(frame, str) and json.loads(frame)["op"] == "advertise":
            channel = next(c["id"] for c in json.loads(frame)["channels"] if c["topic"] == STATE_TOPIC)
            break
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 3, "channelId": channel}]}))
    while STATE_TOPIC not in p.d.wanted_topics():
        time.sleep(0.05)
    p.d.on_message(STATE_TOPIC, topics.JOINT_STATE_TYPE, b"\x00\x01\x00\x00paired", 9)
    while True:
        frame = ws.recv(timeout=10)
        if isinstance(frame, bytes):
            assert struct.unpack_from("<BI", frame) == (1, 3)
            return frame[13:]


def test_the_token_opens_the_websocket_over_tls_as_a_query_or_a_bearer_header(paired: Paired) -> None:
    with wss(paired, f"?token={paired.token}") as ws:
        assert first_data(paired, ws) == b"\x00\x01\x00\x00paired"
        who = paired.d.diagnostics()
        assert who["link"]["encrypted"] is True and who["link"]["paired"] is True
        assert [c["credential"] for c in who["clients"]] == ["token"]
    with wss(paired, additional_headers={"Authorization": f"Bearer {paired.token}"}) as ws:
        assert first_data(paired, ws) == b"\x00\x01\x00\x00paired"


def test_without_the_token_with_a_wrong_one_or_without_tls_nothing_is_sent(paired: Paired) -> None:
    for query in ("", "?token=", "?token=" + "A" * 43, f"?token={paired.token[:-1]}"):
        with pytest.raises(InvalidStatus) as refused:
            wss(paired, query)
        assert refused.value.response.status_code == 401, query
        assert b"serverInfo" not in (refused.value.response.body or b"")
    # Plain ws:// and http:// on the TLS ports: a handshake that is not TLS gets no byte of data.
    for port in (paired.d.foxglove_port, paired.d.port):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
            sock.sendall(f"GET /?token={paired.token} HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                         "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                         "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n".encode())
            sock.settimeout(5)
            answer = b""
            with contextlib.suppress(TimeoutError, ConnectionResetError):
                while chunk := sock.recv(65536):
                    answer += chunk
        assert b"serverInfo" not in answer and b"HTTP/1.1 101" not in answer and b"advertise" not in answer
    # A TLS client that does not trust the dashboard's CA does not complete the handshake.
    with pytest.raises(ssl.SSLCertVerificationError):
        connect(f"wss://127.0.0.1:{paired.d.foxglove_port}/?token={paired.token}", ssl=ssl.create_default_context(),
                subprotocols=["foxglove.websocket.v1"], open_timeout=30)  # type: ignore[list-item]
    assert paired.d.diagnostics()["clients"] == []


def test_a_hundred_wrong_tokens_are_held_off_and_the_right_one_still_opens(paired: Paired) -> None:
    statuses = []
    for i in range(100):
        with pytest.raises(InvalidStatus) as refused:
            wss(paired, f"?token=wrong{i:04d}" + "x" * 30)
        statuses.append(refused.value.response.status_code)
    assert statuses[:10] == [401] * 10  # Pairing's default: 10 wrong tokens a minute per peer
    assert set(statuses[10:]) == {429}
    # The right token from the same address opens: no stranger sharing it locks a tablet out.
    with wss(paired, f"?token={paired.token}") as ws:
        assert first_data(paired, ws) == b"\x00\x01\x00\x00paired"
    assert paired.d.link.pairing is not None and paired.d.link.pairing.rate_limited_count == 90


def test_the_page_trades_the_token_for_a_strict_session_cookie_that_opens_config_and_the_websocket(
        paired: Paired) -> None:
    assert https(paired, "GET", "/config.json").status == 401
    assert https(paired, "GET", "/diagnostics").status == 401
    assert https(paired, "GET", "/").status == 200  # the page itself holds no data: it asks to pair
    assert https(paired, "POST", "/pair", b"not-the-token-" + b"x" * 30).status == 401
    answer = https(paired, "POST", "/pair", paired.token.encode())
    assert answer.status == 204
    cookie = answer.getheader("Set-Cookie", "")
    attrs = {a.strip().split("=")[0].lower() for a in cookie.split(";")}
    assert {"httponly", "secure", "samesite", "path", "max-age"} <= attrs and "SameSite=Strict" in cookie
    session = cookie.split(";")[0]
    config = https(paired, "GET", "/config.json", headers={"Cookie": session})
    assert config.status == 200
    body = json.loads(config.read())
    assert (body["tls"], body["paired"], body["insecure"], body["credential"]) == (True, True, False, "session")
    with wss(paired, additional_headers={"Cookie": session}) as ws:
        assert first_data(paired, ws) == b"\x00\x01\x00\x00paired"
        assert [c["credential"] for c in paired.d.diagnostics()["clients"]] == ["session"]
    # A rotation revokes it.
    assert paired.d.link.pairing is not None
    paired.d.link.pairing.rotate(pairing.new_token())
    assert https(paired, "GET", "/config.json", headers={"Cookie": session}).status == 401
    with pytest.raises(InvalidStatus):
        wss(paired, additional_headers={"Cookie": session})


def test_the_ca_is_offered_for_a_tablet_which_checks_the_installed_certificate_against_the_console(
        paired: Paired) -> None:
    pem = https(paired, "GET", "/ca.pem").read()
    assert pem == paired.ca.read_bytes() and b"PRIVATE" not in pem
    page = https(paired, "GET", "/ca.html").read().decode()
    fingerprint = paired.d.link.ca_fingerprint_sha256
    assert fingerprint and 'href="ca.pem"' in page
    # Not the fingerprint itself: a page that came over the connection being checked proves
    # nothing; the user compares the installed certificate with the dashboard's console.
    assert fingerprint not in page and fingerprint.replace(":", "") not in page
    assert "installed" in page and "console" in page


def test_the_npm_foxglove_client_gets_data_with_the_token_and_the_ca_and_nothing_without(paired: Paired) -> None:
    d = paired.d
    url = f"wss://localhost:{d.foxglove_port}/"
    import threading

    stop = threading.Event()

    def ticks() -> None:  # the status channel, as the dashboard's own clock sends it
        while not stop.is_set():
            d.state._next_status_ns = 0
            d.on_tick(time.time_ns())
            time.sleep(0.1)

    ticker = threading.Thread(target=ticks, daemon=True)
    ticker.start()
    try:
        got = run_node_client(url + f"?token={paired.token}", STATUS_TOPIC, 3, ca=paired.ca)
        assert got["opened"] and got["subprotocol"] == "foxglove.websocket.v1", got
        assert got["serverInfo"]["capabilities"] == [] and got["channels"] == len(d._raw) + len(d._json)
        assert got["messages"] >= 3 and json.loads(got["payloads"][0])["level_name"], got
        bearer = run_node_client(url, STATUS_TOPIC, 1, ca=paired.ca, bearer=paired.token)
        assert bearer["messages"] >= 1, bearer
        for token in (None, "B" * 43):
            refused = run_node_client(url + (f"?token={token}" if token else ""), STATUS_TOPIC, 1, ca=paired.ca,
                                      timeout_s=5)
            assert refused["httpStatus"] == 401 and refused["messages"] == 0 and not refused["opened"], refused
        untrusted = run_node_client(url + f"?token={paired.token}", STATUS_TOPIC, 1, timeout_s=5)
        assert untrusted["messages"] == 0 and not untrusted["opened"] and untrusted["error"], untrusted
    finally:
        stop.set()
        ticker.join()


# --- the command ---------------------------------------------------------------------------------


def test_the_command_in_network_mode_logs_no_token_only_its_fingerprint_and_serves_paired_clients(
        tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    cmd = [sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", f"/pair_{os.getpid()}",
           "--port", "0", "--foxglove-port", "0", "--require-pairing", "--state-dir", str(tmp_path / "state"),
           "--token-file", str(token_file), "--nice", "0"]
    proc = NodeProcess(cmd)  # its output is a pipe, as a service's journal
    try:
        proc.wait_for("a client without a browser presents the token")
        token = token_file.read_text().strip()
        assert token_file.stat().st_mode & 0o077 == 0
        assert token not in proc.output and "#token=" not in proc.output, proc.output
        assert f"pairing token {pairing.token_fingerprint(token)} (its fingerprint)" in proc.output
        assert "\u2580" not in proc.output and "\u2584" not in proc.output  # no QR code of it either
        ready = re.search(r"Foxglove wss://127\.0\.0\.1:(\d+)", proc.output)
        assert ready is not None
        material = tls.local_tls(tmp_path / "state", HOSTS)  # reused, not made anew
        assert f"fingerprint {material.ca_fingerprint_sha256}" in proc.output
        assert material.ca_cert_path is not None
        got = run_node_client(f"wss://127.0.0.1:{ready[1]}/?token={token}", f"/pair_{os.getpid()}/dashboard/status",
                              1, ca=material.ca_cert_path, timeout_s=20)
        assert got["messages"] >= 1, got
        nothing = run_node_client(f"wss://127.0.0.1:{ready[1]}/", f"/pair_{os.getpid()}/dashboard/status", 1,
                                  ca=material.ca_cert_path, timeout_s=5)
        assert nothing["messages"] == 0 and nothing["httpStatus"] == 401
        # SIGHUP: a new token, written to the token file; named by its fingerprint; the old one is refused.
        proc.proc.send_signal(signal.SIGHUP)
        proc.wait_for("SIGHUP: a new pairing token")
        deadline = time.monotonic() + 20
        while token_file.read_text().strip() == token and time.monotonic() < deadline:
            time.sleep(0.1)
        new = token_file.read_text().strip()
        proc.wait_for(pairing.token_fingerprint(new))
        assert new != token and new not in proc.output
        old = run_node_client(f"wss://127.0.0.1:{ready[1]}/?token={token}", f"/pair_{os.getpid()}/dashboard/status", 1,
                              ca=material.ca_cert_path, timeout_s=5)
        assert old["messages"] == 0 and old["httpStatus"] == 401
    finally:
        assert proc.stop(signal.SIGTERM) == 143, proc.output
    assert "Traceback" not in proc.output
    # --rotate-token at start: another token in the file; --show-token prints its URL and QR code.
    before = token_file.read_text()
    again = NodeProcess([*cmd, "--rotate-token", "--show-token"])
    try:
        again.wait_for("a client without a browser presents the token")
        assert token_file.read_text() != before and token_file.stat().st_mode & 0o077 == 0
        url = re.search(r"https://127\.0\.0\.1:(\d+)/#token=(\S+)", again.output)
        assert url is not None and url[2] == token_file.read_text().strip(), again.output
        assert "\u2580" in again.output or "\u2584" in again.output  # the QR code's half blocks
    finally:
        assert again.stop(signal.SIGTERM) == 143, again.output


def test_a_sites_own_certificate_serves_tls_and_its_names_pass_the_host_check(tmp_path: Path) -> None:
    # A site's pair: here a certificate for site.example and 127.0.0.1 issued by a CA of the test's.
    site = tls.local_tls(tmp_path / "site-pki", ["site.example", "127.0.0.1"])
    assert site.ca_cert_path is not None
    cmd = [sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", f"/site_{os.getpid()}",
           "--port", "0", "--foxglove-port", "0", "--require-pairing", "--tls-cert", str(site.cert_path),
           "--tls-key", str(site.key_path), "--state-dir", str(tmp_path / "state"), "--nice", "0"]
    proc = NodeProcess(cmd)
    try:
        proc.wait_for("a client without a browser presents the token")
        page = re.search(r"page https://127\.0\.0\.1:(\d+)/", proc.output)
        assert page is not None and "TLS by the local CA" not in proc.output
        assert not (tmp_path / "state" / "ca.pem").exists()  # no local CA made: the site's serves
        context = ssl.create_default_context(cafile=site.ca_cert_path)

        def status(host: str) -> int:
            conn = http.client.HTTPSConnection("127.0.0.1", int(page[1]), timeout=10, context=context)
            conn.request("GET", "/config.json", headers={"Host": f"{host}:{page[1]}"})
            return conn.getresponse().status

        assert status("site.example") == 401  # let past the Host check, then asked to pair
        assert status("other.example") == 403
    finally:
        assert proc.stop(signal.SIGTERM) == 143, proc.output


def test_a_paired_cookie_opens_the_dashboard_again_after_a_restart_until_a_rotation(tmp_path: Path) -> None:
    token_file, state = tmp_path / "token", tmp_path / "state"
    cmd = [sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", f"/restart_{os.getpid()}",
           "--port", "0", "--foxglove-port", "0", "--require-pairing", "--state-dir", str(state),
           "--token-file", str(token_file), "--nice", "0"]

    def started() -> tuple[NodeProcess, int, int]:
        proc = NodeProcess(cmd)
        proc.wait_for("a client without a browser presents the token")
        ports = re.search(r"page https://127\.0\.0\.1:(\d+)/ ; Foxglove wss://127\.0\.0\.1:(\d+)", proc.output)
        assert ports is not None, proc.output
        return proc, int(ports[1]), int(ports[2])

    def request(port: int, method: str, path: str, body: bytes | None = None,
                headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
        conn = http.client.HTTPSConnection("127.0.0.1", port, timeout=10, context=context)
        conn.request(method, path, body=body, headers=headers or {})
        return conn.getresponse()

    proc, page, _ = started()
    context = ssl.create_default_context(cafile=state / "ca.pem")  # the CA the dashboard made
    try:
        answer = request(page, "POST", "/pair", token_file.read_text().strip().encode(),
                         {"X-Npts-Roll-Device": "tablet 3"})
        assert answer.status == 204
        cookie = answer.getheader("Set-Cookie", "").split(";")[0]
        assert request(page, "GET", "/config.json", headers={"Cookie": cookie}).status == 200
    finally:
        assert proc.stop(signal.SIGTERM) == 143, proc.output
    saved = (state / "sessions.json").read_text()
    assert "tablet 3" in saved and cookie.split("=", 1)[1] not in saved  # the store holds no credential
    assert (state / "session-key").stat().st_mode & 0o077 == 0
    proc, page, foxglove = started()
    try:
        # The restarted dashboard knows the device: its cookie opens the page's data and the WebSocket.
        config = request(page, "GET", "/config.json", headers={"Cookie": cookie})
        assert config.status == 200 and json.loads(config.read())["credential"] == "session"
        diagnostics = json.loads(request(page, "GET", "/diagnostics", headers={"Cookie": cookie}).read())
        assert [s["device"] for s in diagnostics["sessions"]] == ["tablet 3"]
        with connect(f"wss://127.0.0.1:{foxglove}/", ssl=context, subprotocols=["foxglove.websocket.v1"],  # type: ignore[list-item]
                     additional_headers={"Cookie": cookie}, open_timeout=20) as ws:
            assert json.loads(ws.recv(timeout=10))["op"] == "serverInfo"
        proc.proc.send_signal(signal.SIGUSR1)  # the paired devices, listed on the console
        proc.wait_for("'tablet 3', paired")
        assert diagnostics["sessions"][0]["id"] in proc.output
        # A forged cookie (another signature) is not a session.
        forged = cookie[:-3] + ("AAA" if not cookie.endswith("AAA") else "BBB")
        assert request(page, "GET", "/config.json", headers={"Cookie": forged}).status == 401
        proc.proc.send_signal(signal.SIGHUP)
        proc.wait_for("SIGHUP: a new pairing token")
        deadline = time.monotonic() + 20
        while request(page, "GET", "/config.json", headers={"Cookie": cookie}).status != 401:
            assert time.monotonic() < deadline, "the rotation did not revoke the session"
            time.sleep(0.2)
    finally:
        assert proc.stop(signal.SIGTERM) == 143, proc.output
    assert "tablet 3" not in (state / "sessions.json").read_text()
