"""The MAVLink bridge of one drone (`cooplift bridge`): a companion computer between its agent on Zenoh and its
autopilot (a real PX4 or ArduPilot, or cooplift's emulated vehicle).

Out: the agent's latest command as SET_ATTITUDE_TARGET (the plan's next attitude + normalised collective thrust, body
rates as feed-forward), re-sent at STREAM_HZ while it is fresh, never once it is stale: no command for WATCHDOG_S and
the stream stops (and, if asked, the bridge commands hold or land). Offboard (PX4) or GUIDED_NOGPS (ArduPilot) is
requested only after the stream has run for more than STREAM_BEFORE_MODE_S, and the vehicle is armed only if asked.
In: LOCAL_POSITION_NED + ATTITUDE_QUATERNION (or ODOMETRY) of the vehicle -> the drone's DroneState for its agent.

Every setpoint carries in time_boot_ms the vehicle time of the telemetry it answers (link.NO_TICK_MS: none), which
the emulated vehicle uses to fly a lockstep run tick for tick; a real autopilot ignores the field.
"""

from __future__ import annotations

import logging
import math
import queue
import time
from dataclasses import dataclass, field

import numpy as np

from cooplift import wire
from cooplift.bridge import frames
from cooplift.bridge.link import (
    ARDUPILOT_GUIDED_NOGPS,
    AUTOPILOT_COMPONENT,
    NO_TICK_MS,
    ONBOARD_COMPONENT,
    PX4_MODES,
    Frame,
    LinkError,
    Reader,
    ardupilot_mode_name,
    mavlink,
    open_link,
    px4_mode_name,
    refused_frames,
)
from cooplift.bridge.options import Autopilot, OnStale, Stamp
from cooplift.scenario import Vehicle
from cooplift.state import DRONE_DIM, POS, QUAT, RATE, VEL, euler_to_quat, quat_to_euler, quat_to_rotation
from cooplift.wire import Command, DroneState, Keys, Reference

STREAM_HZ = 50.0  # setpoint stream rate while a fresh command exists (PX4 needs > 2 Hz; we promise >= 20)
WATCHDOG_S = 0.5  # a command older than this is stale: nothing is sent
STREAM_BEFORE_MODE_S = 1.0  # PX4: setpoints for > 1 s before OFFBOARD is requested
ACK_TIMEOUT_S = 1.0  # a COMMAND_LONG without COMMAND_ACK is sent again after this ...
ACK_TRIES = 3  # ... at most this many times
HEARTBEAT_S = 1.0
TELEMETRY_FRESH_S = 0.25  # --stamp ref: the telemetry a tick's state is made of must be this recent [wall s]


class BridgeError(RuntimeError):
    """The bridge cannot go on safely (the vehicle refused or never answered); str() says why."""


@dataclass
class Pending:
    command: int
    params: tuple[float, ...]
    what: str  # for messages: "OFFBOARD", "arming", ...
    sent_at: float = -math.inf
    tries: int = 0


@dataclass
class Telemetry:
    """The newest position and attitude samples, by the vehicle's time_boot_ms."""

    pos: tuple[int, np.ndarray, np.ndarray] | None = None  # (t_ms, pos [m; ENU], vel [m/s; ENU])
    att: tuple[int, np.ndarray, np.ndarray] | None = None  # (t_ms, q ENU/FLU, rates [rad/s; FLU])
    at_wall: float = -math.inf
    ignored: int = 0  # samples refused (non-finite, absurd, not a unit quaternion)
    positions: int = 0  # LOCAL_POSITION_NED samples taken

    def state(self) -> tuple[int, np.ndarray] | None:
        """(t_ms, state (13,)) once position and attitude of one instant are in."""
        if self.pos is None or self.att is None or self.pos[0] != self.att[0]:
            return None
        state = np.empty(DRONE_DIM)
        state[POS], state[VEL], state[QUAT], state[RATE] = self.pos[1], self.pos[2], self.att[1], self.att[2]
        return self.pos[0], state


@dataclass
class Bridge:
    """The offboard state machine of one drone; `send` is the link, `publish` hands a DroneState to Zenoh."""

    conn: object
    drone_id: str
    target: int  # the vehicle's system id
    autopilot: Autopilot = "px4"
    arm: bool = False
    on_stale: OnStale = "none"  # what to command when the commands stop
    stamp: Stamp = "vehicle"  # ticks from the vehicle's time ("vehicle") or from the drone's references ("ref")
    publish: object = None
    log: object = print
    armed: bool = False
    mode: str = ""  # the vehicle's flight mode, from its HEARTBEAT
    seen_vehicle: bool = False
    setpoint: frames.AttitudeSetpoint | None = None
    stamp_ms: int = NO_TICK_MS
    command_at: float = -math.inf  # wall time the agent's latest command arrived
    stream_since: float | None = None  # wall time the (unbroken) setpoint stream began
    sent_at: float = -math.inf
    pending: Pending | None = None
    stale: bool = False
    beat_at: float = -math.inf  # wall time of our last HEARTBEAT
    asked_mode: bool = False  # OFFBOARD / GUIDED_NOGPS requested (once)
    asked_arm: bool = False
    tel: Telemetry = field(default_factory=Telemetry)
    tick_ms: dict = field(default_factory=dict)  # tick -> the telemetry time_boot_ms its state was made of
    vehicle: Vehicle | None = None  # known once the mission is found (fly): until then only the preflight stream
    gravity: float = 9.81
    control_dt: float = 0.1
    sent_setpoints: int = 0
    refused_commands: int = 0  # agent commands unfit to send (no planned attitude, non-finite)
    stale_events: int = 0

    def fly(self, vehicle: Vehicle, gravity: float, control_dt: float, publish) -> None:
        """The drone the bridge flies, now that the mission is known."""
        self.vehicle, self.gravity, self.control_dt, self.publish = vehicle, gravity, control_dt, publish

    # --- from the agent -------------------------------------------------------------------------------------
    def on_command(self, cmd: Command, wall_s: float) -> None:
        if self.vehicle is None:
            return
        if cmd.next_att_rad is None:
            self._refuse(f"the command of tick {cmd.tick} has no planned attitude (next_att_rad): a controller "
                         "flown through MAVLink must plan its attitude")
            return
        try:
            sp = frames.attitude_setpoint(np.array(cmd.rotor_forces_n), np.array(cmd.next_att_rad),
                                          np.array(cmd.next_rate_rad_s or (0.0, 0.0, 0.0)), self.vehicle.mass,
                                          self.gravity, self.vehicle.hover_thrust,
                                          rate_feedforward=cmd.next_rate_rad_s is not None)
        except ValueError as exc:  # never let a non-finite setpoint out
            self._refuse(f"command of tick {cmd.tick}: {exc}")
            return
        self.setpoint, self.stamp_ms, self.command_at = sp, self.tick_ms.get(cmd.tick, NO_TICK_MS), wall_s
        if self.stale:
            self.log(f"commands are back (tick {cmd.tick}): setpoints resume")
            self.stale = False
        if self.seen_vehicle:  # nothing goes out to a vehicle that has not shown itself (nor been authenticated)
            self._send_setpoint(sp, self.stamp_ms, wall_s)

    def _refuse(self, why: str) -> None:
        self.refused_commands += 1
        if self.refused_commands <= 5:
            self.log(f"refused: {why}")

    # --- the clock ------------------------------------------------------------------------------------------
    def tick(self, wall_s: float) -> None:
        """Called at least at STREAM_HZ: heartbeat, the setpoint stream and its watchdog, mode and arming."""
        if wall_s - self.beat_at >= HEARTBEAT_S:
            self.beat_at = wall_s
            self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                         mavlink.MAV_STATE_ACTIVE)
        if not self.seen_vehicle:
            return
        fresh = wall_s - self.command_at < WATCHDOG_S
        if fresh:
            if wall_s - self.sent_at >= 1.0 / STREAM_HZ:
                self._send_setpoint(self.setpoint, self.stamp_ms, wall_s)
        elif self.setpoint is not None:  # the commands stopped: stop, never replay an old setpoint
            self._stale(wall_s)
        elif wall_s - self.sent_at >= 1.0 / STREAM_HZ:
            # no command yet (preflight, and armed in offboard until the first one): a neutral setpoint (level, no
            # thrust, its heading) proves the link's life; silent there, the vehicle's 1 s loss timer ran out on a
            # loaded machine while the mission was starting, and it failed safe before its first command
            yaw = float(quat_to_euler(self.tel.att[1])[2]) if self.tel.att is not None else 0.0
            self._send_setpoint(frames.AttitudeSetpoint(
                tuple(frames.quat_enu_flu_to_ned_frd(euler_to_quat(np.array([0.0, 0.0, yaw]))).tolist()),
                0.0, (0.0, 0.0, 0.0), 7), NO_TICK_MS, wall_s)
        self._modes(wall_s)

    @property
    def in_mode(self) -> bool:
        return self.mode == ("offboard" if self.autopilot == "px4" else "guided_nogps")

    @property
    def flying(self) -> bool:
        return self.in_mode and (self.armed or not self.arm)

    def _modes(self, wall_s: float) -> None:
        if self.vehicle is None:  # no mode change, no arming before the mission and its drone are known
            return
        p = self.pending
        if p is not None:
            if wall_s - p.sent_at >= ACK_TIMEOUT_S:
                if p.tries >= ACK_TRIES:
                    raise BridgeError(f"the vehicle (system {self.target}) did not acknowledge {p.what} "
                                      f"after {ACK_TRIES} tries of {ACK_TIMEOUT_S:g} s")
                self._command(p, wall_s)
            return
        streaming = self.stream_since is not None and wall_s - self.stream_since > STREAM_BEFORE_MODE_S
        if not self.in_mode and streaming and not self.stale and not self.asked_mode:
            self.asked_mode = True  # once: a pilot who takes over is not overruled
            main = PX4_MODES["offboard"][0] if self.autopilot == "px4" else ARDUPILOT_GUIDED_NOGPS
            what = "OFFBOARD" if self.autopilot == "px4" else "GUIDED_NOGPS"
            self._command(Pending(mavlink.MAV_CMD_DO_SET_MODE, (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, 0, 0,
                                                               0, 0, 0), what), wall_s)
        elif self.in_mode and self.arm and not self.armed and not self.asked_arm:
            self.asked_arm = True
            self._command(Pending(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0, 0, 0, 0, 0, 0), "arming"), wall_s)

    def _command(self, p: Pending, wall_s: float) -> None:
        p.tries += 1
        p.sent_at = wall_s
        self.pending = p
        self.conn.mav.command_long_send(self.target, AUTOPILOT_COMPONENT, p.command, p.tries - 1, *p.params)
        self.log(f"requested {p.what}" + (f" (try {p.tries})" if p.tries > 1 else ""))

    def _stale(self, wall_s: float) -> None:
        if self.stale:
            return
        self.stale, self.stream_since = True, None
        self.stale_events += 1
        self.log(f"watchdog: no command for {WATCHDOG_S:g} s: setpoints stopped"
                 + (f"; commanding {self.on_stale}" if self.on_stale != "none" else ""))
        if self.on_stale == "hold" and self.autopilot == "px4":
            self._command(Pending(mavlink.MAV_CMD_DO_SET_MODE, (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                                               *PX4_MODES["loiter"], 0, 0, 0, 0), "hold"), wall_s)
        elif self.on_stale in ("hold", "land"):
            self._command(Pending(mavlink.MAV_CMD_NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan),
                                  "land"), wall_s)

    def _send_setpoint(self, sp: frames.AttitudeSetpoint, stamp_ms: int, wall_s: float) -> None:
        if self.stream_since is None:
            self.stream_since = wall_s
        self.sent_at = wall_s
        self.sent_setpoints += 1
        self.conn.mav.set_attitude_target_send(stamp_ms, self.target, AUTOPILOT_COMPONENT, sp.type_mask,
                                               list(sp.q_ned_frd), *sp.body_rates_frd_rad_s, sp.thrust)

    # --- from the vehicle -----------------------------------------------------------------------------------
    def on_frame(self, frame: Frame, wall_s: float) -> None:
        """One frame from the vehicle; one that breaks the handling is ignored and counted, never fatal."""
        try:
            self._on_frame(frame, wall_s)
        except BridgeError:
            raise
        except Exception as exc:  # a hostile frame must not end the bridge
            self.tel.ignored += 1
            if self.tel.ignored <= 5:
                self.log(f"ignored {frame.kind}: {type(exc).__name__}: {exc}")

    def _on_frame(self, frame: Frame, wall_s: float) -> None:
        msg, kind = frame.msg, frame.kind
        if kind == "HEARTBEAT":
            if frame.compid != AUTOPILOT_COMPONENT or msg.type == mavlink.MAV_TYPE_GCS:
                return
            if not self.seen_vehicle:
                self.log(f"vehicle system {self.target} is up (autopilot {msg.autopilot})")
            self.seen_vehicle = True
            armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            mode = px4_mode_name(msg.custom_mode) if self.autopilot == "px4" else ardupilot_mode_name(msg.custom_mode)
            if (armed, mode) != (self.armed, self.mode):
                self.log(f"vehicle {'armed' if armed else 'disarmed'}, mode {mode}")
            self.armed, self.mode = armed, mode
        elif kind == "COMMAND_ACK":
            self._ack(msg)
        elif kind in ("LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ODOMETRY"):
            self._telemetry(msg, kind, wall_s)

    def _ack(self, msg) -> None:
        p = self.pending
        if p is None or msg.command != p.command:
            return
        self.pending = None
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            self.log(f"{p.what} accepted")
            return
        name = mavlink.enums["MAV_RESULT"][msg.result].name if msg.result in mavlink.enums["MAV_RESULT"] else \
            str(msg.result)
        raise BridgeError(f"the vehicle refused {p.what}: {name}")

    def _telemetry(self, msg, kind: str, wall_s: float) -> None:
        t = self.tel
        if kind == "LOCAL_POSITION_NED":
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not _sane(values):
                t.ignored += 1
                return
            t.pos = (msg.time_boot_ms, frames.ned_to_enu(values[:3]), frames.ned_to_enu(values[3:]))
            t.positions += 1
        elif kind == "ATTITUDE_QUATERNION":
            q, rates = (msg.q1, msg.q2, msg.q3, msg.q4), (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if not _sane(q + rates) or abs(math.fsum(c * c for c in q) - 1.0) > 1e-3:
                t.ignored += 1
                return
            t.att = (msg.time_boot_ms, frames.quat_ned_frd_to_enu_flu(np.array(q)), frames.frd_to_flu(rates))
        else:  # ODOMETRY: pose in LOCAL_NED, velocity in BODY_FRD (PX4's choice) or LOCAL_NED
            q = tuple(msg.q)
            values = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            if msg.frame_id != mavlink.MAV_FRAME_LOCAL_NED or not _sane(q + values) \
                    or abs(math.fsum(c * c for c in q) - 1.0) > 1e-3:
                t.ignored += 1
                return
            q_enu = frames.quat_ned_frd_to_enu_flu(np.array(q))
            vel = np.array(values[3:6])
            if msg.child_frame_id == mavlink.MAV_FRAME_BODY_FRD:  # body FRD -> world ENU
                vel = quat_to_rotation(q_enu) @ frames.frd_to_flu(vel)
            else:
                vel = frames.ned_to_enu(vel)
            t_ms = msg.time_usec // 1000
            t.pos = (t_ms, frames.ned_to_enu(values[:3]), vel)
            t.att = (t_ms, q_enu, frames.frd_to_flu(values[6:9]))
            t.positions += 1
        t.at_wall = wall_s
        sample = t.state()
        if sample is not None and self.stamp == "vehicle":
            t_ms, state = sample
            tick = round(t_ms / 1000.0 / self.control_dt)
            if abs(t_ms - tick * self.control_dt * 1000.0) >= 0.5 or self.tick_ms.get(tick) == t_ms:
                return  # between ticks (telemetry only), or this instant has been published already
            self.tick_ms[tick] = t_ms
            self.tick_ms.pop(tick - 100, None)
            self._publish(tick, tick * self.control_dt, state)

    def on_reference(self, ref: Reference, wall_s: float) -> None:
        """--stamp ref: a tick of the mission's clock; its state is the freshest telemetry."""
        sample = self.tel.state()
        if sample is None or wall_s - self.tel.at_wall > TELEMETRY_FRESH_S:
            return
        self.tick_ms[ref.tick] = sample[0]
        self._publish(ref.tick, ref.t_s, sample[1])

    def _publish(self, tick: int, t_s: float, state: np.ndarray) -> None:
        state = state.copy()
        state[QUAT] /= np.linalg.norm(state[QUAT])
        if self.publish is not None:
            self.publish(DroneState(tick=tick, t_s=t_s, id=self.drone_id, state=tuple(state.tolist())))


def _sane(values) -> bool:
    return all(math.isfinite(v) and abs(v) <= wire.MAX_ABS for v in values)


_LOG = logging.getLogger("cooplift.bridge")


def wait_for_vehicle(bridge: Bridge, inbox: queue.SimpleQueue, timeout_s: float) -> None:
    """Heartbeat until the vehicle's own heartbeat arrives; BridgeError after timeout_s."""
    end = time.monotonic() + timeout_s
    while not bridge.seen_vehicle:
        now = time.monotonic()
        if now >= end:
            raise BridgeError(f"no HEARTBEAT from vehicle system {bridge.target} within {timeout_s:g} s "
                              "(is it running, and is the URL right?)")
        bridge.tick(now)
        try:
            kind, item = inbox.get(timeout=min(0.05, end - now))
        except queue.Empty:
            continue
        if kind == "mavlink":
            bridge.on_frame(item, time.monotonic())


def serve(opts, drone_id: str, url: str, sysid: int, *, autopilot: Autopilot = "px4", key: bytes | None = None,
          arm: bool = False, on_stale: OnStale = "none", stamp: Stamp = "vehicle", connect_timeout_s: float = 10.0,
          start_timeout_s: float = 30.0) -> int:
    """Bridge drone `drone_id` of the running mission to the autopilot at `url` until the simhost goes away."""
    from cooplift.zconfig import fetch_scenario, find_sim, open_session, watch_sim

    inbox: queue.SimpleQueue = queue.SimpleQueue()
    log = _LOG.info
    conn = open_link(url, sysid, ONBOARD_COMPONENT, key)
    reader = Reader(conn, sysid, inbox.put, peer_sysid=sysid, backlog=inbox.qsize).start()
    bridge = Bridge(conn, drone_id, target=sysid, autopilot=autopilot, arm=arm, on_stale=on_stale, stamp=stamp,
                    log=log)
    log(f"MAVLink {url} -> system {sysid} ({autopilot}{', signed' if key else ''}); waiting for its heartbeat")
    try:  # the vehicle first: an unreachable one is reported within connect_timeout_s, before any mission is sought
        wait_for_vehicle(bridge, inbox, connect_timeout_s)
    except BaseException:
        reader.stop()
        raise
    with open_session(opts) as z:
        run = find_sim(z, opts.run, start_timeout_s)
        keys = Keys(run)
        s = fetch_scenario(z, keys)
        gate = wire.Gate(_LOG.warning)
        pub = z.declare_publisher(keys.state(drone_id))
        bridge.fly(s.vehicles().get(drone_id, s.vehicle), s.sim.gravity, s.sim.control_dt,
                   publish=lambda m: pub.put(wire.encode(m)))
        keep = [watch_sim(z, run, lambda: inbox.put(("gone", None))),
                z.declare_subscriber(keys.cmd(drone_id), lambda smp: inbox.put(("cmd", smp.payload.to_bytes())))]
        if stamp == "ref":
            keep.append(z.declare_subscriber(keys.ref(drone_id), lambda smp: inbox.put(("ref",
                                                                                      smp.payload.to_bytes()))))
        token = None
        try:
            while True:
                now = time.monotonic()
                bridge.tick(now)
                # a vehicle the simhost does not own: the mission's clock may start once it is armed in offboard
                if stamp == "ref" and token is None and bridge.in_mode and bridge.armed:
                    token = z.liveliness().declare_token(keys.alive_vehicle(drone_id))
                    log("vehicle armed in offboard: ready")
                try:
                    kind, item = inbox.get(timeout=1.0 / STREAM_HZ / 2)
                except queue.Empty:
                    continue
                if kind == "gone":
                    break
                if kind == "mavlink":
                    bridge.on_frame(item, time.monotonic())
                elif kind == "cmd":
                    cmd = gate.accept(Command, keys.cmd(drone_id), item, drone_id=drone_id)
                    if cmd is not None:
                        bridge.on_command(cmd, time.monotonic())
                elif kind == "ref":
                    ref = gate.accept(Reference, keys.ref(drone_id), item, drone_id=drone_id)
                    if ref is not None:
                        bridge.on_reference(ref, time.monotonic())
        finally:
            reader.stop()
            ignored = reader.ignored + reader.bad + bridge.tel.ignored + refused_frames(conn)
            last_s = bridge.tel.pos[0] / 1e3 if bridge.tel.pos else 0.0
            log(f"took {bridge.tel.positions} position samples up to t = {last_s:g} s; "
                f"sent {bridge.sent_setpoints} setpoints; refused {bridge.refused_commands} commands and "
                f"{gate.rejected} messages; ignored {ignored} MAVLink frames; {bridge.stale_events} watchdog stops")
            del keep
    return 0


__all__ = ["Bridge", "BridgeError", "LinkError", "serve"]
