"""The page as a transport team reads it, on a 10-inch tablet upright (800 x 1280) in Chromium.

A real :class:`Dashboard` (no ROS) fed the CDR a node publishes, encoded by the project's encoders:
a patient above the alert threshold at an OK pipeline, a gravity warning and a missing channel, a
trip its journal fails to record, spectra with nothing above 60 Hz from a 1 kHz IMU. What the page
shows is read from its DOM and checked against values written here by hand.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dashboard_messages import RUNNING, T0_NS, chromium_page, diagnostics, joint_state

from npts_roll.dashboard.server import Dashboard
from npts_roll.dashboard.views import Thresholds
from npts_roll.io import topics
from npts_roll.io.cdr import encode_accel_stamped_batch, encode_float64_multiarray

NS = "/ambulance_3"
GRAVITY = ("gravity is on +x of the sensor (FLU, 9.81 m/s^2 mean specific force), 88.0 deg from vehicle up with the "
           "configured mounting: it looks mounted on its back")
TRIP_ID = "20261219T214000.000Z"


def _trip() -> bytes:
    values = {"trip.state": 1.0, "trip.start_unix_s": 1_797_716_400.0, "trip.measured_s": 2400.0,
              "trip.wall_s": 2700.0, "trip.gap_s": 300.0, "trip.sessions": 2.0, "patient.a8_m_s2": 0.62,
              "patient.vdv_m_s175": 10.4, "patient.total_value_m_s2": 1.3, "patient.time_above_action_s": 95.0,
              "patient.eu_zone": 1.0, "patient.health_zone": 2.0, "journal.ok": 0.0, "journal.failures": 4.0}
    position = np.array([values.get(n, np.nan) for n in topics.TRIP_NAMES])
    return joint_state(list(topics.TRIP_NAMES), position, frame_id=TRIP_ID)


def _psd(key: str, units: str) -> bytes:
    freq = np.arange(513) * 1000.0 / 1024  # a 1 kHz IMU: Nyquist 500 Hz
    psd = np.where(freq <= 60.0, 1e-2 / (1 + freq), 1e-12)
    [raw] = encode_float64_multiarray(np.array([[*freq, *psd]]), dims=topics.psd_dims(topics.psd_quantity(key), units, 513))
    return raw


class Feeder:
    """A running node's topics at 200 Hz of samples and 1 Hz of the rest; ``samples`` off stops them all."""

    def __init__(self, d: Dashboard) -> None:
        self.d = d
        self.running = threading.Event()  # cleared: the dashboard ticks, the node sends nothing
        self._stop = threading.Event()
        names = topics.metrics_names()
        values = np.full(len(names), np.nan)
        for name, value in (("vertical.a_w_rms_m_s2", 0.5), ("vertical.vdv_m_s175", 2.0), ("lateral.vdv_m_s175", 1.0),
                            ("vertical.basic_method_valid", 1.0), ("vertical.full_band", 1.0),
                            ("vertical.band_limit_hz", 80.0), ("vertical.duration_s", 30.0)):
            values[names.index(name)] = value
        self._metrics = joint_state(names, values)
        self._psd = {key: _psd(key, "(rad/s^2)^2/Hz" if key == "npts_roll" else "(m/s^2)^2/Hz")
                     for key in topics.PSD_TOPICS}
        self._values = {**RUNNING, "gravity.ok": "false", "gravity.sensor_axis": "+x", "gravity.angle_from_up_deg": "88.00",
                        "caveat.missing_channels": "angular_velocity all zero: roll not measured",
                        "trip.journal": "failing: database or disk is full"}
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i, next_slow = 0, 0.0
        while not self._stop.is_set():
            now_ns = time.time_ns()
            if self.running.is_set():
                [raw] = encode_accel_stamped_batch(np.array([T0_NS + i * 5_000_000]), "patient",
                                                   np.array([[0.0, 0.0, np.sin(i / 10)]]), np.zeros((1, 3)))
                self.d.on_message(f"{NS}/patient/accel", topics.ACCEL_TYPE, raw, now_ns)
                i += 1
                if time.monotonic() >= next_slow:
                    next_slow = time.monotonic() + 1.0
                    self.d.on_message("/diagnostics", topics.DIAGNOSTICS_TYPE,
                                      diagnostics(f"{NS[1:]}/roll_node: pipeline", 1, GRAVITY, self._values), now_ns)
                    self.d.on_message(f"{NS}/vibration/patient", topics.METRICS_TYPE, self._metrics, now_ns)
                    self.d.on_message(f"{NS}/trip/current", topics.TRIP_CURRENT_TYPE, _trip(), now_ns)
                    for key, topic in topics.PSD_TOPICS.items():
                        self.d.on_message(f"{NS}/{topic}", topics.PSD_TYPE, self._psd[key], now_ns)
            self.d.on_tick(now_ns)
            time.sleep(0.005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@pytest.fixture
def dashboard() -> Iterator[Dashboard]:
    d = Dashboard(namespace=NS, host="127.0.0.1", port=0, foxglove_port=0, thresholds=Thresholds(a_w_m_s2=0.35))
    d.start()
    try:
        yield d
    finally:
        d.stop()


SEEN = """() => { const d = window.__dashboard, $ = (id) => document.getElementById(id);
  const header = [...document.querySelector('header').children].filter((e) => e.offsetParent !== null);
  const overflowing = [...document.querySelectorAll('.value, .pill, h2, .zone')]
    .filter((e) => e.offsetParent !== null && e.scrollWidth > e.clientWidth + 1).map((e) => e.id || e.className);
  return {live: d.live, psdRange: d.psdRange, text: document.body.innerText, level: $('level').textContent,
          levelClass: $('level').className, vehicle: $('vehicle').textContent, title: document.title,
          a8: $('t-a8').textContent, vdv: $('t-vdv').textContent, eu: $('t-eu').textContent,
          health: $('t-health').textContent, tripId: $('t-id').textContent, tripTime: $('t-time').textContent,
          reset: $('t-reset').textContent, tripBanner: $('trip-banner').hidden ? null : $('trip-banner').innerText,
          caveats: $('caveat-banner').hidden ? null : $('caveat-banner').innerText,
          stale: $('stale-banner').hidden ? null : $('stale-banner').innerText, keeps: $('s-keeps').textContent,
          scrollX: document.documentElement.scrollWidth - window.innerWidth,
          headerTops: header.map((e) => Math.round(e.getBoundingClientRect().top)),
          headerHeight: document.querySelector('header').getBoundingClientRect().height, overflowing}; }"""


def _until(page: Any, condition: str, timeout_s: float) -> dict[str, Any]:
    page.wait_for_function(f"() => {{ const d = window.__dashboard; return d && ({condition}); }}",
                           timeout=timeout_s * 1000, polling=200)
    return page.evaluate(SEEN)  # type: ignore[no-any-return]


def test_the_page_on_an_upright_tablet_says_one_level_one_unit_style_the_trip_and_the_caveats(
        dashboard: Dashboard, tmp_path: Path) -> None:
    problems: list[str] = []
    with chromium_page(problems, console_errors=True) as page:
        page.set_viewport_size({"width": 800, "height": 1280})
        page.goto(f"http://127.0.0.1:{dashboard.port}/", timeout=60_000)
        feeder = Feeder(dashboard)
        try:
            # Before any data: said so.
            before = _until(page, "d.status && d.status.level === null", 30)
            assert before["stale"] is not None and "No live data received yet" in before["stale"]
            feeder.running.set()
            seen = _until(page, "d.live === true && d.trip && d.trip.a8_m_s2 > 0 && d.psdRange "
                                "&& d.status.caveats.length && d.status.alerts.length", 60)
            page.screenshot(path=str(tmp_path / "tablet.png"), full_page=True)

            # One level, and it agrees with the alert: no green OK beside the red ALERT.
            assert (seen["level"], seen["levelClass"]) == ("ALERT", "pill pill-err")
            assert not re.search(r"\bOK\b", page.evaluate("() => [...document.querySelectorAll('.pill-ok')]"
                                                          ".map((e) => e.textContent).join(' ')"))
            # The vehicle (the namespace's last name) in the header and the tab's title.
            assert seen["vehicle"] == "ambulance_3" and seen["title"].endswith("ambulance_3")
            # Units one way, as printed: m/s², m/s¹·⁷⁵; no caret, no raw booleans.
            text = seen["text"]
            assert "m/s²" in text and "m/s¹·⁷⁵" in text and "(m/s²)²/Hz" in text
            assert "^" not in text and not re.search(r"m/s(2|1\.75)\b", text)
            assert not re.search(r"\b(true|false)\b", text), re.findall(r".{30}\b(?:true|false)\b.{10}", text)
            assert seen["keeps"] == "yes"
            # The spectra hold nothing above 60 Hz from a 1 kHz IMU: the axis ends at 80 Hz, not 500 or 1000.
            lo, hi = seen["psdRange"]
            assert hi == pytest.approx(80.0) and 0 < lo <= 1.0

            # The trip beside the live numbers, against the EU values, and why it is not recorded.
            assert (seen["a8"], seen["vdv"]) == ("0.620", "10.4")
            assert "action 0.5 · limit 1.15" in text and "action 9.1 · limit 21" in text
            assert seen["eu"] == "above the action value" and seen["health"] == "caution"
            assert seen["tripId"] == f"{TRIP_ID} · in progress"
            assert seen["tripTime"].startswith("measured 40.0 min of 45.0 min wall time (gaps 5.0 min, not counted) "
                                               "· 2 sessions of the node")
            assert "95" in page.evaluate("() => document.getElementById('t-above').textContent")
            assert seen["tripBanner"] == "Trip not recorded: database or disk is full"
            # Started without --allow-trip-end: no button, the commands that end it on the vehicle.
            assert "npts-roll end-trip --namespace /ambulance_3" in seen["reset"]
            assert "ros2 service call /ambulance_3/trip/end std_srvs/srv/Trigger" in seen["reset"]
            assert page.evaluate("() => document.getElementById('t-end').hidden")

            # The node's caveats, in words, not only its WARN.
            caveats = seen["caveats"]
            assert caveats is not None and caveats.startswith("Caveats on these numbers")
            assert "gravity is on +x of the sensor (FLU, 9.81 m/s² mean specific force), 88.0 deg" in caveats
            assert "missing channels: angular_velocity all zero: roll not measured" in caveats

            # Upright on a 10-inch tablet: nothing wider than the screen, the header on one line,
            # no number cut off in its tile.
            assert seen["scrollX"] <= 0, f"{seen['scrollX']} px wider than 800"
            assert len(set(seen["headerTops"])) == 1 or max(seen["headerTops"]) - min(seen["headerTops"]) <= 4, \
                seen["headerTops"]
            assert seen["headerHeight"] < 80
            assert seen["overflowing"] == [], seen["overflowing"]

            # Data stop: stale since a time (the tablet's clock) and how long, not "no data yet".
            feeder.running.clear()
            stopped = _until(page, "d.live === false && d.staleSinceShownMs", 30)
            assert stopped["stale"] is not None
            assert re.search(r"Stale since \d\d:\d\d:\d\d \(\d+ s\)", stopped["stale"]), stopped["stale"]
            assert "No live data received yet" not in stopped["stale"]
            page.screenshot(path=str(tmp_path / "tablet_stale.png"), full_page=True)
            # A page opened after the data stopped (a reload, another tablet) knows since when too:
            # the dashboard saw the data stop.
            page.reload()
            reopened = _until(page, "d.connected && d.status && d.live === false && d.staleSinceShownMs", 30)
            assert re.search(r"Stale since \d\d:\d\d:\d\d \(\d+ s\)", reopened["stale"] or ""), reopened["stale"]
        finally:
            feeder.close()
    print(f"\nscreenshots in {tmp_path}")
    assert problems == [], problems
