"""The wire protocol: every message the roles exchange, its key, and how it is checked. The only module that knows it.

Messages are frozen msgspec Structs encoded as MessagePack (float64 travels exactly, so a distributed lockstep run
flies the very numbers of the local one). Every message carries the protocol `version`; per-tick messages carry the
`tick` they belong to. Decoding validates types, shapes and magnitudes (a non-finite or absurd number is refused:
MAX_ABS bounds every physical quantity) and returns a reason instead of raising into the math; what needs context
(known ids, tick order) is checked by `Gate`, which also counts what it rejected.

Keys live under a run prefix, ``cooplift/<run>/`` (several runs can share one Zenoh network):
    sim/world            Snapshot per tick              simhost -> planner, recorder, viewer
    drone/<id>/state     DroneState per tick            simhost (or a bridge) -> that drone's agent; in lockstep the
                                                        simhost's carries the drone's Reference from the plan
    drone/<id>/ref       Reference per tick             planner -> that drone's agent (when its states do not carry
                                                        it) and its MAVLink bridge
    drone/<id>/cmd       Command per tick (on a late link sent for a tick up to MAX_LEAD_TICKS ahead of its
                         state's, see agents/node.py)   agent -> simhost (or a bridge)
    drone/<id>/truth     DroneState per tick            simhost -> the emulated MAVLink vehicle of a drone flown
                                                        through MAVLink (its agent's state then comes from its bridge)
    drone/<id>/actuators Command per tick (rotor forces, status = the vehicle's flight mode)   vehicle -> simhost
    planner/plan         Plan per tick (all refs, phase, events, hooks)   planner -> simhost
    planner/goal         queryable: Goal -> GoalReply   user -> planner
    sim/join             queryable: JoinRequest -> JoinReply   agent -> simhost
    sim/scenario         queryable: -> the Scenario     any role -> simhost
    sim/progress         Progress, a few per wall second, and on every wait for a joiner
    alive/sim, alive/planner, alive/agent/<id>/<token>, alive/view/<token>   liveliness tokens
    alive/vehicle/<id>   an emulated vehicle armed in offboard, ready to fly (the simhost waits for it)
"""

from __future__ import annotations

import math
import re
from enum import StrEnum
from typing import Annotated, Literal, TypeVar

import msgspec

from cooplift.layout import QUAT
from cooplift.scenario import ControllerConfig, DroneId, SensorSpec, Vehicle

VERSION = 1
MAX_ABS = 1e6  # bound on every number of a state, force or position [SI]: beyond it a message is nonsense
MAX_DRONES = 1024
MAX_PAYLOAD_BYTES = 1 << 20  # a message larger is refused unread (the largest, a snapshot of MAX_DRONES, is ~150 kB)
MAX_LEAD_TICKS = 3  # an agent whose commands come late may send them this many ticks ahead of the state they
                    # answer (its controller then plans from the state predicted at the tick they will fly)
TICK_WINDOW = 1000  # a role accepts ticks at most this far ahead of the last it saw (a forged far-future tick
                    # would otherwise lock it out of every real one)
RUN_PATTERN = r"^[a-z0-9_-]{1,32}$"

Clock = Literal["lockstep", "realtime"]  # lockstep: each tick waits for every command; realtime: the wall clock's
Mode = Literal["local", "distributed"]  # one process, or one per role over Zenoh
# a physical quantity: finite and within MAX_ABS, checked by the decoder itself (NaN and infinities fail its bounds;
# in C, where checking them in Python after decoding cost more than the decoding: 29 against 12 us a command)
Num = Annotated[float, msgspec.Meta(ge=-MAX_ABS, le=MAX_ABS)]
Vec3 = tuple[Num, Num, Num]
State13 = Annotated[tuple[Num, ...], msgspec.Meta(min_length=13, max_length=13)]  # layout in cooplift.state
Box6 = Annotated[tuple[Num, ...], msgspec.Meta(min_length=6, max_length=6)]
Attitude7 = Annotated[tuple[Num, ...], msgspec.Meta(min_length=7, max_length=7)]  # quat (w, x, y, z), body rates
Rotors4 = Annotated[tuple[Num, ...], msgspec.Meta(min_length=4, max_length=4)]
Tick = Annotated[int, msgspec.Meta(ge=0, le=2**40)]
Count = Annotated[int, msgspec.Meta(ge=0, le=2**31)]
SimTime = Annotated[float, msgspec.Meta(ge=0.0, le=1e7)]  # s; NaN fails the bound too
Magnitude = Annotated[float, msgspec.Meta(ge=0, le=MAX_ABS)]
Millis = Magnitude


class Phase(StrEnum):
    GATHER = "gather"
    LIFTOFF = "liftoff"
    CRUISE = "cruise"
    SETDOWN = "setdown"
    LANDING = "landing"
    DONE = "done"


class EventKind(StrEnum):
    JOIN = "join"  # simhost admitted a drone
    LEAVE = "leave"  # a drone's agent vanished: its rope is released and its autopilot lands it
    PHASE = "phase"
    LIFTOFF = "liftoff"  # the box left the ground
    WAYPOINT = "waypoint"
    HOOKED = "hooked"  # the planner hooks a drone's rope to the box (simhost carries it out)
    PARKED = "parked"  # a late joiner held on the ground
    BOX_LANDED = "box_landed"
    LANDED = "landed"


class _Msg(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    version: int = VERSION

    def check(self) -> None:
        """Raise ValueError naming the field if the message is not fit for the math (run on every decode; the
        messages a process builds itself are trusted)."""
        if self.version != VERSION:
            raise ValueError(f"version: {self.version} is not the protocol version {VERSION}")


class Event(msgspec.Struct, frozen=True, kw_only=True, omit_defaults=True, forbid_unknown_fields=True):
    """Something that happened at sim time t [s]; the optional fields depend on the kind."""

    t: SimTime
    kind: EventKind
    id: str | None = None
    phase: Phase | None = None
    index: int | None = None  # waypoint index
    error_m: Num | None = None  # box distance to the waypoint when it was reached
    reason: str | None = None  # why a drone left
    hook: int | None = None  # hooked: the rigid payload's attach point its rope ties to


class Reference(_Msg, frozen=True):
    """Where the planner wants one drone at this tick."""

    tick: Tick
    t_s: SimTime
    id: DroneId
    pos_m: Vec3  # world ENU
    vel_m_s: Vec3 = (0.0, 0.0, 0.0)  # the reference's own velocity (feed-forward)
    yaw_rad: Num = 0.0


class DroneState(_Msg, frozen=True):
    """One drone's own state at the start of a tick (what its agent may know)."""

    tick: Tick
    t_s: SimTime
    id: DroneId
    state: State13  # pos [m], vel [m/s] world ENU, quat (w, x, y, z) body FLU -> ENU, body rates [rad/s]
    # what became of the agent's commands (None: not known, e.g. from a MAVLink bridge), for its latency:
    flew_cmd_tick: Tick | None = None  # the tick of the command this drone flew over the last tick
    heard_cmd: tuple[Tick, Tick] | None = None  # (tick it is for, the first tick that could fly it) of the newest
                                                # command heard from the agent
    measured_t_s: SimTime | None = None  # with [sensors]: `state` is a measurement, taken at this time (its age is
    # t_s - measured_t_s; unchanged from the last tick's when no new one came); None: the truth at t_s
    ref: Reference | None = None  # this tick's reference of the drone, when the simhost sends them together (in
    # lockstep, once the plan is in: JoinReply.ref_in_state); None: it comes on drone/<id>/ref

    def check(self) -> None:
        super().check()
        if abs(math.fsum(q * q for q in self.state[QUAT]) - 1.0) > 1e-6:
            raise ValueError("state: quaternion must have unit norm")
        if self.ref is not None:
            self.ref.check()
            if (self.ref.tick, self.ref.id) != (self.tick, self.id):
                raise ValueError(f"ref: the reference of {self.ref.id!r} at tick {self.ref.tick} in the state of "
                                 f"{self.id!r} at tick {self.tick}")


class Command(_Msg, frozen=True):
    """A drone's rotor forces for one tick (and the rest of its plan), with the diagnostics the report and the
    viewer need."""

    tick: Tick
    id: DroneId
    rotor_forces_n: Rotors4  # F1..F4 [N], applied over the tick
    plan_u_n: Annotated[tuple[Rotors4, ...], msgspec.Meta(max_length=1000)] = ()  # the plan's rotor forces for the
    # ticks after it [N]: flown tick by tick while no newer command has come (a late or lost one)
    force_estimate_n: Vec3 = (0.0, 0.0, 0.0)  # observer's external-force estimate [N; world ENU]
    solve_ms: Millis = 0.0
    step_ms: Millis = 0.0
    fallback: bool = False
    soft_violation: Magnitude = 0.0  # largest softened-limit slack [rad or rad/s]
    status: Annotated[str, msgspec.Meta(max_length=64)] = ""
    plan_pos_m: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=1000)] = ()  # predicted positions x_0..x_N
    next_att_rad: Vec3 | None = None  # the plan's (roll, pitch, yaw) at the next tick [rad; ENU/FLU, Z-Y-X]: what
    next_rate_rad_s: Vec3 | None = None  # a MAVLink bridge sends as the attitude setpoint; body rates [rad/s; FLU]
    rejected: Count = 0  # messages this agent has rejected so far (the report sums every process's count)
    estimate_pos_m: Vec3 | None = None  # the state its controller planned from: position [m; world ENU] and
    estimate_att_rad: Vec3 | None = None  # (roll, pitch, yaw) [rad] (the report's estimation error)


class Snapshot(_Msg, frozen=True):
    """The world at the start of a tick. Arrays are in `ids` order; rope forces are the means over the tick that
    ended here (zero at tick 0)."""

    tick: Tick
    t_s: SimTime
    ids: Annotated[tuple[DroneId, ...], msgspec.Meta(max_length=MAX_DRONES)]
    states: tuple[State13, ...]
    hooked: tuple[bool, ...]
    failsafe: tuple[bool, ...]  # its agent is gone: the simulated autopilot holds and lands it
    rope_force_n: tuple[Vec3, ...]
    box: Box6 | None = None  # pos [m], vel [m/s] world ENU; None when there is no payload
    events: tuple[Event, ...] = ()  # join and leave, applied before this tick
    deadline_misses: Count = 0  # so far in the run
    rejected_messages: Count = 0
    wind_m_s: Vec3 | None = None  # the air's velocity over the last tick [m/s; world ENU]; None: no [wind]
    wind_force_n: tuple[Vec3, ...] = ()  # the wind's drag on each drone over the last tick (mean) [N]; () if no wind
    # a rigid payload: its attitude (quaternion body -> world, body rates [rad/s]; cooplift.layout) and each drone's
    # hook (an index into its attach points, -1 for none); None and () for a point payload
    box_attitude: Attitude7 | None = None
    hooks: tuple[int, ...] = ()

    def check(self) -> None:
        super().check()
        n = len(self.ids)
        if self.hooks and len(self.hooks) != n:
            raise ValueError(f"hooks: {len(self.hooks)} rows for {n} drones")
        if self.box_attitude is not None and abs(math.hypot(*self.box_attitude[:4]) - 1.0) > 1e-6:
            raise ValueError("box_attitude: its quaternion must have unit norm")
        if len(set(self.ids)) != n:
            raise ValueError("ids: duplicate drone ids")
        if self.wind_force_n and len(self.wind_force_n) != n:
            raise ValueError(f"wind_force_n: {len(self.wind_force_n)} rows for {n} drones")
        for name in ("states", "hooked", "failsafe", "rope_force_n"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"{name}: {len(getattr(self, name))} rows for {n} drones")

    @property
    def team(self) -> list[str]:
        """The drones flown by agents (not by a failsafe)."""
        return [i for i, f in zip(self.ids, self.failsafe, strict=True) if not f]


class Plan(_Msg, frozen=True):
    """The planner's answer to a snapshot: every drone's reference, the phase and what happened (hooks included)."""

    tick: Tick
    t_s: SimTime
    phase: Phase
    waypoint: Count  # index of the waypoint being approached; waypoints_total once all are reached
    waypoints_total: Count
    refs: tuple[Reference, ...]
    events: tuple[Event, ...] = ()
    steady: bool = True  # no formation change is in progress
    done: bool = False
    rejected: Count = 0  # messages the planner has rejected so far
    heading_rad: Num | None = None  # a rigid payload: the heading the team holds it at now (world ENU, from +x)

    def check(self) -> None:
        super().check()
        for r in self.refs:
            r.check()
            if r.tick != self.tick:
                raise ValueError(f"refs: the reference of {r.id!r} is for tick {r.tick}, not {self.tick}")
        if len({r.id for r in self.refs}) != len(self.refs):
            raise ValueError("refs: two references for one drone")
        if any(e.kind == EventKind.WAYPOINT and (e.error_m is None or e.index is None) for e in self.events):
            raise ValueError("events: a waypoint event needs its index and error_m")

    def ref(self, drone_id: str) -> Reference | None:
        return next((r for r in self.refs if r.id == drone_id), None)


class JoinRequest(_Msg, frozen=True):
    id: DroneId
    start: Vec3 | None = None  # on the ground [m; world ENU]; None for a drone of the scenario's initial team
    pid: int | None = None  # the agent's process, for the report
    host: Annotated[str, msgspec.Meta(max_length=255)] = ""
    token: Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_-]{0,64}$")] = ""  # its alive/agent/<id>/<token>


class JoinReply(_Msg, frozen=True):
    ok: bool
    reason: str | None = None  # why a join was refused
    run: str = ""
    id: str = ""
    tick: Tick = 0  # the first tick the drone is in the world
    t_s: SimTime = 0.0
    vehicle: Vehicle | None = None  # what the agent needs to build its controller
    controller: ControllerConfig | None = None
    sensors: SensorSpec | None = None  # the drone's own sensors, as its estimator must know them (None: ideal)
    gravity: float = 9.81
    control_dt: float = 0.1
    clock: Clock = "lockstep"  # the simhost's: on the realtime clock an agent whose
    # commands come late sends them ahead; in lockstep the clock waits for them instead (a lead would let it run
    # ahead of a slow agent)
    ref_in_state: bool = False  # each of the drone's states carries its reference (DroneState.ref): its agent need
    # not listen to drone/<id>/ref (one message a tick instead of two)

    def check(self) -> None:
        """A refusal says why; an acceptance carries all an agent needs to build its controller and fly."""
        super().check()
        if not self.ok:
            if not self.reason:
                raise ValueError("reason: a refused join must say why")
            return
        if not self.id or self.vehicle is None or self.controller is None:
            raise ValueError("an accepted join must name the drone, its vehicle and its controller")
        for name, value in (("gravity", self.gravity), ("control_dt", self.control_dt)):
            if not 0.0 < value <= MAX_ABS:  # (NaN fails the comparison too)
                raise ValueError(f"{name}: {value} is not a positive finite number")


class Goal(_Msg, frozen=True):
    """New box waypoints [m; world ENU]: they replace the ones not reached yet."""

    waypoints: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=1000)]


class GoalReply(_Msg, frozen=True):
    ok: bool
    reason: str | None = None

    def check(self) -> None:
        super().check()
        if not self.ok and not self.reason:
            raise ValueError("reason: a refused goal must say why")


class Progress(_Msg, frozen=True):
    tick: Tick
    t_s: SimTime
    phase: Phase
    waypoint: Count
    waypoints_total: Count
    drones: Count
    awaiting: tuple[str, ...] = ()  # scheduled joiners the clock is waiting for
    ended: bool = False
    failure: str | None = None


M = TypeVar("M", bound=msgspec.Struct)
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}
_ENCODER = msgspec.msgpack.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    return _ENCODER.encode(msg)


def decode(kind: type[M], payload: bytes) -> tuple[M | None, str | None]:
    """(message, None) or (None, reason): never raises on bad bytes."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None, f"{kind.__name__}: {len(payload)} bytes, over the {MAX_PAYLOAD_BYTES} bytes a message may have"
    dec = _DECODERS.get(kind)
    if dec is None:
        dec = _DECODERS[kind] = msgspec.msgpack.Decoder(kind)
    try:
        msg = dec.decode(payload)
        if isinstance(msg, _Msg):  # (a Scenario is validated by its decoder alone)
            msg.check()
        return msg, None
    except (msgspec.ValidationError, msgspec.DecodeError, ValueError) as exc:
        return None, f"{kind.__name__}: {_said(exc)}"[:300]
    except Exception as exc:  # a hostile payload must not reach the caller as an exception
        return None, f"{kind.__name__}: {type(exc).__name__}: {exc}"[:300]


_OUT_OF_BOUNDS = re.compile(rf"Expected `float` [<>]= -?{re.escape(repr(float(MAX_ABS)))} - at `\$\.?(.*)`")


def _said(exc: Exception) -> str:
    """The decoder's reason, a bound of Num said as what it means (NaN, too, fails it)."""
    m = _OUT_OF_BOUNDS.fullmatch(str(exc))
    return f"{m.group(1) or 'value'}: not a finite number within {MAX_ABS:g}" if m else str(exc)


class Gate:
    """Context checks on decoded messages and the count of everything rejected (the report's rejected_messages).

    `log` gets one line for each of the first few rejections of every message type, not a flood."""

    def __init__(self, log=None) -> None:
        self.rejected = 0
        self.reasons: dict[str, int] = {}
        self._log = log

    def reject(self, key: str, reason: str) -> None:
        self.rejected += 1
        head = reason.split(":", 1)[0]
        self.reasons[head] = self.reasons.get(head, 0) + 1
        if self._log is not None and self.reasons[head] <= 5:  # the first few of each kind, not a flood
            self._log(f"rejected message on {key}: {reason}")

    def accept(self, kind: type[M], key: str, payload: bytes, *, tick: int | None = None,
               drone_id: str | None = None, ids=None) -> M | None:
        """Decode and check: the expected tick (when given), the expected drone id, ids known to the receiver."""
        msg, reason = decode(kind, payload)
        if msg is not None:
            reason = _context(msg, tick, drone_id, ids)
        if reason is not None:
            self.reject(key, reason)
            return None
        return msg


def _context(msg, tick, drone_id, ids) -> str | None:
    t = getattr(msg, "tick", None)
    if tick is not None and t != tick:
        return f"{type(msg).__name__}: tick {t} is not the current tick {tick}"
    i = getattr(msg, "id", None)
    if drone_id is not None and i != drone_id:
        return f"{type(msg).__name__}: id {i!r} on the key of {drone_id!r}"
    if ids is not None and isinstance(msg, Plan):
        unknown = [r.id for r in msg.refs if r.id not in ids]
        unknown += [e.id for e in msg.events if e.kind == EventKind.HOOKED and e.id not in ids]
        if unknown:
            return f"Plan: references for unknown drones {unknown}"
    return None


# --- keys -------------------------------------------------------------------------------------------------------
def check_run(run: str) -> str | None:
    """Why a run id is unusable (None if fine)."""
    return None if re.match(RUN_PATTERN, run) else f"run id {run!r} must match {RUN_PATTERN}"


class Keys:
    """The key expressions of one run (run may be '*' to find a run)."""

    ALL = "cooplift/**"  # every run's every key

    def __init__(self, run: str) -> None:
        self.run = run
        self.prefix = f"cooplift/{run}"
        self.world = f"{self.prefix}/sim/world"
        self.join = f"{self.prefix}/sim/join"
        self.scenario = f"{self.prefix}/sim/scenario"
        self.progress = f"{self.prefix}/sim/progress"
        self.plan = f"{self.prefix}/planner/plan"
        self.goal = f"{self.prefix}/planner/goal"
        self.alive_sim = f"{self.prefix}/alive/sim"
        self.alive_planner = f"{self.prefix}/alive/planner"
        self.alive_all = f"{self.prefix}/alive/**"
        self.alive_views = f"{self.prefix}/alive/view/**"
        self.all_cmds = f"{self.prefix}/drone/*/cmd"
        self.all_actuators = f"{self.prefix}/drone/*/actuators"

    def state(self, drone_id: str) -> str:
        return f"{self.prefix}/drone/{drone_id}/state"

    def ref(self, drone_id: str) -> str:
        return f"{self.prefix}/drone/{drone_id}/ref"

    def cmd(self, drone_id: str) -> str:
        return f"{self.prefix}/drone/{drone_id}/cmd"

    def truth(self, drone_id: str) -> str:
        return f"{self.prefix}/drone/{drone_id}/truth"

    def actuators(self, drone_id: str) -> str:
        return f"{self.prefix}/drone/{drone_id}/actuators"

    def alive_vehicle(self, drone_id: str) -> str:
        return f"{self.prefix}/alive/vehicle/{drone_id}"

    def alive_agent(self, drone_id: str, token: str) -> str:
        """An agent's liveliness token: per process, so a refused second agent with the same id cannot end it."""
        return f"{self.prefix}/alive/agent/{drone_id}/{token}"

    def alive_view(self, token: str) -> str:
        return f"{self.prefix}/alive/view/{token}"

    def liveliness_of(self, key: str) -> tuple[str, str | None, str | None]:
        """(role, drone id, token) of a liveliness key of this run: ("planner", None, None),
        ("agent", id, token), ...; ("", None, None) for anything else."""
        parts = key[len(self.prefix) + 1:].split("/") if key.startswith(self.prefix + "/alive/") else []
        if len(parts) == 2:
            return parts[1], None, None
        if len(parts) == 3 and parts[1] == "vehicle":
            return "vehicle", parts[2], None
        if len(parts) == 3 and parts[1] == "view":
            return "view", None, parts[2]
        if len(parts) == 4 and parts[1] == "agent":
            return "agent", parts[2], parts[3]
        return "", None, None

    @staticmethod
    def run_of(key: str) -> str:
        """The run id of any key of a run (cooplift/<run>/...)."""
        return key.split("/")[1]

    @staticmethod
    def drone_of(key: str) -> str:
        """The drone id of a drone/<id>/... key."""
        return key.split("/")[-2]
