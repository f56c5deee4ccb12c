"""The emulated vehicle's process: an Autopilot on a MAVLink link, its physics from the simhost (drone/<id>/truth in,
drone/<id>/actuators out, one tick at a time) or, with --standalone, from a world of its own paced by the wall clock
(a vehicle to point a ground station at, like PX4's SITL).
"""

from __future__ import annotations

import logging
import queue
import time

import numpy as np

from cooplift import wire
from cooplift.bridge.link import AUTOPILOT_COMPONENT, Frame, Reader, mavlink, open_link, refused_frames
from cooplift.bridge.vehicle import Autopilot, Setpoint, decode_setpoint, telemetry
from cooplift.scenario import Scenario
from cooplift.sensors import SensorModel
from cooplift.wire import Command, DroneState, Keys

HEARTBEAT_S = 1.0


_LOG = logging.getLogger("cooplift.vehicle")


class VehicleNode:
    """Heartbeats, command acks, setpoints in, telemetry out: the MAVLink face of one Autopilot."""

    def __init__(self, autopilot: Autopilot, conn, sysid: int, drone_id: str, gravity: float) -> None:
        self.ap, self.conn, self.sysid, self.id, self.gravity = autopilot, conn, sysid, drone_id, gravity
        self.rejected = 0  # setpoints unfit to fly
        self.latest: Setpoint | None = None  # the newest setpoint, and the wall time it came
        self._beat_at = -np.inf
        self._shown = (None, None)  # (armed, mode) the last heartbeat showed
        self.peers: set[int] = set()  # system ids heard from

    def handle(self, frame: Frame, wall_s: float) -> None:
        """One frame from the link; one that breaks the handling is dropped, counted and logged, never fatal."""
        try:
            self._handle(frame, wall_s)
        except Exception as exc:  # a hostile frame must not end the vehicle
            self.rejected += 1
            if self.rejected <= 5:
                _LOG.info(self.id, f"refused {frame.kind}: {type(exc).__name__}: {exc}")

    def _handle(self, frame: Frame, wall_s: float) -> None:
        msg, kind = frame.msg, frame.kind
        if kind == "HEARTBEAT" and frame.sysid not in self.peers:  # a new peer: show ourselves at once
            self.peers.add(frame.sysid)
            self.beat(wall_s, force=True)
        elif kind == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            result = self.ap.command(msg.command, params, wall_s)
            self.conn.mav.command_ack_send(msg.command, result, 0, 0, frame.sysid, frame.compid)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                _LOG.info(self.id, f"command {msg.command} from system {frame.sysid}: result {result}")
            self.beat(wall_s)
        elif kind == "SET_ATTITUDE_TARGET":
            sp = decode_setpoint(msg, self.ap.vehicle, self.gravity)
            if sp is None:
                self.rejected += 1
                if self.rejected <= 5:
                    _LOG.info(self.id, f"refused SET_ATTITUDE_TARGET (q {list(msg.q)}, thrust {msg.thrust}, "
                                  f"mask {msg.type_mask})")
                return
            self.ap.take_setpoint(sp, wall_s)
            self.latest = sp

    def beat(self, wall_s: float, force: bool = False) -> None:
        """HEARTBEAT at 1 Hz, and at once when the armed state or the mode changed."""
        shown = (self.ap.armed, self.ap.mode)
        if not force and shown == self._shown and wall_s - self._beat_at < HEARTBEAT_S:
            return
        if shown != self._shown and self._shown != (None, None):
            _LOG.info(self.id, f"{'armed' if shown[0] else 'disarmed'}, {shown[1]}"
                          + (" (loss-of-offboard failsafe)" if self.ap.failsafe else ""))
        self._beat_at, self._shown = wall_s, shown
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.ap.armed else 0)
        status = mavlink.MAV_STATE_ACTIVE if self.ap.armed else mavlink.MAV_STATE_STANDBY
        self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                                     self.ap.custom_mode, status)
        landed = mavlink.MAV_LANDED_STATE_ON_GROUND if self.ap.landed else mavlink.MAV_LANDED_STATE_IN_AIR
        self.conn.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def telemetry(self, state: np.ndarray, t_s: float) -> int:
        t_ms = round(t_s * 1000)
        self.ap.state = np.asarray(state, dtype=float)
        telemetry(self.conn, state, t_ms)
        return t_ms


def _open(drone_id: str, url: str, sysid: int, key: bytes | None, inbox: queue.SimpleQueue):
    conn = open_link(url, sysid, AUTOPILOT_COMPONENT, key)
    reader = Reader(conn, sysid, inbox.put, backlog=inbox.qsize).start()
    _LOG.info(f"MAVLink system {sysid} on {url}{' (signed)' if key else ''}")
    return conn, reader


def _estimator(s: Scenario, drone_id: str):
    """(t_s, truth (13,)) -> what the autopilot's estimator gives: the truth on ideal sensors, else the drone's
    sensor model (its [sensors], from sim.seed) applied to it: what it flies on and reports."""
    spec = s.sensors_of(drone_id)
    if spec.ideal:
        return lambda t_s, x: x
    model = SensorModel(spec, drone_id, s.sim.seed)

    def estimate(t_s: float, x: np.ndarray) -> np.ndarray:
        model.advance(t_s, x)
        return model.last[1].copy()

    return estimate


def serve_simhost(opts, drone_id: str, url: str, sysid: int, key: bytes | None, setpoint_wait_s: float,
                  start_timeout_s: float = 30.0) -> int:
    """Fly the simhost's drone `drone_id`: its truth in, its rotor forces out, tick by tick. Exit code."""
    from cooplift.zconfig import fetch_scenario, find_sim, open_session, watch_sim

    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(opts) as z:
        run = find_sim(z, opts.run, start_timeout_s)
        keys = Keys(run)
        s = fetch_scenario(z, keys)
        model, _ = s.uncertainty.model_of(s.vehicles().get(drone_id, s.vehicle), s.sim.seed, drone_id)
        ap = Autopilot(model, s.sim.gravity, s.sim.control_dt)  # (it flies on its model of the vehicle)
        estimate = _estimator(s, drone_id)
        conn, reader = _open(drone_id, url, sysid, key, inbox)
        node = VehicleNode(ap, conn, sysid, drone_id, s.sim.gravity)
        gate = wire.Gate(_LOG.warning)
        keep = [watch_sim(z, run, lambda: inbox.put(("gone", None))),
                z.declare_subscriber(keys.truth(drone_id), lambda smp: inbox.put(("truth", smp.payload.to_bytes())))]
        pub = z.declare_publisher(keys.actuators(drone_id))
        token = None
        try:
            while True:
                node.beat(time.monotonic())
                try:
                    kind, item = inbox.get(timeout=0.1)
                except queue.Empty:
                    continue
                if kind == "gone":
                    break
                if kind == "mavlink":
                    node.handle(item, time.monotonic())
                    if token is None and ap.armed and ap.mode == "offboard":  # ready: the simhost may start
                        token = z.liveliness().declare_token(keys.alive_vehicle(drone_id))
                        _LOG.info("armed in offboard: ready")
                    continue
                truth = gate.accept(DroneState, keys.truth(drone_id), item, drone_id=drone_id)
                if truth is None:
                    continue
                state = estimate(truth.t_s, np.array(truth.state))
                t_ms = node.telemetry(state, truth.t_s)
                if abs(truth.t_s - truth.tick * s.sim.control_dt) > 1e-9:
                    continue  # between ticks: telemetry only, the rotor forces hold until the next tick
                sp = _answer(node, inbox, t_ms, setpoint_wait_s) if ap.armed and ap.mode == "offboard" else None
                forces = ap.actuate(state, truth.t_s, sp)
                node.beat(time.monotonic())  # a mode the failsafe changed shows at once
                pub.put(wire.encode(Command(tick=truth.tick, id=drone_id, rotor_forces_n=tuple(forces.tolist()),
                                            status=ap.mode, rejected=gate.rejected + node.rejected
                                            + reader.ignored + reader.bad + refused_frames(conn))))
        finally:
            reader.stop()
            del keep
    return 0


def _answer(node: VehicleNode, inbox: queue.SimpleQueue, t_ms: int, wait_s: float) -> Setpoint | None:
    """The setpoint that answers the telemetry of t_ms, waiting up to wait_s [wall s] while serving the link; None
    if it does not come (the autopilot then flies the last one until its loss timeout)."""
    end = time.monotonic() + wait_s
    node.latest = None
    while True:
        if node.latest is not None and node.latest.stamp_ms == t_ms:
            return node.latest
        left = end - time.monotonic()
        if left <= 0:
            return None
        try:
            kind, item = inbox.get(timeout=left)
        except queue.Empty:
            return None
        if kind == "mavlink":
            node.handle(item, time.monotonic())
        else:  # the next tick (or the end) came first: put it back for the main loop
            inbox.put((kind, item))
            return None


def serve_standalone(scenario: Scenario, drone_id: str, url: str, sysid: int, key: bytes | None,
                     loop_dt_s: float = 0.01, duration_s: float | None = None) -> int:
    """Fly one drone of the scenario in a world of its own (no box, no others), paced by the wall clock, with
    telemetry every loop_dt_s [s]. Runs until interrupted (or for duration_s)."""
    from cooplift.world import World

    s = scenario
    spec = next((d for d in s.drones if d.id == drone_id), None)
    if spec is None:
        raise ValueError(f"--id {drone_id!r} is not a drone of the scenario ({', '.join(d.id for d in s.drones)})")
    vehicle = spec.vehicle(s.vehicle)
    world = World(loop_dt_s, min(s.sim.physics_dt, loop_dt_s), s.sim.gravity)
    world.add_drone(drone_id, vehicle, spec.start)
    scratch = World(loop_dt_s, min(s.sim.physics_dt, loop_dt_s), s.sim.gravity)
    scratch.add_drone(drone_id, vehicle, spec.start)
    scratch.step(np.zeros((1, 4)))  # compile (or load) the physics now: the link opens on a vehicle ready to fly
    ap = Autopilot(vehicle, s.sim.gravity, s.sim.control_dt, loop_dt_s)  # a setpoint plans one control tick ahead
    estimate = _estimator(s, drone_id)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    conn, reader = _open(drone_id, url, sysid, key, inbox)
    node = VehicleNode(ap, conn, sysid, drone_id, s.sim.gravity)
    t0 = time.monotonic()
    try:
        while duration_s is None or world.t_s < duration_s:
            node.beat(time.monotonic())
            node.latest = None
            due = t0 + world.t_s + loop_dt_s
            late = time.monotonic() - due
            if late > loop_dt_s:  # starved by a loaded machine: go on from now, as a real-time loop does; replayed
                t0, due = t0 + late, due + late  # in a burst, the missed loops aged the last setpoint by simulated
                # seconds that took wall milliseconds, and tripped the loss-of-offboard failsafe with setpoints coming
            while True:  # what has come, always (a loop running late must not starve the link), then wait
                try:
                    kind, item = inbox.get(timeout=max(due - time.monotonic(), 0.0))
                except queue.Empty:
                    break
                node.handle(item, time.monotonic())
            state = estimate(world.t_s, world.state(drone_id))
            node.telemetry(state, world.t_s)
            forces = ap.actuate(state, world.t_s, node.latest)
            node.beat(time.monotonic())
            world.step(forces[None, :])
    finally:
        reader.stop()
    return 0

