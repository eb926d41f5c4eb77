"""What the dashboard makes of the node's trip, caveats and spectra, and how it words its status.

No server, no browser: :class:`DashboardState` fed the CDR a node publishes (encoded by the
project's encoders) with values written here by hand, and the tap's subscription to
``trip/current`` over real loopback DDS against a publisher with the node's own QoS.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
from dashboard_messages import RUNNING, T0_NS, diagnostics, joint_state

from npts_roll.dashboard.views import (
    TRIP_CHANNEL,
    DashboardState,
    Thresholds,
    content_max_hz,
    psd_axis_max_hz,
    schema_of,
)
from npts_roll.io import topics
from npts_roll.io.cdr import encode_accel_stamped_batch

NS = "/amb_7"
DIAG_NAME = "amb_7/roll_node: pipeline"
TRIP_ID = "20261219T214000.000Z"


def trip_current(values: dict[str, float], trip_id: str = TRIP_ID) -> bytes:
    position = np.full(len(topics.TRIP_NAMES), np.nan)
    for name, value in values.items():
        position[topics.TRIP_NAMES.index(name)] = value
    return joint_state(list(topics.TRIP_NAMES), position, frame_id=trip_id)


#: An open trip of 40 min measured in 45 min of wall time over two sessions, A(8) 0.62 m/s^2 and
#: VDV 10.4 m/s^1.75: above the EU action values (0.5, 9.1), below the limits (1.15, 21).
OPEN_TRIP = {
    "trip.state": 1.0, "trip.start_unix_s": 1_797_716_400.0, "trip.measured_s": 2400.0, "trip.wall_s": 2700.0,
    "trip.gap_s": 300.0, "trip.sessions": 2.0, "trip.restarts": 1.0, "trip.rejected": 0.0, "trip.resets": 1.0,
    "patient.a_w_rms_m_s2": 1.2, "patient.vdv_m_s175": 10.4, "patient.total_value_m_s2": 1.3,
    "patient.a8_m_s2": 0.62, "patient.time_above_action_s": 95.0, "patient.eu_zone": 1.0,
    "patient.health_zone": 2.0, "journal.ok": 1.0, "journal.writes": 480.0, "journal.failures": 0.0,
}


def fed(values: dict[str, str] | None = None, *, level: int = 0, message: str = "running at 500 Hz",
        t_ns: int = T0_NS) -> DashboardState:
    state = DashboardState(NS, Thresholds(a_w_m_s2=0.35))
    state.on_message("/diagnostics", topics.DIAGNOSTICS_TYPE,
                     diagnostics(DIAG_NAME, level, message, {**RUNNING, **(values or {})}), t_ns)
    return state


def test_the_trip_channel_shows_the_trip_against_the_eu_values() -> None:
    state = fed({"trip.journal": "ok"})
    [(channel, trip)] = state.on_message(f"{NS}/{topics.TRIP_CURRENT}", topics.TRIP_CURRENT_TYPE,
                                         trip_current(OPEN_TRIP), T0_NS)
    assert channel == TRIP_CHANNEL
    assert (trip["trip_id"], trip["state"], trip["start_utc"]) == (TRIP_ID, "open", "2026-12-19T21:40:00Z")
    assert (trip["a8_m_s2"], trip["vdv_m_s175"], trip["time_above_action_s"]) == (0.62, 10.4, 95.0)
    # EU Directive 2002/44/EC Art. 3: daily exposure action 0.5 m/s^2 (VDV 9.1), limit 1.15 (VDV 21).
    assert trip["eu_values"] == {"a8_m_s2": {"action": 0.5, "limit": 1.15},
                                 "vdv_m_s175": {"action": 9.1, "limit": 21.0}}
    assert (trip["eu_zone"], trip["eu_zone_index"]) == ("above_action", 1)
    assert (trip["health_zone"], trip["health_zone_index"]) == ("caution", 2)
    assert (trip["measured_s"], trip["wall_s"], trip["gap_s"], trip["sessions"]) == (2400.0, 2700.0, 300.0, 2)
    assert trip["total_value_m_s2"] == 1.3
    assert (trip["recorded"], trip["journal"], trip["not_recorded"]) == (True, "ok", None)
    assert trip["units"]["a8_m_s2"] == "m/s^2" and trip["units"]["vdv_m_s175"] == "m/s^1.75"
    assert trip["vertical"]["peak_m_s2"] is None  # NaN is null, not a number
    schema = schema_of(TRIP_CHANNEL)["properties"]
    assert {"a8_m_s2", "vdv_m_s175", "time_above_action_s", "eu_zone", "not_recorded"} <= set(schema)


@pytest.mark.parametrize(("journal", "ok", "recorded", "reason"), [
    ("failing: database or disk is full", 0.0, False, "database or disk is full"),
    ("ok", 0.0, False, "the node's journal failed to write the trip (3 failed writes)"),
    ("off (trip.journal_dir is empty): trips are not recorded", math.nan, False,
     "the node runs without trip.journal_dir: the trip is in its memory only and a restart loses it"),
])
def test_a_trip_the_journal_does_not_record_says_why(journal: str, ok: float, recorded: bool, reason: str) -> None:
    state = fed({"trip.journal": journal}, level=1)
    values = {**OPEN_TRIP, "journal.ok": ok, "journal.failures": 3.0 if ok == 0.0 else math.nan}
    [(_, trip)] = state.on_message(f"{NS}/{topics.TRIP_CURRENT}", topics.TRIP_CURRENT_TYPE, trip_current(values), T0_NS)
    assert (trip["recorded"], trip["not_recorded"]) == (recorded, reason)


def test_a_trip_topic_of_another_namespace_is_not_this_vehicles() -> None:
    state = fed()
    assert state.on_message(f"/other/{topics.TRIP_CURRENT}", topics.TRIP_CURRENT_TYPE, trip_current(OPEN_TRIP),
                            T0_NS) == []


def _alerting(t_ns: int = T0_NS) -> DashboardState:
    state = fed(t_ns=t_ns)
    [sample] = encode_accel_stamped_batch(np.array([T0_NS]), "patient", np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    names = topics.metrics_names()
    values = np.full(len(names), np.nan)
    values[names.index("vertical.a_w_rms_m_s2")] = 0.5
    state.on_message(f"{NS}/patient/accel", topics.ACCEL_TYPE, sample, t_ns)
    state.on_message(f"{NS}/vibration/patient", topics.METRICS_TYPE, joint_state(names, values), t_ns)
    return state


def test_the_level_shown_agrees_with_an_alert() -> None:
    status = _alerting().status(T0_NS / 1e9 + 0.5)
    assert status["level_name"] == "OK" and status["alerts"]  # the node's pipeline is fine, the patient is not
    assert (status["shown_level_name"], status["shown_severity"]) == ("ALERT", 2)
    quiet = fed().status(T0_NS / 1e9 + 0.5)
    assert (quiet["shown_level_name"], quiet["shown_severity"]) == ("OK", 0)


def test_stale_says_since_when_the_data_stopped_and_never_live_says_nothing() -> None:
    state = _alerting()
    assert state.status(T0_NS / 1e9 + 0.5)["stale_since_unix_s"] is None  # live
    later = state.status(T0_NS / 1e9 + 10.0)
    assert later["live"] is False and later["ever_live"] is True
    assert later["stale_since_unix_s"] == pytest.approx(T0_NS / 1e9) and later["stale_for_s"] == pytest.approx(10.0)
    # A dashboard that never saw the node live cannot say since when.
    never = fed().status(T0_NS / 1e9 + 10.0)
    assert (never["ever_live"], never["stale_since_unix_s"], never["stale_for_s"]) == (False, None, None)


def test_the_nodes_caveats_are_listed_not_only_its_level() -> None:
    gravity = ("gravity is on +x of the sensor (FLU, 9.81 m/s^2 mean specific force), 90.0 deg from vehicle up "
               "with the configured mounting: it looks mounted on its side")
    state = fed({"gravity.ok": "false", "gravity.sensor_axis": "+x", "gravity.angle_from_up_deg": "90.00",
                 "caveat.missing_channels": "no angular_velocity (all zero): roll not measured"},
                level=1, message=f"{gravity}; lost 0 messages reported by the middleware and about 12 more estimated")
    names = topics.metrics_names()
    values = np.full(len(names), np.nan)
    values[names.index("vertical.band_limit_hz")] = 20.0
    values[names.index("vertical.full_band")] = 0.0
    values[names.index("lateral.full_band")] = 1.0
    values[names.index("lateral.band_limit_hz")] = 80.0
    state.on_message(f"{NS}/vibration/patient", topics.METRICS_TYPE, joint_state(names, values), T0_NS)
    caveats = state.status(T0_NS / 1e9 + 0.5)["caveats"]
    assert caveats == [
        gravity,
        "lost 0 messages reported by the middleware and about 12 more estimated",
        "missing channels: no angular_velocity (all zero): roll not measured",
        "vertical metrics band-limited to 20 Hz (IMU at 500 Hz): not the full ISO 2631-1 band 0.5-80 Hz, "
        "compare like with like",
    ]
    # Gravity off at an OK level (the message says something else) is still a caveat.
    ok_level = fed({"gravity.ok": "false", "gravity.sensor_axis": "-z", "gravity.angle_from_up_deg": "180.00"})
    [only] = ok_level.status(T0_NS / 1e9 + 0.5)["caveats"]
    assert only.startswith("gravity is on -z of the sensor, 180.00 deg from vehicle up")
    assert fed().status(T0_NS / 1e9 + 0.5)["caveats"] == []


def _spectrum(fs_hz: float, corner_hz: float, nfft: int = 1024) -> tuple[list[float], list[float]]:
    """A one-sided PSD flat to ``corner_hz`` then 1e-8 of it: content ends at the corner."""
    freq = [k * fs_hz / nfft for k in range(nfft // 2 + 1)]
    return freq, [1e-2 if f <= corner_hz else 1e-10 for f in freq]


@pytest.mark.parametrize(("fs_hz", "corner_hz", "axis_max_hz"), [
    (1000.0, 60.0, 80.0),   # nothing above 60 Hz: the axis ends at the ISO band's 80 Hz, not at 500 or 1000
    (1000.0, 150.0, None),  # content to 150 Hz: shown (the last bin at or below 150 Hz)
    (50.0, 40.0, 25.0),     # a 50 Hz IMU: never past Nyquist
])
def test_the_psd_axis_ends_where_the_content_does(fs_hz: float, corner_hz: float, axis_max_hz: float | None) -> None:
    freq, psd = _spectrum(fs_hz, corner_hz)
    top = content_max_hz(freq, psd)
    assert top <= corner_hz and top > min(corner_hz, freq[-1]) - fs_hz / 1024
    got = psd_axis_max_hz([{"nyquist_hz": freq[-1], "content_max_hz": top}])
    assert got == (axis_max_hz if axis_max_hz is not None else top)
    assert psd_axis_max_hz([]) is None
    assert math.isnan(content_max_hz(freq, [0.0] * len(freq)))


def test_the_psd_message_carries_the_axis_of_all_spectra() -> None:
    from npts_roll.io.cdr import encode_float64_multiarray

    state = fed()
    out = {}
    for key, corner in (("floor_vertical", 120.0), ("patient_vertical", 30.0)):
        freq, psd = _spectrum(1000.0, corner)
        units = "(m/s^2)^2/Hz"
        [raw] = encode_float64_multiarray(np.array([[*freq, *psd]]),
                                          dims=topics.psd_dims(topics.psd_quantity(key), units, len(freq)))
        [(_, out[key])] = state.on_message(f"{NS}/{topics.PSD_TOPICS[key]}", topics.PSD_TYPE, raw, T0_NS)
    assert out["patient_vertical"]["nyquist_hz"] == 500.0
    assert out["patient_vertical"]["content_max_hz"] <= 30.0
    # The floor's content reaches 120 Hz: the axis of every spectrum shown with it goes there.
    assert 119.0 < out["patient_vertical"]["axis_max_hz"] <= 120.0


# --- the tap reads trip/current as the node offers it ---------------------------------------------


def test_every_contract_topic_has_a_tap_qos_and_trip_current_is_read_as_the_node_offers_it() -> None:
    from npts_roll.ros.topic_tap import tapped_topics

    tapped = {t.name: t for t in tapped_topics(NS)}
    assert set(tapped) == {topics.join_namespace(NS, t) for t in topics.TYPES}
    trip = tapped[f"{NS}/trip/current"]
    # The node publishes it with the spectra's QoS (reliable, transient local, depth 1): written out.
    assert (trip.msgtype, trip.qos, trip.on_demand) == (
        "sensor_msgs/msg/JointState", topics.QosSpec("reliable", 1, "transient_local"), False)


def test_a_topic_added_to_the_contract_without_a_tap_qos_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from npts_roll.core.errors import ParameterError
    from npts_roll.ros.topic_tap import tapped_topics

    monkeypatch.setattr(topics, "TYPES", {**topics.TYPES, "new/topic": "std_msgs/msg/String"})
    with pytest.raises(ParameterError, match="no tap QoS for new/topic"):
        tapped_topics(NS)


def test_the_tap_gets_the_latched_trip_of_a_node_started_before_it() -> None:
    """Real DDS: a publisher with the node's QoS publishes once, then the tap starts and gets it."""
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from npts_roll.ros.topic_tap import spin_tap, tapped_topics

    ns = f"/trip_tap_{int(time.time() * 1000) % 100000}"
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("latched_trip", context=context)
    try:
        qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pub = node.create_publisher(JointState, f"{ns}/trip/current", qos)
        msg = JointState()
        msg.header.frame_id = TRIP_ID
        msg.name = list(topics.TRIP_NAMES)
        msg.position = [0.62 if n == "patient.a8_m_s2" else math.nan for n in topics.TRIP_NAMES]
        pub.publish(msg)
        got: list[tuple[str, bytes]] = []
        state = DashboardState(ns)
        published: list[dict[str, object]] = []

        def on_message(topic: str, msgtype: str, raw: bytes, receive_ns: int) -> None:
            got.append((topic, raw))
            published.extend(m for c, m in state.on_message(topic, msgtype, raw, receive_ns) if c == TRIP_CHANNEL)

        deadline = time.monotonic() + 30
        # The publisher's process must answer discovery while the tap runs in this thread.
        from rclpy.executors import SingleThreadedExecutor

        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=lambda: [executor.spin_once(timeout_sec=0.05) for _ in range(600)
                                                   if not published], daemon=True)
        spinner.start()
        spin_tap(tapped_topics(ns), on_message, keep_going=lambda: not published and time.monotonic() < deadline)
        spinner.join(timeout=35)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    assert published, "the tap got no trip/current from a publisher started before it"
    assert published[0]["trip_id"] == TRIP_ID and published[0]["a8_m_s2"] == pytest.approx(0.62)


def test_the_metrics_channel_carries_the_patient_band_and_says_a_straddled_zone() -> None:
    names = topics.metrics_names()
    values = np.full(len(names), np.nan)
    for name, value in (("vertical.a_w_rms_m_s2", 3.31), ("band.a_w_rms_m_s2_low", 1.72),
                        ("band.a_w_rms_m_s2_high", 5.03), ("band.vdv_m_s175_low", 6.3), ("band.vdv_m_s175_high", 18.5),
                        ("band.health_zone_low", 1.0), ("band.health_zone_high", 2.0)):  # caution .. above
        values[names.index(name)] = value
    state = fed()
    published = state.on_message(f"{NS}/vibration/patient", topics.METRICS_TYPE, joint_state(names, values), T0_NS)
    [(_, message)] = [p for p in published if p[0] == "dashboard/metrics"]
    assert message["band"] == {"a_w_rms_m_s2": [1.72, 5.03], "vdv_m_s175": [6.3, 18.5],
                               "health_zone": "between caution and above"}
    values[names.index("band.health_zone_low")] = 2.0
    published = state.on_message(f"{NS}/vibration/patient", topics.METRICS_TYPE, joint_state(names, values), T0_NS + 1)
    [(_, message)] = [p for p in published if p[0] == "dashboard/metrics"]
    assert message["band"]["health_zone"] == "above"
