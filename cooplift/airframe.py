"""The quadcopter's geometry, written once: where its four rotors are and which way each turns (paper eq. 3).

The controller's model, the emulated vehicle's allocation and the viewer's drawing take it from here. The numba
physics (cooplift/physics.py) writes the same moments out term by term for speed; tests/test_physics.py checks its
Jacobian against the model built from this mixer, so the two cannot drift apart."""

from __future__ import annotations

import math

import numpy as np

from cooplift.scenario import Vehicle

ROTOR_XY = np.array([(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)])  # rotor i at arm * (x, y), body FLU
SPIN = np.array([1.0, -1.0, 1.0, -1.0])  # yaw moment per unit thrust, in units of kappa (rotors 1, 3 one way)


def rotor_positions_m(arm_m: float) -> np.ndarray:
    """(4, 3) rotor centres [m; body FLU]."""
    return np.column_stack([arm_m * ROTOR_XY, np.zeros(4)])


def mixer(vehicle: Vehicle) -> np.ndarray:
    """(3, 4) body moments [N m] per rotor force [N] (paper eq. 3/5): rows roll (y F), pitch (-x F), yaw."""
    l, k = vehicle.arm, vehicle.kappa
    return np.vstack([l * ROTOR_XY[:, 1], -l * ROTOR_XY[:, 0], k * SPIN])


def motor_lag(dt_s: float, tau_s: float) -> tuple[float, float]:
    """(decay, mean_gain) of a rotor's first-order lag over dt_s: a force f heading for the command u ends at
    u + decay (f - u) and averages f + mean_gain (u - f) over dt_s (exact, as the physics integrates it)."""
    decay = math.exp(-dt_s / tau_s)
    return decay, 1.0 - tau_s / dt_s * (1.0 - decay)
