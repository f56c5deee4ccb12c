"""The state layouts, defined once. Nothing else in cooplift indexes a state vector by number.

Drone (simulator truth, 13 floats, float64):
    pos_m      [0:3]   world ENU
    vel_m_s    [3:6]   world ENU
    quat       [6:10]  (w, x, y, z), rotates body FLU into world ENU, unit norm
    rate_rad_s [10:13] body FLU angular velocity
Box (6 floats): pos_m [0:3], vel_m_s [3:6], world ENU.
Linear hover model (paper eq. 6, 12 floats): pos [0:3], vel [3:6], (roll, pitch, yaw) [6:9] Z-Y-X Euler angles,
    body rates [9:12].
"""

from __future__ import annotations

import math

import numpy as np

# Drone truth state: integer offsets (usable inside numba kernels) and the slices built from them.
POS0, VEL0, QUAT0, RATE0, DRONE_DIM = 0, 3, 6, 10, 13
POS, VEL, QUAT, RATE = slice(POS0, VEL0), slice(VEL0, QUAT0), slice(QUAT0, RATE0), slice(RATE0, DRONE_DIM)

BOX_POS, BOX_VEL, BOX_DIM = slice(0, 3), slice(3, 6), 6

# Linear model state (paper eq. 6).
L_POS, L_VEL, L_ANG, L_RATE, LIN_DIM = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), 12
ROLL, PITCH, YAW = 6, 7, 8
ROLL_RATE, PITCH_RATE, YAW_RATE = 9, 10, 11
N_INPUTS = 4  # rotor forces F1..F4 [N], rotors where cooplift/airframe.py puts them
N_DIST = 3  # disturbance force [N; world ENU]


def drone_at_rest(pos_m) -> np.ndarray:
    """(13,) state of a level drone at rest at pos_m [m; world ENU]."""
    x = np.zeros(DRONE_DIM)
    x[POS] = pos_m
    x[QUAT0] = 1.0
    return x


def _floats(q) -> list[float]:
    """A short vector's entries as Python floats (scalar math on them is ~10x cheaper than on numpy scalars)."""
    return q.tolist() if isinstance(q, np.ndarray) else [float(c) for c in q]


def wrap_rad(angle_rad: float) -> float:
    """The same angle in [-pi, pi]."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion -> (roll, pitch, yaw) [rad], Z-Y-X convention."""
    w, x, y, z = _floats(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) [rad], Z-Y-X -> (w, x, y, z) unit quaternion."""
    cr, sr = np.cos(rpy[0] / 2), np.sin(rpy[0] / 2)
    cp, sp = np.cos(rpy[1] / 2), np.sin(rpy[1] / 2)
    cy, sy = np.cos(rpy[2] / 2), np.sin(rpy[2] / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """(3, 3) rotation body FLU -> world ENU of a (w, x, y, z) unit quaternion."""
    w, x, y, z = _floats(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def to_linear(x13: np.ndarray) -> np.ndarray:
    """Drone truth (13,) -> linear-model state (12,) (paper eq. 6)."""
    out = np.empty(LIN_DIM)
    out[L_POS] = x13[POS]
    out[L_VEL] = x13[VEL]
    out[L_ANG] = quat_to_euler(x13[QUAT])
    out[L_RATE] = x13[RATE]
    return out


def from_linear(x12: np.ndarray) -> np.ndarray:
    """Linear-model state (12,) -> drone truth (13,)."""
    out = np.empty(DRONE_DIM)
    out[POS] = x12[L_POS]
    out[VEL] = x12[L_VEL]
    out[QUAT] = euler_to_quat(x12[L_ANG])
    out[RATE] = x12[L_RATE]
    return out
