"""The dashboard's web server and what its page shows, without ROS.

A real HTTP server on a free port and real requests (``http.client``, and raw sockets for the
requests a browser would never send). The view's conventions are checked against values written
here by hand: ISO 2631-1 Annex C.2.3's comfort table, the envelope decimation of a known signal,
units from the metric names.
"""

from __future__ import annotations

import http.client
import json
import math
import re
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from npts_roll.core.errors import ParameterError
from npts_roll.dashboard.views import Envelope, Thresholds, comfort_reaction, unit_of
from npts_roll.dashboard.web import StaticServer

STATIC = Path(__file__).resolve().parents[1] / "npts_roll" / "dashboard" / "static"


@pytest.fixture
def server() -> Iterator[StaticServer]:
    s = StaticServer("127.0.0.1", 0, lambda: {"foxglove_port": 8765, "namespace": "/a"})
    s.start()
    try:
        yield s
    finally:
        s.stop()


def get(server: StaticServer, path: str, method: str = "GET") -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request(method, path)
    return conn.getresponse()


def raw_request(server: StaticServer, request: bytes) -> bytes:
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as sock:
        sock.sendall(request)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def test_the_page_and_its_files_are_served_with_their_types(server: StaticServer) -> None:
    index = get(server, "/")
    assert index.status == 200 and index.getheader("Content-Type") == "text/html; charset=utf-8"
    body = index.read()
    assert body == (STATIC / "index.html").read_bytes()
    # Everything the page loads is local: no CDN, no build step.
    assert b"http://" not in body and b"https://" not in body
    for name, ctype in (("app.js", "text/javascript"), ("style.css", "text/css"), ("uPlot.iife.min.js", "text/javascript"),
                        ("uPlot.min.css", "text/css"), ("uPlot.LICENSE.txt", "text/plain")):
        response = get(server, f"/{name}")
        assert response.status == 200, name
        assert response.getheader("Content-Type", "").startswith(ctype), name
        assert response.read() == (STATIC / name).read_bytes()
    assert b"MIT License" in (STATIC / "uPlot.LICENSE.txt").read_bytes()
    head = get(server, "/app.js", "HEAD")
    assert head.status == 200 and head.read() == b""
    assert int(head.getheader("Content-Length", "0")) == (STATIC / "app.js").stat().st_size


def test_config_tells_the_page_where_the_websocket_is(server: StaticServer) -> None:
    response = get(server, "/config.json?nocache=1")
    assert response.status == 200
    # With the ground the request was let in on: this machine, no credential asked.
    assert json.loads(response.read()) == {"foxglove_port": 8765, "namespace": "/a", "credential": "loopback"}


@pytest.mark.parametrize("path", [b"/../setup.py", b"/../../README.md", b"/%2e%2e/setup.py", b"/static/index.html",
                                  b"/..%2fviews.py", b"//etc/passwd", b"/views.py", b"/__init__.py", b"/index.html/.."])
def test_nothing_outside_the_static_files_is_served(server: StaticServer, path: bytes) -> None:
    answer = raw_request(server, b"GET " + path + b" HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n")
    assert answer.startswith((b"HTTP/1.0 404", b"HTTP/1.1 404")), answer[:80]


def test_malformed_http_is_refused_and_the_server_serves_on(server: StaticServer) -> None:
    for junk in (b"\x00\xff\xfe garbage\r\n\r\n", b"GET\r\n\r\n", b"POST / HTTP/1.1\r\nContent-Length: 5\r\n\r\nhello",
                 b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n\r\n"):
        answer = raw_request(server, junk)
        # An error (a line that is no HTTP/1.x request gets an HTTP/0.9 answer: the error page alone).
        assert answer == b"" or re.search(rb"\b(400|403|404|414|501)\b", answer[:300]), answer[:80]
        assert b" 200 " not in answer[:20]
    assert get(server, "/").status == 200


# --- what the page shows --------------------------------------------------------------------------


@pytest.mark.parametrize(("total_m_s2", "reaction"), [
    # ISO 2631-1:1997 Annex C.2.3: the ranges overlap, and a value in two of them is both.
    (0.1, "not uncomfortable"),
    (0.4, "a little uncomfortable"),
    (0.55, "a little uncomfortable to fairly uncomfortable"),
    (0.7, "fairly uncomfortable"),
    (0.9, "fairly uncomfortable to uncomfortable"),
    (1.3, "uncomfortable to very uncomfortable"),
    (2.2, "very uncomfortable to extremely uncomfortable"),
    (3.0, "extremely uncomfortable"),
])
def test_the_comfort_reaction_follows_the_standards_table(total_m_s2: float, reaction: str) -> None:
    assert comfort_reaction(total_m_s2) == reaction


def test_no_comfort_reaction_without_a_value() -> None:
    assert comfort_reaction(math.nan) is None


def test_the_envelope_keeps_each_blocks_extremes_in_time_order() -> None:
    env = Envelope(block_ns=10)
    # Block 0 (t 0..9): 1, 5, -2 -> min -2 at t 4, max 5 at t 2; block 1: one sample; block 2 open.
    for t, v in [(0, 1.0), (2, 5.0), (4, -2.0), (6, math.nan), (12, 3.0), (25, 9.0)]:
        env.push(t, v)
    t_s, values = env.take()
    assert values == [5.0, -2.0, 3.0]
    assert t_s == [2e-9, 4e-9, 12e-9]
    assert env.take() == ([], [])


@pytest.mark.parametrize(("name", "unit"), [("a_w_rms_m_s2", "m/s^2"), ("vdv_m_s175", "m/s^1.75"),
                                            ("band_limit_hz", "Hz"), ("duration_s", "s"), ("crest_factor", "1")])
def test_units_come_from_the_names(name: str, unit: str) -> None:
    assert unit_of(name) == unit


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf])
def test_a_threshold_must_be_a_positive_number(value: float) -> None:
    with pytest.raises(ParameterError, match="--alert-a-w must be a positive number"):
        Thresholds(a_w_m_s2=value)


def test_a_client_that_sends_nothing_is_dropped_and_holds_no_thread(server: StaticServer) -> None:
    from npts_roll.dashboard.web import IDLE_TIMEOUT_S

    idle = [socket.create_connection(("127.0.0.1", server.port), timeout=60) for _ in range(20)]
    try:
        t0 = time.monotonic()
        assert idle[0].recv(1) == b""  # closed by the server, not by our timeout
        assert time.monotonic() - t0 < 60 and IDLE_TIMEOUT_S < 60
        # Others are still served meanwhile.
        assert get(server, "/").status == 200
    finally:
        for sock in idle:
            sock.close()


# --- the Foxglove layout in the repo -------------------------------------------------------------


def _ros2msg_fields(text: str) -> dict[str, dict[str, str]]:
    """Type name -> {field: type} of a ros2msg text with its ``MSG:`` sections ("" is the top type)."""
    types: dict[str, dict[str, str]] = {"": {}}
    current = ""
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or line.startswith("==="):
            continue
        if line.startswith("MSG: "):
            current = line[5:].strip()
            types[current] = {}
        elif "=" not in line:  # a field, not a constant
            ftype, fname = line.split()[:2]
            types[current][fname] = ftype.split("[")[0]
    return types


def _resolves(topic_path: str) -> bool:
    """Whether a Foxglove message path names a field the dashboard publishes (root namespace)."""
    from npts_roll.dashboard.views import JSON_CHANNELS, ros2msg_schema, schema_of
    from npts_roll.io import topics

    raw = {topics.join_namespace("", t): msgtype for t, msgtype in topics.TYPES.items()}
    json_topics = {topics.join_namespace("", c): c for c in JSON_CHANNELS}
    topic = max((t for t in [*raw, *json_topics] if topic_path == t or topic_path.startswith(t + ".")), key=len)
    fields = [f.split("[")[0] for f in topic_path[len(topic) + 1:].split(".") if f]
    if topic in json_topics:
        node = schema_of(json_topics[topic])
        for f in fields:
            if f not in node.get("properties", {}):
                return False
            node = node["properties"][f]
        return True
    types = _ros2msg_fields(ros2msg_schema(raw[topic]))
    current = ""
    for f in fields:
        ftype = types[current].get(f)
        if ftype is None:
            return False
        current = next((t for t in types if t and (t == ftype or t.endswith("/" + ftype))), "")
    return True


def test_the_foxglove_layout_plots_fields_the_dashboard_publishes() -> None:
    layout = json.loads((STATIC.parents[2] / "config" / "foxglove_layout.json").read_text())

    def leaves(node: object) -> set[str]:
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])  # type: ignore[index]

    assert leaves(layout["layout"]) == set(layout["configById"])
    paths = []
    for panel_id, config in layout["configById"].items():
        if panel_id.startswith("Plot!"):
            paths += [p["value"] for p in config["paths"]]
            if config["xAxisVal"] == "currentCustom":  # the PSD as an x-y plot of one message
                paths.append(config["xAxisPath"]["value"])
        else:
            paths.append(config["topicPath"])
    assert any(p.endswith(".log10_frequency_hz[:]") for p in paths)
    assert [p for p in paths if not _resolves(p)] == []
    # The check itself can fail: a misspelt field does not resolve.
    assert not _resolves("/patient/accel.accel.linear.w") and not _resolves("/dashboard/metrics.vertical.a_w")
