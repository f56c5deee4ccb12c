"""What a drone measures of itself: the truth plus noise, at a rate, with an age (the scenario's [sensors]).

Each drone draws from its own stream of sim.seed, keyed by its id, so a drone meets the same noise whichever team
it flies in and whatever order the drones joined in, locally and distributed alike. Every call of `advance` draws
the same count of numbers, fresh measurement or not, so the stream does not depend on the rate.
"""

from __future__ import annotations

import math
import zlib
from collections import deque

import numpy as np

from cooplift.scenario import SensorSpec
from cooplift.state import POS, QUAT, RATE, VEL

SENSOR_STREAM = 0x53454E53  # "SENS": this stream's key beside the seed (the wind's is "WIND")
_DRAWS = 15  # per call: bias walk, position, velocity, attitude, rate (3 each)


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of two (w, x, y, z) quaternions."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw])


def rotvec_quat(v_rad: np.ndarray) -> np.ndarray:
    """The unit quaternion of a rotation vector [rad]."""
    angle = math.sqrt(float(v_rad @ v_rad))
    if angle < 1e-12:
        return np.array([1.0, *(0.5 * v_rad)])
    return np.array([math.cos(angle / 2), *(math.sin(angle / 2) / angle * v_rad)])


def interpolate(t_s: float, history) -> np.ndarray:
    """The state (13,) at t_s from (t_s, state) samples in time order: linear between the two around it (the
    quaternion normalised), the oldest before them all, the newest after."""
    t0, x0 = history[0]
    if t_s <= t0:
        return x0.copy()
    for t1, x1 in history:
        if t1 >= t_s:
            f = (t_s - t0) / (t1 - t0) if t1 > t0 else 1.0
            q1 = x1[QUAT] if float(x0[QUAT] @ x1[QUAT]) >= 0 else -x1[QUAT]
            x = x0 + f * (x1 - x0)
            q = x0[QUAT] + f * (q1 - x0[QUAT])
            x[QUAT] = q / math.sqrt(float(q @ q))
            return x
        t0, x0 = t1, x1
    return x0.copy()


class SensorModel:
    """One drone's sensors: `advance` at each instant of its truth, `measurement` for what it measured last."""

    def __init__(self, spec: SensorSpec, drone_id: str, seed: int) -> None:
        self.spec = spec
        self.rng = np.random.default_rng([seed, SENSOR_STREAM, zlib.crc32(drone_id.encode())])
        self.pos_std = np.asarray(spec.pos_std_m, dtype=float)
        self.vel_std = np.asarray(spec.vel_std_m_s, dtype=float)
        self.att_std = math.radians(spec.att_std_deg)
        self.rate_std = math.radians(spec.rate_std_deg_s)
        self.walk = math.radians(spec.gyro_bias_walk_deg_s)
        self.period_s = None if spec.rate_hz is None else 1.0 / spec.rate_hz
        self.pos_err = self.pos_std * self.rng.standard_normal(3)  # a correlated error starts in its steady state
        self.bias_rad_s = np.zeros(3)
        self.history: deque[tuple[float, np.ndarray]] = deque()
        self.t_s: float | None = None
        self._due_s = -math.inf
        self.last: tuple[float, np.ndarray] | None = None  # (when it was measured [s], the measured state (13,))

    def advance(self, t_s: float, truth: np.ndarray) -> bool:
        """The truth (13,) at t_s (after the last call's); True if a new measurement was taken."""
        dt = 0.0 if self.t_s is None else t_s - self.t_s
        self.t_s = t_s
        self.history.append((t_s, np.array(truth, dtype=float)))
        while len(self.history) > 2 and self.history[1][0] <= t_s - self.spec.latency_s:
            self.history.popleft()
        w = self.rng.standard_normal(_DRAWS)
        self.bias_rad_s = self.bias_rad_s + self.walk * math.sqrt(dt) * w[0:3]
        tau = self.spec.pos_correlation_s
        a = math.exp(-dt / tau) if tau > 0 else 0.0
        self.pos_err = a * self.pos_err + math.sqrt(1.0 - a * a) * self.pos_std * w[3:6]
        if self.last is not None and t_s < self._due_s - 1e-9:
            return False
        if self.period_s is not None:
            self._due_s = t_s if self.last is None else self._due_s
            while self._due_s <= t_s + 1e-9:
                self._due_s += self.period_s
        t_m = max(t_s - self.spec.latency_s, self.history[0][0])  # (before the first truth: that one)
        x = interpolate(t_m, self.history)
        x[POS] += self.pos_err
        x[VEL] += self.vel_std * w[6:9]
        x[QUAT] = quat_mul(x[QUAT], rotvec_quat(self.att_std * w[9:12]))  # a small rotation about body axes
        x[RATE] += self.rate_std * w[12:15] + self.bias_rad_s
        self.last = (t_m, x)
        return True
