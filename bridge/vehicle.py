"""An emulated PX4-style vehicle: one simulated drone that speaks MAVLink like a PX4 autopilot, so the bridge (and any
ground station: MAVSDK, QGroundControl, MAVProxy) can fly it as it would fly hardware.

`Autopilot` is the pure part: flight modes, arming rules, COMMAND_LONG handling, the loss-of-offboard failsafe and the
controllers that turn an attitude setpoint, a position hold or a landing into rotor forces. `VehicleNode` puts it
on a MAVLink link (heartbeat, acks, telemetry); the simhost or a small world of its own supplies the physics.

The attitude controller runs once per control tick, as the MPC does: per axis it picks the one angular acceleration
that best reaches the setpoint's attitude and body rate at the end of the tick (least squares, the rate weighted by
dt/2). When the setpoint is the MPC's own plan the answer is the MPC's own rotor forces; a held setpoint is reached
deadbeat in two ticks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cooplift.airframe import mixer
from cooplift.bridge import frames
from cooplift.bridge.link import PX4_MODES, mavlink, px4_custom_mode
from cooplift.scenario import Vehicle
from cooplift.state import L_ANG, L_RATE, POS, QUAT, RATE, VEL, YAW, quat_to_euler, to_linear

OFFBOARD_LOSS_S = 1.0  # PX4 COM_OF_LOSS_T: offboard without a fresh setpoint this long -> failsafe
FAILSAFE_HOLD_S = 1.0  # the failsafe holds position this long, then lands
SIGNAL_FRESH_S = 0.5  # offboard can be entered (and armed in) only with a setpoint this recent [wall s]
LAND_SPEED_M_S = 0.5  # PX4 MPC_LAND_SPEED
LANDED_Z_M = 0.05
MAX_HOLD_TILT_RAD = math.radians(20.0)  # the hold and land controllers' tilt limit
HOLD_OMEGA = 2.0  # rad/s, natural frequency of the hold/land position loop (critically damped)
MAX_RATE_RAD_S = 100.0  # a body-rate feed-forward beyond this is nonsense
HISTORY_MS = 2000  # states kept for the setpoints that answer them
FORCE_DISARM = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that disarms in the air (PX4, ArduPilot)


@dataclass(frozen=True)
class Setpoint:
    """A received SET_ATTITUDE_TARGET, in cooplift's frames."""

    q_enu_flu: np.ndarray  # (4,) w, x, y, z
    thrust_n: float  # collective [N]
    rates_flu_rad_s: np.ndarray  # (3,) body rates feed-forward (zero if the mask ignores them)
    stamp_ms: int  # its time_boot_ms: the telemetry time it answers (link.NO_TICK_MS: none)

    def same_as(self, other: Setpoint | None) -> bool:
        """The same setpoint (a stream re-sends it until the next one)."""
        return other is not None and self.thrust_n == other.thrust_n and np.array_equal(self.q_enu_flu,
                                                                                         other.q_enu_flu) \
            and np.array_equal(self.rates_flu_rad_s, other.rates_flu_rad_s)


def attitude_forces(vehicle: Vehicle, horizon_s: float, state: np.ndarray, rpy_sp: np.ndarray,
                    rates_sp: np.ndarray, thrust_n: float) -> tuple[np.ndarray, np.ndarray]:
    """((4,) rotor forces [N], (3,) the body torque asked of them [N m; FLU]): with this collective, the constant
    angular acceleration that would bring the drone's (roll, pitch, yaw) [rad; ENU Z-Y-X] and body rates [rad/s;
    FLU] to the setpoint in horizon_s [s] (least squares per axis, the rate weighted by horizon_s / 2)."""
    dt = horizon_s
    x = to_linear(state)
    angle, rate = x[L_ANG], x[L_RATE]
    target = rpy_sp.copy()
    target[2] = angle[2] + math.remainder(rpy_sp[2] - angle[2], 2 * math.pi)  # yaw the short way round
    alpha = dt * dt / 2
    c_angle = angle + rate * dt - target
    c_rate = (dt / 2) * (rate - rates_sp)
    accel = -(c_angle + c_rate) / (2 * alpha)  # rad/s^2
    torque = np.asarray(vehicle.inertia) * accel
    return _allocate(vehicle, thrust_n, torque), torque


def _allocate(vehicle: Vehicle, thrust_n: float, torque_nm: np.ndarray) -> np.ndarray:
    """Rotor forces for a collective thrust [N] and body torques [N m; FLU] within [0, max], by priority as an
    autopilot's mixer does: the collective first, then as much of the roll and pitch torque as fits, then of the yaw."""
    inv = np.linalg.inv(np.vstack([np.ones(4), mixer(vehicle)]))
    fmax = vehicle.max_rotor_force
    base = inv[:, 0] * min(max(thrust_n, 0.0), 4 * fmax)
    base = np.clip(base, 0.0, fmax)
    for part in (inv[:, 1:3] @ torque_nm[:2], inv[:, 3] * torque_nm[2]):
        base = base + _fit(base, part, fmax) * part
    return np.clip(base, 0.0, fmax)


def _fit(base: np.ndarray, part: np.ndarray, fmax: float) -> float:
    """The largest s in [0, 1] with base + s part within [0, fmax]."""
    s = 1.0
    for b, p in zip(base, part, strict=True):
        if p > 1e-12:
            s = min(s, (fmax - b) / p)
        elif p < -1e-12:
            s = min(s, -b / p)
    return max(s, 0.0)


def position_attitude(vehicle: Vehicle, gravity: float, state: np.ndarray, pos_ref: np.ndarray, vel_ref: np.ndarray,
                      yaw_rad: float) -> tuple[np.ndarray, float]:
    """The hold and land controllers: ((roll, pitch, yaw) [rad; ENU], collective [N]) that steer toward pos_ref
    (critically damped at HOLD_OMEGA, tilt at most MAX_HOLD_TILT_RAD)."""
    accel = HOLD_OMEGA**2 * (pos_ref - state[POS]) + 2 * HOLD_OMEGA * (vel_ref - state[VEL])
    vertical = max(gravity + accel[2], 0.2 * gravity)  # never command free fall
    horizontal = accel[:2]
    limit, size = vertical * math.tan(MAX_HOLD_TILT_RAD), float(np.linalg.norm(accel[:2]))
    if size > limit:
        horizontal = horizontal * (limit / size)
    force = vehicle.mass * np.array([*horizontal, vertical])
    b3 = force / np.linalg.norm(force)
    b1c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    b2 = np.cross(b3, b1c)
    b2 /= np.linalg.norm(b2)
    b1 = np.cross(b2, b3)
    r = np.column_stack([b1, b2, b3])  # body FLU -> world ENU
    rpy = np.array([math.atan2(r[2, 1], r[2, 2]), -math.asin(max(-1.0, min(1.0, r[2, 0]))),
                    math.atan2(r[1, 0], r[0, 0])])
    return rpy, float(force @ b3)


class Autopilot:
    """The vehicle's flight modes and controllers. Times: `now_s` is the vehicle's own clock (the simulation's),
    `wall_s` the link's (the freshness of the offboard signal)."""

    def __init__(self, vehicle: Vehicle, gravity: float, horizon_s: float, loop_dt_s: float | None = None) -> None:
        """horizon_s: when a setpoint is due, from its arrival (the agent's control tick: its setpoint is the attitude
        it planned one tick ahead); loop_dt_s: how often actuate runs (default: once per horizon). Between the two
        the attitude controller re-aims each loop at the setpoint over the time left (a shrinking horizon, so the
        drone follows the very path the agent planned), and at a held setpoint over one loop (deadbeat in two)."""
        self.vehicle, self.gravity, self.dt = vehicle, gravity, horizon_s
        self.loop_dt = loop_dt_s or horizon_s
        self._due_s = -math.inf  # when the setpoint in use is due
        self.armed = False
        self.mode = "loiter"  # PX4 boots in hold (AUTO.LOITER; no RC)
        self.failsafe = False  # the mode is the loss-of-offboard failsafe's, not the operator's
        self.setpoint: Setpoint | None = None
        self.setpoint_wall_s = -math.inf  # when the last setpoint arrived
        self.setpoint_used_s = -math.inf  # sim time of the last tick a fresh setpoint flew
        self.state: np.ndarray | None = None  # the latest truth (13,)
        self.now_s = 0.0
        self.flown = False  # no tick flown yet: the simulated clock (and so the loss timer) starts with the first
        self._hold: np.ndarray | None = None  # position the hold keeps [m; ENU]
        self._land_from: tuple[np.ndarray, float] | None = None  # (position, time) the landing began
        self._failsafe_at_s = 0.0
        self._flying: Setpoint | None = None  # the setpoint the attitude controller aims at
        self._torque: np.ndarray | None = None  # the body torque it holds [N m; FLU]
        self._history: dict[int, np.ndarray] = {}  # recent states by their telemetry time [ms]

    # --- the link side ----------------------------------------------------------------------------------------
    def take_setpoint(self, sp: Setpoint, wall_s: float) -> None:
        self.setpoint, self.setpoint_wall_s = sp, wall_s

    def signal_fresh(self, wall_s: float) -> bool:
        return wall_s - self.setpoint_wall_s < SIGNAL_FRESH_S

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.mode)

    @property
    def landed(self) -> bool:
        return self.state is None or self.state[POS][2] < LANDED_Z_M

    def command(self, cmd: int, params: tuple[float, ...], wall_s: float) -> int:
        """A COMMAND_LONG -> its MAV_RESULT (the caller acks it). A NaN parameter means "default" (MAVLink's
        convention: MAVSDK sends them), read here as 0; an infinite one makes the command unfit."""
        if any(math.isinf(p) for p in params):
            return mavlink.MAV_RESULT_DENIED
        params = tuple(0.0 if math.isnan(p) else p for p in params)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(params[0] > 0.5, int(params[1]) == FORCE_DISARM, wall_s)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(params[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED
            main, sub = int(params[1]), int(params[2])
            mode = next((m for m, (mm, ms) in PX4_MODES.items() if mm == main and ms == (sub if mm == 4 else 0)), None)
            if mode in ("offboard", "loiter", "land"):
                return self._enter(mode, wall_s)
            return mavlink.MAV_RESULT_UNSUPPORTED  # the emulator flies offboard, hold (loiter) and land only
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return self._enter("land", wall_s)
        if cmd in (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
                   mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            return mavlink.MAV_RESULT_ACCEPTED  # telemetry already streams at the tick rate
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _arm(self, arm: bool, force: bool, wall_s: float) -> int:
        if not arm:
            if not self.landed and not force:
                return mavlink.MAV_RESULT_DENIED  # disarming in the air drops the drone
            self.armed = False
            return mavlink.MAV_RESULT_ACCEPTED
        if self.mode == "offboard" and not self.signal_fresh(wall_s):
            return mavlink.MAV_RESULT_DENIED  # PX4: no arming in offboard without the offboard signal
        self.armed = True
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter(self, mode: str, wall_s: float) -> int:
        if mode == "offboard" and not self.signal_fresh(wall_s):
            return mavlink.MAV_RESULT_DENIED  # proof of life first: a setpoint stream must be running
        self._switch(mode)
        self.failsafe = False
        return mavlink.MAV_RESULT_ACCEPTED

    def _switch(self, mode: str) -> None:
        self.mode = mode
        pos = self.state[POS].copy() if self.state is not None else np.zeros(3)
        self._hold = pos if mode == "loiter" else None
        self._land_from = (pos, self.now_s) if mode == "land" else None
        if mode == "offboard":
            self.setpoint_used_s = self.now_s  # the loss timer starts with the mode

    # --- one tick ---------------------------------------------------------------------------------------------
    def actuate(self, state: np.ndarray, t_s: float, setpoint: Setpoint | None) -> np.ndarray:
        """(4,) rotor forces [N] over the tick starting at t_s [s] from state (13,); setpoint: the one that answers
        this tick's telemetry, or None if none came."""
        self.state, self.now_s = np.asarray(state, dtype=float), t_s
        if not self.flown and self.mode == "offboard":  # a joiner's vehicle was put in offboard before its drone
            self.setpoint_used_s = t_s  # entered the world at t_s: its loss timer counts from there, not from 0
        self.flown = True
        t_ms = round(t_s * 1000)
        self._history[t_ms] = self.state
        self._history.pop(t_ms - HISTORY_MS, None)  # (stamps older than this answer nothing)
        if self.mode == "offboard":
            if setpoint is not None:
                self.setpoint_used_s = t_s
            elif t_s - self.setpoint_used_s >= OFFBOARD_LOSS_S - 1e-9:
                self._switch("loiter")  # the loss-of-offboard failsafe: hold, then land
                self.failsafe, self._failsafe_at_s = True, t_s
        if self.failsafe and self.mode == "loiter" and t_s - self._failsafe_at_s >= FAILSAFE_HOLD_S:
            self._switch("land")
        if self.mode == "land" and self.armed and self.landed and t_s - self._land_from[1] > 1.0:
            self.armed = False  # PX4 auto-disarms after touchdown
        if not self.armed:
            return np.zeros(4)
        if self.mode == "offboard":
            return self._offboard(setpoint, t_s)
        return self._position_mode()

    def _offboard(self, setpoint: Setpoint | None, t_s: float) -> np.ndarray:
        """Attitude and thrust control. A new setpoint is turned back into the torque the agent planned: the one
        that takes the state it answers (its stamp) to it in one tick. That torque is held until the next setpoint,
        as the agent's rotor forces would be, so a late setpoint only delays the plan; one more than a tick past
        due is held deadbeat (two loops) instead."""
        sp = setpoint or self.setpoint  # PX4 flies the last setpoint until the loss timeout
        if sp is None:
            return np.zeros(4)
        if setpoint is not None and not setpoint.same_as(self._flying):  # a re-sent one is not new
            answered = setpoint.stamp_ms / 1000.0  # a stamp not from our recent clock answers nothing of ours
            # one that answers a state more than a loop and a half old (a slow link or machine) is flown from the
            # state now: the plan a little late, not a torque meant for a past the drone has left (that diverged)
            recent = t_s - 1.5 * self.loop_dt - 1e-9 <= answered <= t_s + 1e-9
            start = self._history.get(setpoint.stamp_ms, self.state) if recent else self.state
            rpy = quat_to_euler(setpoint.q_enu_flu)
            self._torque = attitude_forces(self.vehicle, self.dt, start, rpy, setpoint.rates_flu_rad_s,
                                           setpoint.thrust_n)[1]
            self._flying, self._due_s = setpoint, t_s + self.dt
        if self._torque is not None and t_s < self._due_s + self.dt - 1e-9:
            return _allocate(self.vehicle, sp.thrust_n, self._torque)
        rpy = quat_to_euler(sp.q_enu_flu)
        return attitude_forces(self.vehicle, self.loop_dt, self.state, rpy, np.zeros(3), sp.thrust_n)[0]

    def _position_mode(self) -> np.ndarray:
        yaw = float(to_linear(self.state)[YAW])
        if self.mode == "land":
            start, t0 = self._land_from
            z = max(start[2] - LAND_SPEED_M_S * (self.now_s - t0), -0.1)  # a little below: it surely touches
            ref, vel = np.array([start[0], start[1], z]), np.array([0.0, 0.0, -LAND_SPEED_M_S if z > -0.1 else 0.0])
        else:
            if self._hold is None:  # armed in the mode it booted in: hold where it is
                self._hold = self.state[POS].copy()
            ref, vel = self._hold, np.zeros(3)
        rpy, thrust = position_attitude(self.vehicle, self.gravity, self.state, ref, vel, yaw)
        self._torque = None
        return attitude_forces(self.vehicle, self.loop_dt, self.state, rpy, np.zeros(3), thrust)[0]


def decode_setpoint(msg, vehicle: Vehicle, gravity: float) -> Setpoint | None:
    """A SET_ATTITUDE_TARGET as a Setpoint, or None if it is unfit to fly (non-finite, not a unit quaternion,
    thrust outside 0..1, a mask that leaves out the attitude or the thrust, absurd rates): PX4 refuses those too."""
    rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    try:  # bit 32 (THRUST_BODY_SET) names a field pymavlink 2.4.50 lacks: the collective is `thrust` either way
        sp = frames.AttitudeSetpoint(tuple(msg.q), msg.thrust, rates, int(msg.type_mask) & ~32)
        q_enu, force, rates_flu = frames.setpoint_to_enu(sp, vehicle.mass, gravity, vehicle.hover_thrust)
    except (ValueError, TypeError):
        return None
    if np.any(np.abs(rates_flu) > MAX_RATE_RAD_S):
        return None
    return Setpoint(q_enu, force, rates_flu, int(msg.time_boot_ms))


def telemetry(conn, state: np.ndarray, t_ms: int) -> None:
    """LOCAL_POSITION_NED, ATTITUDE_QUATERNION and ATTITUDE of a truth state (13,) at time_boot_ms t_ms."""
    pos, vel = frames.enu_to_ned(state[POS]), frames.enu_to_ned(state[VEL])
    q = frames.quat_enu_flu_to_ned_frd(state[QUAT])
    rates = frames.flu_to_frd(state[RATE])
    conn.mav.local_position_ned_send(t_ms, *map(float, pos), *map(float, vel))
    conn.mav.attitude_quaternion_send(t_ms, *map(float, q), *map(float, rates))
    rpy = frames.euler_enu_to_ned(to_linear(state)[L_ANG])
    conn.mav.attitude_send(t_ms, *map(float, rpy), *map(float, rates))
