"""Where gravity is: the mounting check, its suggested fix, and levelling (no ROS, no state).

An IMU reports specific force: at rest it reads +g on the axis that points up (REP-145). After
the configured mounting (:func:`npts_roll.core.conditioning.sensor_to_sae`) that axis must be the
vehicle's up (FLU +z). When it is not, the model is driven with gravity on the wrong axis and
every prediction is wrong without a word; :func:`check` measures the angle, names the sensor axis
that carries gravity and the ``conditioning.mount_*`` setting that puts it right.

Gravity fixes two of the three mounting angles. Which horizontal sensor axis points forward
(the yaw) is not in it; :func:`forward_from_turns` infers it from a record when the vehicle
turns while driving forward (the centripetal acceleration v r points to the left of a vehicle
turning left, REP-103 signs), otherwise the suggestion says that yaw is unknown.

Frames: ``up_sensor`` is in the sensor's own reported axes (FLU or FRD); ``up_vehicle`` is the
vehicle's FLU frame after the mounting. Angles in rad unless named ``_deg``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from .conditioning import LEVEL_MAX_TILT_DEG, ConditioningConfig
from .frames import FLU_TO_SAE, rotation_rpy
from .rate import estimate_rate_hz

#: Angle between measured and vehicle up beyond which the mounting is reported as wrong [deg].
#: The same as the largest tilt levelling removes: below it a tilt is levelled, above it the
#: mounting must be configured.
MAX_TILT_DEG = LEVEL_MAX_TILT_DEG
#: Forward from the turns is taken as the sensor axis it lies within this of [deg]. (Up is never
#: snapped: a tilt of 15 deg snapped to the axis would leave a 15 deg warning after the advice.)
SNAP_DEG = 20.0
#: Decimals of the suggested angles in degrees: 0.1 deg leaves under 0.1 deg of tilt.
ADVICE_DECIMALS = 1
#: Block length of the robust record mean [s]: motion averages out within a block, and the median
#: over blocks discards those spent braking, cornering or on a slope.
BLOCK_S = 1.0
#: Low-pass corner for the turn analysis [Hz]: keeps the manoeuvres, drops the ride vibration.
TURN_LOWPASS_HZ = 1.0
#: Least correlation between lateral acceleration and yaw rate to trust the inferred forward axis.
TURN_MIN_CORR = 0.3
#: Least yaw-rate standard deviation for the turn analysis [rad/s] (a record that never turns).
TURN_MIN_RATE_RAD_S = 0.02
#: Shortest record for the turn analysis [s].
TURN_MIN_S = 30.0

_AXES = ("x", "y", "z")
# What a sensor whose FLU-equivalent axis points up looks like, by that axis.
_POSE = {("z", 1): "upright", ("z", -1): "upside down", ("y", 1): "on its side", ("y", -1): "on its side",
         ("x", 1): "on its end (x up)", ("x", -1): "on its end (x down)"}


def sensor_to_flu(cfg: ConditioningConfig) -> np.ndarray:
    """The sensor convention alone: identity for FLU, the half turn about x for FRD."""
    return FLU_TO_SAE.copy() if cfg.sensor_frame == "frd" else np.eye(3)


def vehicle_from_sensor(cfg: ConditioningConfig) -> np.ndarray:
    """FLU vehicle axes from the sensor's reported axes: ``R_mount @ sensor_to_flu``."""
    return rotation_rpy(cfg.mount_roll_rad, cfg.mount_pitch_rad, cfg.mount_yaw_rad) @ sensor_to_flu(cfg)


def level_rpy(up: np.ndarray) -> tuple[float, float]:
    """Roll and pitch [rad] of the rotation ``Ry(pitch) Rx(roll)`` that turns ``up`` onto +z.

    Roll first brings ``up`` into the x-z plane (atan2(u_y, u_z)), pitch then onto z
    (atan2(-u_x, |(u_y, u_z)|)); written out in docs/model.md.
    """
    ux, uy, uz = (float(v) for v in up)
    return math.atan2(uy, uz), math.atan2(-ux, math.hypot(uy, uz))


def level_matrix(up: np.ndarray) -> np.ndarray:
    """``Ry(pitch) Rx(roll)`` of :func:`level_rpy`: the levelling rotation, yaw left alone."""
    roll, pitch = level_rpy(up)
    return rotation_rpy(roll, pitch, 0.0)


def rpy_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw [rad] with ``r = Rz(yaw) Ry(pitch) Rx(roll)`` (REP-103 fixed axes).

    At pitch +-90 degrees roll and yaw turn about the same axis; yaw is then taken as 0.
    """
    s = -float(r[2, 0])
    if abs(s) > 1.0 - 1e-9:
        pitch = math.copysign(math.pi / 2.0, s)
        # With yaw 0: r[0, 1] = sin(pitch) sin(roll), r[1, 1] = cos(roll).
        return math.atan2(float(r[0, 1]) * math.copysign(1.0, s), float(r[1, 1])), pitch, 0.0
    return math.atan2(float(r[2, 1]), float(r[2, 2])), math.asin(s), math.atan2(float(r[1, 0]), float(r[0, 0]))


def record_up(stamp_ns: np.ndarray, acc: np.ndarray, *, saturation_m_s2: float = math.inf) -> np.ndarray | None:
    """Mean specific force of a record in the sensor frame [m/s^2], robust to motion.

    Means over :data:`BLOCK_S` blocks, then the median of each component over the blocks.
    Samples that are not finite, saturated or stamped before the epoch are left out. None when
    nothing is usable.
    """
    a = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.abs(a) < saturation_m_s2, axis=1) & (t >= 0)
    a, t = a[ok], t[ok]
    if a.shape[0] == 0:
        return None
    block = ((t - t.min()) // int(BLOCK_S * 1e9)).astype(np.int64)
    _, start = np.unique(block, return_index=True)
    sums = np.add.reduceat(a, start, axis=0)
    counts = np.diff(np.append(start, a.shape[0]))[:, None]
    up = np.median(sums / counts, axis=0)
    return up if float(np.linalg.norm(up)) > 0.0 else None


#: What :func:`record_up_chunked` returns for a record whose blocks are not in time order.
UNORDERED: Final = object()


def record_up_chunked(
    chunks: Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]], *, saturation_m_s2: float = math.inf
) -> np.ndarray | object | None:
    """:func:`record_up` of a record too long to hold: ``chunks()`` yields its (stamps, acc) in order, twice.

    The same blocks (from the earliest usable stamp), their means and the median over them; the
    sums of a block split between two pieces are added in another order, so the result agrees to
    rounding. Returns :data:`UNORDERED` when a block comes back after a later one (stamps that
    jump back): :func:`record_up` must then see the whole record.
    """
    t_min: int | None = None
    for t, a in chunks():
        t, a = _usable(t, a, saturation_m_s2)
        if t.size:
            t_min = int(t.min()) if t_min is None else min(t_min, int(t.min()))
    if t_min is None:
        return None
    means: list[np.ndarray] = []
    current = -1
    acc_sum = np.zeros(3)
    acc_n = 0
    for t, a in chunks():
        t, a = _usable(t, a, saturation_m_s2)
        if t.size == 0:
            continue
        block = (t - t_min) // int(BLOCK_S * 1e9)
        if block[0] < current or np.any(np.diff(block) < 0):
            return UNORDERED
        _, start = np.unique(block, return_index=True)
        sums = np.add.reduceat(a, start, axis=0)
        counts = np.diff(np.append(start, a.shape[0]))
        for i, b in enumerate(block[start].tolist()):
            if b != current:
                if acc_n:
                    means.append(acc_sum / acc_n)
                current, acc_sum, acc_n = b, np.zeros(3), 0
            acc_sum = acc_sum + sums[i]
            acc_n += int(counts[i])
    if acc_n:
        means.append(acc_sum / acc_n)
    up = np.median(np.vstack(means), axis=0)
    return up if float(np.linalg.norm(up)) > 0.0 else None


def _usable(t: np.ndarray, acc: np.ndarray, saturation_m_s2: float) -> tuple[np.ndarray, np.ndarray]:
    """The samples :func:`record_up` uses: finite, unsaturated, stamped at or after the epoch."""
    a = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(t, dtype=np.int64).reshape(-1)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.abs(a) < saturation_m_s2, axis=1) & (s >= 0)
    return s[ok], a[ok]


def _axis_of(u: np.ndarray) -> tuple[int, int, float]:
    """Index, sign and angle [deg] to the sensor axis nearest ``u`` (unit)."""
    k = int(np.argmax(np.abs(u)))
    sign = 1 if u[k] >= 0 else -1
    return k, sign, math.degrees(math.acos(min(1.0, abs(float(u[k])))))


def _snapped_forward(left: np.ndarray, up: np.ndarray, s: np.ndarray) -> np.ndarray | None:
    """The sensor axis (a signed unit vector) nearest the vehicle's forward ``left x up``, or None
    when it is more than SNAP_DEG from every axis."""
    forward_flu = np.cross(left, up)
    k, sign, off_deg = _axis_of(s.T @ forward_flu)
    if off_deg > SNAP_DEG:
        return None
    out = np.zeros(3)
    out[k] = sign
    return out


def forward_from_turns(
    stamp_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray, cfg: ConditioningConfig, up_sensor: np.ndarray
) -> np.ndarray | None:
    """The sensor axis pointing forward (a signed unit vector in the sensor's axes), or None.

    A ground vehicle driving forward through a turn at yaw rate r feels a centripetal
    acceleration v r toward the inside: to its left when r > 0 (REP-103, z up). So the
    horizontal direction of the specific force that follows the yaw rate is left, and forward is
    left x up. Trusted only when the record turns, the correlation is clear and the result lies
    near a sensor axis; a vehicle that mostly reverses would invert it (docs/model.md).
    """
    from scipy.signal import butter, sosfiltfilt  # the core import stays light without it

    t = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
    a = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(w), axis=1) & (t >= 0)
    t, a, w = t[ok], a[ok], w[ok]
    if t.shape[0] < 16 or (t.max() - t.min()) * 1e-9 < TURN_MIN_S:
        return None
    if not np.any(np.diff(t) > 0):
        return None
    fs_hz = estimate_rate_hz(t).rate_hz  # the filter's design rate: that of the samples (rate.py)
    if fs_hz < 4.0 * TURN_LOWPASS_HZ:
        return None
    s = sensor_to_flu(cfg)
    up = s @ (np.asarray(up_sensor, dtype=np.float64) / np.linalg.norm(up_sensor))
    a_f = a @ s.T
    rate = (w @ s.T) @ up
    horiz = a_f - np.outer(a_f @ up, up)
    sos = butter(2, TURN_LOWPASS_HZ, fs=fs_hz, output="sos")
    rate = sosfiltfilt(sos, rate - rate.mean())
    horiz = sosfiltfilt(sos, horiz - horiz.mean(axis=0), axis=0)
    if float(np.std(rate)) < TURN_MIN_RATE_RAD_S:
        return None
    coef = horiz.T @ rate / float(rate @ rate)  # m/s per rad/s along each axis: the speed, leftward
    norm = float(np.linalg.norm(coef))
    if norm == 0.0:
        return None
    left = coef / norm
    along = horiz @ left
    if float(np.std(along)) == 0.0 or float(np.corrcoef(along, rate)[0, 1]) < TURN_MIN_CORR:
        return None
    return _snapped_forward(left, up, s)


def forward_from_turns_chunked(
    chunks: Callable[[], Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]], cfg: ConditioningConfig,
    up_sensor: np.ndarray,
) -> np.ndarray | None:
    """:func:`forward_from_turns` of a record too long to hold; ``chunks()`` yields its (stamps, acc, gyro) in order.

    ``chunks`` is called twice (a scratch file read again), and memory does not grow with the
    record: the rule needs only sums. The whole-record rule low-passes the yaw rate and the
    horizontal specific force with a zero-phase Butterworth (``sosfiltfilt``: ``|H|^2`` on each)
    and then takes sums of their products: their means, the yaw rate's variance, their
    covariances. Here each series goes forward twice through the same filter, its state carried
    from piece to piece (``H^2`` on each: the same ``|H|^4`` weighting of the cross-spectrum as
    the zero-phase filter gives, and a common phase, which the products cancel), and the products
    are summed as they come. The filter starts in its steady state at the first sample, as
    ``sosfiltfilt`` does (``sosfilt_zi``), so the two differ only in the filter's transient at the
    record's two ends (about a second of a record of at least :data:`TURN_MIN_S`); the answer is a
    sensor axis or None, the same for a record that clearly turns or clearly does not.
    """
    from scipy.signal import butter, sosfilt, sosfilt_zi  # the core import stays light without it

    from .rate import estimate_rate_hz_chunked

    def valid() -> Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        for t, acc, gyro in chunks():
            t = np.asarray(t, dtype=np.int64).reshape(-1)
            a = np.asarray(acc, dtype=np.float64).reshape(-1, 3)
            w = np.asarray(gyro, dtype=np.float64).reshape(-1, 3)
            ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(w), axis=1) & (t >= 0)
            if np.any(ok):
                yield t[ok], a[ok], w[ok]

    n = 0
    t_lo = t_hi = 0
    increasing = False
    last: int | None = None
    for t, _a, _w in valid():
        t_lo, t_hi = (int(t.min()), int(t.max())) if n == 0 else (min(t_lo, int(t.min())), max(t_hi, int(t.max())))
        increasing = increasing or bool(np.any(np.diff(t) > 0)) or (last is not None and int(t[0]) > last)
        last = int(t[-1])
        n += t.shape[0]
    if n < 16 or (t_hi - t_lo) * 1e-9 < TURN_MIN_S or not increasing:
        return None
    fs_hz = estimate_rate_hz_chunked(lambda: (t for t, _a, _w in valid())).rate_hz
    if fs_hz < 4.0 * TURN_LOWPASS_HZ:
        return None
    s = sensor_to_flu(cfg)
    up = s @ (np.asarray(up_sensor, dtype=np.float64) / np.linalg.norm(up_sensor))
    sos = butter(2, TURN_LOWPASS_HZ, fs=fs_hz, output="sos")
    zi_unit = sosfilt_zi(sos)  # (sections, 2): the state of a unit step's steady state
    # Columns: yaw rate, then the horizontal specific force (3); two passes' states per column.
    zi: list[np.ndarray] | None = None
    sums = np.zeros(4)
    prods = np.zeros((4, 4))
    for _t, a, w in valid():
        a_f = a @ s.T
        x = np.column_stack(((w @ s.T) @ up, a_f - np.outer(a_f @ up, up)))
        if zi is None:
            first = x[0]
            zi = [zi_unit[:, :, None] * first[None, None, :], zi_unit[:, :, None] * first[None, None, :]]
        y, zi[0] = sosfilt(sos, x, axis=0, zi=zi[0])
        y, zi[1] = sosfilt(sos, y, axis=0, zi=zi[1])
        sums += y.sum(axis=0)
        prods += y.T @ y
    mean = sums / n
    cov = prods / n - np.outer(mean, mean)
    var_rate = float(cov[0, 0])
    if math.sqrt(max(var_rate, 0.0)) < TURN_MIN_RATE_RAD_S:
        return None
    coef = cov[1:, 0] / var_rate  # m/s per rad/s along each axis: the speed, leftward
    norm = float(np.linalg.norm(coef))
    if norm == 0.0:
        return None
    left = coef / norm
    var_along = float(left @ cov[1:, 1:] @ left)
    if var_along <= 0.0 or float(left @ cov[1:, 0]) / math.sqrt(var_along * var_rate) < TURN_MIN_CORR:
        return None
    return _snapped_forward(left, up, s)


@dataclass(frozen=True)
class GravityCheck:
    """Where gravity was measured, and what to set when the mounting looks wrong."""

    #: Measured up (specific force direction) in the sensor's reported axes, unit vector.
    up_sensor: tuple[float, float, float]
    #: The same direction in the vehicle's FLU axes after the configured mounting.
    up_vehicle: tuple[float, float, float]
    #: Angle between measured up and vehicle up [deg].
    angle_from_up_deg: float
    #: Within :data:`MAX_TILT_DEG`.
    ok: bool
    #: The sensor axis nearest to up, e.g. "+y".
    sensor_axis: str
    #: Magnitude of the mean specific force [m/s^2] (about g when the record is long enough).
    magnitude_m_s2: float
    #: One line for a user: the finding and, when not ok, the settings to try.
    message: str
    #: The conditioning.mount_* values that would put gravity on vehicle up (None when ok).
    suggestion: dict[str, float] | None = field(default=None)
    #: Whether the suggestion's yaw is known (from the turns), not just kept.
    yaw_known: bool = False
    #: The replay options that apply the suggestion (``--mount-rpy-deg R P Y``, degrees), or None.
    advice: str | None = None
    #: ``message`` as the node words it: the node's parameters instead of the replay's options.
    node_message: str | None = None
    #: False when the record cannot show gravity's direction (an accelerometer axis not measured):
    #: then ``up_vehicle`` and ``angle_from_up_deg`` are NaN (null in summary.json) and ``ok`` False.
    checked: bool = True

    def as_dict(self) -> dict[str, object]:
        return {
            "checked": self.checked,
            "up_sensor": list(self.up_sensor),
            "up_vehicle": list(self.up_vehicle) if self.checked else None,
            "angle_from_up_deg": self.angle_from_up_deg if self.checked else None,
            "ok": self.ok,
            "sensor_axis": self.sensor_axis,
            "magnitude_m_s2": self.magnitude_m_s2,
            "message": self.message,
            "suggestion": self.suggestion,
            "advice": self.advice,
            "yaw_known": self.yaw_known,
        }


def _suggest(up_sensor: np.ndarray, cfg: ConditioningConfig, forward_sensor: np.ndarray | None) -> dict[str, float]:
    """Mounting angles that put ``up_sensor`` exactly on vehicle up (and ``forward_sensor`` forward).

    Rounded to :data:`ADVICE_DECIMALS` in degrees, so the radians are those of the flags a user
    pastes (``--mount-rpy-deg``), and the advice converges: applied, it leaves under 0.1 deg.
    """
    s = sensor_to_flu(cfg)
    up = s @ up_sensor
    up = up / np.linalg.norm(up)
    if forward_sensor is not None:
        fwd = s @ forward_sensor
        fwd = fwd - (fwd @ up) * up
        fwd /= np.linalg.norm(fwd)
        # Rows: where forward, left and up of the vehicle lie in the sensor axes.
        roll, pitch, yaw = rpy_from_matrix(np.vstack([fwd, np.cross(up, fwd), up]))
    else:
        roll, pitch = level_rpy(up)
        yaw = cfg.mount_yaw_rad  # not in gravity: the configured one is kept
    deg = [round(math.degrees(a), ADVICE_DECIMALS) + 0.0 for a in (roll, pitch, yaw)]  # + 0.0: no "-0"
    deg = [180.0 if d == -180.0 else d for d in deg]  # one name for the half turn
    return {"mount_roll_rad": math.radians(deg[0]), "mount_pitch_rad": math.radians(deg[1]),
            "mount_yaw_rad": math.radians(deg[2])}


def advice_degrees(suggestion: dict[str, float]) -> tuple[str, str, str]:
    """Roll, pitch and yaw of ``suggestion`` in degrees as the advice writes them."""
    r, p, y = (f"{round(math.degrees(suggestion[k]), ADVICE_DECIMALS) + 0.0:g}"
               for k in ("mount_roll_rad", "mount_pitch_rad", "mount_yaw_rad"))
    return r, p, y


def advice_flags(suggestion: dict[str, float], cfg: ConditioningConfig) -> str:
    """The replay options that apply ``suggestion``, in degrees as the CLI takes them."""
    r, p, y = advice_degrees(suggestion)
    frame = f"--sensor-frame {cfg.sensor_frame} " if cfg.sensor_frame != "flu" else ""
    return f"{frame}--mount-rpy-deg {r} {p} {y}"


def node_advice(suggestion: dict[str, float]) -> str:
    """The node's parameters that apply ``suggestion``: ROS parameters are radians (REP-103), given
    to six digits, which keeps the degrees of :func:`advice_flags` to well under 0.001 deg."""
    return "--ros-args " + " ".join(f"-p conditioning.{k}:={suggestion[k]:.6f}"
                                    for k in ("mount_roll_rad", "mount_pitch_rad", "mount_yaw_rad"))


def _forward_axis(suggestion: dict[str, float], cfg: ConditioningConfig) -> str:
    """The sensor axis (e.g. "+x") nearest vehicle forward under ``suggestion``."""
    rot = rotation_rpy(suggestion["mount_roll_rad"], suggestion["mount_pitch_rad"],
                       suggestion["mount_yaw_rad"]) @ sensor_to_flu(cfg)
    k, sign, _ = _axis_of(rot.T @ np.array([1.0, 0.0, 0.0]))
    return f"{'+' if sign > 0 else '-'}{_AXES[k]}"


#: A mean specific force outside this fraction of g is a unit or scale error, not motion: a
#: sustained 0.3 g of braking or cornering moves it by under 5 %.
MAGNITUDE_TOLERANCE = 0.25


def _scale_note(magnitude_m_s2: float, g_m_s2: float) -> str:
    """Why a mean specific force of this magnitude cannot be gravity in m/s^2, or ""."""
    ratio = magnitude_m_s2 / g_m_s2
    if abs(ratio - 1.0) <= MAGNITUDE_TOLERANCE:
        return ""
    if abs(ratio * g_m_s2 - 1.0) <= MAGNITUDE_TOLERANCE:
        hint = "it looks like the accelerometer is in g: give --accel-unit g for a CSV, or scale the input by 9.81"
    elif abs(ratio - g_m_s2) <= MAGNITUDE_TOLERANCE * g_m_s2:
        hint = "it looks like m/s^2 read as g: drop --accel-unit g"
    else:
        hint = "check the accelerometer's unit and scale"
    return (f"the mean specific force is {magnitude_m_s2:.3g} m/s^2, not about g = {g_m_s2:g} m/s^2, so every "
            f"acceleration is scaled wrong; {hint}")


def check(
    up_sensor: np.ndarray,
    cfg: ConditioningConfig,
    *,
    forward_sensor: np.ndarray | None = None,
    vehicle_from_sensor_axes: np.ndarray | None = None,
) -> GravityCheck:
    """Check a measured up (mean specific force, sensor axes) against the configured mounting.

    ``vehicle_from_sensor_axes`` replaces the configured mounting (a levelled one, live).
    """
    u = np.asarray(up_sensor, dtype=np.float64).reshape(3)
    magnitude = float(np.linalg.norm(u))
    u = u / magnitude
    u_t = (float(u[0]), float(u[1]), float(u[2]))
    rot = vehicle_from_sensor(cfg) if vehicle_from_sensor_axes is None else vehicle_from_sensor_axes
    uv = rot @ u
    uv_t = (float(uv[0]), float(uv[1]), float(uv[2]))
    angle = math.degrees(math.acos(max(-1.0, min(1.0, float(uv[2])))))
    k, sign, _ = _axis_of(u)
    axis = f"{'+' if sign > 0 else '-'}{_AXES[k]}"
    where = (f"gravity is on {axis} of the sensor ({cfg.sensor_frame.upper()}, {magnitude:.2f} m/s^2 mean specific "
             f"force), {angle:.1f} deg from vehicle up with the configured mounting")
    scale = _scale_note(magnitude, cfg.g_m_s2)
    if scale:
        # A wrong unit scales every number the run gives: no mounting advice can make up for it.
        return GravityCheck(u_t, uv_t, angle, False, axis, magnitude, f"{where}: {scale}")
    if angle <= MAX_TILT_DEG:
        return GravityCheck(u_t, uv_t, angle, True, axis, magnitude, where + ": ok")
    suggestion = _suggest(u, cfg, forward_sensor)
    fk, fsign, _ = _axis_of(sensor_to_flu(cfg) @ u)
    pose = _POSE[(_AXES[fk], fsign)]
    flags = advice_flags(suggestion, cfg)
    deg = advice_degrees(suggestion)

    def yaw_note(yaw: str) -> str:
        if forward_sensor is not None:
            fa, fs_, _ = _axis_of(forward_sensor)
            return f" (forward is {'+' if fs_ > 0 else '-'}{_AXES[fa]} of the sensor, from the turns)"
        # Gravity fixes roll and pitch only: the yaw is a question for the user, not a guess.
        return (f"; gravity cannot show the yaw: {yaw} keeps the configured one, which takes "
                f"{_forward_axis(suggestion, cfg)} of the sensor as forward. Is that the sensor axis pointing to "
                f"the front of the vehicle? If not, change {yaw.split(' ', 1)[0]} by the turn about up that brings it "
                "there")

    message = f"{where}: it looks mounted {pose}; rerun with {flags}{yaw_note(f'Y = {deg[2]}')}"
    node_yaw = f"conditioning.mount_yaw_rad = {suggestion['mount_yaw_rad']:.6f} ({deg[2]} deg)"
    node_message = (f"{where}: it looks mounted {pose}; restart the node with {node_advice(suggestion)} (roll "
                    f"{deg[0]}, pitch {deg[1]}, yaw {deg[2]} deg; the same keys in its --params-file)"
                    f"{yaw_note(node_yaw)}")
    return GravityCheck(u_t, uv_t, angle, False, axis, magnitude, message, suggestion, forward_sensor is not None,
                        advice=flags, node_message=node_message)


def check_record(
    stamp_ns: np.ndarray,
    acc: np.ndarray,
    gyro: np.ndarray | None,
    cfg: ConditioningConfig,
    *,
    accel_measured: tuple[bool, bool, bool] = (True, True, True),
    vehicle_from_sensor_axes: np.ndarray | None = None,
) -> GravityCheck | None:
    """:func:`check` for a whole record (the offline replay); None when no sample is usable.

    ``accel_measured`` says which accelerometer axes the recording has: with one missing, the
    direction of gravity cannot be seen (a single-axis sensor always reads it on its one axis),
    so the check says it was not made, never "ok". ``vehicle_from_sensor_axes`` replaces the
    configured mounting (a levelled one).
    """
    up = record_up(stamp_ns, acc, saturation_m_s2=cfg.accel_saturation_m_s2)
    if up is None:
        return None
    return check_up(up, cfg, accel_measured=accel_measured, vehicle_from_sensor_axes=vehicle_from_sensor_axes,
                    forward=None if gyro is None else lambda: forward_from_turns(stamp_ns, acc, gyro, cfg, up))


def check_up(
    up: np.ndarray,
    cfg: ConditioningConfig,
    *,
    accel_measured: tuple[bool, bool, bool] = (True, True, True),
    vehicle_from_sensor_axes: np.ndarray | None = None,
    forward: Callable[[], np.ndarray | None] | None = None,
) -> GravityCheck:
    """:func:`check_record` once the record's mean ``up`` is known (a reader in pieces sums it itself).

    ``forward()`` finds the sensor's forward axis from the turns; it is asked only when the
    configured mounting is found wrong, since it needs the whole record.
    """
    if not all(accel_measured):
        missing = ", ".join(a for a, ok in zip(_AXES, accel_measured, strict=True) if not ok)
        u = up / float(np.linalg.norm(up))
        k, sign, _ = _axis_of(u)
        return GravityCheck(
            (float(u[0]), float(u[1]), float(u[2])), (math.nan,) * 3, math.nan, False,
            f"{'+' if sign > 0 else '-'}{_AXES[k]}", float(np.linalg.norm(up)),
            f"gravity not checked: the accelerometer's {missing} axis is not measured, so the direction of "
            "gravity (the mounting) cannot be seen; make sure the measured axis is the vehicle's vertical",
            checked=False)
    first = check(up, cfg, vehicle_from_sensor_axes=vehicle_from_sensor_axes)
    if first.ok or forward is None or vehicle_from_sensor_axes is not None:
        return first
    found = forward()
    return first if found is None else check(up, cfg, forward_sensor=found)
