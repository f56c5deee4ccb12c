"""The state math on the layouts of cooplift/layout.py (re-exported here): rest states, quaternions, Euler angles,
the linear model's state. Nothing else in cooplift indexes a state vector by number."""

from __future__ import annotations

import math

import numpy as np

from cooplift.layout import (  # noqa: F401  (the layouts, re-exported beside the math on them)
    BODY_DIM,
    BODY_QUAT,
    BODY_QUAT0,
    BODY_RATE,
    BODY_RATE0,
    BOX_DIM,
    BOX_POS,
    BOX_VEL,
    DRONE_DIM,
    L_ANG,
    L_POS,
    L_RATE,
    L_VEL,
    LIN_DIM,
    N_DIST,
    N_INPUTS,
    PITCH,
    PITCH_RATE,
    POS,
    POS0,
    QUAT,
    QUAT0,
    RATE,
    RATE0,
    ROLL,
    ROLL_RATE,
    VEL,
    VEL0,
    YAW,
    YAW_RATE,
)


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
    return np.array(euler_floats(*_floats(q)))


def euler_floats(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """quat_to_euler on Python floats."""
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def euler_to_quat(rpy: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) [rad], Z-Y-X -> (w, x, y, z) unit quaternion."""
    return np.array(quat_floats(*_floats(rpy)))


def quat_floats(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """euler_to_quat on Python floats (w, x, y, z)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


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
