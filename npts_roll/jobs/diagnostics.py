"""What the live node says about its input in ``/diagnostics``, as plain data (no DDS, no clock).

:class:`DiagnosticsEstimator` is fed, per IMU message, the arrival time (monotonic ns) and the
stamp; per answered sample, its stamp and processing time; and once a diagnostics period (1 Hz in
the node), :meth:`DiagnosticsEstimator.tick` returns a :class:`DiagnosticReport`: the status level
(``OK``/``WARN``/``ERROR``, the numbers of ``diagnostic_msgs/DiagnosticStatus``), the message and
the key/value pairs (keys in :mod:`npts_roll.io.topics` and ``docs/topics.md``). Time comes in as
arguments, so hand-written scenarios test it without a node.

Lag: arrival minus stamp, above the smallest such offset of the last two periods, so a sensor or
bag clock that is not the host's clock does not count as lag; an idle input (a paused replay) or
a stamp jumping back re-arms the baseline. Losses before the node are counted once each:
``dropped.middleware`` is what the middleware reported, ``dropped.unreported_estimate`` what the
runs of stamps say is missing beyond it (an estimate, labelled so).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.pipeline import Pipeline
from ..io import topics
from .settings import Settings

NS_PER_S = 1_000_000_000
#: ``diagnostic_msgs/DiagnosticStatus`` levels (OK, WARN, ERROR).
OK, WARN, ERROR = 0, 1, 2
#: An input idle this long, or stamps jumping back this far, re-arm the lag baseline [ns].
REARM_NS = 200_000_000
#: Stamp intervals kept per diagnostics period to estimate the nominal one.
N_INTERVALS = 256


@dataclass
class Period:
    """What happened since the last diagnostics tick."""

    callbacks: int = 0
    proc_ns: int = 0
    proc_max_ns: int = 0
    lag_max_ns: int = 0
    lag_drops: int = 0
    answered: int = 0
    undecodable: int = 0
    failed: int = 0
    spectra_skipped: int = 0
    first_stamp_ns: int = 0
    last_stamp_ns: int = 0


@dataclass
class DiagnosticReport:
    """One diagnostics period: level (OK, WARN, ERROR), message, values; lines for the node's log."""

    level: int
    message: str
    values: dict[str, str]
    log_info: list[str] = field(default_factory=list)
    log_warning: list[str] = field(default_factory=list)


class DiagnosticsEstimator:
    """Counts, lag and loss bookkeeping of the IMU input, and the status they make each period.

    The node's IMU path calls :meth:`arrive` for every decodable message (it says whether the
    sample is dropped for lag), :meth:`undecodable` for the others and :meth:`finish` once a
    sample is done; the executor calls :meth:`tick` (the caller serialises the two, the node by
    its lock).
    """

    def __init__(self, *, max_lag_s: float, now_ns: int) -> None:
        self.received = 0
        self.undecodable_count = 0
        self.last_undecodable = ""
        self.failed = 0
        self.last_failure = ""
        self.lag_drops = 0
        self.middleware_lost = 0
        self.missed_by_stamp = 0
        self.spectra_skipped = 0
        self.hardware_id = ""
        self.last_stamp_ns = 0  # last answered sample
        self.max_lag_ns = int(max_lag_s * NS_PER_S)
        self.period = Period()
        self._prev_lost = (0, 0)  # middleware, unreported estimate: at the last tick
        self._prev_counts: dict[str, int] = {}
        self._gravity_warned = False
        self._level_logged = ""
        self._last_rx_stamp_ns = 0  # last received sample
        self._last_cb_mono_ns = 0
        self._lag_base_cur = math.inf
        self._lag_base_prev = math.inf
        self._nominal_ns = 0.0
        self._interval_ring = np.zeros(N_INTERVALS, dtype=np.int64)
        self._n_intervals = 0
        self._run_first_ns = 0
        self._run_n = 0
        self._run_bad = 0  # samples of the open run that came with a corrupt stamp
        self._last_tick_ns = now_ns

    # --- per message (IMU path) -------------------------------------------------------------------

    def undecodable(self, reason: str, mono_ns: int) -> None:
        """A message that is not a decodable Imu: input is arriving, if unusable."""
        self.received += 1
        self.undecodable_count += 1
        self.last_undecodable = reason
        self._last_cb_mono_ns = mono_ns
        self.period.callbacks += 1
        self.period.undecodable += 1

    def arrive(self, stamp_ns: int, mono_ns: int) -> bool:
        """A decoded sample arrived at ``mono_ns``; False if it is dropped for lag (counted)."""
        period = self.period
        period.callbacks += 1
        self.received += 1
        if stamp_ns < 0:
            # A corrupt stamp (before the epoch): the pipeline counts it as bad_stamp; it must not
            # re-arm the lag baseline or break the run of stamps the loss estimate follows. It came,
            # so the hole its true stamp leaves in the run is no loss.
            self._last_cb_mono_ns = mono_ns
            if self._run_n:
                self._run_bad += 1
            return True
        offset = mono_ns - stamp_ns
        gap = stamp_ns - self._last_rx_stamp_ns
        if mono_ns - self._last_cb_mono_ns > REARM_NS or gap < -REARM_NS:
            # After an idle input (a paused replay, a restarted sensor) or a jump back in time
            # (a looped bag), the old best offset says nothing about lag.
            self._lag_base_cur = self._lag_base_prev = offset
        elif offset < self._lag_base_cur:
            self._lag_base_cur = offset
        self._last_cb_mono_ns = mono_ns
        # Runs of stamps going forward, for the count of samples that never arrived.
        if self._run_n and 0 < gap < NS_PER_S:
            self._run_n += 1
            if self._n_intervals < N_INTERVALS:
                self._interval_ring[self._n_intervals] = gap
                self._n_intervals += 1
        else:
            self._close_run()
            self._run_first_ns = stamp_ns
            self._run_n = 1
        self._last_rx_stamp_ns = stamp_ns
        lag = offset - min(self._lag_base_cur, self._lag_base_prev)
        if lag > period.lag_max_ns:
            period.lag_max_ns = int(lag)
        if self.max_lag_ns and lag > self.max_lag_ns:
            self.lag_drops += 1
            period.lag_drops += 1
            return False
        return True

    def finish(self, answered_stamp_ns: int | None, proc_ns: int, frame_id: str) -> None:
        """A sample done in ``proc_ns``; ``answered_stamp_ns`` is its stamp if it was answered."""
        period = self.period
        if answered_stamp_ns is not None:
            if not period.answered:
                period.first_stamp_ns = answered_stamp_ns
            period.answered += 1
            period.last_stamp_ns = answered_stamp_ns
            self.last_stamp_ns = answered_stamp_ns
        period.proc_ns += proc_ns
        if proc_ns > period.proc_max_ns:
            period.proc_max_ns = proc_ns
        if not self.hardware_id:
            self.hardware_id = frame_id

    def skip_spectra(self) -> None:
        """An answered row the spectra could not take (the executor fell behind)."""
        self.spectra_skipped += 1
        self.period.spectra_skipped += 1

    def sample_failed(self, exc: BaseException) -> bool:
        """A sample whose processing raised; True for the first of the period (to log it)."""
        self.failed += 1
        self.period.failed += 1
        self.last_failure = repr(exc)
        return self.period.failed == 1

    def message_lost(self, count: int) -> None:
        """Messages the middleware reports lost before the node."""
        self.middleware_lost += count

    # --- per period (executor) ----------------------------------------------------------------

    def _close_run(self) -> None:
        """Count the samples missing from the run of stamps that ends at the last one received.

        Span over nominal interval, plus one, is what the sensor sent; what came is the run's
        length. Over a run, stamp jitter cancels (a late sample's long interval is followed by a
        short one), unlike a count of single long intervals. An estimate: it cannot see samples
        lost before the first or after the last of a run, nor within a gap of a second or more.
        """
        if self._run_n >= 2 and self._nominal_ns:
            expected = round((self._last_rx_stamp_ns - self._run_first_ns) / self._nominal_ns) + 1
            self.missed_by_stamp += max(0, expected - self._run_n - self._run_bad)
        self._run_n = 0
        self._run_bad = 0

    @property
    def unreported_estimate(self) -> int:
        return max(0, self.missed_by_stamp - self.middleware_lost)

    def tick(self, now_ns: int, pipeline: Pipeline, settings: Settings, *, spectra_fs_hz: float | None = None,
             thread_error: BaseException | None = None, monitor_error: str = "") -> DiagnosticReport:
        """The status of the period ending at ``now_ns`` (monotonic); starts the next period."""
        elapsed_s = max((now_ns - self._last_tick_ns) * 1e-9, 1e-3)
        self._last_tick_ns = now_ns
        p, self.period = self.period, Period()
        report = DiagnosticReport(OK, "", {})
        # Lag baseline: a rolling minimum over the last two periods.
        self._lag_base_prev, self._lag_base_cur = self._lag_base_cur, math.inf
        if settings.imu_rate_hz:
            self._nominal_ns = NS_PER_S / settings.imu_rate_hz
        elif self._n_intervals >= 16:
            ring = self._interval_ring[: self._n_intervals]
            # The median interval, not core.rate's samples-per-second: the holes this period is
            # used to count must not lower it (an interval across a hole of three samples is 4
            # periods, which the rate estimator keeps and averages in).
            self._nominal_ns = float(np.median(ring[ring > 0])) if np.any(ring > 0) else 0.0
        self._n_intervals = 0
        if self._nominal_ns:  # else the run goes on whole until the interval is known
            running = self._run_n > 0
            self._close_run()
            if running:  # the run goes on from its last sample: a hole across the tick is counted
                self._run_first_ns, self._run_n = self._last_rx_stamp_ns, 1
        # Losses outside the node: what the middleware reported (exact, where it can see them)
        # and what the stamps say is missing beyond it (an estimate); see docs/topics.md.
        unreported = self.unreported_estimate
        lost_mw = self.middleware_lost - self._prev_lost[0]
        lost_est = unreported - self._prev_lost[1]
        self._prev_lost = (self.middleware_lost, unreported)
        gravity_check = pipeline.gravity_check()
        if pipeline.level_note and pipeline.level_note != self._level_logged:
            self._level_logged = pipeline.level_note
            report.log_info.append(f"conditioning.level {settings.conditioning.level}: {self._level_logged}")
        gravity_warning = ("" if gravity_check is None or gravity_check.ok
                           else gravity_check.node_message or gravity_check.message)
        if gravity_warning and not self._gravity_warned:  # logged once per episode, WARN every tick
            report.log_warning.append(gravity_warning)
        self._gravity_warned = bool(gravity_warning)

        counters = pipeline.counters
        counts = dict(counters.by_status)
        new = {k: counts[k] - self._prev_counts.get(k, 0) for k in counts}
        self._prev_counts = counts
        rejected_now = {k: v for k, v in new.items() if k in counters.rejected and v}
        rate_hz = p.callbacks / elapsed_s
        # The sample interval the sensor promises (its stamps), else the arrival interval.
        interval_s = self._nominal_ns * 1e-9 if self._nominal_ns else (1.0 / rate_hz if rate_hz > 0 else math.inf)
        mean_us = p.proc_ns / p.callbacks / 1e3 if p.callbacks else 0.0
        load = p.proc_ns * 1e-9 / elapsed_s
        # Keeping up: the work per sample is well inside a sample interval, the samples leave the
        # IMU thread idle most of the time, and nothing had to be dropped for lag.
        keeps_up = p.lag_drops == 0 and mean_us * 1e-6 < 0.5 * interval_s and load < 0.8
        idle_s = (now_ns - self._last_cb_mono_ns) * 1e-9 if self._last_cb_mono_ns else math.inf
        timeout_s = settings.conditioning.sensor_timeout_s

        level = OK
        notes: list[str] = []
        if not keeps_up:
            level = ERROR
            notes.append(f"not keeping up: load {100 * load:.0f} %, {p.lag_drops} samples dropped for lag")
        warnings: list[str] = []
        if idle_s > timeout_s:
            warnings.append("no input on floor/imu yet" if math.isinf(idle_s) else f"no input for {idle_s:.1f} s")
        if lost_mw > 0 or lost_est > 0:
            warnings.append(f"lost {max(0, lost_mw)} messages reported by the middleware and about {max(0, lost_est)} "
                            "more estimated from the stamps")
        if gravity_warning:
            warnings.append(gravity_warning)
        if rejected_now:
            warnings.append("rejected " + ", ".join(f"{v} {k}" for k, v in rejected_now.items()))
        if p.undecodable:
            warnings.append(f"{p.undecodable} floor/imu messages not decodable: {self.last_undecodable}")
        if p.spectra_skipped:
            warnings.append(f"{p.spectra_skipped} samples left out of the spectra (the executor fell behind)")
        if warnings:
            level = max(level, WARN)
            notes += warnings
        if thread_error is not None:
            level = ERROR
            notes.insert(0, f"IMU thread stopped, no samples are answered: {thread_error!r}")
        if p.failed:
            level = ERROR
            notes.append(f"{p.failed} samples failed: {self.last_failure}")
        if monitor_error:
            level = max(level, WARN)
            notes.append(monitor_error)
        if not notes:
            notes.append(f"running at {rate_hz:.0f} Hz")

        kv = report.values
        kv[topics.DIAG_INPUT_RATE] = f"{rate_hz:.6g}"
        kv["stamp_rate_hz"] = (f"{(p.answered - 1) * NS_PER_S / (p.last_stamp_ns - p.first_stamp_ns):.6g}"
                               if p.answered > 1 and p.last_stamp_ns > p.first_stamp_ns else "0")
        kv[topics.DIAG_RECEIVED] = str(self.received)
        kv[topics.DIAG_ANSWERED] = str(counters.answered)
        for k, v in counters.rejected.items():
            kv[topics.DIAG_REJECTED_PREFIX + k] = str(v)
        kv[topics.DIAG_REJECTED_PREFIX + "undecodable"] = str(self.undecodable_count)
        kv["failed"] = str(self.failed)
        kv[topics.DIAG_DROPPED_PREFIX + "lag"] = str(self.lag_drops)
        kv[topics.DIAG_DROPPED_PREFIX + "middleware"] = str(self.middleware_lost)
        kv[topics.DIAG_DROPPED_PREFIX + "unreported_estimate"] = str(unreported)
        kv["estimate.missing_by_stamp"] = str(self.missed_by_stamp)
        if gravity_check is None:
            kv["gravity.angle_from_up_deg"] = "estimating"
        else:
            kv["gravity.angle_from_up_deg"] = f"{gravity_check.angle_from_up_deg:.2f}"
            kv["gravity.sensor_axis"] = gravity_check.sensor_axis
            kv["gravity.ok"] = "true" if gravity_check.ok else "false"
        kv["gravity.level"] = pipeline.level_note or settings.conditioning.level
        for k, v in counters.resets.items():
            kv[topics.DIAG_RESETS_PREFIX + k] = str(v)
        kv.update({
            "processing_mean_us": f"{mean_us:.3f}",
            "processing_max_us": f"{p.proc_max_ns / 1e3:.3f}",
            "lag_max_ms": f"{p.lag_max_ns / 1e6:.3f}",
            "load": f"{load:.4f}",
            topics.DIAG_KEEPS_UP: "true" if keeps_up else "false",
            "integrator_steps": str(pipeline.steps),
            "spectra_fs_hz": f"{spectra_fs_hz:g}" if spectra_fs_hz else "estimating",
            "spectra_skipped": str(self.spectra_skipped),
        })
        kv.update(settings.summary())
        report.level = level
        report.message = "; ".join(notes)
        return report

    def final_report(self, pipeline: Pipeline) -> str:
        """The closing log line; closes the run of stamps still open, so its holes are counted."""
        if self._nominal_ns:
            self._close_run()
        c = pipeline.counters
        counts = {**c.rejected, "undecodable": self.undecodable_count}
        rejected = ", ".join(f"{k} {v}" for k, v in counts.items() if v) or "none"
        head = f"npts_roll roll_node stopped: received {self.received}, answered {c.answered}, rejected {rejected}, "
        lost = []
        if self.lag_drops:
            lost.append(f"dropped for lag {self.lag_drops} (older than max_lag_s when taken: the node fell behind)")
        if self.middleware_lost:
            lost.append(f"lost in the middleware {self.middleware_lost} (reported by it, before the node: a queue "
                        "overflowed or a reliable writer gave up)")
        if self.unreported_estimate:
            lost.append(f"about {self.unreported_estimate} more missing from the stamps with no report (lost on the "
                        "way or in the node's queue, or never sent: the stamps cannot tell which)")
        if not lost:
            return head + "nothing lost (every message received was answered or rejected for its reason above)"
        return head + "; ".join(lost)
