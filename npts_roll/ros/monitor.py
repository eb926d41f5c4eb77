"""``npts-roll monitor``: watch a running ``roll_node`` in the terminal, as a UI would.

Everything here is read from the topics alone, through the contract in :mod:`npts_roll.io.topics`
(names, PSD layout, metric names, diagnostics keys); nothing of the pipeline is imported. The
subscriber itself lives in :mod:`npts_roll.ros.monitor_node` (it imports rclpy) and hands
plain values to :class:`MonitorView`, which keeps the latest of each topic and formats a report:
input rate, the patient's weighted r.m.s. and VDV with the band they cover (``band 0.5-20 Hz
(band-limited)`` below 200 Hz), the PSD peak frequencies, and any diagnostics warning.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence

from ..core.errors import NptsRollError, ParameterError
from ..io import topics

_LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


class MonitorTimeout(NptsRollError):
    """--once gave up before every topic was seen."""

    exit_code = 1


class MonitorView:
    """The latest message of each topic, decoded; :meth:`report` formats it."""

    def __init__(self, namespace: str = "") -> None:
        # The node names its entry after its fully qualified name without the leading slash.
        self.diagnostic_name = topics.diagnostic_name(topics.join_namespace(namespace, topics.NODE_NAME).lstrip("/"))
        self.psd: dict[str, topics.DecodedPsd] = {}
        self.metrics: dict[str, float] = {}
        self.diag_level: int | None = None
        self.diag_message = ""
        self.diag_values: dict[str, str] = {}
        self.accel_count = 0
        self.errors: list[str] = []
        self._accel_times: list[float] = []

    # --- fed by the subscriber ---------------------------------------------------------------------

    def on_accel(self, stamp_ns: int) -> None:
        del stamp_ns
        self.accel_count += 1
        now = time.monotonic()
        self._accel_times.append(now)
        while self._accel_times and self._accel_times[0] < now - 2.0:
            self._accel_times.pop(0)

    def on_psd(self, key: str, dims: Sequence[tuple[str, int, int]], data: Sequence[float], data_offset: int = 0) -> None:
        try:
            self.psd[key] = topics.decode_psd(dims, data, data_offset)
        except ParameterError as exc:
            self.errors.append(f"{topics.PSD_TOPICS.get(key, key)}: {exc}")

    def on_metrics(self, names: Sequence[str], values: Sequence[float]) -> None:
        self.metrics = dict(zip(names, (float(v) for v in values), strict=False))

    def on_diagnostics(self, name: str, level: int, message: str, values: Mapping[str, str]) -> None:
        if name != self.diagnostic_name:
            return
        self.diag_level = level
        self.diag_message = message
        self.diag_values = dict(values)

    # --- reading ---------------------------------------------------------------------------------

    def missing(self) -> list[str]:
        """Topics not seen yet."""
        out = []
        if self.diag_level is None:
            out.append(f"{topics.DIAGNOSTICS} ({self.diagnostic_name})")
        if not self.accel_count:
            out.append(topics.PATIENT_ACCEL)
        out += [topic for key, topic in topics.PSD_TOPICS.items() if key not in self.psd]
        if not self.metrics:
            out.append(topics.VIBRATION_PATIENT)
        return out

    def complete(self) -> bool:
        return not self.missing()

    def output_rate_hz(self) -> float:
        t = self._accel_times
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 and t[-1] > t[0] else 0.0

    def _metric(self, name: str, fmt: str = ".4g") -> str:
        value = self.metrics.get(name, math.nan)
        return "-" if not math.isfinite(value) else format(value, fmt)

    def _band(self, axis: str) -> str:
        """The band the axis's metrics cover, flagged when it is less than ISO 2631-1's 0.5-80 Hz."""
        band = self.metrics.get(f"{axis}.band_limit_hz", math.nan)
        if not math.isfinite(band):
            return "band -"
        return f"band 0.5-{band:.3g} Hz" + ("" if band >= 80.0 else " (band-limited)")

    def report(self) -> str:
        lines = [time.strftime("%H:%M:%S ") + self._diag_line()]
        for axis, weighting in topics.AXIS_WEIGHTING.items():
            zone = topics.decode_enum(f"{axis}.health_zone", self.metrics.get(f"{axis}.health_zone", math.nan))
            lines.append(
                f"  patient {axis:<8} ({weighting}): a_w {self._metric(f'{axis}.a_w_rms_m_s2')} m/s^2"
                f"  VDV {self._metric(f'{axis}.vdv_m_s175')} m/s^1.75"
                f"  MTVV {self._metric(f'{axis}.mtvv_exp_m_s2')} m/s^2"
                f"  over {self._metric(f'{axis}.duration_s', '.1f')} s  zone {zone or '-'}"
                f"  {self._band(axis)}"
            )
        peaks = []
        for key in topics.PSD_TOPICS:
            peak = self.metrics.get(topics.peak_metric_name(key), math.nan)
            if not math.isfinite(peak) and key in self.psd:
                peak = self.psd[key].peak_hz()
            psd = self.psd.get(key)
            unit = f" [{psd.units}, df {psd.df_hz:.3g} Hz]" if psd else ""
            peaks.append(f"{key} {'-' if not math.isfinite(peak) else f'{peak:.2f}'} Hz{unit}")
        lines.append("  PSD peaks: " + " | ".join(peaks))
        if self.errors:
            lines.append("  errors: " + "; ".join(self.errors[-3:]))
        return "\n".join(lines)

    def _diag_line(self) -> str:
        if self.diag_level is None:
            return f"{self.diagnostic_name}: no diagnostics yet (output {self.output_rate_hz():.0f} Hz)"
        v = self.diag_values
        rejected = {k[len(topics.DIAG_REJECTED_PREFIX):]: v[k] for k in v if k.startswith(topics.DIAG_REJECTED_PREFIX)}
        dropped = {k[len(topics.DIAG_DROPPED_PREFIX):]: v[k] for k in v if k.startswith(topics.DIAG_DROPPED_PREFIX)}
        level = _LEVELS.get(self.diag_level, str(self.diag_level))
        text = (
            f"{self.diagnostic_name} {level}: input {float(v.get(topics.DIAG_INPUT_RATE, 'nan')):.1f} Hz, "
            f"received {v.get(topics.DIAG_RECEIVED, '-')}, answered {v.get(topics.DIAG_ANSWERED, '-')}, "
            f"rejected {_counts(rejected)}, dropped {_counts(dropped)}, keeps up {v.get(topics.DIAG_KEEPS_UP, '-')}"
        )
        if self.diag_level != 0:
            text += f"\n  {level}: {self.diag_message}"
        return text


def _counts(counts: Mapping[str, str]) -> str:
    nonzero = {k: c for k, c in counts.items() if c not in ("0", "")}
    return ", ".join(f"{k} {c}" for k, c in nonzero.items()) if nonzero else "0"
