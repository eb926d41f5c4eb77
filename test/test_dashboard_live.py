"""``npts-roll dashboard`` live: the node, a live replay of the bundled bag, the dashboard, and a
browser and a Foxglove client looking at it.

Three real processes on loopback DDS: ``roll_node`` (reliable IMU QoS, for a lossless replay),
``npts-roll replay bags/arterial_small --topics /floor/imu`` at real time, and ``npts-roll
dashboard``. The browser is Debian's Chromium driven by playwright (playwright's own browser
download cannot work here). CI installs chromium (``.ci/run``), so a missing
``/usr/bin/chromium`` fails the browser test; ``NPTS_ROLL_SKIP_BROWSER=1`` skips it on a machine
that cannot have one. The screenshot is saved in the test's tmp dir and copied to
``out/dashboard_screenshot.png``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import struct
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from dashboard_messages import chromium_page
from ros_harness import REPO, Harness, NodeProcess, node_command

from npts_roll.io import topics
from npts_roll.io.cdr import decode_message

#: Low enough that the bundled road's patient exposure crosses it: the alert banner must show.
ALERT_A_W_M_S2 = 0.01
READY = re.compile(r"page http://localhost:(\d+)/ ; Foxglove ws://localhost:(\d+)")


@dataclass
class Live:
    namespace: str
    dashboard: NodeProcess
    port: int
    foxglove_port: int


def dashboard_command(namespace: str, *extra: str) -> list[str]:
    return [sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--namespace", namespace, "--port", "0",
            "--foxglove-port", "0", *extra]


def ports(proc: NodeProcess) -> tuple[int, int]:
    proc.wait_for("npts-roll dashboard: page")
    match = next(m for line in proc.lines if (m := READY.search(line)))
    return int(match[1]), int(match[2])


@pytest.fixture(scope="module")
def live() -> Iterator[Live]:
    ns = f"/dash_{os.getpid()}"
    procs: list[NodeProcess] = []
    try:
        node = NodeProcess(node_command(ns, "imu_qos_reliability:=reliable", "imu_qos_depth:=1000"))
        procs.append(node)
        dashboard = NodeProcess(dashboard_command(ns, "--alert-a-w", str(ALERT_A_W_M_S2)))
        procs.append(dashboard)
        node.wait_for("ready")
        port, fox_port = ports(dashboard)
        replay = NodeProcess([sys.executable, "-m", "npts_roll.cli.main", "replay", str(REPO / "bags" / "arterial_small"),
                              "--topics", "/floor/imu", "--remap", f"/floor/imu:={ns}/floor/imu", "--no-progress",
                              "--wait-subscribers", "60"])
        procs.append(replay)
        yield Live(ns, dashboard, port, fox_port)
    finally:
        for proc in reversed(procs):
            proc.stop(signal.SIGTERM)


def test_the_page_draws_the_live_node(live: Live, tmp_path: Path) -> None:
    problems: list[str] = []
    with chromium_page(problems, console_errors=True) as page:
        page.goto(f"http://127.0.0.1:{live.port}/", timeout=60_000)
        # Data in both charts (points drawn, after decimation), metrics and a status, 15 s of strip.
        page.wait_for_function(
            """() => { const d = window.__dashboard;
                       return d && d.stripSpan_s >= 15 && d.points.strip > 400 && d.points.psd > 100
                         && d.metrics && d.metrics.vertical
                         && d.metrics.vertical.a_w_rms_m_s2 > 0 && d.status && d.status.level !== null
                         && d.status.alerts.length > 0 && d.trip && d.trip.a8_m_s2 > 0 && d.psdRange
                         && d.metrics.band && d.metrics.band.a_w_rms_m_s2
                         && d.metrics.band.a_w_rms_m_s2[0] > 0; }""",
            timeout=120_000, polling=500)
        time.sleep(2.0)  # a few more redraws, then look
        # The page's state and its text in one evaluate (the page's JS cannot run in between): read
        # apart, a metrics message arriving between the two made them disagree.
        seen: dict[str, Any] = page.evaluate(
            """(sels) => ({state: JSON.parse(JSON.stringify(window.__dashboard)),
                           text: Object.fromEntries(sels.map(s => [s, document.querySelector(s).innerText]))})""",
            ["#m-a_w", "#m-vdv", "#m-mtvv", "#m-crest", "#m-running_rms", "#s-input", "#level", "#m-zone", "#banner",
             "#psd-peaks", "#t-a8", "#t-id", "#vehicle", "#m-a_w-band"])
        state: dict[str, Any] = seen["state"]
        text: dict[str, str] = seen["text"]
        units = page.eval_on_selector_all(".tile .unit", "els => els.map(e => e.textContent)")
        comfort_on = page.eval_on_selector_all("#comfort-scale li.on", "els => els.map(e => e.textContent)")
        canvases = page.eval_on_selector_all("#strip canvas, #psd canvas", "els => els.length")
        shot = tmp_path / "dashboard.png"
        page.screenshot(path=str(shot), full_page=True)
        # A tablet upright: one column, charts resized, nothing wider than the screen.
        page.set_viewport_size({"width": 820, "height": 1180})
        time.sleep(1.0)
        overflow = page.evaluate("() => document.documentElement.scrollWidth - window.innerWidth")
        chart_width = page.evaluate("() => document.querySelector('#psd canvas').getBoundingClientRect().width")
        tablet = tmp_path / "dashboard_tablet.png"
        page.screenshot(path=str(tablet), full_page=True)
    out = REPO / "out" / "dashboard_screenshot.png"
    out.parent.mkdir(exist_ok=True)
    shutil.copyfile(shot, out)
    shutil.copyfile(tablet, out.with_name("dashboard_screenshot_tablet.png"))
    print(f"\ndashboard screenshot: {shot} (copied to {out}; upright tablet: {out.with_name('dashboard_screenshot_tablet.png')})")

    assert problems == [], problems
    assert state["errors"] == [], state["errors"]
    assert state["connected"] is True
    # Decimated for display: at most 2 points per 20 ms block of each body, over at most 20 s.
    assert state["stripSpan_s"] <= 20.0 and state["points"]["strip"] <= 2 * 2 * 50 * 20 + 8
    # Subscribed to every JSON channel of its namespace, and none of the 1 kHz raw topics.
    assert set(state["subscribed"]) == {f"{live.namespace}/{c}" for c in (
        "dashboard/accel", "dashboard/metrics", "dashboard/trip", "dashboard/status",
        *(f"dashboard/psd/{k}" for k in topics.PSD_TOPICS))}
    for sel in ("#m-a_w", "#m-vdv", "#m-mtvv", "#m-crest", "#m-running_rms"):
        assert float(text[sel]) > 0, (sel, text[sel])
    assert float(text["#m-a_w"]) == pytest.approx(state["metrics"]["vertical"]["a_w_rms_m_s2"], rel=1e-2)
    assert {"m/s²", "m/s¹·⁷⁵", "Hz", "s"} <= set(units), units
    # The band the unknown mattress leaves, beside the value and not in its unit: the page's text
    # is the band of the metrics it shows (to its 3 digits), and holds the value itself.
    low, high = state["metrics"]["band"]["a_w_rms_m_s2"]
    band = re.fullmatch(r"band ([0-9.]+)–([0-9.]+)", text["#m-a_w-band"])
    assert band is not None, text["#m-a_w-band"]
    assert (float(band[1]), float(band[2])) == pytest.approx((low, high), rel=5e-3)
    assert low <= state["metrics"]["vertical"]["a_w_rms_m_s2"] <= high
    assert float(text["#s-input"]) > 0
    # A live run shorter than 227 s has no verdict yet (ISO 2631-1 clause 5.5): too_short.
    assert re.sub(r" \(provisional\)$", "", text["#m-zone"]) in ("below", "caution", "above", "too short")
    assert len(comfort_on) >= 1
    assert f"above the alert threshold {ALERT_A_W_M_S2:g} m/s²" in text["#banner"]
    assert "Hz [(m/s²)²/Hz]" in text["#psd-peaks"] and "[(rad/s²)²/Hz]" in text["#psd-peaks"]
    assert canvases == 2
    # The node's trip, through the tap's subscription to trip/current (reliable, transient local).
    trip = state["trip"]
    assert trip["state"] == "open" and re.fullmatch(r"\d{8}T\d{6}\.\d{3}Z", trip["trip_id"]), trip
    assert float(text["#t-a8"]) == pytest.approx(trip["a8_m_s2"], rel=1e-2) and trip["measured_s"] > 0
    assert text["#t-id"].startswith(trip["trip_id"]) and text["#vehicle"] == live.namespace.strip("/")
    # This node runs without a journal: the page says the trip is not recorded, and why.
    assert "Trip not recorded: the node runs without trip.journal_dir" in text["#banner"]
    assert text["#level"] == "ALERT"  # the alert is up: the level shown says so
    assert state["psdRange"][1] <= 500.0  # never past Nyquist of the 1 kHz bag, nor the next decade
    assert overflow <= 0, f"{overflow} px wider than an upright tablet"
    assert 600 < chart_width <= 820
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_foxglove_client_gets_the_nodes_cdr_and_the_json_channels(live: Live, harness: Harness) -> None:
    from websockets.sync.client import connect

    def subscribers(topic: str) -> int:
        return int(harness.node.count_subscribers(f"{live.namespace}/{topic}"))

    # Before any client wants npts/state, the dashboard does not subscribe to it (nor does anyone).
    harness.spin_until(lambda: subscribers("patient/accel") >= 1, 60, "the dashboard's subscriptions")
    assert subscribers("npts/state") == 0

    ns = live.namespace
    # npts/state and floor/imu are subscribed on demand: only once a client wants them.
    wanted = {f"{ns}/patient/accel", f"{ns}/dashboard/metrics", f"{ns}/psd/npts_roll", f"{ns}/npts/state",
              f"{ns}/floor/imu"}
    got: dict[str, bytes] = {}
    with connect(f"ws://127.0.0.1:{live.foxglove_port}", subprotocols=["foxglove.sdk.v1"],  # type: ignore[list-item]
                 open_timeout=30) as ws:
        advertised: dict[int, str] = {}
        deadline = time.monotonic() + 90
        while len(got) < len(wanted) and time.monotonic() < deadline:
            frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    advertised.update({ch["id"]: ch["topic"] for ch in msg["channels"]})
                    subs = [{"id": cid, "channelId": cid} for cid, topic in advertised.items() if topic in wanted]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif frame[:1] == b"\x01":
                (sub_id,) = struct.unpack_from("<I", frame, 1)
                got.setdefault(advertised[sub_id], frame[13:])
        harness.spin_until(lambda: subscribers("npts/state") == 1, 30, "one subscriber of npts/state, the dashboard")
    assert set(got) == wanted
    # The client gone, so is the dashboard's subscription.
    harness.spin_until(lambda: subscribers("npts/state") == 0, 30, "the dashboard to drop npts/state")
    accel: Any = decode_message(got[f"{live.namespace}/patient/accel"], topics.ACCEL_TYPE)
    assert accel.header.frame_id == "patient"
    assert accel.header.stamp.sec > 1_000_000_000  # the bag's stamps, not zero
    psd: Any = decode_message(got[f"{live.namespace}/psd/npts_roll"], topics.PSD_TYPE)
    assert psd.layout.dim[0].label == "rows: frequency_hz | npts_roll_psd [(rad/s^2)^2/Hz]"
    state: Any = decode_message(got[f"{ns}/npts/state"], topics.JOINT_STATE_TYPE)
    assert list(state.name) == ["q1", "q2", "q3"] and len(state.position) == 3
    imu: Any = decode_message(got[f"{ns}/floor/imu"], topics.IMU_TYPE)
    assert abs(imu.linear_acceleration.z) > 5.0  # specific force: gravity on the floor IMU's up axis
    metrics = json.loads(got[f"{live.namespace}/dashboard/metrics"])
    assert metrics["vertical"]["weighting"] == "Wk" and metrics["lateral"]["weighting"] == "Wd"
    assert metrics["units"]["a_w_rms_m_s2"] == "m/s^2"


def test_the_dashboard_stops_on_sigint_with_one_line(live: Live) -> None:
    code = live.dashboard.stop(signal.SIGINT)
    assert code == 130, live.dashboard.output
    assert "npts-roll dashboard: interrupted by SIGINT" in live.dashboard.output
    assert "Traceback" not in live.dashboard.output


def test_another_address_than_loopback_is_tls_and_pairing_or_insecure_with_a_warning(tmp_path: Path) -> None:
    # Bound on every interface, but nothing is sent to them: the test only reads what it prints.
    secure = NodeProcess(dashboard_command(f"/dash_tls_{os.getpid()}", "--host", "0.0.0.0", "--state-dir",
                                           str(tmp_path / "state"), "--nice", "0"))
    try:
        secure.wait_for("a client without a browser presents the token")
        assert re.search(r"page https://\S+ ; Foxglove wss://", secure.output), secure.output
        # Its output is a pipe, as a service's journal: the token's fingerprint, never the token.
        assert "#token=" not in secure.output and "pairing token sha256:" in secure.output, secure.output
        assert "fingerprint" in secure.output and "--insecure" not in secure.output
        assert (tmp_path / "state" / "ca.pem").is_file()
    finally:
        assert secure.stop(signal.SIGTERM) == 143, secure.output
    proc = NodeProcess(dashboard_command(f"/dash_host_{os.getpid()}", "--host", "0.0.0.0", "--insecure"))
    try:
        proc.wait_for("npts-roll dashboard: page")
        assert "WARNING: --insecure: serving on 0.0.0.0 without TLS and without pairing" in proc.output
        assert "#token=" not in proc.output
        # The page is told, to say it in red (asked on 127.0.0.1, one of the addresses served).
        page_port = re.search(r"page http://\S+:(\d+)/", proc.output)
        assert page_port is not None
        import urllib.request

        with urllib.request.urlopen(f"http://127.0.0.1:{page_port[1]}/config.json", timeout=10) as answer:
            config = json.loads(answer.read())
        assert (config["insecure"], config["tls"], config["paired"], config["credential"]) == (True, False, False,
                                                                                               "insecure")
        # Every thread (the servers', the middleware's) at nice 10: the node gets the CPU first.
        nice = {int(stat.read_text().rsplit(")", 1)[1].split()[16]) for stat in
                Path(f"/proc/{proc.proc.pid}/task").glob("*/stat")}
        assert nice == {os.getpriority(os.PRIO_PROCESS, 0) + 10}, nice
    finally:
        assert proc.stop(signal.SIGTERM) == 143, proc.output


def test_a_bad_threshold_is_one_line_and_exit_2() -> None:
    import subprocess

    done = subprocess.run(dashboard_command("/x", "--alert-vdv", "-1"), capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip() == "npts-roll dashboard: error: --alert-vdv must be a positive number, got -1.0"
