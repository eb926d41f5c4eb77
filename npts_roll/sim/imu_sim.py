"""Synthetic IMUs: the exact inverse of :mod:`npts_roll.core.conditioning`, for tests and bag making.

A floor IMU on a floor that heaves, sways and rolls measures specific force f = a - g in its own
axes, rolled with the floor; a body IMU on the NPTS or at the patient measures the same along
the NPTS body axes. Vectors are produced in SAE, then taken to the sensor frame by the inverse of
the conditioning's ``sensor_to_sae`` matrix, so the mounting rotation and the FLU/FRD choice are
covered by the same code that undoes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.conditioning import ConditioningConfig, sensor_to_sae


@dataclass(frozen=True)
class ImuNoise:
    """White noise densities as standard deviations per sample, and constant biases."""

    accel_sigma_m_s2: float = 0.0
    gyro_sigma_rad_s: float = 0.0
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gyro_bias_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


def specific_force_sae(
    a_y_m_s2: np.ndarray, a_z_m_s2: np.ndarray, roll_rad: np.ndarray, *, g_m_s2: float = 9.81
) -> np.ndarray:
    """Specific force (N, 3) in body SAE axes of a point accelerating (0, a_y, a_z) in the
    horizontal SAE frame, on a body rolled by ``roll_rad``: f_b = Rx(roll)^T (a - (0, 0, g))."""
    c = np.cos(roll_rad)
    s = np.sin(roll_rad)
    fy_w = np.asarray(a_y_m_s2, dtype=np.float64)
    fz_w = np.asarray(a_z_m_s2, dtype=np.float64) - g_m_s2
    out = np.zeros((fy_w.shape[0], 3))
    out[:, 1] = c * fy_w + s * fz_w
    out[:, 2] = -s * fy_w + c * fz_w
    return out


def to_sensor(
    f_sae: np.ndarray,
    omega_sae: np.ndarray,
    cfg: ConditioningConfig,
    *,
    noise: ImuNoise | None = None,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(specific force, angular rate) in the sensor frame of ``cfg``, with optional noise/bias."""
    rot = sensor_to_sae(cfg)
    acc = f_sae @ rot  # rot^T applied row-wise: v_sensor = rot^T v_sae
    gyro = omega_sae @ rot
    if noise is not None:
        acc, gyro = add_noise(acc, gyro, noise, rng)
    return acc, gyro


def add_noise(
    acc: np.ndarray, gyro: np.ndarray, noise: ImuNoise, rng: np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray]:
    """Readings with the constant biases and white noise of ``noise`` added (new arrays)."""
    acc = acc + np.asarray(noise.accel_bias_m_s2)
    gyro = gyro + np.asarray(noise.gyro_bias_rad_s)
    if noise.accel_sigma_m_s2 > 0.0 or noise.gyro_sigma_rad_s > 0.0:
        if rng is None:
            raise ValueError("noise needs an rng")
        acc = acc + rng.normal(0.0, noise.accel_sigma_m_s2, acc.shape)
        gyro = gyro + rng.normal(0.0, noise.gyro_sigma_rad_s, gyro.shape)
    return acc, gyro


def floor_imu(
    zdd_m_s2: np.ndarray,
    ydd_m_s2: np.ndarray,
    theta_rad: np.ndarray,
    thetad_rad_s: np.ndarray,
    cfg: ConditioningConfig,
    *,
    noise: ImuNoise | None = None,
    rng: np.random.Generator | None = None,
    g_m_s2: float = 9.81,
) -> tuple[np.ndarray, np.ndarray]:
    """Floor IMU readings (sensor frame) for floor heave/sway accelerations and roll (SAE)."""
    f = specific_force_sae(ydd_m_s2, zdd_m_s2, theta_rad, g_m_s2=g_m_s2)
    omega = np.zeros_like(f)
    omega[:, 0] = thetad_rad_s
    return to_sensor(f, omega, cfg, noise=noise, rng=rng)


def body_imus(
    zdd_m_s2: np.ndarray,
    ydd_m_s2: np.ndarray,
    states: np.ndarray,
    outputs: np.ndarray,
    cfg: ConditioningConfig | None = None,
    *,
    noise: ImuNoise | None = None,
    rng: np.random.Generator | None = None,
    g_m_s2: float = 9.81,
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """IMUs at the NPTS centre of mass and at the patient, axes along the NPTS body.

    ``states`` and ``outputs`` are a model run (:func:`npts_roll.core.integrate.simulate`, any form)
    driven by the same floor motion. Eqs. (8)-(9) give each point's acceleration relative to the
    floor pivot in body axes, with the absolute vertical included through q1dd; the floor's sway
    is added in the horizontal frame, then the specific force is taken back to the body rolled by
    q2. The roll rate q2d is what both gyros see.
    """
    del zdd_m_s2  # already inside the absolute q1dd of the outputs
    cfg = cfg or ConditioningConfig()
    q2 = states[:, 1]
    omega = np.zeros((q2.shape[0], 3))
    omega[:, 0] = states[:, 4]
    c = np.cos(q2)
    s = np.sin(q2)
    result: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (col_y, col_z) in (("npts", (4, 5)), ("patient", (6, 7))):
        a_by = outputs[:, col_y]
        a_bz = outputs[:, col_z]
        a_wy = ydd_m_s2 + c * a_by - s * a_bz
        a_wz = s * a_by + c * a_bz
        f = specific_force_sae(a_wy, a_wz, q2, g_m_s2=g_m_s2)
        result[name] = to_sensor(f, omega, cfg, noise=noise, rng=rng)
    return result
