"""Slot assignment and smooth reference motion (pure)."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment


def assign(current_m: np.ndarray, goals_m: np.ndarray) -> np.ndarray:
    """Slot index for each drone minimising the total squared travel (with synchronised straight-line motion this
    keeps paths from crossing: the CAPT result). current_m (n, 3), goals_m (n, 3) -> (n,) permutation."""
    cost = ((current_m[:, None, :] - goals_m[None, :, :]) ** 2).sum(axis=2)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(len(rows), dtype=int)
    out[rows] = cols
    return out


def smoothstep(s: float) -> float:
    """C1 ramp 0 -> 1 on s in [0, 1]: zero speed at both ends, peak speed 1.5x the mean."""
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


class Shaper:
    """Moves a point toward a target with bounded speed and acceleration, braking in time (a smooth reference)."""

    def __init__(self, pos_m, speed_m_s: float, accel_m_s2: float) -> None:
        self.pos = np.asarray(pos_m, dtype=float).copy()
        self.vel = np.zeros(3)
        self.speed, self.accel = speed_m_s, accel_m_s2

    def step(self, target_m: np.ndarray, dt: float) -> np.ndarray:
        to = np.asarray(target_m, dtype=float) - self.pos
        dist = float(np.linalg.norm(to))
        if dist < 1e-4 and np.linalg.norm(self.vel) < self.accel * dt:
            self.pos, self.vel = np.asarray(target_m, dtype=float).copy(), np.zeros(3)
            return self.pos.copy()
        v_des = to / max(dist, 1e-12) * min(self.speed, self._braking_speed(dist, dt))
        dv = v_des - self.vel
        dv_norm = np.linalg.norm(dv)
        if dv_norm > self.accel * dt:
            dv *= self.accel * dt / dv_norm
        step = (self.vel + dv) * dt
        if np.linalg.norm(step) > dist:  # never overshoot the target
            step = to
        self.vel = step / dt  # the velocity is the motion: the feed-forward never disagrees with the position
        self.pos = self.pos + step
        return self.pos.copy()

    def _braking_speed(self, dist: float, dt: float) -> float:
        """The fastest speed for this step from which braking by accel*dt per step still stops within dist
        (discrete: n steps of speeds n, n-1, ..., 1 times accel*dt cover accel*dt^2 n (n+1) / 2)."""
        a_dt = self.accel * dt
        return a_dt * (np.sqrt(0.25 + 2.0 * dist / (a_dt * dt)) - 0.5)

    def stopping_point(self, dt: float) -> np.ndarray:
        """Where the point comes to rest if it brakes by accel*dt per step of dt from now."""
        speed = float(np.linalg.norm(self.vel))
        if speed == 0.0:
            return self.pos.copy()
        a_dt = self.accel * dt
        m = np.floor(speed / a_dt)
        travel = m * speed * dt - a_dt * dt * m * (m + 1) / 2  # speeds speed - a_dt, speed - 2 a_dt, ... > 0
        return self.pos + self.vel / speed * travel

    @property
    def at_rest(self) -> bool:
        return bool(np.linalg.norm(self.vel) == 0.0)
