"""Kalman estimator: the observer's augmented model (paper eq. 14, state + external force, and with the ramp model
the force's rate) plus the gyro's bias, under measurement noise, latency and a measurement rate below the control
rate ([controller] estimator = "kalman").

    z = [x (12); d (3); d_rate (3, ramp model); b (3)],   z' = Ac z + Bc u + bc + Bdc r + noise,
    y = x + [0; 0; 0; b] + noise  (position, velocity, Euler angles, gyro rates = body rates + bias)

The gain is the steady-state one (no covariance is carried at run time): P solves the discrete Riccati equation of
the model sampled at the measurement interval, with the sensors' noise as R and the process noise below as Q, and
K = P C' (C P C' + R)^-1. A measurement of an earlier instant (its latency) updates the estimate kept at the last
measured instant, which is then predicted up to now through the inputs flown since: the delayed-state filter, exact
for any latency, sub-tick ones included (the model is discretised over each piece of a tick).
"""

from __future__ import annotations

import math

import numpy as np

from cooplift.agents.linalg import expm, solve_dare
from cooplift.agents.model import continuous
from cooplift.scenario import ControllerConfig, SensorSpec, Vehicle
from cooplift.state import L_ANG, L_POS, L_RATE, L_VEL, LIN_DIM, N_DIST, N_INPUTS, YAW, wrap_rad

# the noise floor of a sensor given as exact: R must be positive definite (a filter on perfect sensors follows them)
R_FLOOR = {"pos": 1e-5, "vel": 1e-4, "att": 1e-5, "rate": 1e-5}  # m, m/s, rad, rad/s (one standard deviation)
STILL = 1e-9  # [unit^2/s] process noise of the positions and angles, which follow their rates exactly

_ONE = np.ones(1)  # the gravity input, between the rotor forces and the residual force


class KalmanModel:
    """The continuous augmented model and its noise, discretised on demand over any interval h (cached)."""

    def __init__(self, vehicle: Vehicle, gravity: float, cfg: ControllerConfig, sensors: SensorSpec) -> None:
        lin = continuous(vehicle, gravity)
        self.ramp = cfg.disturbance_model == "ramp"
        self.i_force = slice(LIN_DIM, LIN_DIM + N_DIST)
        self.i_rate = slice(self.i_force.stop, self.i_force.stop + N_DIST) if self.ramp else None
        start = (self.i_rate or self.i_force).stop
        self.i_bias = slice(start, start + 3)
        n = self.n = self.i_bias.stop
        A = np.zeros((n, n))
        A[:LIN_DIM, :LIN_DIM] = lin.A
        A[:LIN_DIM, self.i_force] = lin.Bd
        if self.ramp:
            A[self.i_force, self.i_rate] = np.eye(N_DIST)
        inputs = np.zeros((n, N_INPUTS + 1 + N_DIST))  # [u (4), gravity (1), residual force r (3)]
        inputs[:LIN_DIM, :N_INPUTS] = lin.B
        inputs[:LIN_DIM, N_INPUTS] = lin.b
        inputs[:LIN_DIM, N_INPUTS + 1:] = lin.Bd
        self.A, self.inputs = A, inputs
        weight = vehicle.mass * gravity
        q = np.full(n, STILL)
        q[L_VEL] = cfg.kalman_accel_std**2
        q[L_RATE] = cfg.kalman_ang_accel_std**2
        q[self.i_rate or self.i_force] = (cfg.kalman_force_walk * weight) ** 2
        if self.ramp:
            q[self.i_force] = (0.1 * cfg.kalman_force_walk * weight) ** 2  # (a step, too, not only ramps)
        q[self.i_bias] = max(math.radians(sensors.gyro_bias_walk_deg_s), 1e-6) ** 2
        self.Qc = np.diag(q)
        self.C = np.zeros((LIN_DIM, n))
        self.C[:, :LIN_DIM] = np.eye(LIN_DIM)
        self.C[L_RATE, self.i_bias] = np.eye(3)
        r = np.zeros(LIN_DIM)
        r[L_POS] = np.maximum(sensors.pos_std_m, R_FLOOR["pos"])
        r[L_VEL] = np.maximum(sensors.vel_std_m_s, R_FLOOR["vel"])
        r[L_ANG] = max(math.radians(sensors.att_std_deg), R_FLOOR["att"])
        r[L_RATE] = max(math.radians(sensors.rate_std_deg_s), R_FLOOR["rate"])
        self.R = np.diag(r**2)
        self._cache: dict[float, np.ndarray] = {}

    def over(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(F (n, n), G (n, 8)) of z(t + h) = F z(t) + G [u; 1; r], the inputs held over h (exact)."""
        FG = self.fused(h)
        return FG[:, :self.n], FG[:, self.n:]

    def fused(self, h: float) -> np.ndarray:
        """[F G] (n, n + 8) over h: z(t + h) = [F G] [z(t); u; 1; r] in one product (cached per h)."""
        key = round(h, 12)
        if key not in self._cache:
            n, m = self.n, self.inputs.shape[1]
            block = np.zeros((n + m, n + m))
            block[:n, :n], block[:n, n:] = self.A, self.inputs
            self._cache[key] = np.ascontiguousarray(expm(block * h)[:n, :])
        return self._cache[key]

    def noise_over(self, h: float) -> np.ndarray:
        """(n, n) covariance the process noise adds over h (Van Loan's method)."""
        n = self.n
        block = np.zeros((2 * n, 2 * n))
        block[:n, :n], block[:n, n:], block[n:, n:] = -self.A, self.Qc, self.A.T
        phi = expm(block * h)
        F = phi[n:, n:].T
        Q = F @ phi[:n, n:]
        return 0.5 * (Q + Q.T)

    def gain(self, interval_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(K (n, 12), P (n, n)): the steady-state gain and prior covariance for a measurement every interval_s."""
        F, _ = self.over(interval_s)
        P = solve_dare(F.T, self.C.T, self.noise_over(interval_s), self.R)
        S = self.C @ P @ self.C.T + self.R
        return np.linalg.solve(S, self.C @ P).T, P


class KalmanEstimator:
    """The delayed-state steady-state Kalman filter of one drone, stepped once per control tick."""

    def __init__(self, vehicle: Vehicle, gravity: float, dt: float, cfg: ControllerConfig,
                 sensors: SensorSpec) -> None:
        self.model, self.dt = KalmanModel(vehicle, gravity, cfg, sensors), dt
        interval = dt * sensors.every_ticks(dt)
        self.K, self.P = self.model.gain(interval)
        self._whole = self.model.fused(dt)  # [F G] over a whole tick, the common piece
        n = self.model.n
        self._tick_map = np.hstack([(np.eye(n) - self.K @ self.model.C) @ self._whole, self.K])  # (_measure_tick)
        self.z: np.ndarray | None = None  # the estimate at t_measured_s, the newest measured instant
        self.t_measured_s = -math.inf
        self.flown: list[tuple[float, np.ndarray]] = []  # (start [s], [u; 1; r] (8,)) of each tick since then

    @property
    def n(self) -> int:
        return self.model.n

    def fly(self, t_start_s: float, u_n: np.ndarray, residual_n: np.ndarray) -> None:
        """The rotor forces u_n (4,) [N] and the known residual force (3,) flown over the tick from t_start_s."""
        self.flown.append((t_start_s, np.concatenate((u_n, _ONE, residual_n))))  # (np.r_: 10x the time)

    def measure(self, y: np.ndarray, t_m_s: float) -> None:
        """A measurement y (12,) of the drone at t_m_s (rates as the gyro reads them, bias and all)."""
        if self.z is None:
            self.z = np.r_[y, np.zeros(self.n - LIN_DIM)]
            self.t_measured_s = t_m_s
            return
        if t_m_s <= self.t_measured_s + 1e-9:  # the same measurement again (none came since)
            return
        if len(self.flown) == 1 and abs(self.flown[0][0] - self.t_measured_s) < 1e-12 and \
                abs(t_m_s - self.t_measured_s - self.dt) < 1e-12:  # (the common case: a tick flown, measured after)
            self._measure_tick(y, t_m_s)
            return
        z = self._propagate(self.z, self.t_measured_s, t_m_s)
        innovation = y - z[:LIN_DIM]  # (C z: the state, the gyro's bias on the rates)
        innovation[L_RATE] -= z[self.model.i_bias]
        innovation[YAW] = wrap_rad(float(innovation[YAW]))
        self.z, self.t_measured_s = z + self.K @ innovation, t_m_s
        while self.flown and self.flown[0][0] + self.dt <= t_m_s + 1e-9:  # what no longer lies ahead of it
            self.flown.pop(0)

    def _measure_tick(self, y: np.ndarray, t_m_s: float) -> None:
        """measure() after one whole tick, as one mat-vec of (z, [u; 1; r], y): the prediction z- = [F G] (z, v)
        and the update z- + K (y - C z-) are z+ = [(I - K C) [F G], K] (z, v, y), y's yaw taken next to z-'s."""
        v = np.concatenate((self.z, self.flown[0][1], y))
        n8 = len(v) - LIN_DIM
        yaw_ahead = float(self._whole[YAW] @ v[:n8])
        v[n8 + YAW] = yaw_ahead + wrap_rad(float(y[YAW]) - yaw_ahead)
        self.z, self.t_measured_s = self._tick_map @ v, t_m_s
        self.flown.pop(0)

    def now(self, t_s: float) -> np.ndarray:
        """(n,) the estimate at t_s, predicted from the newest measured instant through what was flown since."""
        return self._propagate(self.z, self.t_measured_s, t_s)

    def predict(self, z: np.ndarray, inputs_n, residuals_n) -> np.ndarray:
        """z (n,) carried over whole ticks with these rotor forces (d, 4) and residual forces (d, 3)."""
        F, G = self.model.over(self.dt)
        for u_n, r_n in zip(inputs_n, residuals_n, strict=True):
            z = F @ z + G @ np.concatenate((u_n, _ONE, r_n))
        return z

    def force_n(self, z: np.ndarray) -> np.ndarray:
        return z[self.model.i_force].copy()

    def state(self, z: np.ndarray) -> np.ndarray:
        """(12,) the linear-model state of z, rates without the gyro's bias."""
        return z[:LIN_DIM].copy()

    def _propagate(self, z: np.ndarray, t_from: float, t_to: float) -> np.ndarray:
        for start, v in self.flown:
            lo, hi = max(start, t_from), min(start + self.dt, t_to)
            if hi - lo > 1e-9:
                FG = self._whole if abs(hi - lo - self.dt) < 1e-12 else self.model.fused(hi - lo)
                z = FG @ np.concatenate((z, v))
        return z
