"""Frame conventions against vectors written by hand, independent of the code's helpers.

Each case states where the sensor's axes point in the vehicle, what it reads at rest and under a
known vehicle acceleration or rate, and what the model must receive in SAE (x forward, y right,
z down; REP-103 FLU outside, SAE J670 inside). The readings and the expectations are worked out
from the physical picture in the comments, never from ``sensor_to_sae`` or ``rotation_rpy``, so a
wrong sign, a dropped FRD flip or a reversed roll-pitch-yaw order fails here.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from npts_roll.core.conditioning import ConditioningConfig
from npts_roll.core.pipeline import COL_W, Pipeline

G = 9.81
A = 1.5  # a vehicle acceleration [m/s^2]
P_RATE = 0.3  # a roll rate, right side down [rad/s]
R_RATE = 0.2  # a yaw rate, turning left (about up) [rad/s]
H = math.pi / 2
T0_NS = 1_700_000_000_000_000_000

# Per case: the mounting, then pairs of (sensor reading, expected SAE vector).
# SAE expectations: at rest the specific force points up, i.e. (0, 0, -g); a forward
# acceleration is +x; a leftward one is -y (SAE y is right); a right-side-down roll rate is +x;
# a left turn (yaw about up) is -z (SAE z is down).
CASES = {
    # FLU sensor, level: its axes are the vehicle's.
    "flu level": (ConditioningConfig(), [
        ((0, 0, G), (0, 0, -G)),
        ((A, 0, G), (A, 0, -G)),  # forward
        ((0, A, G), (0, -A, -G)),  # left
    ], [((P_RATE, 0, 0), (P_RATE, 0, 0)), ((0, 0, R_RATE), (0, 0, -R_RATE))]),
    # FLU sensor upside down (rolled half a turn about x): its y points right, its z down, so it
    # reads -g on z at rest and a leftward acceleration on -y.
    "flu upside down": (ConditioningConfig(mount_roll_rad=math.pi), [
        ((0, 0, -G), (0, 0, -G)),
        ((0, -A, -G), (0, -A, -G)),  # left
        ((A, 0, -G), (A, 0, -G)),  # forward
    ], [((0, 0, -R_RATE), (0, 0, -R_RATE))]),  # a left turn is about its -z
    # FLU sensor yawed +90 deg: its x points left, its y points back. A forward acceleration
    # reads on -y, a leftward one on +x; a right-side-down roll (about forward) on -y.
    "flu yawed 90": (ConditioningConfig(mount_yaw_rad=H), [
        ((0, 0, G), (0, 0, -G)),
        ((0, -A, G), (A, 0, -G)),  # forward
        ((A, 0, G), (0, -A, -G)),  # left
    ], [((0, -P_RATE, 0), (P_RATE, 0, 0)), ((0, 0, R_RATE), (0, 0, -R_RATE))]),
    # FLU sensor on its side, +y up, x forward: its z = x cross y points right. It reads +g on
    # y at rest and a leftward acceleration on -z; a left turn is about its +y.
    "flu on its side": (ConditioningConfig(mount_roll_rad=H), [
        ((0, G, 0), (0, 0, -G)),
        ((0, G, -A), (0, -A, -G)),  # left
        ((A, G, 0), (A, 0, -G)),  # forward
    ], [((0, R_RATE, 0), (0, 0, -R_RATE)), ((P_RATE, 0, 0), (P_RATE, 0, 0))]),
    # The Husky of test/data/real (PROVENANCE.md): FLU, +y up, -z forward, so x points right.
    # A forward acceleration reads on -z, a leftward one on -x. Two angles: order matters.
    "flu husky": (ConditioningConfig(mount_roll_rad=H, mount_yaw_rad=-H), [
        ((0, G, 0), (0, 0, -G)),
        ((0, G, -A), (A, 0, -G)),  # forward
        ((-A, G, 0), (0, -A, -G)),  # left
    ], [((0, R_RATE, 0), (0, 0, -R_RATE)), ((0, 0, -P_RATE), (P_RATE, 0, 0))]),
    # FRD sensor, level: x forward, y right, z down, the SAE axes themselves. At rest it reads
    # -g on z (specific force points up); a leftward acceleration reads on -y.
    "frd level": (ConditioningConfig(sensor_frame="frd"), [
        ((0, 0, -G), (0, 0, -G)),
        ((0, -A, -G), (0, -A, -G)),  # left
        ((A, 0, -G), (A, 0, -G)),  # forward
    ], [((P_RATE, 0, 0), (P_RATE, 0, 0)), ((0, 0, -R_RATE), (0, 0, -R_RATE))]),
    # FRD sensor upside down: its z points up (reads +g), its y points left.
    "frd upside down": (ConditioningConfig(sensor_frame="frd", mount_roll_rad=math.pi), [
        ((0, 0, G), (0, 0, -G)),
        ((0, A, G), (0, -A, -G)),  # left
    ], [((0, 0, R_RATE), (0, 0, -R_RATE))]),
    # FRD sensor yawed +90 deg (the mounting acts on its FLU equivalent, whose x points left
    # and y back): its x points left, its y (minus the FLU y) forward, its z down.
    "frd yawed 90": (ConditioningConfig(sensor_frame="frd", mount_yaw_rad=H), [
        ((0, 0, -G), (0, 0, -G)),
        ((0, A, -G), (A, 0, -G)),  # forward
        ((A, 0, -G), (0, -A, -G)),  # left
    ], [((0, P_RATE, 0), (P_RATE, 0, 0))]),
    # FRD sensor on its side (FLU equivalent: y up, z right): its y points down (reads -g at
    # rest), its z points left.
    "frd on its side": (ConditioningConfig(sensor_frame="frd", mount_roll_rad=H), [
        ((0, -G, 0), (0, 0, -G)),
        ((0, -G, A), (0, -A, -G)),  # left
        ((A, -G, 0), (A, 0, -G)),  # forward
    ], [((0, -R_RATE, 0), (0, 0, -R_RATE))]),
}


@pytest.mark.parametrize("name", list(CASES))
def test_sensor_readings_reach_the_model_in_sae_as_worked_out_by_hand(name: str) -> None:
    cfg, accel_cases, gyro_cases = CASES[name]
    rot = cfg.sensor_to_sae()
    for reading, expected in accel_cases:
        assert_allclose(rot @ np.array(reading, dtype=float), expected, atol=1e-12, err_msg=f"{name}: {reading}")
    for reading, expected in gyro_cases:
        assert_allclose(rot @ np.array(reading, dtype=float), expected, atol=1e-12, err_msg=f"{name}: {reading}")


@pytest.mark.parametrize("name", list(CASES))
def test_a_sway_sine_reaches_the_pipeline_as_sae_sway_and_gravity_as_vehicle_up(name: str) -> None:
    """Through the pipeline: the case's rest reading plus its leftward reading scaled by a 2 Hz
    sine. The model's sway input (SAE, right positive) must be minus that sine, heave none, and
    the pipeline's running gravity estimate must say the mounting is right."""
    cfg, accel_cases, _ = CASES[name]
    rest = np.array(accel_cases[0][0], dtype=float)
    left = next(np.array(r, dtype=float) for r, e in accel_cases if e[1] == -A)
    fs_hz = 100.0
    t = np.arange(0.0, 12.0, 1 / fs_hz)
    wave = np.sin(2 * np.pi * 2.0 * t)
    acc = rest + np.outer(wave, left - rest) / A  # a leftward acceleration of `wave` m/s^2
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    pipe = Pipeline(conditioning=cfg)
    _, pred = pipe.push_batch(stamps, acc, np.zeros((t.size, 3)))
    w = pred.raw[:, COL_W]
    settled = t > 4.0
    # The 0.05 Hz high-pass: gain 0.9997 and 1.4 deg of phase at 2 Hz.
    assert np.corrcoef(w[settled, 1], -wave[settled])[0, 1] > 0.999
    assert np.abs(w[settled, 0]).max() < 1e-9
    check = pipe.gravity_check()
    assert check is not None and check.ok and check.angle_from_up_deg < 0.5, check


def test_a_known_heave_sine_keeps_its_sign_through_to_npts_vertical() -> None:
    """A level FLU floor IMU heaving up and down at 1 Hz, 1 m/s^2: far below the 4-9 Hz modes
    the NPTS follows the floor (transmissibility about 1, in phase), so npts/accel.z, up
    positive, is the floor's upward acceleration, not its negative."""
    fs_hz = 200.0
    t = np.arange(0.0, 20.0, 1 / fs_hz)
    up_m_s2 = np.sin(2 * np.pi * 1.0 * t)  # the floor's acceleration, up positive
    acc = np.column_stack([np.zeros_like(t), np.zeros_like(t), G + up_m_s2])  # reads +g up at rest
    stamps = T0_NS + np.round(t * 1e9).astype(np.int64)
    _, pred = Pipeline().push_batch(stamps, acc, np.zeros((t.size, 3)))
    settled = t > 5.0
    got = pred.npts_vertical_m_s2[settled]
    ref = up_m_s2[settled]
    assert np.corrcoef(got, ref)[0, 1] > 0.99
    # Quasi-static: 1 / (1 - (f / f_n)^2) for f_n of 4-9 Hz is 1.01-1.07.
    assert 0.95 < float(got @ ref / (ref @ ref)) < 1.15
    assert np.corrcoef(pred.floor_vertical_m_s2[settled], ref)[0, 1] > 0.99  # 2.9 deg of high-pass phase


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return (aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz)


def test_a_hand_made_quaternion_gives_the_floor_roll() -> None:
    """The vehicle rolled 10 deg right side down: world_from_vehicle = Rx(+10 deg), quaternion
    (sin 5 deg, 0, 0, cos 5 deg) in xyzw. A level sensor reports exactly that; a sensor yawed
    90 deg reports it composed with its mounting, (Rx(10) Rz(90)), whose quaternion is written
    out below; both must give a floor roll of +10 deg. The same sensor quaternion read as if
    the sensor were not yawed is a pitch of the vehicle, not a roll."""
    roll = math.radians(10.0)
    s5, c5, r2 = math.sin(roll / 2), math.cos(roll / 2), math.sqrt(0.5)
    level_q = (s5, 0.0, 0.0, c5)
    # (s5, 0, 0, c5) * (0, 0, sin 45, cos 45) by the Hamilton product, by hand:
    yawed_q = (r2 * s5, -r2 * s5, r2 * c5, r2 * c5)
    assert_allclose(_quat_mul(level_q, (0.0, 0.0, r2, r2)), yawed_q, atol=1e-15)  # the hand product
    n = 50
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 2_000_000
    for cfg, q, expected in (
        (ConditioningConfig(use_orientation=True), level_q, roll),
        (ConditioningConfig(use_orientation=True, mount_yaw_rad=H), yawed_q, roll),
        (ConditioningConfig(use_orientation=True), yawed_q, 0.0),  # x of this sensor points left: no roll
    ):
        # The specific force of the rolled floor at rest: up in the world, seen from the sensor.
        _, pred = Pipeline(conditioning=cfg).push_batch(stamps, np.tile((0.0, 0.0, G), (n, 1)), np.zeros((n, 3)),
                                                        np.tile(q, (n, 1)))
        assert_allclose(pred.raw[:, COL_W][:, 2], expected, atol=1e-12)
