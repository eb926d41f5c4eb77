"""What the dashboard shows, as JSON: the node's topics decoded into plot-ready messages.

Fed with the raw CDR of the node's topics (:meth:`DashboardState.on_message`) and a clock
(:meth:`DashboardState.on_tick`), it returns the JSON messages to publish, each on one of the
channels of :data:`JSON_CHANNELS`. Decoding goes through the topic contract
(:mod:`npts_roll.io.topics`: PSD layout, metric names, enumerations, diagnostics keys) and the
project's CDR decoder (:func:`npts_roll.io.cdr.decode_message`), as the terminal monitor reads
them. No server, no ROS: the Foxglove side is :mod:`npts_roll.dashboard.server`.

Messages (every number has its unit in its name or in ``units``; NaN is sent as ``null``):

* ``dashboard/accel`` about 10 times a second: the patient's and the NPTS's vertical acceleration
  (``linear.z``, up +, m/s^2) since the last message, decimated for display to the smallest and
  largest value of each 20 ms of stamp time (two points per block, in time order), so a 1 kHz
  signal is drawn as its true envelope with 100 points a second instead of 1000;
* ``dashboard/psd/<key>`` per spectrum: ``frequency_hz``, ``psd``, ``units``, ``peak_hz``,
  ``nyquist_hz``, ``content_max_hz`` (where it falls 40 dB below its peak), ``axis_max_hz`` (where a
  plot of all four should end: :func:`psd_axis_max_hz`), and
  ``log10_frequency_hz``, ``log10_psd`` for plot panels that have no log axes;
* ``dashboard/metrics``: the patient's ISO 2631-1 metrics per axis, the health guidance caution
  zone and the comfort reaction of the vibration total value;
* ``dashboard/trip`` on each ``trip/current``: the trip's totals (A(8) and VDV against the EU
  action and limit values, time above the action value, total value, EU and health zones as names
  and as indices into ``topics.TRIP_EU_ZONES`` / ``TRIP_HEALTH_ZONES``, measured and wall time,
  sessions, trip id) and whether the node's journal records it (``not_recorded``: why not);
* ``dashboard/status`` on each diagnostics message of the node and at least once a second: level,
  message, input rate, the node's warnings, and the alerts (threshold crossings, node gone).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

from ..analysis.exposure_limits import (
    EU_ACTION_A8_M_S2,
    EU_ACTION_VDV_M_S175,
    EU_LIMIT_A8_M_S2,
    EU_LIMIT_VDV_M_S175,
)
from ..core.errors import NptsRollError, ParameterError
from ..io import topics
from ..io.cdr import decode_message

ACCEL_CHANNEL: Final = "dashboard/accel"
METRICS_CHANNEL: Final = "dashboard/metrics"
STATUS_CHANNEL: Final = "dashboard/status"
TRIP_CHANNEL: Final = "dashboard/trip"
PSD_CHANNELS: Final[Mapping[str, str]] = {key: f"dashboard/psd/{key}" for key in topics.PSD_TOPICS}
#: Every JSON channel, relative to the node's namespace like the node's own topics.
JSON_CHANNELS: Final = (ACCEL_CHANNEL, *PSD_CHANNELS.values(), METRICS_CHANNEL, TRIP_CHANNEL, STATUS_CHANNEL)

#: Stamp-time block of the display decimation [ns]: a min and a max per block.
ENVELOPE_BLOCK_NS: Final = 20_000_000
#: Least time between two ``dashboard/accel`` messages [ns].
ACCEL_PERIOD_NS: Final = 100_000_000
#: Least time between two ``dashboard/status`` messages without diagnostics [ns].
STATUS_PERIOD_NS: Final = 1_000_000_000
#: Diagnostics come at 1 Hz; this long without them, the node is reported gone [s].
DIAGNOSTICS_STALE_S: Final = 3.0
#: The node answers every floor/imu sample on patient/accel; this long without one, the numbers
#: shown are no longer live (no input, or the node stopped answering) [s].
SAMPLES_STALE_S: Final = 2.0
#: Metrics come at the node's psd_rate_hz; this many periods without one (at least
#: DIAGNOSTICS_STALE_S), the exposure shown is no longer live.
METRICS_STALE_PERIODS: Final = 3.0
LEVEL_NAMES: Final[Mapping[int, str]] = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
#: What the page's level pill says when an alert is up, whatever the node's own level: an "OK"
#: beside a red alert reads as "all is well" (the node's level is about its pipeline, not the patient).
ALERT_LEVEL: Final = ("ALERT", 2)
#: A PSD's content ends where it falls this far below its own peak (-40 dB) for good; the page's
#: frequency axis ends there, at least at the ISO 2631-1 band's top, never past Nyquist.
PSD_CONTENT_FLOOR: Final = 1e-4
ISO_BAND_TOP_HZ: Final = 80.0
#: The EU Directive 2002/44/EC values the trip's A(8) and VDV are shown against (analysis.exposure_limits).
EU_VALUES: Final[Mapping[str, Mapping[str, float]]] = {
    "a8_m_s2": {"action": EU_ACTION_A8_M_S2, "limit": EU_LIMIT_A8_M_S2},
    "vdv_m_s175": {"action": EU_ACTION_VDV_M_S175, "limit": EU_LIMIT_VDV_M_S175},
}
#: Prefix of diagnostics values that are caveats on the numbers in their own words (``caveat.<what>``).
DIAG_CAVEAT_PREFIX: Final = "caveat."


#: ISO 2631-1:1997 Annex C.2.3, approximate comfort reactions in public transport, by the
#: vibration total value [m/s^2]; the ranges overlap on purpose (the standard's own table).
COMFORT_SCALE: Final = (
    (0.0, 0.315, "not uncomfortable"),
    (0.315, 0.63, "a little uncomfortable"),
    (0.5, 1.0, "fairly uncomfortable"),
    (0.8, 1.6, "uncomfortable"),
    (1.25, 2.5, "very uncomfortable"),
    (2.0, math.inf, "extremely uncomfortable"),
)


def comfort_reaction(total_m_s2: float) -> str | None:
    """The Annex C.2.3 reaction(s) whose range holds ``total_m_s2``: "fairly uncomfortable to
    uncomfortable" where two overlap; None for NaN. An indicator for a neonate, not a verdict."""
    if not math.isfinite(total_m_s2) or total_m_s2 < 0:
        return None
    names = [name for lo, hi, name in COMFORT_SCALE if lo <= total_m_s2 < hi]
    return " to ".join(names)


def unit_of(field_name: str) -> str:
    """The unit a metric field's name carries (``vdv_m_s175`` -> ``m/s^1.75``)."""
    for suffix, unit in (("_m_s2", "m/s^2"), ("_m_s175", "m/s^1.75"), ("_hz", "Hz"), ("_s", "s")):
        if field_name.endswith(suffix):
            return unit
    return "1"


def content_max_hz(freq_hz: Sequence[float], psd: Sequence[float], floor: float = PSD_CONTENT_FLOOR) -> float:
    """The highest frequency at or above 0.5 Hz where ``psd`` is still within ``floor`` of its peak
    there (NaN for a spectrum with no finite positive bin): above it the spectrum is the window's
    leakage and the sensor's noise, and a plot axis that runs on to Nyquist shows nothing but that."""
    bins = [(f, p) for f, p in zip(freq_hz, psd, strict=True) if f >= 0.5 and math.isfinite(p) and p > 0]
    if not bins:
        return math.nan
    peak = max(p for _, p in bins)
    return max(f for f, p in bins if p >= floor * peak)


def psd_axis_max_hz(messages: Sequence[Mapping[str, Any]]) -> float | None:
    """Where the page's frequency axis ends for these ``dashboard/psd`` messages: the highest content
    of any (:func:`content_max_hz`), at least the ISO 2631-1 band's top (80 Hz), never past the
    lowest Nyquist; None without a spectrum."""
    nyquist = [m["nyquist_hz"] for m in messages if m.get("nyquist_hz")]
    if not nyquist:
        return None
    content = [m["content_max_hz"] for m in messages if m.get("content_max_hz")]
    return min(min(nyquist), max([ISO_BAND_TOP_HZ, *content]))


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a number not known is null."""
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class Thresholds:
    """The patient's exposure above which the dashboard raises an alert (None: no alert)."""

    a_w_m_s2: float | None = None
    vdv_m_s175: float | None = None

    def __post_init__(self) -> None:
        for name, value in (("--alert-a-w", self.a_w_m_s2), ("--alert-vdv", self.vdv_m_s175)):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{name} must be a positive number, got {value}")


class Envelope:
    """Display decimation: the smallest and largest value of each block of stamp time, in order."""

    def __init__(self, block_ns: int = ENVELOPE_BLOCK_NS) -> None:
        self.block_ns = block_ns
        self._block: int | None = None
        self._lo: tuple[int, float] = (0, math.inf)
        self._hi: tuple[int, float] = (0, -math.inf)
        self.t_s: list[float] = []
        self.values: list[float] = []

    def push(self, stamp_ns: int, value: float) -> None:
        if not math.isfinite(value):
            return
        block = stamp_ns // self.block_ns
        if block != self._block:
            self._finish()
            self._block = block
        if value < self._lo[1]:
            self._lo = (stamp_ns, value)
        if value > self._hi[1]:
            self._hi = (stamp_ns, value)

    def _finish(self) -> None:
        if self._block is None:
            return
        points = sorted({self._lo, self._hi})
        for stamp_ns, value in points:
            self.t_s.append(stamp_ns / 1e9)
            self.values.append(value)
        self._block = None
        self._lo, self._hi = (0, math.inf), (0, -math.inf)

    def take(self) -> tuple[list[float], list[float]]:
        """The finished blocks' points since the last take (the open block stays open)."""
        out = self.t_s, self.values
        self.t_s, self.values = [], []
        return out


@dataclass
class _Rate:
    """Messages per second of wall time over the last few seconds.

    Counted over the window rather than from the first to the last arrival in it: the messages
    come in bursts (the tap takes what queued every 10 ms), which read a 500 Hz node as up to
    507 Hz, and a stopped one kept its last rate until the window held one message. After a stop
    the rate falls to 0 over the window.
    """

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self.times: deque[float] = deque()
        self.first_s: float | None = None

    def add(self, now_s: float) -> None:
        if self.first_s is None:
            self.first_s = now_s
        self.times.append(now_s)
        self._cut(now_s)

    def _cut(self, now_s: float) -> None:
        cut = now_s - self.window_s
        while self.times and self.times[0] < cut:
            self.times.popleft()

    def hz(self, now_s: float) -> float:
        self._cut(now_s)
        if self.first_s is None or not self.times:
            return 0.0
        if now_s - self.first_s >= self.window_s:
            return len(self.times) / self.window_s
        t = self.times
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0


Published = list[tuple[str, dict[str, Any]]]


class DashboardState:
    """The latest of every topic, turned into the JSON messages of :data:`JSON_CHANNELS`."""

    def __init__(self, namespace: str = "", thresholds: Thresholds | None = None) -> None:
        self.namespace = namespace
        self.thresholds = thresholds or Thresholds()
        self.diagnostic_name = topics.diagnostic_name(topics.join_namespace(namespace, topics.NODE_NAME).lstrip("/"))
        ns = lambda name: topics.join_namespace(namespace, name)  # noqa: E731
        self._accel = {ns(topics.PATIENT_ACCEL): "patient", ns(topics.NPTS_ACCEL): "npts"}
        self._psd = {ns(topic): key for key, topic in topics.PSD_TOPICS.items()}
        self._metrics_topic = ns(topics.VIBRATION_PATIENT)
        self._trip_topic = ns(topics.TRIP_CURRENT)
        self.trip: dict[str, float] = {}
        self.psd_latest: dict[str, dict[str, Any]] = {}
        self.trip_id = ""
        self.trip_wall_s: float | None = None
        self.ever_live = False
        self._imu_topic = ns(topics.IMU)
        self.envelopes = {body: Envelope() for body in self._accel.values()}
        self.metrics: dict[str, float] = {}
        self.diag: dict[str, Any] | None = None
        self.diag_wall_s: float | None = None
        self.samples_wall_s: float | None = None  # the last patient/accel received
        self.metrics_wall_s: float | None = None  # the last vibration/patient received
        self.decode_errors: dict[str, str] = {}
        self.started_s = time.time()
        self._imu_rate = _Rate()
        self._output_rate = _Rate()
        self._next_accel_ns = 0
        self._next_status_ns = 0

    # --- in --------------------------------------------------------------------------------------

    def on_message(self, topic: str, msgtype: str, raw: bytes, receive_ns: int) -> Published:
        """The JSON messages ``raw`` (a message of ``topic``) gives now; [] for most."""
        now_s = receive_ns / 1e9
        try:
            if topic in self._accel:
                self._on_accel(self._accel[topic], raw, now_s)
                return self._accel_due(receive_ns)
            if topic == self._imu_topic:
                self._imu_rate.add(now_s)
                return []
            if topic in self._psd:
                channel, message = self._on_psd(self._psd[topic], raw)
                self.psd_latest[message["key"]] = message
                message["axis_max_hz"] = psd_axis_max_hz(list(self.psd_latest.values()))
                return [(channel, message)]
            if topic == self._metrics_topic:
                published = self._on_metrics(raw)
                self.metrics_wall_s = now_s
                return [published]
            if topic == self._trip_topic:
                self._on_trip(raw)
                self.trip_wall_s = now_s
                return [(TRIP_CHANNEL, self.trip_message())]
            if topic == topics.DIAGNOSTICS:
                return self._on_diagnostics(raw, receive_ns)
        except (NptsRollError, AttributeError, ValueError, TypeError) as exc:
            # A message that is no well-formed instance of its type is reported, never fatal.
            self.decode_errors[topic] = f"{type(exc).__name__}: {exc}"
        return []

    def on_tick(self, now_ns: int) -> Published:
        out = self._accel_due(now_ns)
        if now_ns >= self._next_status_ns:
            out.append((STATUS_CHANNEL, self.status(now_ns / 1e9)))
            self._next_status_ns = now_ns + STATUS_PERIOD_NS
        return out

    def _on_accel(self, body: str, raw: bytes, now_s: float) -> None:
        msg: Any = decode_message(raw, topics.ACCEL_TYPE)
        stamp_ns = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        self.envelopes[body].push(stamp_ns, float(msg.accel.linear.z))
        if body == "patient":
            self._output_rate.add(now_s)
            self.samples_wall_s = now_s

    def _accel_due(self, now_ns: int) -> Published:
        if now_ns < self._next_accel_ns:
            return []
        self._next_accel_ns = now_ns + ACCEL_PERIOD_NS
        series = {body: env.take() for body, env in self.envelopes.items()}
        if not any(t for t, _ in series.values()):
            return []
        out: dict[str, Any] = {"units": "m/s^2", "quantity": "vertical acceleration (linear.z, up +)",
                               "decimation": f"min and max per {ENVELOPE_BLOCK_NS / 1e6:g} ms of stamp time"}
        for body, (t_s, values) in series.items():
            out[body] = {"t_s": t_s, "z_m_s2": values}
        return [(ACCEL_CHANNEL, out)]

    def _on_psd(self, key: str, raw: bytes) -> tuple[str, dict[str, Any]]:
        msg: Any = decode_message(raw, topics.PSD_TYPE)
        dims = [(str(d.label), int(d.size), int(d.stride)) for d in msg.layout.dim]
        psd = topics.decode_psd(dims, [float(v) for v in msg.data], int(msg.layout.data_offset))
        return PSD_CHANNELS[key], {
            "key": key,
            "quantity": psd.quantity,
            "units": psd.units,
            "frequency_hz": list(psd.freq_hz),
            "psd": [finite_or_none(p) for p in psd.psd],
            "peak_hz": finite_or_none(psd.peak_hz()),
            "df_hz": finite_or_none(psd.df_hz),
            "nyquist_hz": finite_or_none(psd.freq_hz[-1]) if psd.freq_hz else None,
            "content_max_hz": finite_or_none(content_max_hz(psd.freq_hz, psd.psd)),
            # For plot panels without log axes (Foxglove's Plot): the paper's Fig. 5 as log10-log10.
            "log10_frequency_hz": [_log10(f) for f in psd.freq_hz],
            "log10_psd": [_log10(p) for p in psd.psd],
        }

    def _on_metrics(self, raw: bytes) -> tuple[str, dict[str, Any]]:
        msg: Any = decode_message(raw, topics.METRICS_TYPE)
        self.metrics = dict(zip((str(n) for n in msg.name), (float(v) for v in msg.position), strict=False))
        return METRICS_CHANNEL, self.metrics_message(int(msg.header.stamp.sec) + int(msg.header.stamp.nanosec) / 1e9)

    def _on_trip(self, raw: bytes) -> None:
        msg: Any = decode_message(raw, topics.TRIP_CURRENT_TYPE)
        self.trip = dict(zip((str(n) for n in msg.name), (float(v) for v in msg.position), strict=False))
        self.trip_id = str(msg.header.frame_id)

    def _on_diagnostics(self, raw: bytes, receive_ns: int) -> Published:
        msg: Any = decode_message(raw, topics.DIAGNOSTICS_TYPE)
        mine = [s for s in msg.status if str(s.name) == self.diagnostic_name]
        if not mine:
            return []
        status = mine[-1]
        self.diag = {"level": int(status.level), "message": str(status.message),
                     "values": {str(kv.key): str(kv.value) for kv in status.values}}
        self.diag_wall_s = receive_ns / 1e9
        self._next_status_ns = receive_ns + STATUS_PERIOD_NS
        return [(STATUS_CHANNEL, self.status(receive_ns / 1e9))]

    # --- out -------------------------------------------------------------------------------------

    def metrics_message(self, stamp_s: float) -> dict[str, Any]:
        m = self.metrics
        out: dict[str, Any] = {"stamp_s": stamp_s}
        units: dict[str, str] = {}
        enums = topics.enum_codes()
        for axis, weighting in topics.AXIS_WEIGHTING.items():
            values: dict[str, Any] = {"weighting": weighting}
            for field_name, kind, _ in topics.metric_fields():
                value = m.get(topics.metric_name(axis, field_name), math.nan)
                if kind == "enum":
                    values[field_name] = topics.decode_enum(topics.metric_name(axis, field_name), value)
                elif kind == "bool":
                    values[field_name] = None if not math.isfinite(value) else bool(value)
                else:
                    values[field_name] = finite_or_none(value)
                    units[field_name] = unit_of(field_name)
            out[axis] = values
        vertical = m.get("vertical.a_w_rms_m_s2", math.nan)
        lateral = m.get("lateral.a_w_rms_m_s2", math.nan)
        # ISO 2631-1 6.5: the vibration total value of the axes measured, k = 1 for both.
        total = math.hypot(*(v for v in (vertical, lateral) if math.isfinite(v))) if math.isfinite(vertical) else math.nan
        out["total_a_w_m_s2"] = finite_or_none(total)
        out["comfort"] = comfort_reaction(total)
        out["peak_hz"] = {key: finite_or_none(m.get(topics.peak_metric_name(key), math.nan)) for key in topics.PSD_TOPICS}
        out["band"] = topics.decode_band(m)  # what the unknown mattress leaves (docs/model.md, the patient band)
        units["total_a_w_m_s2"] = "m/s^2"
        out["units"] = units
        out["enumerations"] = {name: list(codes) for name, codes in enums.items()}
        return out

    def trip_message(self) -> dict[str, Any]:
        """``dashboard/trip``: the node's trip as ``trip/current`` and ``/diagnostics`` say it."""
        t = self.trip
        get = lambda name: finite_or_none(t.get(name, math.nan))  # noqa: E731

        def index(name: str, codes: Sequence[str]) -> tuple[int | None, str | None]:
            value = t.get(name, math.nan)
            if not math.isfinite(value) or not 0 <= int(value) < len(codes):
                return None, None
            return int(value), codes[int(value)]

        state_index, state = index("trip.state", topics.TRIP_STATES)
        eu_index, eu_zone = index("patient.eu_zone", topics.TRIP_EU_ZONES)
        health_index, health_zone = index("patient.health_zone", topics.TRIP_HEALTH_ZONES)
        start = get("trip.start_unix_s")
        journal = self._journal()
        out: dict[str, Any] = {
            "trip_id": self.trip_id or None,
            "state": state, "state_index": state_index,
            "start_utc": None if start is None else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)),
            "eu_zone": eu_zone, "eu_zone_index": eu_index,
            "health_zone": health_zone, "health_zone_index": health_index,
            "eu_values": {name: dict(values) for name, values in EU_VALUES.items()},
            **journal,
        }
        for name in topics.TRIP_NAMES:
            group, field_name = name.split(".", 1)
            if name in ("trip.state", "patient.eu_zone", "patient.health_zone") or group == "journal":
                continue
            out.setdefault(group, {})[field_name] = get(name)
        for group in ("trip", "patient"):
            for key, value in out.pop(group, {}).items():
                out[key] = value
        for key in ("sessions", "restarts", "rejected", "resets"):
            if out.get(key) is not None:
                out[key] = int(out[key])
        out["units"] = {key: unit_of(key) for key in (n.split(".", 1)[1] for n in topics.TRIP_NAMES) if unit_of(key) != "1"}
        return out

    def _journal(self) -> dict[str, Any]:
        """Whether the node's journal records the trip: ``recorded`` True/False/None (unknown),
        ``journal`` ok/failing/off/unknown, ``not_recorded`` the reason when it does not."""
        values = (self.diag or {}).get("values", {})
        said = str(values.get("trip.journal", ""))
        ok = self.trip.get("journal.ok", math.nan)
        writes, failures = self.trip.get("journal.writes", math.nan), self.trip.get("journal.failures", math.nan)
        counts = {"journal_writes": int(writes) if math.isfinite(writes) else None,
                  "journal_failures": int(failures) if math.isfinite(failures) else None}
        if said.startswith("failing"):
            return {"recorded": False, "journal": "failing", "not_recorded": said.partition(":")[2].strip()
                    or "the journal fails", **counts}
        if ok == 0.0:
            return {"recorded": False, "journal": "failing",
                    "not_recorded": "the node's journal failed to write the trip"
                    + (f" ({counts['journal_failures']} failed writes)" if counts["journal_failures"] else ""),
                    **counts}
        if said.startswith("off") or (said == "" and self.trip and not math.isfinite(ok)):
            return {"recorded": False, "journal": "off",
                    "not_recorded": "the node runs without trip.journal_dir: the trip is in its memory only and a "
                                    "restart loses it", **counts}
        if ok == 1.0 or said == "ok":
            return {"recorded": True, "journal": "ok", "not_recorded": None, **counts}
        return {"recorded": None, "journal": "unknown", "not_recorded": None, **counts}

    def caveats(self) -> list[str]:
        """What the node says limits its numbers, one line each: its warnings (gravity and mounting,
        lost or rejected samples, no input), a band-limited metric (a low IMU rate), and every
        ``caveat.<what>`` diagnostics value (missing channels, say) in its own words."""
        out: list[str] = []
        diag = self.diag
        values: Mapping[str, str] = diag["values"] if diag else {}
        if diag is not None and diag["level"] != 0:
            out += [part for part in str(diag["message"]).split("; ") if part]
        if values.get("gravity.ok") == "false" and not any("gravity" in c for c in out):
            out.append(f"gravity is on {values.get('gravity.sensor_axis', '?')} of the sensor, "
                       f"{values.get('gravity.angle_from_up_deg', '?')} deg from vehicle up: the mounting is wrong "
                       "or unknown, and so are the directions of the numbers")
        out += [f"{key[len(DIAG_CAVEAT_PREFIX):].replace('_', ' ')}: {value}" for key, value in sorted(values.items())
                if key.startswith(DIAG_CAVEAT_PREFIX)]
        for axis in topics.AXIS_WEIGHTING:
            band = self.metrics.get(topics.metric_name(axis, "band_limit_hz"), math.nan)
            full = self.metrics.get(topics.metric_name(axis, "full_band"), math.nan)
            if full == 0.0 and math.isfinite(band):
                rate = _float(values.get(topics.DIAG_INPUT_RATE))
                at = f" (IMU at {rate:.0f} Hz)" if rate else ""
                out.append(f"{axis} metrics band-limited to {band:.3g} Hz{at}: not the full ISO 2631-1 band "
                           "0.5-80 Hz, compare like with like")
        return out

    def alerts(self, stale_for_s: float | None = None) -> list[str]:
        """The patient's exposure above the user's thresholds, one line each; with ``stale_for_s``
        (the values are not live), each line says how old its value is."""
        out = []
        th = self.thresholds
        old = "" if stale_for_s is None else f" (last value, {stale_for_s:.0f} s old: not live)"
        for axis in topics.AXIS_WEIGHTING:
            for value_name, limit, unit, label in (("a_w_rms_m_s2", th.a_w_m_s2, "m/s^2", "a_w"),
                                                   ("vdv_m_s175", th.vdv_m_s175, "m/s^1.75", "VDV")):
                value = self.metrics.get(topics.metric_name(axis, value_name), math.nan)
                if limit is not None and math.isfinite(value) and value > limit:
                    out.append(f"patient {axis} {label} {value:.3g} {unit} is above the alert threshold "
                               f"{limit:g} {unit}{old}")
        return out

    def not_live(self, now_s: float) -> str | None:
        """Why the numbers shown are not live as of ``now_s`` (None: they are).

        Live means the node reports (diagnostics), answers samples (patient/accel) and publishes
        its exposure (vibration/patient): a node that died, an IMU that stopped, a dashboard that
        lost the node each leave the last values in place, and they must not read as current.
        """
        where = f" in {self.namespace}" if self.namespace.strip("/") else ""
        if self.diag_wall_s is None:
            return f"no diagnostics from {self.diagnostic_name}: is roll_node running{where}?"
        if (age := now_s - self.diag_wall_s) > DIAGNOSTICS_STALE_S:
            return f"no diagnostics from {self.diagnostic_name} for {age:.0f} s: has roll_node stopped?"
        if self.samples_wall_s is None:
            return "no samples answered yet (no input on floor/imu?)"
        if (age := now_s - self.samples_wall_s) > SAMPLES_STALE_S:
            return f"no samples answered for {age:.0f} s (no input on floor/imu?)"
        if self.metrics_wall_s is None:
            return None  # none shown yet, so none stale: the node is still gathering its first
        period_s = _psd_period_s((self.diag or {}).get("values", {}))
        if (age := now_s - self.metrics_wall_s) > max(DIAGNOSTICS_STALE_S, METRICS_STALE_PERIODS * period_s):
            return f"no exposure metrics for {age:.0f} s"
        return None

    def stale_since(self, now_s: float) -> float | None:
        """When the numbers stopped being live (wall clock [s]): the last arrival of the first stream
        that went quiet (diagnostics, samples, metrics). None while live, and when the dashboard never
        saw them live: then nobody here knows since when."""
        if not self.ever_live or self.not_live(now_s) is None:
            return None
        overdue = []
        if self.diag_wall_s is not None and now_s - self.diag_wall_s > DIAGNOSTICS_STALE_S:
            overdue.append(self.diag_wall_s)
        if self.samples_wall_s is not None and now_s - self.samples_wall_s > SAMPLES_STALE_S:
            overdue.append(self.samples_wall_s)
        if self.metrics_wall_s is not None:
            period_s = _psd_period_s((self.diag or {}).get("values", {}))
            if now_s - self.metrics_wall_s > max(DIAGNOSTICS_STALE_S, METRICS_STALE_PERIODS * period_s):
                overdue.append(self.metrics_wall_s)
        return min(overdue) if overdue else now_s

    def status(self, now_s: float) -> dict[str, Any]:
        """Level, message, input rate, warnings and alerts as of ``now_s`` (wall clock [s]).

        With the node's diagnostics stale, nothing of them is passed on as current: the level is
        None ("NO NODE") and the rates and counters are null, so a page cannot show the last
        "OK, 500 Hz" of a node that has gone.
        """
        warnings: list[str] = []
        age = None if self.diag_wall_s is None else max(0.0, now_s - self.diag_wall_s)
        diag = self.diag if age is not None and age <= DIAGNOSTICS_STALE_S else None
        values: Mapping[str, str] = diag["values"] if diag else {}
        not_live = self.not_live(now_s)
        if diag is None:
            if now_s - self.started_s > DIAGNOSTICS_STALE_S or self.diag is not None:
                warnings.append(str(not_live))
        elif diag["level"] != 0:
            warnings += [part for part in str(diag["message"]).split("; ") if part]
        warnings += [f"{topic}: {reason}" for topic, reason in sorted(self.decode_errors.items())]
        # Not live, the metrics shown are as old as the older of the last sample answered (a node
        # without input republishes the same values) and the last metrics (a restarted node that
        # has not published its own yet).
        seen = [t for t in (self.samples_wall_s, self.metrics_wall_s) if t is not None]
        last_s = min(seen) if seen else None
        stale_for_s = max(0.0, now_s - last_s) if not_live is not None and last_s is not None else None
        alerts = self.alerts(stale_for_s)
        level = diag["level"] if diag else None
        level_name = LEVEL_NAMES.get(level, str(level)) if level is not None else "NO NODE"
        if not_live is None:
            self.ever_live = True
        since = self.stale_since(now_s)
        caveats = self.caveats()
        return {
            "node": self.diagnostic_name,
            "namespace": self.namespace.rstrip("/") or "/",
            "level": level,
            "level_name": level_name,
            # The one level the page shows: an alert outranks the node's own (see ALERT_LEVEL).
            "shown_level_name": ALERT_LEVEL[0] if alerts else level_name,
            "shown_severity": ALERT_LEVEL[1] if alerts else level,
            "ever_live": self.ever_live,
            "stale_since_unix_s": since,
            "stale_for_s": None if since is None else max(0.0, now_s - since),
            "caveats": caveats,
            "message": diag["message"] if diag else (not_live or ""),
            "live": not_live is None,
            "not_live": not_live,
            "diagnostics_age_s": age,
            "samples_age_s": None if self.samples_wall_s is None else max(0.0, now_s - self.samples_wall_s),
            "metrics_age_s": None if self.metrics_wall_s is None else max(0.0, now_s - self.metrics_wall_s),
            "input_rate_hz": _float(values.get(topics.DIAG_INPUT_RATE)),
            "tapped_imu_rate_hz": self._imu_rate.hz(now_s),
            "output_rate_hz": self._output_rate.hz(now_s),
            "received": _int(values.get(topics.DIAG_RECEIVED)),
            "answered": _int(values.get(topics.DIAG_ANSWERED)),
            "keeps_up": values.get(topics.DIAG_KEEPS_UP),
            "values": dict(values),
            "warnings": warnings,
            "alerts": alerts,
            "thresholds": {"a_w_m_s2": self.thresholds.a_w_m_s2, "vdv_m_s175": self.thresholds.vdv_m_s175},
            "units": {"input_rate_hz": "Hz", "tapped_imu_rate_hz": "Hz", "output_rate_hz": "Hz",
                      "diagnostics_age_s": "s", "samples_age_s": "s", "metrics_age_s": "s", "stale_for_s": "s",
                      "stale_since_unix_s": "s"},
        }


def _psd_period_s(values: Mapping[str, str]) -> float:
    """The node's spectra/metrics period [s] from its ``params.psd`` diagnostics value
    (``... rate_hz=1 ...``); 1 s when it is not there."""
    for part in str(values.get("params.psd", "")).split():
        if part.startswith("rate_hz="):
            rate_hz = _float(part[len("rate_hz="):])
            if rate_hz is not None and rate_hz > 0:
                return 1.0 / rate_hz
    return 1.0


def _log10(value: float) -> float | None:
    return math.log10(value) if value > 0 and math.isfinite(value) else None


def _float(text: str | None) -> float | None:
    try:
        return finite_or_none(float(text)) if text is not None else None
    except ValueError:
        return None


def _int(text: str | None) -> int | None:
    try:
        return int(text) if text is not None else None
    except ValueError:
        return None


def schema_of(channel: str) -> dict[str, Any]:
    """A JSON schema (draft 2020-12) naming the fields of a dashboard channel, for Foxglove's
    message path completion; the values are loose where they may be null."""
    number = {"type": ["number", "null"]}
    array = {"type": "array", "items": number}
    if channel == ACCEL_CHANNEL:
        series = {"type": "object", "properties": {"t_s": array, "z_m_s2": array}}
        props: dict[str, Any] = {"units": {"type": "string"}, "patient": series, "npts": series}
        title = "npts_roll.dashboard.Accel"
    elif channel in PSD_CHANNELS.values():
        props = {"key": {"type": "string"}, "quantity": {"type": "string"}, "units": {"type": "string"},
                 "frequency_hz": array, "psd": array, "peak_hz": number, "df_hz": number, "nyquist_hz": number,
                 "content_max_hz": number, "axis_max_hz": number,
                 "log10_frequency_hz": array, "log10_psd": array}
        title = "npts_roll.dashboard.Psd"
    elif channel == METRICS_CHANNEL:
        axis = {"type": "object", "properties": {f: number for f, kind, _ in topics.metric_fields() if kind == "float"}}
        props = {"stamp_s": number, "vertical": axis, "lateral": axis, "total_a_w_m_s2": number,
                 "comfort": {"type": ["string", "null"]}, "band": {"type": "object", "properties": {
                     "a_w_rms_m_s2": array, "vdv_m_s175": array, "health_zone": {"type": ["string", "null"]}}}}
        title = "npts_roll.dashboard.Metrics"
    elif channel == TRIP_CHANNEL:
        text = {"type": ["string", "null"]}
        props = {"trip_id": text, "state": text, "start_utc": text, "eu_zone": text, "health_zone": text,
                 "eu_zone_index": number, "health_zone_index": number, "state_index": number,
                 "recorded": {"type": ["boolean", "null"]}, "journal": text, "not_recorded": text,
                 **{name.split(".", 1)[1]: number for name in topics.TRIP_NAMES if name.split(".", 1)[0] in ("trip", "patient")
                    and name not in ("trip.state", "patient.eu_zone", "patient.health_zone")},
                 "eu_values": {"type": "object", "properties": {
                     name: {"type": "object", "properties": {"action": number, "limit": number}} for name in EU_VALUES}},
                 "vertical": {"type": "object"}, "lateral": {"type": "object"},
                 "transmission": {"type": "object"}}
        title = "npts_roll.dashboard.Trip"
    elif channel == STATUS_CHANNEL:
        props = {"shown_level_name": {"type": "string"}, "stale_for_s": number,
                 "caveats": {"type": "array", "items": {"type": "string"}},
                 "level": number, "level_name": {"type": "string"}, "message": {"type": "string"},
                 "live": {"type": "boolean"}, "not_live": {"type": ["string", "null"]},
                 "samples_age_s": number, "metrics_age_s": number, "diagnostics_age_s": number,
                 "input_rate_hz": number, "warnings": {"type": "array", "items": {"type": "string"}},
                 "alerts": {"type": "array", "items": {"type": "string"}}}
        title = "npts_roll.dashboard.Status"
    else:
        raise ParameterError(f"no dashboard channel {channel!r}")
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props}


def ros2msg_schema(msgtype: str) -> str:
    """The ``ros2msg`` text of ``msgtype`` with its dependencies (``MSG:`` sections), as rosbag2
    stores it in mcap files and Foxglove reads it (https://mcap.dev/spec/registry, "ros2msg")."""
    from ..io.cdr import jazzy_typestore

    text, _ = jazzy_typestore().generate_msgdef(msgtype, ros_version=2)
    return text


def channel_topics(namespace: str) -> Sequence[str]:
    return [topics.join_namespace(namespace, c) for c in JSON_CHANNELS]
