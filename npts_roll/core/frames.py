"""Axis conventions, written once.

The model works in SAE vehicle axes (SAE J670): x forward, y right, z down; roll positive right
side down. ROS (REP-103) uses FLU: x forward, y left, z up. The two frames share the x axis and
differ by a half turn about it, so roll angles and roll rates are the same number in both, while y
and z components change sign.
"""

from __future__ import annotations

import numpy as np

#: Maps a FLU vector to SAE (and back: the matrix is its own inverse).
FLU_TO_SAE = np.diag([1.0, -1.0, -1.0])


def rotation_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) Ry(pitch) Rx(roll) (REP-103 fixed-axis roll, pitch, yaw).

    Used for the IMU mounting: ``v_vehicle = R @ v_imu``.
    """
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx
