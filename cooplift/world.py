"""The World: every body of a run, stepped one control tick at a time (pure: no clocks, no I/O).

Drones are kept in id order in contiguous arrays so that one compiled call steps them all; adding or removing a
drone between ticks rebuilds those arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cooplift.geometry import initial_hooks_of, nearest_free_hook
from cooplift.physics import clip_rotor_forces, step_system
from cooplift.scenario import Payload, Scenario, Vehicle
from cooplift.state import BODY_DIM, BODY_QUAT, BODY_QUAT0, BOX_DIM, DRONE_DIM, POS, drone_at_rest, quat_to_rotation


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
                 payload: Payload | None = None, air_density: float | None = None, hooks: int = 4) -> None:
        """hooks: how many attach points a rigid payload without its own gets (its largest team)."""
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
        self.body = np.zeros(BODY_DIM)  # the payload (cooplift.layout; a point: its quaternion stays level)
        self.body[BODY_QUAT0] = 1.0
        self.hook_points = np.zeros((0, 3))  # a rigid payload's attach points [m; body frame]
        self._rigid = payload is not None and payload.rigid
        if payload is not None:
            self.body[:3] = payload.start
        if self._rigid:
            k, c = payload.contact(gravity)
            self.body[2] += payload.size[2] / 2 - payload.mass * gravity / (4 * k)  # resting on its four corners
            self.hook_points = np.array(payload.hooks(hooks), dtype=float)
            self._inertia_b = np.array(payload.principal_inertia, dtype=float)
            self._vertices = np.array(payload.vertices(), dtype=float)
            self._contact = np.array([k, c, payload.friction])
        else:
            self._inertia_b, self._vertices, self._contact = np.ones(3), np.zeros((0, 3)), np.zeros(3)
        self._anchors = np.zeros((len(self._vertices), 3))  # where each corner sticks to the ground
        self._still_air = np.array([0.0, 0.0, 0.0, air_density or 0.0, payload.cd_area_m2 if payload else 0.0])
        self._hooked: dict[str, bool] = {}
        self._hook_of: dict[str, int | None] = {}  # each drone's attach point (a rigid payload's)
        self._rope_l0: dict[str, float] = {}
        self._pack()

    @property
    def box(self) -> np.ndarray:
        """(6,) the payload's centre of mass: position and velocity (a view of `body`)."""
        return self.body[:BOX_DIM]

    @property
    def rigid(self) -> bool:
        return self._rigid

    @classmethod
    def from_scenario(cls, s: Scenario) -> World:
        """A world with the scenario's payload and initial drones on their start poses, all hooked."""
        world = cls(s.sim.control_dt, s.sim.physics_dt, s.sim.gravity, s.payload,
                    s.wind.air_density if s.wind is not None else None, hooks=s.largest_team)
        for d in s.drones:
            world.add_drone(d.id, d.vehicle(s.vehicle), d.start, rope_length_m=d.rope_length)
        hooks = initial_hooks_of(s) if world.rigid else {}
        for d in s.drones:
            if s.payload is not None:
                world.hook(d.id, hooks.get(d.id))
        return world

    # --- team changes (between ticks) -------------------------------------------------------------------------
    def add_drone(self, drone_id: str, vehicle: Vehicle, start_m, hooked: bool = False,
                  state: np.ndarray | None = None, rope_length_m: float | None = None) -> None:
        """Add a drone at rest at start_m [m; world ENU], its rotors still (or with a full (13,) state, its rotors
        holding its weight); its rope rope_length_m long (None: the payload's). hooked: its rope tied to the
        payload at once (a rigid one's nearest free hook)."""
        if drone_id in self.vehicles:
            raise ValueError(f"drone {drone_id!r} is already in the world")
        x = drone_at_rest(start_m) if state is None else np.asarray(state, dtype=float).copy()
        if x.shape != (DRONE_DIM,) or not np.all(np.isfinite(x)):
            raise ValueError(f"drone {drone_id!r}: state must be {DRONE_DIM} finite numbers")
        self.ids.append(drone_id)
        self.vehicles[drone_id] = vehicle
        self._hooked[drone_id] = False
        self._hook_of[drone_id] = None
        self._rope_l0[drone_id] = rope_length_m if rope_length_m is not None else \
            (self.payload.rope_length if self.payload is not None else 1.0)
        self.states = np.vstack([self.states, x[None, :]])
        spin = 0.0 if state is None else vehicle.mass * self.gravity / 4.0
        self.rotor_forces_n = np.vstack([self.rotor_forces_n, np.full((1, 4), spin)])
        self._pack()
        if hooked and self.payload is not None:
            self.hook(drone_id)

    def remove_drone(self, drone_id: str) -> np.ndarray:
        """Remove a drone; returns its last state."""
        i = self.index(drone_id)
        x = self.states[i].copy()
        self.ids.pop(i)
        del self.vehicles[drone_id]
        del self._hooked[drone_id]
        del self._hook_of[drone_id]
        del self._rope_l0[drone_id]
        self.states = np.delete(self.states, i, axis=0)
        self.rotor_forces_n = np.delete(self.rotor_forces_n, i, axis=0)
        self._pack()
        return x

    def hook(self, drone_id: str, index: int | None = None) -> None:
        """Attach the drone's rope to the box: a rigid one's attach point `index`, or (None) the free one nearest
        to the drone now (the one it had, if it had one)."""
        if self.payload is None:
            raise ValueError("this world has no payload to hook to")
        self.index(drone_id)
        if self._rigid:
            taken = {h for i, h in self._hook_of.items() if i != drone_id and h is not None}
            index = index if index is not None else self._hook_of[drone_id]
            if index is None:
                index = nearest_free_hook(self.hook_positions_m(), taken, self.state(drone_id)[POS])
            elif not 0 <= index < len(self.hook_points) or index in taken:
                raise ValueError(f"attach point {index} for {drone_id!r}: "
                                 + ("taken" if index in taken else f"there are {len(self.hook_points)}"))
            self._hook_of[drone_id] = index
        self._hooked[drone_id] = True
        self._pack()

    def hook_of(self, drone_id: str) -> int | None:
        """The attach point a drone's rope is (or was last) tied to; None on a point payload."""
        return self._hook_of[drone_id]

    def hook_positions_m(self) -> np.ndarray:
        """(H, 3) the rigid payload's attach points where they are now [m; world ENU]."""
        return self.body[:3] + self.hook_points @ quat_to_rotation(self.body[BODY_QUAT]).T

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
        self._l0 = np.array([self._rope_l0[i] for i in self.ids], dtype=float)
        self._hooks = np.array([self.hook_points[h] if h is not None else (0.0, 0.0, 0.0)
                                for h in (self._hook_of[i] for i in self.ids)], dtype=float).reshape(-1, 3)
        self.states = np.ascontiguousarray(self.states, dtype=float).reshape(-1, DRONE_DIM)
        self.rotor_forces_n = np.ascontiguousarray(self.rotor_forces_n, dtype=float).reshape(-1, 4)
        tau = np.array([v.motor_time_constant_s for v in vs], dtype=float)
        lagged = tau > 0.0
        self._has_lag = bool(lagged.any())  # (none: the commanded force at once, the same arithmetic as before)
        tau = np.where(lagged, tau, 1.0)  # (a placeholder where there is no lag: its factors are 0)
        self._lag_decay = np.where(lagged, np.exp(-self.physics_dt / tau), 0.0)
        self._lag_mean = np.where(lagged, tau / self.physics_dt * (1.0 - self._lag_decay), 0.0)
        self._no_force = np.zeros((len(vs), 3))  # (the kernel only reads it)
        self._body = (self._inertia_b, self._hooks, self._vertices, self._contact, np.zeros(3), self._anchors)

    # --- stepping -------------------------------------------------------------------------------------------
    def step(self, rotor_forces_n: np.ndarray, external_force_n: np.ndarray | None = None,
             wind_m_s=None, chunks: int = 1, on_chunk=None, payload_force_n=None) -> TickResult:
        """Advance one control tick. rotor_forces_n (N, 4) [N] in `ids` order, clipped to each drone's [0, max]
        (actuator saturation); external_force_n (N, 3) [N; world ENU], constant over the tick; wind_m_s (3,)
        [m/s; world ENU] the air's velocity over the tick (drag on every body from its velocity relative to it).
        chunks > 1 (a divisor of the substeps) calls on_chunk(t_s) inside the tick after each but the last chunk,
        the states then being those of t_s (a vehicle's telemetry between ticks). payload_force_n (3,) [N; world
        ENU]: a force on a rigid payload's centre of mass over the tick (a push)."""
        n = len(self.ids)
        u = np.empty((n, 4))  # (clipped to each drone's [0, max]: actuator saturation)
        if not clip_rotor_forces(np.asarray(rotor_forces_n, dtype=float).reshape(n, 4), self._fmax, u):
            raise ValueError("rotor forces must be finite")
        ext = self._no_force if external_force_n is None else \
            np.ascontiguousarray(np.asarray(external_force_n, dtype=float).reshape(n, 3))
        p = self.payload
        air = self._still_air if wind_m_s is None else \
            np.array([*(float(w) for w in wind_m_s), self._still_air[3], self._still_air[4]])
        if self.substeps % chunks:
            raise ValueError(f"chunks: {chunks} does not divide the {self.substeps} substeps of a tick")
        part, rope_end = self.substeps // chunks, np.empty((n, 3))  # (the kernel fills what it is given)
        if chunks == 1:
            rope_mean, drag = np.empty((n, 3)), np.empty((n, 3))
            part_rope, part_drag = rope_mean, drag
        else:
            rope_mean, drag, part_rope, part_drag = np.zeros((n, 3)), np.zeros((n, 3)), np.empty((n, 3)), \
                np.empty((n, 3))
        body = self._body if payload_force_n is None else \
            (*self._body[:4], np.asarray(payload_force_n, dtype=float).reshape(3), self._body[5])
        for c in range(chunks):
            step_system(self.states, self.body, u, ext, self._mass, self._inertia, self._arm, self._kappa,
                        p is not None, p.mass if p else 1.0, self._hook_mask, self._l0,
                        p.rope_stiffness if p else 0.0, p.rope_damping if p else 0.0, self.gravity, air,
                        self._cd_area, self.physics_dt, part, part_rope, rope_end, part_drag, self._has_lag,
                        self._lag_decay, self._lag_mean, self.rotor_forces_n, self._rigid, body)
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
