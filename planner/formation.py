"""Formation geometry, slot assignment and smooth reference motion (pure)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from cooplift.scenario import Payload, Scenario, ScenarioError


@dataclass(frozen=True)
class Formation:
    """N slots evenly spaced on a circle around the box, at the height where each rope holds its share statically."""

    n: int
    radius_m: float  # horizontal distance slot - box
    height_m: float  # slot height above the box
    tension_n: float  # static rope tension per drone
    rope_angle_rad: float  # rope angle from the vertical

    def offsets(self, phase_rad: float = np.pi / 2) -> np.ndarray:
        """(n, 3) slot positions relative to the box [m; world ENU]; slot 0 at phase_rad (default +y)."""
        a = phase_rad + 2 * np.pi * np.arange(self.n) / self.n
        return np.column_stack([self.radius_m * np.cos(a), self.radius_m * np.sin(a), np.full(self.n, self.height_m)])

    @property
    def separation_m(self) -> float:
        """Distance between neighbouring slots."""
        return 2 * self.radius_m * np.sin(np.pi / self.n) if self.n > 1 else np.inf


def formation(n: int, payload: Payload, gravity: float, rope_angle_deg: float = 25.0,
              min_separation_m: float = 0.5) -> Formation:
    """Static equilibrium of a box hanging from n drones on identical ropes at the given angle from vertical:
    n T cos(a) = m g, rope length L = l0 + T / k, slot at radius L sin(a), height L cos(a). The angle widens until
    neighbouring slots are at least min_separation_m apart."""
    if n < 1:
        raise ValueError("a formation needs at least one drone")
    if n == 1:
        rope_angle_deg = 0.0  # a lone drone holds the box from straight above
    for angle in np.arange(rope_angle_deg, 80.0, 0.5):
        a = np.deg2rad(angle)
        tension = payload.mass * gravity / (n * np.cos(a))
        length = payload.rope_length + tension / payload.rope_stiffness
        f = Formation(n, length * np.sin(a), length * np.cos(a), tension, a)
        if f.separation_m >= min_separation_m:
            return f
    raise ValueError(f"no formation of {n} drones keeps them {min_separation_m} m apart on these ropes")


SLACK_M = 0.05  # a slack slot leaves the rope this much shorter than its unstretched length


def slack_offset(offset: np.ndarray, rope_length_m: float, slack_m: float = SLACK_M) -> np.ndarray:
    """The slot with the rope just slack (slack_m short of its unstretched length): same radius, lower, so the
    slack ring keeps the loaded ring's spacing; straight in along the rope if the ring is wider than the rope."""
    reach = rope_length_m - slack_m
    r = float(np.linalg.norm(offset[:2]))
    if r < reach:
        return np.array([offset[0], offset[1], np.sqrt(reach**2 - r**2)])
    return offset / np.linalg.norm(offset) * reach


def check_formations(s: Scenario, source: str) -> None:
    """Every team size the scenario reaches (initial team, then one more per join) must have a formation;
    raise ScenarioError naming the field otherwise (so nothing starts)."""
    payload = s.payload or Payload()
    sizes = [(len(s.drones), "drones")] + [(len(s.drones) + k + 1, f"events[{k}]") for k in range(len(s.events))]
    for n, field in sizes:
        try:
            f = formation(n, payload, s.sim.gravity)
        except ValueError as exc:
            raise ScenarioError(f"{source}: payload.rope_length: {exc} (team of {n}, {field})") from None
        if n > 1 and f.radius_m >= payload.rope_length - SLACK_M:
            raise ScenarioError(f"{source}: payload.rope_length: ropes of {payload.rope_length:g} m cannot hang slack "
                                f"below a ring of {n} drones {f.separation_m:.2f} m apart (team of {n}, {field})")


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
