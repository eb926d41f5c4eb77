"""The node's trips: ``trip/current``, ``trip/end``, the journal and the trip's diagnostics.

A trip starts with the first answered sample and ends after ``trip.end_after_s`` without one, or
on the ``trip/end`` service (``std_srvs/srv/Trigger``). Its exposure is the pure
:class:`npts_roll.analysis.trip.TripExposure`, fed the same blocks of predictions as the monitor
(:meth:`TripKeeper.push`, in the executor, never on the IMU path). Every ``trip.sync_period_s``
the whole trip goes to the journal (:class:`npts_roll.io.journal.JournalWriter`, a thread of its
own), and once a second ``trip/current`` is published (layout in :mod:`npts_roll.io.topics`).

A node started with ``trip.journal_dir`` looks for the journal's open trip: written within
``trip.resume_within_s`` it is continued (its totals intact, one more session); older, it is
closed with that reason. A clean shutdown writes the trip and leaves it open, so a restart
continues it too. A journal that cannot be written (no directory, read-only, full) is counted,
said in ``/diagnostics`` (WARN, with the reason) and tried again at every period; the samples are
answered all the same.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import Any

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.clock import Clock
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ..analysis.trip import TripExposure
from ..core import patient
from ..core.errors import JournalError
from ..core.pipeline import Predictions
from ..io import topics
from ..io.journal import Journal, JournalWriter, TripRecord, trip_id
from ..jobs.settings import Settings, TripConfig

NS_PER_S = 1_000_000_000
#: Period of trip/current and of the silence check [s].
PUBLISH_PERIOD_S = 1.0
#: A trip begun this soon after one ended on request, and measured less than this, is dropped when
#: a weight arrives [s]: the samples between ``trip/end`` and ``start-trip``'s weight belong to no patient.
SLIVER_S = 1.0


class _Trip:
    """One trip in progress: its record's fixed part and its exposure."""

    def __init__(self, tid: str, started_wall_ns: int, exposure: TripExposure, settings: Mapping[str, Any],
                 sessions: int = 1, failures: int = 0, prior_counts: Mapping[str, int] | None = None) -> None:
        self.id = tid
        self.started_wall_ns = started_wall_ns
        self.exposure = exposure
        self.settings = dict(settings)
        self.sessions = sessions
        self.failures_before = failures
        #: Counts of the sessions before this one (the exposure's counts are rebuilt from them).
        self.prior_counts = dict(prior_counts or {})
        self.ended_wall_ns: int | None = None
        self.end_reason: str | None = None
        #: Whether the journal was handed this trip (a trip never written can be dropped).
        self.synced = False
        self.started_mono = time.monotonic()


class TripKeeper:
    """Trips of one node (see the module docstring); executor callbacks only.

    ``settings()``: the settings in force; ``counters()``: the pipeline's rejected and reset
    counts since the node started (read under the node's lock by the caller's function).
    """

    def __init__(self, node: Node, *, settings: Callable[[], Settings], counters: Callable[[], dict[str, int]],
                 qos: QoSProfile, clock: Clock) -> None:
        self._node = node
        self._settings = settings
        self._counters = counters
        self._log = node.get_logger()
        config = settings().trip
        self.trip: _Trip | None = None
        self.last: _Trip | None = None
        self._last_sample_mono = time.monotonic()
        self._last_sync_mono = time.monotonic()
        self._last_stamp_ns = 0
        self._count_base: dict[str, int] = {}
        self._ended_on_request_mono = -math.inf
        self.writer: JournalWriter | None = None
        self.resume_note = ""
        #: Blocks the trip's exposure failed on, and the last reason.
        self.failed_blocks = 0
        self.error = ""
        if config.journal_dir:
            self._resume(config)
            self.writer = JournalWriter(config.journal_dir)
            if self.trip is not None:  # the resumed trip's new session, recorded at once
                self._sync()
        self.pub = node.create_publisher(JointState, topics.TRIP_CURRENT, qos)
        self.msg = JointState()
        self.msg.name = list(topics.TRIP_NAMES)
        self.srv = node.create_service(Trigger, topics.TRIP_END, self._on_end)
        self.timer = node.create_timer(PUBLISH_PERIOD_S, self._on_tick, clock=clock)

    # --- resume ------------------------------------------------------------------------------

    def _resume(self, config: TripConfig) -> None:
        try:
            with Journal(config.journal_dir) as journal:
                record = journal.latest_open()
                if record is None:
                    return
                now = time.time_ns()
                down_s = (now - record.updated_wall_ns) / NS_PER_S
                if config.resume_within_s > 0 and 0 <= down_s <= config.resume_within_s:
                    exposure = TripExposure.from_state(record.exposure, self._settings().imu_rate_hz or None)
                    self.trip = _Trip(record.id, record.started_wall_ns, exposure, record.settings,
                                      sessions=record.sessions + 1, failures=record.journal_failures,
                                      prior_counts=exposure.counts)
                    self._count_base = self._counters()
                    self.resume_note = f"trip {record.id} resumed after {down_s:.1f} s down (session {self.trip.sessions})"
                    self._log.info(self.resume_note)
                    return
                reason = f"not resumed: the node was down {down_s:.0f} s (trip.resume_within_s {config.resume_within_s:g})"
                journal.write(_ended(record, reason))
                self.resume_note = f"trip {record.id} closed, {reason}"
                self._log.info(self.resume_note)
        except JournalError as exc:
            self.resume_note = f"no trip resumed: {exc}"
            self._log.warning(self.resume_note)
        except Exception as exc:
            self.resume_note = f"no trip resumed: the journal's open trip is unreadable: {exc}"
            self._log.warning(self.resume_note)

    # --- samples -----------------------------------------------------------------------------

    def push(self, pred: Predictions, settings: Settings | None = None) -> None:
        """A block of answered predictions (the executor's flush, outside the sample lock), made
        under ``settings`` (default: those in force; the node passes the old ones for the rows of a
        model it has just replaced)."""
        if len(pred) == 0:
            return
        self._last_sample_mono = time.monotonic()
        self._last_stamp_ns = int(pred.stamp_ns[-1])
        try:
            if self.trip is None:
                self._start(settings)
            assert self.trip is not None
            self._follow_patient(settings)
            assert self.trip is not None
            self.trip.exposure.push(pred)
        except Exception as exc:
            self.failed_blocks += 1
            if not self.error:
                self._log.error(f"trip exposure failed on a block, counted: {exc!r}")
            self.error = f"trip exposure failed: {exc!r}"

    def _follow_patient(self, settings: Settings | None = None) -> None:
        """The trip's patient segment follows the weight in the model (the rows pushed are the model's
        in force: the node hands the old model's rows over before it switches, see :meth:`push`)."""
        trip = self.trip
        assert trip is not None
        settings = settings or self._settings()
        mass, given = settings.params.m_kg, settings.patient_mass_kg is not None
        segments = trip.exposure.patients
        if segments and segments[-1].same_patient(mass, given):
            return
        after_end = trip.started_mono - self._ended_on_request_mono
        if (segments and not trip.synced and trip.exposure.measured_s < SLIVER_S and 0 <= after_end < SLIVER_S
                and trip.sessions == 1):
            self._log.info(f"trip {trip.id} dropped ({trip.exposure.measured_s:.2f} s between trip/end and the "
                           "next patient's weight)")
            self.trip = None
            self._start(settings)
            return
        if trip.exposure.set_patient(mass, given, wall_ns=time.time_ns()) and len(segments) > 1:
            self._log.info(f"trip {trip.id}: patient weight {mass:g} kg{'' if given else ' (not given)'} from now on, "
                           "a new segment (the model restarts)")

    def _start(self, settings: Settings | None = None) -> None:
        now = time.time_ns()
        settings = settings or self._settings()
        self.trip = _Trip(trip_id(now), now, TripExposure(settings.imu_rate_hz or None), _settings_json(settings))
        self.trip.exposure.set_patient(settings.params.m_kg, settings.patient_mass_kg is not None, wall_ns=now)
        self._count_base = self._counters()
        self._last_sync_mono = time.monotonic()
        self._log.info(f"trip {self.trip.id} started")

    def _update_counts(self) -> None:
        trip = self.trip
        if trip is None:
            return
        now = self._counters()
        counts = dict(trip.prior_counts)
        for key, value in now.items():
            delta = value - self._count_base.get(key, 0)
            if delta:
                counts[key] = counts.get(key, 0) + delta
        trip.exposure.counts = counts
        values = _settings_json(self._settings())
        if values != trip.settings:
            changed = sorted(k for k in values if values[k] != trip.settings.get(k) and k != "changed_during_trip")
            if changed:
                trip.settings = {**values, "changed_during_trip": sorted(set(trip.settings.get("changed_during_trip", []))
                                                                         | set(changed))}

    def end(self, reason: str) -> _Trip | None:
        """End the trip in progress (written at once); None when there is none."""
        trip = self.trip
        if trip is None:
            return None
        trip.ended_wall_ns = time.time_ns()
        trip.end_reason = reason
        self._sync()
        self._log.info(f"trip {trip.id} ended ({reason}): {_brief(trip.exposure.summary())}")
        self.last, self.trip = trip, None
        return trip

    # --- timer, service ----------------------------------------------------------------------

    def _on_tick(self) -> None:
        config = self._settings().trip
        now = time.monotonic()
        if self.trip is not None and now - self._last_sample_mono >= config.end_after_s:
            self.end(f"no answered sample for {config.end_after_s:g} s")
        elif self.trip is not None and now - self._last_sync_mono >= config.sync_period_s:
            self._sync()
        self._publish()

    def _on_end(self, request: Any, response: Any) -> Any:
        trip = self.end("ended on request (trip/end)")
        self._ended_on_request_mono = time.monotonic()
        if trip is None:
            response.success = False
            response.message = "no trip in progress"
        else:
            response.success = True
            s = trip.exposure.summary()
            recorded = "" if self.writer is None else " (journal: " + ("recorded" if self.writer.ok else
                                                                      f"NOT recorded: {self.writer.last_error}") + ")"
            response.message = f"trip {trip.id} ended: {_brief(s)}{recorded}"
        self._publish()
        return response

    def _sync(self) -> None:
        self._last_sync_mono = time.monotonic()
        trip = self.trip
        if trip is None:
            return
        self._update_counts()
        if self.writer is None:
            return
        summary = trip.exposure.summary()
        now = time.time_ns()
        record = TripRecord(
            id=trip.id, started_wall_ns=trip.started_wall_ns, updated_wall_ns=now, ended_wall_ns=trip.ended_wall_ns,
            end_reason=trip.end_reason, state="open" if trip.ended_wall_ns is None else "ended",
            node=self._node.get_fully_qualified_name(), settings=trip.settings, exposure=trip.exposure.state(),
            summary=summary, measured_s=trip.exposure.measured_s, wall_s=(now - trip.started_wall_ns) / NS_PER_S,
            sessions=trip.sessions, journal_failures=trip.failures_before + self.writer.failures)
        p = summary["patient"]
        trip.synced = True
        self.writer.submit(record, {"measured_s": summary["measured_s"], "a_w_rms_m_s2": p["a_w_rms_m_s2"],
                                    "vdv_m_s175": p["vdv_m_s175"], "a8_m_s2": p["a8_m_s2"]})

    def close(self) -> None:
        """At shutdown: the trip written (left open, so a restart continues it), the writer stopped."""
        if self.trip is not None:
            self._sync()
        if self.writer is not None:
            self.writer.close()

    # --- outputs -----------------------------------------------------------------------------

    def _publish(self) -> None:
        trip = self.trip or self.last
        msg = self.msg
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self._last_stamp_ns, NS_PER_S)
        msg.header.frame_id = trip.id if trip is not None else ""
        msg.position = self.values()
        self.pub.publish(msg)

    def values(self) -> list[float]:
        """trip/current's numbers, in :data:`topics.TRIP_NAMES` order."""
        trip = self.trip or self.last
        out: dict[str, float] = dict.fromkeys(topics.TRIP_NAMES, math.nan)
        state = "none" if trip is None else "open" if trip is self.trip else "ended"
        out["trip.state"] = float(topics.TRIP_STATES.index(state))
        if self.writer is not None:
            out["journal.ok"] = 1.0 if self.writer.ok else 0.0
            out["journal.writes"] = float(self.writer.writes)
            out["journal.failures"] = float(self.writer.failures)
        if trip is None:
            return [out[n] for n in topics.TRIP_NAMES]
        s = trip.exposure.summary()
        p, v, lat = s["patient"], s["axes"]["patient_vertical"], s["axes"]["patient_lateral"]
        end_ns = trip.ended_wall_ns or time.time_ns()
        out.update({
            "trip.start_unix_s": trip.started_wall_ns / NS_PER_S, "trip.measured_s": s["measured_s"],
            "trip.span_s": s["span_s"], "trip.wall_s": (end_ns - trip.started_wall_ns) / NS_PER_S,
            "trip.gap_s": s["gap_s"], "trip.sessions": float(trip.sessions), "trip.restarts": float(s["restarts"]),
            "trip.rejected": float(sum(n for k, n in s["counts"].items() if k.startswith("rejected."))),
            "trip.resets": float(sum(n for k, n in s["counts"].items() if k.startswith("resets."))),
            "vertical.mtvv_linear_m_s2": v["mtvv_linear_m_s2"], "vertical.peak_m_s2": v["peak_m_s2"],
            "vertical.crest_factor": v["crest_factor"],
            "lateral.a_w_rms_m_s2": lat["a_w_rms_m_s2"], "lateral.vdv_m_s175": lat["vdv_m_s175"],
            "patient.eu_zone": float(topics.TRIP_EU_ZONES.index(p["eu_zone"])),
            "patient.health_zone": float(topics.TRIP_HEALTH_ZONES.index(p["health_zone"])),
        })
        for key in ("a_w_rms_m_s2", "vdv_m_s175", "total_value_m_s2", "total_vdv_m_s175", "a8_m_s2",
                    "time_above_action_s", "time_to_action_s"):
            out[f"patient.{key}"] = float(p[key])
        for key, value in s["transmission"].items():
            if isinstance(value, float):
                out[f"transmission.{key}"] = value
        if trip.exposure.patients:
            out["patient.mass_kg"] = trip.exposure.patients[-1].mass_kg
            out["patient.weight_given"] = 1.0 if trip.exposure.patients[-1].given else 0.0
        out["patient.weight_segments"] = float(len(s["patient_segments"]))
        return [out[n] for n in topics.TRIP_NAMES]

    def take_up_weight(self, settings: Settings) -> None:
        """A node restarted without a weight takes the resumed trip's up again (its own parameter)."""
        kg = self.resumed_weight_kg
        if kg is not None and settings.patient_mass_kg is None:
            self._log.info(f"{patient.PARAM} {kg:g} kg taken up from the resumed trip")
            self._node.set_parameters([Parameter(patient.PARAM, Parameter.Type.DOUBLE, kg)])

    @property
    def resumed_weight_kg(self) -> float | None:
        """The weight given to the trip resumed from the journal (a restarted node takes it up again)."""
        trip = self.trip
        if trip is None or trip.sessions < 2 or not trip.exposure.patients or not trip.exposure.patients[-1].given:
            return None
        return trip.exposure.patients[-1].mass_kg

    def annotate(self, status: DiagnosticStatus) -> None:
        """The trip's state in the node's DiagnosticStatus; WARN while the journal fails."""
        trip = self.trip or self.last
        state = "none" if trip is None else "open" if trip is self.trip else "ended"
        values = [KeyValue(key="trip.state", value=state), KeyValue(key="trip.id", value=trip.id if trip else "")]
        if trip is not None:
            values.append(KeyValue(key="trip.measured_s", value=f"{trip.exposure.measured_s:.1f}"))
            values.append(KeyValue(key="trip.sessions", value=str(trip.sessions)))
        if self.writer is None:
            values.append(KeyValue(key="trip.journal", value="off (trip.journal_dir is empty): trips are not recorded"))
        else:
            w = self.writer
            values.append(KeyValue(key="trip.journal", value="ok" if w.ok else f"failing: {w.last_error}"))
            values.append(KeyValue(key="trip.journal_writes", value=str(w.writes)))
            values.append(KeyValue(key="trip.journal_failures", value=str(w.failures)))
            if not w.ok:
                if status.level < DiagnosticStatus.WARN:
                    status.level = DiagnosticStatus.WARN
                status.message = (f"{status.message}; " if status.message else "") + \
                    f"trip not recorded: {w.last_error}"
        if self.resume_note:
            values.append(KeyValue(key="trip.resume", value=self.resume_note))
        if self.error:
            values.append(KeyValue(key="trip.failed_blocks", value=f"{self.failed_blocks}: {self.error}"))
        status.values = [*status.values, *values]


def _settings_json(settings: Settings) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.values.items()}


def _ended(record: TripRecord, reason: str) -> TripRecord:
    return TripRecord(**{**record.__dict__, "state": "ended", "end_reason": reason,
                         "ended_wall_ns": record.updated_wall_ns})


def _brief(s: dict[str, Any]) -> str:
    p = s["patient"]
    return (f"measured {s['measured_s']:.1f} s, patient a_w {p['a_w_rms_m_s2']:.3g} m/s^2, VDV {p['vdv_m_s175']:.3g} "
            f"m/s^1.75, A(8) {p['a8_m_s2']:.3g} m/s^2 ({p['eu_zone']})")
