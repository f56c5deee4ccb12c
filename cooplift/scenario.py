"""Scenario files: TOML in, frozen validated config out (CONTRACT.md, "Scenario file").

Every config type is a frozen msgspec Struct: decoding checks types, unknown keys and simple bounds and names the
failing field; `__post_init__` checks the rules that need more than one field. Units are SI, world frame ENU, z up.
Errors surface as one `ScenarioError` line: ``FILE: FIELD: reason``.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Annotated

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
Vec3 = tuple[float, float, float]
DroneId = Annotated[str, msgspec.Meta(pattern=r"^[a-z0-9_-]{1,32}$")]
LIFT_MARGIN = 1.2  # the team's total rotor thrust must be at least this times the weight it carries
_STEP_RATIO_TOL = 1e-9


class ScenarioError(ValueError):
    """A scenario that cannot be used; str() is the one-line message for the user."""


def _floats(value):
    """Every float in a value, however deeply nested in tuples."""
    if isinstance(value, tuple):
        for v in value:
            yield from _floats(v)
    elif isinstance(value, float):
        yield value


def _finite(obj: msgspec.Struct) -> None:
    """Reject inf/nan in any float field, vectors and lists of vectors included."""
    for name in obj.__struct_fields__:
        for v in _floats(getattr(obj, name)):
            if not math.isfinite(v):
                raise ValueError(f"{name}: must be finite numbers (got {v})")


class _Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    def __post_init__(self) -> None:
        _finite(self)


class SimConfig(_Config):
    control_dt: Positive = 0.1  # s: controller, observer and planner period
    physics_dt: Positive = 0.001  # s: integrator substep; control_dt must be a whole multiple
    duration: Positive = 120.0  # s: the mission fails if not complete by then
    seed: Annotated[int, msgspec.Meta(ge=0)] = 0
    gravity: Positive = 9.81  # m/s^2

    def __post_init__(self) -> None:
        super().__post_init__()
        ratio = self.control_dt / self.physics_dt
        if ratio < 1 - _STEP_RATIO_TOL or abs(ratio - round(ratio)) > _STEP_RATIO_TOL * ratio:
            raise ValueError(f"control_dt: must be a whole multiple of physics_dt "
                             f"({self.control_dt} / {self.physics_dt} = {ratio:g})")

    @property
    def substeps(self) -> int:
        """Physics substeps per control tick."""
        return round(self.control_dt / self.physics_dt)


class Vehicle(_Config):
    mass: Positive = 0.032  # kg
    inertia: tuple[Positive, Positive, Positive] = (16e-6, 16e-6, 29e-6)  # kg m^2, diagonal of J (body FLU)
    arm: Positive = 0.033  # m: rotor offset along body x and y (paper's l)
    kappa: Positive = 0.01  # m: yaw moment per unit rotor thrust
    max_rotor_force: Positive = 0.15  # N per rotor


class Payload(_Config):
    mass: Positive = 0.01  # kg, point mass
    start: Vec3 = (0.0, 0.0, 0.0)  # m, world ENU
    rope_length: Positive = 1.0  # m, unstretched l0
    rope_stiffness: Positive = 0.11  # N/m
    rope_damping: NonNegative = 0.0222  # N s/m, along the rope

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")


class ControllerConfig(_Config):
    horizon: Annotated[int, msgspec.Meta(ge=2, le=200)] = 25  # steps of control_dt
    backend: Annotated[str, msgspec.Meta(pattern=r"^(daqp|osqp|lqr)$")] = "daqp"  # lqr: limits ignored (baseline)
    discretization: Annotated[str, msgspec.Meta(pattern=r"^(zoh|euler)$")] = "zoh"
    max_tilt_deg: Positive = 15.0  # |roll|, |pitch| limit
    max_rate_deg_s: Positive = 10.0  # |roll rate|, |pitch rate| limit (paper's 10 deg/s)
    q_pos: Positive = 4.0  # state weights (diagonal of Q, per unit of the state)
    q_vel: Positive = 2.0
    q_angle: Positive = 1.0
    q_rate: Positive = 0.1
    r_force: Positive = 100.0  # input weight (diagonal of R, per N^2)
    observer_poles: tuple[Positive, ...] = tuple((93.0 + i) / 130.0 for i in range(15))  # discrete, inside unit disc

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.observer_poles) != 15:
            raise ValueError(f"observer_poles: needs 15 poles (12 states + 3 forces), got {len(self.observer_poles)}")
        if any(p >= 1.0 for p in self.observer_poles):
            raise ValueError("observer_poles: every pole must be inside the unit circle (< 1)")
        if len(set(self.observer_poles)) != len(self.observer_poles):
            raise ValueError("observer_poles: poles must be distinct")


RESERVED_IDS = ("box",)  # names the report and the trace use for other bodies


def _check_id(drone_id: str) -> None:
    if drone_id in RESERVED_IDS:
        raise ValueError(f"id: {drone_id!r} is reserved (the payload's name in reports and traces)")


class DroneSpec(_Config):
    id: DroneId
    start: Vec3  # m, world ENU; z = 0 on the ground
    # per-drone overrides of [vehicle]; None keeps the default
    mass: Positive | None = None
    inertia: tuple[Positive, Positive, Positive] | None = None
    arm: Positive | None = None
    kappa: Positive | None = None
    max_rotor_force: Positive | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_id(self.id)
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")

    def vehicle(self, default: Vehicle) -> Vehicle:
        """This drone's vehicle: the scenario default with this entry's overrides."""
        overrides = {k: getattr(self, k) for k in Vehicle.__struct_fields__ if getattr(self, k) is not None}
        return msgspec.structs.replace(default, **overrides)


class Plan(_Config):
    waypoints: tuple[Vec3, ...]  # m: where the BOX should go, in order (world ENU)
    tolerance: Positive = 0.15  # m: a waypoint counts as reached when the box is within this distance
    land: bool = True  # lower the box under the last waypoint, then land the drones
    speed: Positive = 0.3  # m/s: how fast the references move
    settle_s: NonNegative = 1.0  # s: the team must be settled this long at a waypoint before advancing

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.waypoints:
            raise ValueError("waypoints: needs at least one waypoint")
        for i, w in enumerate(self.waypoints):
            if w[2] <= 0:
                raise ValueError(f"waypoints: waypoint {i} has z = {w[2]}; box waypoints must be above the ground")


class JoinEvent(_Config):
    id: DroneId
    start: Vec3

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_id(self.id)
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")


class Event(_Config):
    at: NonNegative  # s, simulation time
    join: JoinEvent


class Scenario(_Config):
    name: Annotated[str, msgspec.Meta(min_length=1)]
    drones: tuple[DroneSpec, ...]
    plan: Plan
    sim: SimConfig = SimConfig()
    vehicle: Vehicle = Vehicle()
    payload: Payload | None = None
    controller: ControllerConfig = ControllerConfig()
    events: tuple[Event, ...] = ()

    def __post_init__(self) -> None:
        if not self.drones:
            raise ValueError("drones: needs at least one drone")
        seen: set[str] = set()
        for i, d in enumerate(self.drones):
            if d.id in seen:
                raise ValueError(f"drones[{i}].id: duplicate id {d.id!r}")
            seen.add(d.id)
        last = 0.0
        for i, e in enumerate(self.events):
            if e.join.id in seen:
                raise ValueError(f"events[{i}].join.id: {e.join.id!r} is already in the team")
            seen.add(e.join.id)
            if e.at < last:
                raise ValueError(f"events[{i}].at: {e.at} s is earlier than the event before (keep time order)")
            if e.at >= self.sim.duration:
                raise ValueError(f"events[{i}].at: {e.at} s is not before sim.duration = {self.sim.duration} s")
            last = e.at
        margin = self.thrust_margin
        if margin < LIFT_MARGIN:
            raise ValueError(
                f"drones: the team's total thrust is {margin:.3f}x the weight of drones plus payload; "
                f"needs >= {LIFT_MARGIN}x"
            )
        if self.payload is not None:
            for i, d in enumerate(self.drones):
                gap = math.dist(d.start, self.payload.start)
                if gap > self.payload.rope_length:
                    raise ValueError(f"drones[{i}].start: {d.id} starts {gap:.2f} m from the payload, beyond "
                                     f"rope_length = {self.payload.rope_length:g} m (its rope would be taut at t = 0)")

    def vehicles(self) -> dict[str, Vehicle]:
        """Each initial drone's resolved vehicle, by id."""
        return {d.id: d.vehicle(self.vehicle) for d in self.drones}

    @property
    def thrust_margin(self) -> float:
        """Total max rotor thrust of the initial team over the weight of drones plus payload (dimensionless)."""
        vehicles = [d.vehicle(self.vehicle) for d in self.drones]
        thrust_n = sum(4 * v.max_rotor_force for v in vehicles)
        mass_kg = sum(v.mass for v in vehicles) + (self.payload.mass if self.payload else 0.0)
        return thrust_n / (mass_kg * self.sim.gravity)


_AT = re.compile(r"^(?P<reason>.*) - at `\$(?P<path>[^`]*)`$", re.DOTALL)
_UNKNOWN = re.compile(r"^Object contains unknown field `(?P<key>[^`]*)`$")
_MISSING = re.compile(r"^Object missing required field `(?P<key>[^`]*)`$")
_FIELD_REASON = re.compile(r"^(?P<key>[A-Za-z_][\w\[\].]*): (?P<reason>.*)$", re.DOTALL)


def _one_line(message: str) -> tuple[str, str]:
    """Turn a msgspec validation message into (field path, reason)."""
    m = _AT.match(message)
    path, reason = (m["path"].lstrip("."), m["reason"]) if m else ("", message)
    for pattern, text in ((_UNKNOWN, "unknown key"), (_MISSING, "required key is missing")):
        k = pattern.match(reason)
        if k:
            return (f"{path}.{k['key']}" if path else k["key"]), text
    k = _FIELD_REASON.match(reason)
    if k:
        return (f"{path}.{k['key']}" if path else k["key"]), k["reason"]
    return path or "(top level)", reason[:1].lower() + reason[1:]


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Decode and validate scenario TOML text; raise ScenarioError with a one-line message naming the field."""
    try:
        return msgspec.toml.decode(text.encode(), type=Scenario, strict=True)
    except msgspec.ValidationError as exc:
        field, reason = _one_line(str(exc))
        raise ScenarioError(f"{source}: {field}: {reason}".replace("\n", " ")) from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{source}: invalid TOML: {exc}".replace("\n", " ")) from None


def load_scenario(path: str | Path) -> Scenario:
    """Read, decode and validate a scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ScenarioError(f"{path}: cannot read file: {reason}") from None
    return parse_scenario(text, str(path))


def summary(s: Scenario) -> str:
    """A short human summary of team, payload and thrust margin."""
    lines = [f"scenario {s.name!r}: {len(s.drones)} drones, {len(s.plan.waypoints)} box waypoints, "
             f"control {s.sim.control_dt * 1e3:g} ms / physics {s.sim.physics_dt * 1e3:g} ms, "
             f"duration {s.sim.duration:g} s"]
    for d in s.drones:
        v = d.vehicle(s.vehicle)
        lines.append(f"  drone {d.id}: {v.mass * 1e3:g} g, max thrust {4 * v.max_rotor_force:.2f} N, "
                     f"start ({d.start[0]:g}, {d.start[1]:g}, {d.start[2]:g}) m")
    for e in s.events:
        lines.append(f"  at {e.at:g} s: {e.join.id} joins from ({', '.join(f'{c:g}' for c in e.join.start)}) m")
    if s.payload:
        p = s.payload
        lines.append(f"  payload: {p.mass * 1e3:g} g on ropes l0 {p.rope_length:g} m, k {p.rope_stiffness:g} N/m, "
                     f"c {p.rope_damping:g} N s/m")
    else:
        lines.append("  payload: none (drones only)")
    lines.append(f"  thrust margin: {s.thrust_margin:.2f}x the weight carried (needs >= {LIFT_MARGIN}x)")
    return "\n".join(lines)
