"""Disturbance observer (paper eq. 14-15): the rope's pull, unknown to the drone, estimated as a constant force.

Augmented model  [x; d]+ = [[A, Bd], [0, I]] [x; d] + [B; 0] u + [b; 0] + [Bd; 0] r,  measured y = x (C = [I 0]);
predictor form   z+ = Aa z + Ba u + ba + Bda r - L (C z - x),  with L placing eig(Aa - L C) at the given poles.

r is the known part of the thrust the hover model leaves out: the true thrust force T R(q) e_z minus the model's
(m g pitch, -m g roll, T). Without it a sideways force F reads as F m g / T, an under-read whenever a downward pull
makes T exceed m g; with it, d estimates the external force itself.
"""

from __future__ import annotations

import numpy as np

from cooplift.agents.model import LinearModel
from cooplift.state import L_ANG, L_VEL, LIN_DIM, N_DIST, PITCH, ROLL, YAW, wrap_rad

AUG_DIM = LIN_DIM + N_DIST  # the constant-force model; the ramp model adds the force's rate (3 more states)


def augmented(model: LinearModel, ramp: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Aa, Ba, ba, Bda) of the disturbance-augmented model: [x; d] (15) or, ramp, [x; d; d_rate] (18) with
    d+ = d + dt d_rate, so a load that ramps is followed without lag."""
    n = AUG_DIM + (N_DIST if ramp else 0)
    Aa = np.eye(n)
    Aa[:LIN_DIM, :LIN_DIM] = model.A
    Aa[:LIN_DIM, LIN_DIM:AUG_DIM] = model.Bd
    if ramp:
        Aa[LIN_DIM:AUG_DIM, AUG_DIM:] = model.dt * np.eye(N_DIST)
        # the rate acts on x within the tick too: half a tick of it, as the force grows over the tick
        Aa[:LIN_DIM, AUG_DIM:] = 0.5 * model.dt * model.Bd
    Ba = np.vstack([model.B, np.zeros((n - LIN_DIM, model.B.shape[1]))])
    ba = np.r_[model.b, np.zeros(n - LIN_DIM)]
    Bda = np.vstack([model.Bd, np.zeros((n - LIN_DIM, N_DIST))])
    return Aa, Ba, ba, Bda


def observer_gain(model: LinearModel, poles) -> np.ndarray:
    """(15 or 18, 12) gain L with eig(Aa - L C) = poles; 18 poles: the ramp model.

    Every state is measured (C = [I 0]), so the gain is built in closed form and is unique for its inputs: L cancels
    the model's couplings between measured states and gives each of them one pole, and each axis's velocity carries
    its force (and the force's rate) through a one-output chain whose gain Ackermann's formula fixes. The force
    chains take poles spread evenly over the whole range, interleaved over the axes (with the fastest only, the heavy
    class's stiff ropes kept its box swinging; with the slowest only, the force error grew).
    scipy's place_poles, used before, picks one of many gains by an iteration whose answer moved by up to 74 %
    between two BLAS kernels of one machine: the controller itself was machine-dependent."""
    poles = np.sort(np.asarray(poles, dtype=float))
    Aa, _, _, _ = augmented(model, ramp=len(poles) > AUG_DIM)
    n = len(Aa)
    chain = (n - LIN_DIM) // N_DIST + 1  # per axis: velocity, force (, its rate)
    gain = np.zeros((n, LIN_DIM))
    gain[:LIN_DIM] = Aa[:LIN_DIM, :LIN_DIM]  # the error of each measured state depends on nothing measured
    picked = np.round(np.linspace(0, n - 1, N_DIST * chain)).astype(int)
    chained, others = poles[picked], np.delete(poles, picked)
    velocities = range(L_VEL.start, L_VEL.stop)
    for i, pole in zip((i for i in range(LIN_DIM) if i not in velocities), others, strict=True):
        gain[i, i] -= pole
    for axis, v in enumerate(velocities):
        rows = [v] + [LIN_DIM + axis + N_DIST * r for r in range(chain - 1)]  # velocity, force, rate of this axis
        gain[rows, v] = _ackermann(Aa[np.ix_(rows, rows)], chained[axis::N_DIST])
    return gain


def _ackermann(A: np.ndarray, poles: np.ndarray) -> np.ndarray:
    """(k,) gain l with eig(A - l e1^T) = poles, for a chain A (k, k) observed through its first state."""
    k = len(A)
    observability = np.array([np.linalg.matrix_power(A, r)[0] for r in range(k)])
    char = sum(c * np.linalg.matrix_power(A, k - r) for r, c in enumerate(np.poly(poles)))
    return char @ np.linalg.solve(observability, np.eye(k)[-1])


def thrust_residual_n(x_lin: np.ndarray, quat: np.ndarray, thrust_n: float, mass_kg: float,
                      gravity: float) -> np.ndarray:
    """(3,) [N; world ENU] true thrust force minus what the hover model credits it with, at the measured attitude."""
    qw, qx, qy, qz = quat.tolist() if isinstance(quat, np.ndarray) else quat
    return np.array(residual_floats(qw, qx, qy, qz, float(x_lin[ROLL]), float(x_lin[PITCH]), float(thrust_n),
                                    mass_kg * gravity))


def residual_floats(qw: float, qx: float, qy: float, qz: float, roll_rad: float, pitch_rad: float, thrust_n: float,
                    weight_n: float) -> tuple[float, float, float]:
    """thrust_residual_n on Python floats (the controller's step: a third of the numpy version's cost): the thrust
    along the body z axis, R(q) e_z, less the hover model's (m g pitch, -m g roll, T)."""
    return residual_of(attitude_terms(qw, qx, qy, qz, roll_rad, pitch_rad, weight_n), thrust_n)


def attitude_terms(qw: float, qx: float, qy: float, qz: float, roll_rad: float, pitch_rad: float,
                   weight_n: float) -> tuple[float, float, float, float, float]:
    """What residual_floats needs of an attitude, for any thrust: R(q) e_z (3) and the hover model's -m g pitch,
    m g roll (a step takes the residuals of two thrusts at one attitude)."""
    return (2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy),
            -(weight_n * pitch_rad), weight_n * roll_rad)


def residual_of(terms: tuple[float, float, float, float, float], thrust_n: float) -> tuple[float, float, float]:
    """residual_floats of a thrust [N] at an attitude's terms (attitude_terms)."""
    ez_x, ez_y, ez_z, pitch_n, roll_n = terms
    return thrust_n * ez_x + pitch_n, thrust_n * ez_y + roll_n, thrust_n * ez_z - thrust_n


class DisturbanceObserver:
    """State and disturbance-force estimate of one drone, updated once per control tick."""

    def __init__(self, model: LinearModel, poles) -> None:
        self.Aa, self.Ba, self.ba, self.Bda = augmented(model, ramp=len(poles) > AUG_DIM)
        self.L = observer_gain(model, poles)
        self.z: np.ndarray | None = None  # (15,) [x_hat; d_hat] or, ramp, (18,) [x_hat; d_hat; d_rate_hat]
        # the update as one mat-vec of (z, x, u, r, 1): z+ = (Aa - L C) z + L x + Ba u + Bda r + ba
        C = np.eye(LIN_DIM, len(self.Aa))
        self.update_map = np.hstack([self.Aa - self.L @ C, self.L, self.Ba, self.Bda, self.ba[:, None]])

    @property
    def force_n(self) -> np.ndarray:
        """(3,) disturbance-force estimate [N; world ENU]."""
        return np.zeros(N_DIST) if self.z is None else self.z[LIN_DIM:AUG_DIM].copy()

    def reset(self, x_lin: np.ndarray) -> None:
        """Start at the measured state with zero force (the paper's initial estimate)."""
        self.z = np.r_[x_lin, np.zeros(len(self.Aa) - LIN_DIM)]

    def update(self, x_lin: np.ndarray, u_n: np.ndarray, residual_n: np.ndarray) -> None:
        """Predict the next tick from this tick's measurement x_lin (12,), applied input u_n (4,) and known
        residual force (3,)."""
        if self.z is None:
            self.reset(x_lin)
        self.update_floats(self.z.tolist(), x_lin.tolist(), u_n.tolist(), list(residual_n))

    def update_floats(self, z: list, x_lin: list, u_n: list, residual_n) -> np.ndarray:
        """update on Python floats, z the estimate now (the controller's on-time tick keeps it as floats): the new
        estimate z (an array)."""
        yaw_hat = z[L_ANG.stop - 1]  # the yaw error wrapped: the measured yaw taken next to the estimate
        x = [*x_lin[:YAW], yaw_hat - wrap_rad(yaw_hat - x_lin[YAW]), *x_lin[YAW + 1:]]
        self.z = self.update_map @ np.array(z + x + u_n + [*residual_n, 1.0])  # (one list: one conversion)
        return self.z

    def predict(self, x_lin: np.ndarray, inputs_n, residuals_n) -> tuple[np.ndarray, np.ndarray]:
        """The state (12,) and force (3,) after flying inputs_n (d, 4) [N] with these residual forces (d, 3) from
        the measured x_lin, the force (and, ramp, its rate) carried along as the model has them: what a command
        that takes effect d ticks from now must plan from. The estimate itself is unchanged."""
        z = np.concatenate((x_lin, self.z[LIN_DIM:]))
        for u_n, residual_n in zip(inputs_n, residuals_n, strict=True):
            z = self.Aa @ z + self.Ba @ u_n + self.ba + self.Bda @ residual_n
        return z[:LIN_DIM], z[LIN_DIM:AUG_DIM].copy()

    def coast(self, u_n: np.ndarray, residual_n: np.ndarray) -> None:
        """Predict one more tick without a measurement (a state that never arrived), from the applied input u_n."""
        self.z = self.Aa @ self.z + self.Ba @ u_n + self.ba + self.Bda @ residual_n
