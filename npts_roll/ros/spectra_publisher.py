"""Spectra and metrics of ``roll_node``: answered rows in, ``psd/*`` and ``vibration/patient`` out.

The IMU path queues each answered kernel row (:meth:`SpectraPublisher.add`, under the node's
sample lock); the executor hands the queued block to :class:`npts_roll.analysis.monitoring.Monitor`
(:meth:`SpectraPublisher.flush`, only the copy under the lock) and, at ``psd_rate_hz``, publishes
what the monitor holds (:meth:`SpectraPublisher.publish`). Layouts are those of
:mod:`npts_roll.io.topics` (``docs/topics.md``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from contextlib import AbstractContextManager
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from rclpy.impl.rcutils_logger import RcutilsLogger
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ..analysis.iso2631 import FULL_BAND_FS_HZ, ISO_BAND_HZ
from ..analysis.monitoring import Monitor
from ..analysis.patient_band import PatientBand
from ..analysis.spectra import Spectrum
from ..core.errors import NptsRollError
from ..core.pipeline import N_COLS, Predictions
from ..io import topics
from ..jobs.settings import Settings

NS_PER_S = 1_000_000_000
#: Rows kept for the spectra; the executor takes them every flush period (13 s of 5 kHz fit).
ROWS_CAP = 65536


def time_msg(stamp_ns: int) -> TimeMsg:
    return TimeMsg(sec=stamp_ns // NS_PER_S, nanosec=stamp_ns % NS_PER_S)


class SpectraPublisher:
    """The row queue, the monitor and the low-rate publishers of the node.

    ``publisher(msg_type, topic)`` creates a publisher with the low-rate QoS; ``locked()`` is the
    node's sample lock, for the executor's side of the queue.
    """

    def __init__(self, settings: Settings, *, publisher: Callable[[Any, str], Any],
                 locked: Callable[[], AbstractContextManager[None]], logger: RcutilsLogger) -> None:
        self._locked = locked
        self._logger = logger
        self.monitor: Monitor | None = None
        self.monitor_error = ""
        # The band limit last warned about: the log says once that the metrics cover less than 0.5-80 Hz.
        self._band_warned_hz: float | None = None
        # Rows waiting for the monitor; rows past the cap are refused (the caller counts them).
        self._cap = ROWS_CAP
        self._buf_stamp = np.zeros(self._cap, dtype=np.int64)
        self._buf_status = np.zeros(self._cap, dtype=np.int8)
        self._buf_rows = np.zeros((self._cap, N_COLS))
        self._n_buf = 0
        self.psd_pubs = {key: publisher(Float64MultiArray, t) for key, t in topics.PSD_TOPICS.items()}
        self.metrics_pub = publisher(JointState, topics.VIBRATION_PATIENT)
        self.metrics_msg = JointState()
        self.metrics_msg.name = topics.metrics_names()
        self.psd_msgs: dict[str, Float64MultiArray] = {}
        #: Also handed every flushed block, outside the lock (the node's trip), with the settings it was
        #: made under when those are no longer in force (None: the current ones).
        self.listeners: list[Callable[[Predictions, Settings | None], None]] = []
        self._settings = settings
        self._taken: list[tuple[Predictions, Settings]] = []
        self.restart(settings)

    def add(self, stamp_ns: int, code: int, row: np.ndarray) -> bool:
        """Queue one answered row (IMU path, under the lock); False if the queue is full."""
        n = self._n_buf
        if n >= self._cap:  # the executor has not taken the rows for a long while
            return False
        self._buf_stamp[n] = stamp_ns
        self._buf_status[n] = code
        self._buf_rows[n] = row
        self._n_buf = n + 1
        return True

    def restart(self, settings: Settings) -> None:
        """A new monitor; the queued rows (of the old model) kept from it, for the listeners alone at
        the next flush with the old settings (the trip counts them under the old patient weight
        instead of losing them); the caller holds the lock."""
        rows = self.take()
        if rows is not None:
            self._taken.append((rows, self._settings))
        self._monitor_stamp_ns: int | None = None
        # The patient band (analysis.patient_band) restarts with the model; made once the rate is known.
        self._settings = settings
        self.band: PatientBand | None = None
        self.band_error = ""
        try:
            self.monitor = settings.make_monitor()
            self.monitor_error = ""
        except NptsRollError as exc:
            self._monitor_failed(exc)

    def take(self) -> Predictions | None:
        """The queued rows, taken out of the queue (the caller holds the lock; None when there are none).

        Before a model change: the node hands them to the trip under the old settings instead of
        losing them; the monitor restarts and never mixes them with the new model's.
        """
        n, self._n_buf = self._n_buf, 0
        if n == 0:
            return None
        return Predictions.from_rows(self._buf_stamp[:n].copy(), self._buf_status[:n].copy(), self._buf_rows[:n].copy())

    def _monitor_failed(self, exc: Exception) -> None:
        self.monitor = None
        self.monitor_error = f"spectra and metrics off: {exc}"
        self._logger.warning(self.monitor_error)

    def flush(self) -> None:
        """Hand the waiting rows to the monitor (executor thread; only the copy holds the lock)."""
        with self._locked():
            taken, self._taken = self._taken, []
            n = self._n_buf
            self._n_buf = 0
            pred = None if n == 0 or (self.monitor is None and not self.listeners) else Predictions.from_rows(
                self._buf_stamp[:n].copy(), self._buf_status[:n].copy(), self._buf_rows[:n].copy())
        for rows, old in taken:
            for listener in self.listeners:
                listener(rows, old)
        if pred is None:
            return
        for listener in self.listeners:
            listener(pred, None)
        if self.monitor is None:
            return
        try:
            self.monitor.push(pred)
        except NptsRollError as exc:
            self._monitor_failed(exc)
        # The metrics cover the rows the monitor was handed, not the rows the IMU thread answered
        # since: their stamp is the last of these.
        self._monitor_stamp_ns = int(pred.stamp_ns[-1])
        self._push_band(pred)

    def _push_band(self, pred: Predictions) -> None:
        """The band fed the same rows as the monitor, from the first flush that knows the rate."""
        if self.band is None and not self.band_error and self.monitor is not None and self.monitor.fs_hz:
            try:
                self.band = self._settings.make_band(self.monitor.fs_hz)
            except NptsRollError as exc:
                self.band_error = f"no patient band: {exc}"
                self._logger.warning(self.band_error)
        if self.band is not None:
            self.band.push(pred.status, pred.npts_vertical_m_s2, pred.patient_vertical_m_s2)

    def _band_values(self) -> list[float]:
        out = [math.nan] * len(topics.BAND_METRIC_NAMES)
        summary = self.band.summary() if self.band is not None else None
        if summary is None:
            return out
        v = summary["patient_vertical"]
        codes = topics.enum_codes()["health_zone"]
        zones = v["health_zones"]
        return [*v["a_w_rms_m_s2"], *v["vdv_m_s175"], float(codes.index(zones[0])), float(codes.index(zones[-1]))]

    def publish(self, last_stamp_ns: int) -> None:
        """The spectra, then the metrics stamped with the last sample they cover (``last_stamp_ns``,
        the last answered sample, before any row reached the monitor)."""
        self.flush()
        if self.monitor is None:
            return
        spectra = self.monitor.spectra()
        exposure = self.monitor.exposure()
        peaks: dict[str, float] = {}
        for key, spectrum in spectra.items():
            if spectrum is None or key not in self.psd_pubs:
                continue
            self.psd_pubs[key].publish(self._psd_message(key, spectrum))
            try:
                peaks[key] = spectrum.peak_hz()
            except NptsRollError:
                peaks[key] = math.nan
        if not any(m is not None for m in exposure.values()):
            return
        self._warn_band_limit()
        values: list[float] = []
        for key in topics.METRIC_AXES:
            metrics = exposure.get(key)
            for field, kind, codes in topics.metric_fields():
                values.append(math.nan if metrics is None else topics.metric_value(getattr(metrics, field), kind, codes))
        values += [peaks.get(key, math.nan) for key in topics.PSD_TOPICS]
        values += self._band_values()
        msg = self.metrics_msg
        msg.header.stamp = time_msg(last_stamp_ns if self._monitor_stamp_ns is None else self._monitor_stamp_ns)
        msg.position = values
        self.metrics_pub.publish(msg)

    def _warn_band_limit(self) -> None:
        """Log once (per band limit) that the ISO 2631-1 metrics cover less than 0.5-80 Hz."""
        band = self.monitor.band_limit_hz if self.monitor is not None else None
        if band is None or band >= ISO_BAND_HZ[1] or band == self._band_warned_hz:
            return
        self._band_warned_hz = band
        fs = self.monitor.fs_hz if self.monitor is not None else None
        self._logger.warning(
            f"ISO 2631-1 metrics cover {ISO_BAND_HZ[0]:g}-{band:.3g} Hz only, not {ISO_BAND_HZ[0]:g}-{ISO_BAND_HZ[1]:g} Hz: "
            f"floor/imu runs at {fs:.4g} Hz (the whole band needs {FULL_BAND_FS_HZ:g} Hz); vibration/patient carries "
            f"the band limit as <axis>.band_limit_hz"
        )

    def _psd_message(self, key: str, spectrum: Spectrum) -> Float64MultiArray:
        n = int(spectrum.freq_hz.shape[0])
        msg = self.psd_msgs.get(key)
        dims = topics.psd_dims(topics.psd_quantity(key), spectrum.units, n)
        if msg is None or msg.layout.dim[1].size != n or msg.layout.dim[0].label != dims[0][0]:
            msg = Float64MultiArray()
            msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride) for label, size, stride in dims]
            msg.layout.data_offset = 0
            self.psd_msgs[key] = msg
        msg.data = np.concatenate((spectrum.freq_hz, spectrum.psd)).tolist()
        return msg
