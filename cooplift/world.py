"""The World: every body of a run, stepped one control tick at a time (pure: no clocks, no I/O).

Drones are kept in id order in contiguous arrays so that one compiled call steps them all; adding or removing a
drone between ticks rebuilds those arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cooplift.physics import step_system
from cooplift.scenario import Payload, Scenario, Vehicle
from cooplift.state import BOX_DIM, BOX_POS, DRONE_DIM, drone_at_rest


@dataclass(frozen=True)
class TickResult:
    """What one control tick of the world reports (arrays are in World.ids order)."""

    t_s: float  # simulation time at the end of the tick
    rope_force_mean_n: np.ndarray  # (N, 3) rope force on each drone averaged over the tick [N; world ENU]
    rope_force_n: np.ndarray  # (N, 3) rope force on each drone at the end of the tick [N; world ENU]
    drag_force_mean_n: np.ndarray  # (N, 3) the wind's drag on each drone averaged over the tick [N; world ENU]


class World:
    """Drones + optional box + ropes + ground, advanced by `step` one control tick at a time."""

    def __init__(self, control_dt: float, physics_dt: float, gravity: float = 9.81,
                 payload: Payload | None = None, air_density: float | None = None) -> None:
        self.control_dt = control_dt
        self.physics_dt = physics_dt
        self.substeps = round(control_dt / physics_dt)
        self.gravity = gravity
        self.payload = payload
        self.air_density = air_density  # kg/m^3; None: no air, no drag (a scenario without [wind])
        self.t_s = 0.0
        self.tick = 0
        self.ids: list[str] = []
        self.vehicles: dict[str, Vehicle] = {}
        self.states = np.zeros((0, DRONE_DIM))
        self.rotor_forces_n = np.zeros((0, 4))  # (N, 4) [N]: what each rotor gives now (it lags its command)
        self.box = np.zeros(BOX_DIM)
        if payload is not None:
            self.box[BOX_POS] = payload.start
        self._hooked: dict[str, bool] = {}
        self._pack()

    @classmethod
    def from_scenario(cls, s: Scenario) -> World:
        """A world with the scenario's payload and initial drones on their start poses, all hooked."""
        world = cls(s.sim.control_dt, s.sim.physics_dt, s.sim.gravity, s.payload,
                    s.wind.air_density if s.wind is not None else None)
        for d in s.drones:
            world.add_drone(d.id, d.vehicle(s.vehicle), d.start, hooked=s.payload is not None)
        return world

    # --- team changes (between ticks) -------------------------------------------------------------------------
    def add_drone(self, drone_id: str, vehicle: Vehicle, start_m, hooked: bool = False,
                  state: np.ndarray | None = None) -> None:
        """Add a drone at rest at start_m [m; world ENU], its rotors still (or with a full (13,) state, its rotors
        holding its weight)."""
        if drone_id in self.vehicles:
            raise ValueError(f"drone {drone_id!r} is already in the world")
        x = drone_at_rest(start_m) if state is None else np.asarray(state, dtype=float).copy()
        if x.shape != (DRONE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"drone {drone_id!r}: state must be {DRONE_DIM} finite numbers")
        self.ids.append(drone_id)
        self.vehicles[drone_id] = vehicle
        self._hooked[drone_id] = bool(hooked) and self.payload is not None
        self.states = np.vstack([self.states, x[None, :]])
        spin = 0.0 if state is None else vehicle.mass * self.gravity / 4.0
        self.rotor_forces_n = np.vstack([self.rotor_forces_n, np.full((1, 4), spin)])
        self._pack()

    def remove_drone(self, drone_id: str) -> np.ndarray:
        """Remove a drone; returns its last state."""
        i = self.index(drone_id)
        x = self.states[i].copy()
        self.ids.pop(i)
        del self.vehicles[drone_id]
        del self._hooked[drone_id]
        self.states = np.delete(self.states, i, axis=0)
        self.rotor_forces_n = np.delete(self.rotor_forces_n, i, axis=0)
        self._pack()
        return x

    def hook(self, drone_id: str) -> None:
        """Attach the drone's rope to the box."""
        if self.payload is None:
            raise ValueError("this world has no payload to hook to")
        self.index(drone_id)
        self._hooked[drone_id] = True
        self._pack()

    def release(self, drone_id: str) -> None:
        """Let go of the drone's rope (its cargo hook opens)."""
        self.index(drone_id)
        self._hooked[drone_id] = False
        self._pack()

    def index(self, drone_id: str) -> int:
        try:
            return self.ids.index(drone_id)
        except ValueError:
            raise KeyError(f"no drone {drone_id!r} in the world") from None

    def is_hooked(self, drone_id: str) -> bool:
        return self._hooked[drone_id]

    def _pack(self) -> None:
        vs = [self.vehicles[i] for i in self.ids]
        self._mass = np.array([v.mass for v in vs], dtype=float)
        self._inertia = np.array([v.inertia for v in vs], dtype=float).reshape(-1, 3)
        self._arm = np.array([v.arm for v in vs], dtype=float)
        self._kappa = np.array([v.kappa for v in vs], dtype=float)
        self._fmax = np.array([v.max_rotor_force for v in vs], dtype=float)
        self._cd_area = np.array([v.cd_area_m2 for v in vs], dtype=float)
        self._hook_mask = np.array([self._hooked[i] for i in self.ids], dtype=np.bool_)
        self.states = np.ascontiguousarray(self.states, dtype=float).reshape(-1, DRONE_DIM)
        self.rotor_forces_n = np.ascontiguousarray(self.rotor_forces_n, dtype=float).reshape(-1, 4)
        tau = np.array([v.motor_time_constant_s for v in vs], dtype=float)
        lagged = tau > 0.0
        self._has_lag = bool(lagged.any())  # (none: the commanded force at once, the same arithmetic as before)
        tau = np.where(lagged, tau, 1.0)  # (a placeholder where there is no lag: its factors are 0)
        self._lag_decay = np.where(lagged, np.exp(-self.physics_dt / tau), 0.0)
        self._lag_mean = np.where(lagged, tau / self.physics_dt * (1.0 - self._lag_decay), 0.0)

    # --- stepping -------------------------------------------------------------------------------------------
    def step(self, rotor_forces_n: np.ndarray, external_force_n: np.ndarray | None = None,
             wind_m_s=None, chunks: int = 1, on_chunk=None) -> TickResult:
        """Advance one control tick. rotor_forces_n (N, 4) [N] in `ids` order, clipped to each drone's [0, max]
        (actuator saturation); external_force_n (N, 3) [N; world ENU], constant over the tick; wind_m_s (3,)
        [m/s; world ENU] the air's velocity over the tick (drag on every body from its velocity relative to it).
        chunks > 1 (a divisor of the substeps) calls on_chunk(t_s) inside the tick after each but the last chunk,
        the states then being those of t_s (a vehicle's telemetry between ticks)."""
        n = len(self.ids)
        u = np.asarray(rotor_forces_n, dtype=float).reshape(n, 4)
        if not np.all(np.isfinite(u)):
            raise ValueError("rotor forces must be finite")
        u = np.clip(u, 0.0, self._fmax[:, None])
        ext = np.zeros((n, 3)) if external_force_n is None else np.asarray(external_force_n, dtype=float)
        ext = np.ascontiguousarray(ext.reshape(n, 3))
        p = self.payload
        rope_mean = np.zeros((n, 3))
        rope_end = np.zeros((n, 3))
        drag = np.zeros((n, 3))
        wind = (0.0, 0.0, 0.0) if wind_m_s is None else tuple(float(w) for w in wind_m_s)
        rho = self.air_density or 0.0
        air = np.array([*wind, rho, p.cd_area_m2 if p else 0.0])
        u = np.ascontiguousarray(u)
        if self.substeps % chunks:
            raise ValueError(f"chunks: {chunks} does not divide the {self.substeps} substeps of a tick")
        part, part_rope, part_drag = self.substeps // chunks, np.zeros((n, 3)), np.zeros((n, 3))
        for c in range(chunks):
            step_system(self.states, self.box, u, ext, self._mass, self._inertia, self._arm, self._kappa,
                        p is not None, p.mass if p else 1.0, self._hook_mask, p.rope_length if p else 1.0,
                        p.rope_stiffness if p else 0.0, p.rope_damping if p else 0.0, self.gravity, air,
                        self._cd_area, self.physics_dt, part, part_rope if chunks > 1 else rope_mean, rope_end,
                        part_drag if chunks > 1 else drag, self._has_lag, self._lag_decay, self._lag_mean,
                        self.rotor_forces_n)
            if chunks > 1:
                rope_mean += part_rope / chunks
                drag += part_drag / chunks
                if c < chunks - 1 and on_chunk is not None:
                    on_chunk(self.t_s + (c + 1) * part * self.physics_dt)
        if not self._has_lag:
            self.rotor_forces_n[:] = u
        self.tick += 1
        self.t_s = self.tick * self.control_dt
        return TickResult(self.t_s, rope_mean, rope_end, drag)

    # --- views ----------------------------------------------------------------------------------------------
    def set_state(self, drone_id: str, x13: np.ndarray) -> None:
        """Put a drone where a measurement says it is (a real aircraft in the loop)."""
        x = np.asarray(x13, dtype=float)
        if x.shape != (DRONE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"drone {drone_id!r}: state must be {DRONE_DIM} finite numbers")
        self.states[self.index(drone_id)] = x

    def state(self, drone_id: str) -> np.ndarray:
        """(13,) copy of a drone's state."""
        return self.states[self.index(drone_id)].copy()

    def hover_forces_n(self) -> np.ndarray:
        """(N, 4) rotor forces that balance each drone's own weight."""
        return np.repeat((self._mass * self.gravity / 4.0)[:, None], 4, axis=1)
