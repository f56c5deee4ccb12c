"""Linear hover model of one drone (paper eq. 5-9), continuous and discrete.

State (12,) and inputs (4,) as in cooplift.state; the disturbance d (3,) is a force [N; world ENU] acting on the
drone's centre of mass (paper eq. 14). Continuous form:  x' = Ac x + Bc u + bc + Bdc d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cooplift.agents.linalg import expm
from cooplift.airframe import mixer
from cooplift.scenario import Vehicle
from cooplift.state import L_ANG, L_POS, L_RATE, L_VEL, LIN_DIM, N_DIST, N_INPUTS, PITCH, ROLL


@dataclass(frozen=True)
class LinearModel:
    """x[k+1] = A x[k] + B u[k] + b + Bd d (discrete) or the continuous matrices (dt = 0)."""

    A: np.ndarray  # (n, n): n = 12, or 16 with the rotors' lag (with_rotor_lag)
    B: np.ndarray  # (n, 4)  [per N]
    b: np.ndarray  # (n,)    gravity term
    Bd: np.ndarray  # (n, 3) [per N of disturbance force]
    dt: float  # s; 0 for the continuous model

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """One discrete step (n,) -> (n,)."""
        out = self.A @ x + self.B @ u + self.b
        return out if d is None else out + self.Bd @ d


def continuous(vehicle: Vehicle, gravity: float) -> LinearModel:
    """The small-angle model linearised at level hover (paper eq. 5-6)."""
    A = np.zeros((LIN_DIM, LIN_DIM))
    A[L_POS, L_VEL] = np.eye(3)
    A[L_VEL.start + 0, PITCH] = gravity  # x'' = g pitch
    A[L_VEL.start + 1, ROLL] = -gravity  # y'' = -g roll
    A[L_ANG, L_RATE] = np.eye(3)
    B = np.zeros((LIN_DIM, N_INPUTS))
    B[L_VEL.start + 2, :] = 1.0 / vehicle.mass
    B[L_RATE, :] = mixer(vehicle) / np.array(vehicle.inertia)[:, None]
    b = np.zeros(LIN_DIM)
    b[L_VEL.start + 2] = -gravity
    Bd = np.zeros((LIN_DIM, N_DIST))
    Bd[L_VEL, :] = np.eye(3) / vehicle.mass
    return LinearModel(A, B, b, Bd, 0.0)


def discretize(model: LinearModel, dt: float, method: str = "zoh") -> LinearModel:
    """Exact zero-order hold (inputs, gravity and disturbance held over dt) or forward Euler (the paper's eq. 7-8)."""
    n = model.A.shape[0]
    if method == "euler":
        return LinearModel(np.eye(n) + model.A * dt, model.B * dt, model.b * dt, model.Bd * dt, dt)
    if method != "zoh":
        raise ValueError(f"discretization must be 'zoh' or 'euler', not {method!r}")
    inputs = np.hstack([model.B, model.b[:, None], model.Bd])
    m = inputs.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n] = model.A
    block[:n, n:] = inputs
    phi = expm(block * dt)
    Ad, G = phi[:n, :n], phi[:n, n:]
    return LinearModel(Ad, G[:, :N_INPUTS], G[:, N_INPUTS], G[:, N_INPUTS + 1:], dt)


def with_rotor_lag(model: LinearModel, tau_s: float) -> LinearModel:
    """The continuous model with each rotor's force a first-order lag of its command (time constant tau_s):
    state (x (12,), f (4,) the rotor forces [N]), input the commands; x' = A x + B f + ..., f' = (u - f) / tau_s."""
    n, m = model.A.shape[0], model.B.shape[1]
    A = np.zeros((n + m, n + m))
    A[:n, :n], A[:n, n:], A[n:, n:] = model.A, model.B, -np.eye(m) / tau_s
    B = np.vstack([np.zeros((n, m)), np.eye(m) / tau_s])
    return LinearModel(A, B, np.r_[model.b, np.zeros(m)], np.vstack([model.Bd, np.zeros((m, model.Bd.shape[1]))]),
                       0.0)


def hover_model(vehicle: Vehicle, gravity: float, dt: float, method: str = "zoh") -> LinearModel:
    """The discrete hover model the controller uses."""
    return discretize(continuous(vehicle, gravity), dt, method)


def hover_input(vehicle: Vehicle, gravity: float) -> np.ndarray:
    """(4,) rotor forces [N] that hold the drone level against its own weight."""
    return np.full(N_INPUTS, vehicle.mass * gravity / N_INPUTS)
