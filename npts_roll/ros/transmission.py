"""The node's measured transmission: ``transmission/measured`` from the body IMUs it estimates with.

Owned by :class:`npts_roll.ros.estimation.EstimationPath`, fed in the IMU path under the sample
lock (each answered floor row, each measured IMU sample with its conditioning's verdict) and
published by the executor at 1 Hz. The numbers are
:class:`npts_roll.analysis.live_transmission.LiveTransmission`'s, summarised per pair as the
offline replay's ``summary.json`` ``transmission`` (:func:`npts_roll.jobs.transmission.pair_summary`).

It never costs the estimator anything: a failure here switches the transmission off for the
model's lifetime, counted and said in the estimation status, and the estimator goes on.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState

from ..analysis.live_transmission import LiveTransmission
from ..analysis.spectra import WelchConfig
from ..core.conditioning import ACCEPTED, BACKJUMP_RESET, GAP_RESET
from ..core.pipeline import COL_W
from ..io import topics
from ..jobs.settings import Settings
from ..jobs.transmission import PEAK_FMIN_HZ, band_top_hz, interpolation_band_limit_hz, model_gains, pair_summary

#: Column of the floor heave (zdd, SAE) in a pipeline row: the transmission's input.
COL_HEAVE = COL_W.start
#: Measured-IMU verdicts after which its conditioning restarted: nothing bridges them.
_RESTARTS = (GAP_RESET, BACKJUMP_RESET)


class TransmissionPath:
    """``transmission/measured`` of one node (module docstring)."""

    def __init__(self, node: Node, settings: Settings, low_qos: QoSProfile,
                 welch: Callable[[], WelchConfig | None]) -> None:
        """``welch``: the rolling PSDs' Welch settings at the floor's rate, None until it is known."""
        self._pub = node.create_publisher(JointState, topics.TRANSMISSION_MEASURED, low_qos)
        self.settings = settings
        self._welch = welch
        self.live: LiveTransmission | None = None
        self._model_gain: dict[str, np.ndarray] = {}
        #: Why there is no measured transmission (empty while it runs or waits for the rate).
        self.note = self._settings_note(settings)

    @staticmethod
    def _settings_note(settings: Settings) -> str:
        est = settings.estimation
        assert est is not None
        floor_hz = settings.conditioning.highpass_hz
        for site, cond in est.conditioning.items():
            if cond.highpass_hz != floor_hz:
                return (f"not measured: estimation.{site}_imu.highpass_hz {cond.highpass_hz:g} Hz is not the floor's "
                        f"conditioning.highpass_hz {floor_hz:g} Hz, so H1 would be biased at the band's low end; "
                        "set them equal")
        return ""

    def restart(self, settings: Settings) -> None:
        """A new model: begun again at its first floor row."""
        self.settings = settings
        self.live = None
        self.note = self._settings_note(settings)

    def _start(self) -> LiveTransmission | None:
        config = self._welch()
        est = self.settings.estimation
        assert est is not None
        if config is None:
            return None
        self.live = LiveTransmission(config, list(est.topics), window_segments=config.n_segments,
                                     max_delay_ns=round(est.config.max_delay_s * 1e9))
        self._model_gain = model_gains(self.settings.params, config.freq_hz())
        return self.live

    def _failed(self, exc: Exception) -> None:
        self.live = None
        self.note = f"not measured: switched off after {type(exc).__name__}: {exc}"

    def floor(self, stamp_ns: int, code: int, row: np.ndarray) -> None:
        """One answered floor row; the first at a known rate starts the transmission."""
        if self.note:
            return
        try:
            live = self.live or self._start()
            if live is not None:
                live.push_floor(stamp_ns, float(row[COL_HEAVE]), code != ACCEPTED)
        except Exception as exc:  # never the estimator's floor row
            self._failed(exc)

    def body(self, site: str, stamp_ns: int, code: int, vertical_m_s2: float) -> None:
        """One measured sample on the floor's clock with its conditioning's verdict: accepted, its
        conditioned vertical; a restart (gap, stamp back), a new run; rejected, left out."""
        live = self.live
        if live is None or (code != ACCEPTED and code not in _RESTARTS):
            return
        try:
            live.push_body(site, stamp_ns, vertical_m_s2 if code == ACCEPTED else None)
        except Exception as exc:
            self._failed(exc)

    def message(self, stamp_ns: int, frame_id: str) -> JointState | None:
        """The figures as published (the caller holds the sample lock); None before the first floor row."""
        live = self.live
        if live is None:
            return None
        estimates = live.estimates()
        values = dict.fromkeys(topics.TRANSMISSION_NAMES, math.nan)
        # The offline replay's band: the slowest of all the IMUs, less where a pair's body is interpolated.
        periods = {s: live.body_period_ns(s) for s in live.sites}
        limits = {s: interpolation_band_limit_hz(live.body_q_max(s), p) for s, p in periods.items() if p > 0}
        for name, est in estimates.items():
            a, b = live.pairs[name]
            top = band_top_hz(live.config.fs_hz, periods.values(), [limits[s] for s in (a, b) if s in limits])
            figures: dict[str, Any] = pair_summary(est, self._model_gain[name], (PEAK_FMIN_HZ, top))
            for key in topics.TRANSMISSION_KEYS:
                value = top if key == "band_max_hz" else figures.get(key)
                values[f"{name}.{key}"] = float(value) if isinstance(value, (int, float)) else math.nan
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = frame_id
        msg.name = list(topics.TRANSMISSION_NAMES)
        msg.position = list(values.values())
        return msg

    def publish(self, msg: JointState) -> None:
        self._pub.publish(msg)

    def diagnostic_values(self) -> dict[str, str]:
        """What the estimation status says of it (the caller holds the sample lock)."""
        live = self.live
        if self.note:
            return {"transmission": self.note}
        if live is None:
            return {"transmission": "waiting for the floor IMU's rate"}
        out = {"transmission": f"measured over the last {live.config.n_segments} segments",
               "transmission.floor_rows": str(live.floor_rows)}
        for site in live.sites:
            out[f"transmission.without_{site}"] = str(live.without_body[site])
            out[f"transmission.{site}_dropped"] = str(live.body_dropped(site))
        return out
