"""The trip card's "Patient weight" form (``npts-roll dashboard --allow-patient-weight``) against a
real roll_node over loopback DDS (its ``patient.mass_kg`` read back through rclpy's parameter
service), real HTTP(S) and Debian's Chromium: the weight set by the dashboard's own page, paired
or on loopback; refused for another site, without the action header, for a bad weight (the
dashboard's check) and for one the node's validator refuses (its reason is the answer), the
node's weight unchanged each time; each request in the audit log with who asked."""

from __future__ import annotations

import json
import os
import signal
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
    START_TIMEOUT_S,
    T0_NS,
    Client,
    DashboardPage,
    Harness,
    NodeProcess,
    dashboard_pages,
    node_command,
    samples,
)

from npts_roll.io import topics

# K soft enough that the node's own validator refuses a heavy patient: the static deflection
# (M + m) g / (2 K) must stay below r / 2 (RollParams), so with Table 1's M = 227.5 kg and
# r = 0.43 m, K = 5300 N/m takes m <= 5300 * 0.43 / 9.81 - 227.5 = 4.8 kg (by hand), and 9 kg,
# inside the dashboard's own 0.3-10 kg, is the node's to refuse.
SOFT_K = "model.K_n_per_m:=5300.0"
TRIP_ARGS = [*LOSSLESS_ARGS, f"imu_rate_hz:={FS_HZ}", "max_lag_s:=0.0", "trip.sync_period_s:=0.5", SOFT_K]
SEGMENT = 512  # 2 s at 256 Hz
_STARTS = count(1)


@dataclass
class Vehicle:
    ns: str
    client: Client
    harness: Harness
    params: Any

    def feed(self) -> None:
        """A segment of samples stamped after every earlier one (a trip open, a weight applied)."""
        st, acc, gyro = samples(SEGMENT, T0_NS + next(_STARTS) * 60_000_000_000)
        self.client.publish(st, acc, gyro)

    def mass_kg(self) -> float:
        value = self.harness.call(self.params.get_parameters(["patient.mass_kg"])).values[0]
        return float(value.double_value)


@pytest.fixture(scope="module")
def vehicle(harness: Harness, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Vehicle]:
    from rclpy.parameter_client import AsyncParameterClient

    ns = f"/t_weight_form_{os.getpid()}"
    journal_dir = tmp_path_factory.mktemp("journal")
    node = NodeProcess(node_command(ns, *TRIP_ARGS, f"trip.journal_dir:={journal_dir}"))
    client = Client(harness, ns)
    try:
        node.wait_for("npts_roll roll_node ready")
        client.wait_connected()
        params = AsyncParameterClient(harness.node, topics.join_namespace(ns, topics.NODE_NAME))
        assert params.wait_for_services(timeout_sec=START_TIMEOUT_S)
        yield Vehicle(ns, client, harness, params)
    finally:
        client.close()
        node.stop(signal.SIGINT)


class Page(DashboardPage):
    """The weight form's side of the page: its POST, and the audit lines it logs."""

    def post(self, body: bytes, headers: dict[str, str]) -> tuple[int, str]:
        return self.request("/trip/patient-weight", body, {"Content-Type": "application/json", **headers})

    def audit(self) -> list[str]:
        return [line for line in self.proc.lines if "patient weight asked by" in line]


@pytest.fixture(scope="module")
def form(vehicle: Vehicle) -> Iterator[Page]:
    yield from dashboard_pages(vehicle.ns, "--allow-patient-weight", page=Page)  # type: ignore[misc]


def test_refused_for_another_site_without_the_header_and_for_a_bad_weight(vehicle: Vehicle, form: Page) -> None:
    w = form.config()["patient_weight"]
    assert w["form"] is True and w["path"] == "/trip/patient-weight" and (w["min_kg"], w["max_kg"]) == (0.3, 10.0)
    vehicle.feed()
    before = vehicle.mass_kg()
    assert before == 0.0  # not given at start
    own = {**w["header"], "Origin": form.origin}
    good = b'{"mass_kg": 1.9}'
    # Another site's page, no action header (what an HTML form can send), another action's name:
    # refused before the body is looked at.
    for headers in ({**w["header"], "Origin": "http://evil.example"}, {"Origin": form.origin},
                    {"X-Npts-Roll-Action": "end-trip", "Origin": form.origin}):
        status, body = form.post(good, headers)
        assert status == 403, (headers, status, body)
    # Bad weights: refused by the dashboard before the node is asked, each said and logged.
    cases = {b'{"mass_kg": 0.1}': "within [0.3, 10] kg", b"abc": "must be JSON", b'{"mass_kg": NaN}': "within",
             b'{"mass_kg": "1.9"}': "must be a number", b'{"mass_kg": 0}': "got 0", b'{"kg": 1.9}': "must be JSON",
             b'{"mass_kg": true}': "must be a number", b'{"mass_kg": 1e400}': "within"}
    for payload, reason in cases.items():
        status, body = form.post(payload, own)
        answer = json.loads(body)
        assert status == 400 and answer["success"] is False and reason in answer["message"], (payload, status, body)
    # A 1 MB body: refused on its Content-Length, never read.
    status, body = form.post(b'{"mass_kg": 1.9' + b" " * (1 << 20) + b"}", own)
    assert status == 413 and "at most 1024 bytes" in body
    assert vehicle.mass_kg() == before
    form.proc.wait_for("refused POST /trip/patient-weight from 127.0.0.1", 10.0)
    audit = form.audit()
    assert len(audit) == len(cases) and all("(loopback): refused:" in line for line in audit), audit
    # 9 kg passes the dashboard's range, not the node's validator (SOFT_K): its reason is the answer.
    status, body = form.post(b'{"mass_kg": 9}', own)
    answer = json.loads(body)
    assert status == 422 and answer["success"] is False, body
    assert "the node refused 9 kg" in answer["message"] and "too soft" in answer["message"]
    assert vehicle.mass_kg() == before
    form.proc.wait_for("9 kg refused by the node", 10.0)


def test_a_tablet_sets_the_weight_and_the_node_and_trip_current_show_it(vehicle: Vehicle, form: Page) -> None:
    vehicle.feed()
    problems: list[str] = []
    with chromium_page(problems, console_errors=True) as page:
        page.set_viewport_size({"width": 800, "height": 1280})
        page.goto(f"{form.origin}/")
        page.locator("#w-form").wait_for(state="visible", timeout=30_000)
        page.wait_for_function("() => document.getElementById('t-weight').textContent === 'not given'",
                               timeout=30_000)
        asked = len(form.audit())
        # The page's own check: 0.1 kg never leaves the page.
        page.fill("#w-kg", "0.1")
        page.click("#w-set")
        page.wait_for_function("() => document.getElementById('w-answer').textContent.startsWith('Not set')",
                               timeout=10_000)
        assert "0.3–10 kg" in page.locator("#w-answer").text_content()
        assert len(form.audit()) == asked and vehicle.mass_kg() == 0.0
        page.fill("#w-kg", "1.9")
        page.click("#w-set")
        page.wait_for_function("() => document.getElementById('w-answer').textContent.startsWith('Set')",
                               timeout=30_000)
        assert "patient.mass_kg 1.9 kg" in page.locator("#w-answer").text_content()
        assert vehicle.mass_kg() == 1.9
        vehicle.feed()  # the node applies it from the next sample; trip/current then carries it
        page.wait_for_function("() => document.getElementById('t-weight').textContent === '1.90 kg'",
                               timeout=30_000)
    assert not problems, problems
    form.proc.wait_for("patient.mass_kg 1.9 kg, set", 10.0)
    line = form.audit()[-1]
    assert line.startswith("npts-roll dashboard: patient weight asked by 127.0.0.1:") and "(loopback)" in line
    # A second weight at once is held back, whatever the node would say.
    status, body = form.post(b'{"mass_kg": 2.2}', {**form.config()["patient_weight"]["header"], "Origin": form.origin})
    assert status == 429 and "wait" in json.loads(body)["message"] and vehicle.mass_kg() == 1.9


def test_without_the_option_there_is_no_form_and_no_way_in(vehicle: Vehicle) -> None:
    for page in dashboard_pages(vehicle.ns, page=Page):  # type: ignore[assignment]
        w = page.config()["patient_weight"]
        assert w["form"] is False and w["command"] == f"npts-roll start-trip --same-trip --patient-kg KG --namespace {vehicle.ns}"
        status, _ = page.post(b'{"mass_kg": 1.5}', {**w["header"], "Origin": page.origin})
        assert status == 404


def test_allow_patient_weight_is_refused_with_insecure() -> None:
    import subprocess

    refused = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "dashboard", "--host", "0.0.0.0",
                              "--insecure", "--allow-patient-weight", "--port", "0", "--foxglove-port", "0"],
                             capture_output=True, text=True, timeout=60, env=os.environ.copy())
    assert refused.returncode == 2 and "--allow-patient-weight with --insecure" in refused.stderr


def test_a_paired_dashboard_sets_the_weight_only_for_a_paired_client(vehicle: Vehicle, tmp_path: Path) -> None:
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
    lines: list[str] = []
    with TripEnder(vehicle.ns) as ender:
        def give(kg: float) -> tuple[bool, str]:
            answer = ender.give_weight(kg)
            return answer.success, answer.message

        with Dashboard(namespace=vehicle.ns, host="127.0.0.1", port=0, foxglove_port=0, link=link,
                       set_weight=give, log=lines.append) as d:
            def post(headers: dict[str, str]) -> tuple[int, bytes]:
                conn = http.client.HTTPSConnection("127.0.0.1", d.port, timeout=30, context=client_ssl)
                conn.request("POST", "/trip/patient-weight", body=b'{"mass_kg": 3.3}',
                             headers={"X-Npts-Roll-Action": "patient-weight", **headers})
                response = conn.getresponse()
                return response.status, response.read()

            origin = {"Origin": f"https://127.0.0.1:{d.port}"}
            before = vehicle.mass_kg()
            assert post(origin)[0] == 401  # the dashboard's own page, not paired
            assert post({**origin, "Authorization": "Bearer " + "x" * 43})[0] == 401  # a wrong token
            assert vehicle.mass_kg() == before != 3.3
            status, body = post({**origin, "Authorization": f"Bearer {token}"})
            assert status == 200 and json.loads(body) == {"success": True, "mass_kg": 3.3,
                                                          "message": "patient.mass_kg 3.3 kg"}
            assert vehicle.mass_kg() == 3.3
    deadline = time.monotonic() + 5
    while not any("patient weight asked by 127.0.0.1" in line and "3.3 kg, set" in line for line in lines):
        assert time.monotonic() < deadline, lines
        time.sleep(0.05)
