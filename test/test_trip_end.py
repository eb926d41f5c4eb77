"""Ending the node's trip without the ``ros2`` command: ``npts-roll end-trip`` and the dashboard's
"End this trip" button (``--allow-trip-end``), against a real roll_node over loopback DDS, its
real journal, real HTTP and, for the button, Debian's Chromium at tablet size."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import count
from pathlib import Path
from typing import Any

import pytest
from dashboard_messages import chromium_page
from ros_harness import (
    FS_HZ,
    LOSSLESS_ARGS,
    REPO,
    T0_NS,
    Client,
    DashboardPage,
    Harness,
    NodeProcess,
    dashboard_pages,
    node_command,
    samples,
)

from npts_roll.io.journal import Journal

TRIP_ARGS = [*LOSSLESS_ARGS, f"imu_rate_hz:={FS_HZ}", "max_lag_s:=0.0", "trip.sync_period_s:=0.5"]
SEGMENT = 512  # 2 s at 256 Hz
_STARTS = count(1)


@dataclass
class Vehicle:
    ns: str
    journal_dir: Path
    client: Client

    def start_trip(self) -> str:
        """Feed a segment (stamps after every earlier one) and return the open trip's id."""
        st, acc, gyro = samples(SEGMENT, T0_NS + next(_STARTS) * 60_000_000_000)
        before = {t.id for t in self.trips()}
        self.client.publish(st, acc, gyro)
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            try:
                opened = [t for t in self.trips() if t.state == "open" and t.id not in before]
                if opened:
                    return opened[0].id
            except Exception:  # the journal being created: read it again
                pass
            time.sleep(0.1)
        raise AssertionError("no new open trip in the journal within 60 s")

    def trips(self) -> list[Any]:
        with Journal(self.journal_dir, readonly=True) as j:
            return j.trips()

    def trip(self, trip_id: str) -> Any:
        return next(t for t in self.trips() if t.id == trip_id)

    def ended(self, trip_id: str, timeout_s: float = 30.0) -> bool:
        """Whether the journal says the trip ended, within ``timeout_s``: trip/end answers once the
        end is handed to the journal's writer thread, which commits it a moment later."""
        deadline = time.monotonic() + timeout_s
        while self.trip(trip_id).state != "ended":
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True


@pytest.fixture(scope="module")
def vehicle(harness: Harness, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Vehicle]:
    ns = f"/t_end_{os.getpid()}"
    journal_dir = tmp_path_factory.mktemp("journal")
    node = NodeProcess(node_command(ns, *TRIP_ARGS, f"trip.journal_dir:={journal_dir}"))
    client = Client(harness, ns)
    try:
        node.wait_for("npts_roll roll_node ready")
        client.wait_connected()
        yield Vehicle(ns, journal_dir, client)
    finally:
        client.close()
        node.stop(signal.SIGINT)


def _cli(*args: str, timeout_s: float = 90.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "npts_roll.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout_s, env=os.environ.copy(), cwd=REPO)


def test_end_trip_ends_the_running_trip_and_says_when_there_is_none(vehicle: Vehicle) -> None:
    trip_id = vehicle.start_trip()
    done = _cli("end-trip", "--namespace", vehicle.ns)
    assert done.returncode == 0, done.stderr
    assert f"trip {trip_id} ended" in done.stdout and "journal: recorded" in done.stdout
    ended = vehicle.trip(trip_id)
    assert (ended.state, ended.end_reason) == ("ended", "ended on request (trip/end)")
    again = _cli("end-trip", "--namespace", vehicle.ns)
    assert again.returncode == 1 and "no trip in progress" in again.stderr


def test_end_trip_with_no_node_gives_up_and_says_why() -> None:
    nobody = _cli("end-trip", "--namespace", f"/t_end_nobody_{os.getpid()}", "--timeout", "2")
    assert nobody.returncode == 1
    assert "no node offers" in nobody.stderr and "trip/end" in nobody.stderr
    bad = _cli("end-trip", "--timeout", "0")
    assert bad.returncode == 2 and "--timeout" in bad.stderr


# --- the dashboard's button -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def button(vehicle: Vehicle) -> Iterator[DashboardPage]:
    yield from dashboard_pages(vehicle.ns, "--allow-trip-end")


def test_the_button_ends_the_trip_only_for_the_dashboards_own_page_and_logs_who_asked(vehicle: Vehicle,
                                                                                     button: DashboardPage) -> None:
    end = button.config()["trip_end"]
    assert end["button"] is True and end["path"] == "/trip/end"
    header = end["header"]
    trip_id = vehicle.start_trip()
    # Another site's page (its Origin), a request without the action header (what a form can
    # send) and the action header with another action's name: refused, the trip goes on.
    for headers in ({**header, "Origin": "http://evil.example"}, {"Origin": button.origin},
                    {"X-Npts-Roll-Action": "pair", "Origin": button.origin}):
        status, body = button.request("/trip/end", headers=headers)
        assert status == 403, (headers, status, body)
    assert vehicle.trip(trip_id).state == "open"
    status, body = button.request("/trip/end", headers={**header, "Origin": button.origin})
    answer = json.loads(body)
    assert status == 200 and answer["success"] is True and f"trip {trip_id} ended" in answer["message"]
    assert vehicle.ended(trip_id)
    button.proc.wait_for(f"trip {trip_id} ended", 10.0)
    audit = [line for line in button.proc.lines if "trip end asked by 127.0.0.1" in line]
    assert len(audit) == 1 and trip_id in audit[0] and "(loopback)" in audit[0]
    # A second tap at once is held back, whatever the node would say, and logged as such.
    status, body = button.request("/trip/end", headers={**header, "Origin": button.origin})
    assert status == 429 and "wait" in json.loads(body)["message"]
    button.proc.wait_for("held back, one was ended", 10.0)


def test_no_other_site_gets_a_preflight_or_a_blind_post_through(button: DashboardPage) -> None:
    # The action header is what keeps another site's page out: its fetch with that header needs a
    # CORS preflight, which must never be granted; without the header, or as a cross-site request
    # with no Origin (Sec-Fetch-Site), it is refused.
    import http.client

    conn = http.client.HTTPConnection("localhost", button.port, timeout=30)
    conn.request("OPTIONS", "/trip/end", headers={"Origin": "http://evil.example",
                                                  "Access-Control-Request-Method": "POST",
                                                  "Access-Control-Request-Headers": "x-npts-roll-action"})
    response = conn.getresponse()
    response.read()
    assert response.status >= 400
    assert not any(k.lower().startswith("access-control-allow") for k, _ in response.getheaders())
    status, _ = button.request("/trip/end", headers={"X-Npts-Roll-Action": "end-trip", "Sec-Fetch-Site": "cross-site"})
    assert status == 403


def test_without_allow_trip_end_there_is_no_button_and_no_way_in(vehicle: Vehicle) -> None:
    for page in dashboard_pages(vehicle.ns):
        end = page.config()["trip_end"]
        assert end["button"] is False and end["command"] == f"npts-roll end-trip --namespace {vehicle.ns}"
        status, _ = page.request("/trip/end", headers={**end["header"], "Origin": page.origin})
        assert status == 404


def test_allow_trip_end_is_refused_with_insecure() -> None:
    refused = _cli("dashboard", "--host", "0.0.0.0", "--insecure", "--allow-trip-end", "--port", "0",
                   "--foxglove-port", "0")
    assert refused.returncode == 2 and "--allow-trip-end with --insecure" in refused.stderr


def test_a_tablet_taps_end_this_trip_and_reads_the_nodes_answer(vehicle: Vehicle, button: DashboardPage) -> None:
    trip_id = vehicle.start_trip()
    if any("trip end asked by" in line for line in button.proc.lines):
        time.sleep(5.5)  # the dashboard's hold-off of one trip end per 5 s
    problems: list[str] = []
    with chromium_page(problems, console_errors=True) as page:
        page.set_viewport_size({"width": 800, "height": 1280})
        dialogs: list[str] = []

        def accept(dialog: Any) -> None:
            dialogs.append(dialog.message)
            dialog.accept()

        page.on("dialog", accept)
        page.goto(f"{button.origin}/")
        tap = page.locator("#t-end")
        tap.wait_for(state="visible", timeout=30_000)
        page.wait_for_function("() => !document.getElementById('t-end').disabled", timeout=30_000)
        tap.click()
        page.wait_for_function("() => document.getElementById('t-reset').textContent.startsWith('Ended')",
                               timeout=30_000)
        assert trip_id in page.locator("#t-reset").text_content()
        assert dialogs and dialogs[0].startswith("End this trip?")
    assert not problems, problems
    assert vehicle.ended(trip_id)



def test_a_paired_dashboard_ends_a_trip_only_for_a_paired_client(vehicle: Vehicle, tmp_path: Path) -> None:
    import http.client
    import ssl

    from npts_roll.dashboard import pairing, tls
    from npts_roll.dashboard.server import Dashboard, Link
    from npts_roll.ros.trip_client import TripEnder

    hosts = ("127.0.0.1", "localhost")
    material = tls.local_tls(tmp_path / "state", list(hosts))
    assert material.ca_cert_path is not None
    token = pairing.new_token()
    link = Link(hosts=hosts, ssl_context=tls.server_ssl_context(material), pairing=pairing.Pairing(token))
    client_ssl = ssl.create_default_context(cafile=material.ca_cert_path)
    trip_id = vehicle.start_trip()
    with TripEnder(vehicle.ns) as ender:
        def ask_node() -> tuple[bool, str]:
            answer = ender.end()
            return answer.success, answer.message

        with Dashboard(namespace=vehicle.ns, host="127.0.0.1", port=0, foxglove_port=0, link=link,
                       end_trip=ask_node) as d:
            def post(headers: dict[str, str]) -> tuple[int, bytes]:
                conn = http.client.HTTPSConnection("127.0.0.1", d.port, timeout=30, context=client_ssl)
                conn.request("POST", "/trip/end", body=b"", headers={"X-Npts-Roll-Action": "end-trip", **headers})
                response = conn.getresponse()
                return response.status, response.read()

            origin = {"Origin": f"https://127.0.0.1:{d.port}"}
            assert post(origin)[0] == 401  # the dashboard's own page, not paired
            assert post({**origin, "Authorization": "Bearer " + "x" * 43})[0] == 401  # a wrong token
            assert vehicle.trip(trip_id).state == "open"
            status, body = post({**origin, "Authorization": f"Bearer {token}"})
            assert status == 200 and json.loads(body)["success"] is True
    assert vehicle.ended(trip_id)
