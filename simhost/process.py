"""The simhost process: the clock, the world and the join desk, on Zenoh. Transport only: the work is SimHost's.

Every Zenoh callback only puts what arrived into one inbox; the main thread takes it out at the point of the tick
where it belongs (joins and leaves between ticks, commands and the plan within one), so the order of a tick is the
same as in the local runner and a lockstep run flies the same numbers.
"""

from __future__ import annotations

import copy
import logging
import math
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import numpy as np

from cooplift import wire
from cooplift.report import Outcome, Report
from cooplift.scenario import Scenario
from cooplift.simhost.barrier import Barrier, Verdict
from cooplift.simhost.host import SimHost
from cooplift.simhost.pacer import Pacer
from cooplift.wire import Clock, Command, JoinReply, JoinRequest, Keys, Plan, Progress
from cooplift.zconfig import LEASE_MS, ZenohOptions, _first_line, open_session

PROGRESS_EVERY_S = 0.25
TOKEN_WAIT_S = 2.0  # a join waits this long for its agent's liveliness token to be seen
TELEMETRY_HZ = 50.0  # --via-mavlink: the vehicles' telemetry rate, at least (PX4 streams its estimate at 30-50 Hz)
VEHICLE_WAIT_S = 30.0  # --via-mavlink: a join waits this long for its vehicle to be armed in offboard
LEASE_S = LEASE_MS / 1e3
STALL_S = LEASE_S / 2  # the simhost's loop late by this much was itself stopped (logged; realtime resumes from it)
VIEWS_FINISH_S = 10.0  # at its end the simhost waits this long at most for each viewer to have read the run
STALL_BLAME_S = 3 * LEASE_S  # a peer lost this soon after a stall past the lease was lost to that stall


class Signalled(KeyboardInterrupt):
    """A signal the process had noted, raised again in the run loop (SimProcess._heed_signal)."""

    def __init__(self, signal_name: str) -> None:
        self.signal_name = signal_name
        super().__init__(signal_name)


@dataclass(frozen=True)
class SimOptions:
    zenoh: ZenohOptions
    clock: Clock = "lockstep"
    speed: float | None = None  # simulated seconds per wall second: realtime paces at it (None: 1), lockstep goes
    # no faster (None: as fast as the commands come)
    deadline_s: float = 2.0  # lockstep: a tick waits this long for the plan and every command, then steps anyway
    start_timeout_s: float = 120.0  # the planner and the initial team must be up within this
    join_timeout_s: float = 60.0  # lockstep: a scheduled joiner must ask within this
    trace: bool = False
    external: tuple[str, ...] = ()  # drones the simhost does not fly: real aircraft whose states their bridges
    # publish on drone/<id>/state (realtime only, no payload); the simhost only mirrors them in its world
    via_mavlink: bool = False  # every drone is flown through a MAVLink bridge and an emulated vehicle: its truth goes
    # to drone/<id>/truth, its rotor forces come from drone/<id>/actuators, and the clock waits for its vehicle


_LOG = logging.getLogger("cooplift.sim")


class SimProcess:
    def __init__(self, scenario: Scenario, opts: SimOptions, failsafe_factory: Callable | None = None,
                 signalled: Callable[[], str | None] | None = None) -> None:
        """signalled: the name of the signal that is ending the process, if one came (see _heed_signal)."""
        self.s, self.opts = scenario, opts
        self.signalled = signalled
        self.keys = Keys(opts.zenoh.run)
        self.host = SimHost(scenario, opts.zenoh.run, failsafe_factory, trace=opts.trace)
        self.host.clock = opts.clock
        self.host.defer_record = True  # recorded while the planner and the agents work on the next tick
        # in lockstep each drone's state goes out with its reference, once the plan is in: one message a tick wakes
        # its agent, not two (1.07-1.57x the real-time factor, docs/runtime.md); on the realtime clock a state must
        # not wait for the planner, and a drone flown through MAVLink gets its state from its bridge
        self.host.ref_in_state = opts.clock == "lockstep" and not opts.via_mavlink
        self._states_held: list = []  # (publisher, DroneState) of this tick, until the plan's references come
        self._states_out: float | None = None  # the wall time this tick's states went out (None: not yet)
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.gate = wire.Gate(_LOG.warning)
        self.joins: list[tuple[object, JoinRequest, float]] = []  # (query, request, since) for the next boundary
        self.live_tokens: set[tuple[str, str]] = set()  # (drone id, token) of every agent token seen alive
        self.barrier = Barrier()  # the lockstep tick's book-keeping (simhost/barrier.py)
        speed = opts.speed or 1.0
        self.pacer = Pacer(opts.clock == "realtime", scenario.sim.control_dt / speed, opts.deadline_s,
                           min_tick_s=scenario.sim.control_dt / opts.speed if opts.speed else 0.0, stall_s=STALL_S)
        self.planner_rejected = 0
        self.restarting = False  # the tick is starting again (no plan came): no boundary work in between
        self.leaves: list[str] = []
        self.tokens: dict[str, str] = {}  # drone id -> the liveliness token of its agent
        self.dead_tokens: set[str] = set()
        self.views: set[str] = set()  # the tokens of the viewers (recorders) attached: the end waits for them
        self.planner_alive = False
        self.vehicles_ready: set[str] = set()  # --via-mavlink: drones whose emulated vehicle is armed in offboard
        self.external_states: dict[str, np.ndarray] = {}  # the latest measured state of each external drone
        self.autopilot_left: dict[str, str] = {}  # drones whose vehicle left offboard, and its flight mode
        self.planner_lost = False
        self.agent_rejected: dict[str, int] = {}
        self.timing: dict[str, list[float]] = {"tick_ms": [], "physics_ms": [], "slowest_agent_ms": [],
                                                "messaging_ms": []}
        self.late_commands = 0
        self._progress_at = 0.0
        self.wall_s = 0.0
        self._awake = 0.0  # the wall time the inbox was last left (a gap since then is the simhost's own stall)
        self.stall: tuple[float, float, float] | None = None  # the longest stall: (t_s, length s, wall time it ended)

    # --- Zenoh side: callbacks only enqueue -------------------------------------------------------------------
    def _declare(self, z) -> list:
        k, put = self.keys, self.inbox.put
        scenario_bytes = wire.encode(self.s)

        def on_scenario(query) -> None:
            query.reply(k.scenario, scenario_bytes)

        self.pub_world = z.declare_publisher(k.world)
        self.pub_progress = z.declare_publisher(k.progress)
        self.pub_state: dict[str, object] = {}
        self.z = z
        keep = [
            z.declare_queryable(k.join, lambda q: put(("join", q))),
            z.declare_queryable(k.scenario, on_scenario),
            z.declare_subscriber(k.all_cmds, lambda s: put(("cmd", str(s.key_expr),
                                                                           s.payload.to_bytes()))),
            z.declare_subscriber(k.plan, lambda s: put(("plan", s.payload.to_bytes()))),
            *[z.declare_subscriber(k.state(i), lambda s: put(("ext", str(s.key_expr), s.payload.to_bytes())))
              for i in self.opts.external],
            *([z.declare_subscriber(k.all_actuators, lambda s: put(("act", str(s.key_expr), s.payload.to_bytes())))]
              if self.opts.via_mavlink else []),
            z.liveliness().declare_subscriber(k.alive_all, lambda s: put(
                ("alive", str(s.key_expr), s.kind == _put_kind())), history=True),
        ]
        # the token last: it tells every role the simhost is ready, and a join asked before the join queryable
        # existed went nowhere (its agent waited out its 30 s timeout)
        return [*keep, z.liveliness().declare_token(k.alive_sim)]

    def _publish(self) -> wire.Snapshot:
        snap = self.host.snapshot()
        self.pub_world.put(wire.encode(snap))
        states = [m for m in self.host.states() if m.id not in self.opts.external]  # theirs come from bridges
        if self.opts.via_mavlink:  # each vehicle's truth, failsafe or not: its autopilot flies it either way
            states = [wire.DroneState(tick=snap.tick, t_s=snap.t_s, id=i, state=x)
                      for i, x in zip(snap.ids, snap.states, strict=True) if i in self.vehicles_ready]
        key = self.keys.truth if self.opts.via_mavlink else self.keys.state
        out = []
        for msg in states:
            pub = self.pub_state.get(msg.id)
            if pub is None:
                pub = self.pub_state[msg.id] = self.z.declare_publisher(key(msg.id))
            out.append((pub, msg))
        if self.host.ref_in_state:
            self._states_held, self._states_out = out, None  # (sent by _plan)
        else:
            for pub, msg in out:
                pub.put(wire.encode(msg))
            self._states_out = time.perf_counter()
        return snap

    def _send_states(self, plan: Plan) -> None:
        """This tick's states, each with its drone's reference from the plan (once a tick: a plan sent again for
        it changes nothing)."""
        held, self._states_held = self._states_held, []
        refs = {r.id: r for r in plan.refs}
        for pub, msg in held:
            pub.put(wire.encode(msgspec.structs.replace(msg, ref=refs.get(msg.id))))
        self._states_out = time.perf_counter()

    @property
    def telemetry_chunks(self) -> int:
        """--via-mavlink: truth is published this many times a tick, so that telemetry runs at >= TELEMETRY_HZ
        (the smallest divisor of the tick's physics substeps that is enough)."""
        substeps = self.host.world.substeps
        need = math.ceil(self.s.sim.control_dt * TELEMETRY_HZ - 1e-9)
        return next(c for c in range(max(need, 1), substeps + 1) if substeps % c == 0)

    def _publish_truth(self, t_s: float) -> None:
        """The vehicles' truth between ticks (for their telemetry only: an agent never sees it)."""
        w = self.host.world
        for i, x in zip(w.ids, w.states.tolist(), strict=True):
            if i in self.vehicles_ready and i in self.pub_state:
                self.pub_state[i].put(wire.encode(wire.DroneState(tick=w.tick, t_s=t_s, id=i, state=tuple(x))))

    def _progress(self, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._progress_at < PROGRESS_EVERY_S:
            return
        self._progress_at = now
        h = self.host
        ended = h.outcome is not None
        awaiting = tuple(h.due_joins())  # the launcher starts a scheduled joiner when it is named here
        self.pub_progress.put(wire.encode(Progress(
            tick=h.world.tick, t_s=h.t_s, phase=h.phase, waypoint=h.waypoint, waypoints_total=h.rec.waypoints_total,
            drones=len(h.team), awaiting=awaiting, ended=ended, failure=h.outcome.failure if ended else None)))

    # --- the inbox ----------------------------------------------------------------------------------------------
    def _take(self, timeout: float) -> str | None:
        """Handle one inbox item (waiting up to timeout s); returns its kind. Commands and the plan count for a tick
        only while the barrier waits for it."""
        self._heed_signal()
        start = time.perf_counter()
        self._stalled(start - self._awake if self._awake else 0.0)
        try:
            item = self.inbox.get(timeout=max(timeout, 0.0))
        except queue.Empty:
            item = None
        self._awake = time.perf_counter()
        self._stalled(self._awake - start - max(timeout, 0.0))  # (an item too can come only once it resumed)
        if item is None:
            return None
        kind = item[0]
        if kind == "join":
            self._join_request(item[1])
        elif kind == "alive":
            self._liveliness(item[1], item[2])
        elif kind == "cmd":
            self._command(item[1], item[2])
        elif kind == "plan":
            self._plan(item[1])
        elif kind == "act":
            self._actuators(item[1], item[2])
        elif kind == "ext":
            msg = self.gate.accept(wire.DroneState, item[1], item[2], drone_id=Keys.drone_of(item[1]))
            if msg is not None:
                self.external_states[msg.id] = np.array(msg.state)
        return kind

    def _heed_signal(self) -> None:
        """End the run on a signal that came, even if its KeyboardInterrupt was lost: raised where Python runs a
        signal handler inside code that swallows exceptions (a finalizer, a callback), the run flew on, ignored the
        launcher's later SIGTERM as "already ending", and failed on the planner that SIGTERM stopped ("the planner
        vanished at t = 29.9 s", once in ten full suites here; a 'failed' report on CI). Every wait of the run loop
        passes here."""
        name = self.signalled() if self.signalled is not None else None
        if name is not None and self.host.outcome is None:
            raise Signalled(name)

    def _stalled(self, late_s: float) -> None:
        """Note a stall of the simhost itself (SIGSTOP, a suspended machine, a starved CPU): this much longer than
        its loop could take. Past the lease its peers' sessions expire, and a run that then ends must say why."""
        if late_s < STALL_S:
            return
        _LOG.info(f"stalled for {late_s:.1f} s at t = {self.host.t_s:.1f} s (stopped or starved of CPU)")
        if self.stall is None or late_s >= self.stall[1]:
            self.stall = (self.host.t_s, late_s, time.perf_counter())

    def _lost(self, who: str) -> str:
        """Why the run ends with `who` gone: the simhost's own stall past the lease, if one came just before."""
        if self._stall_blamed():
            return (f"the simhost itself stalled for {self.stall[1]:.1f} s at t = {self.stall[0]:.1f} s (stopped or "
                    f"starved of CPU), past the {LEASE_S:g} s lease: {who}'s session expired")
        return f"{who} vanished at t = {self.host.t_s:.1f} s"

    def _stall_blamed(self) -> bool:
        """A stall past the lease ended just now: what is lost now was lost to it."""
        return self.stall is not None and self.stall[1] >= LEASE_S and \
            time.perf_counter() - self.stall[2] < STALL_BLAME_S

    def _join_request(self, query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        req = self.gate.accept(JoinRequest, self.keys.join, payload)
        if req is None:
            self._reply(query, JoinReply(ok=False, reason="malformed join request", run=self.keys.run))
        else:
            self.joins.append((query, req, time.perf_counter()))

    def _reply(self, query, reply: JoinReply) -> None:
        try:
            query.reply(self.keys.join, wire.encode(reply))
        except Exception as exc:  # zenoh.ZError: its asker gave up or the query is gone; nothing to tell
            _LOG.info(f"{reply.id or 'a drone'}: the join reply could not be sent ({_first_line(exc)})")
        finally:
            query.drop()

    def _liveliness(self, key: str, alive: bool) -> None:
        role, drone_id, token = self.keys.liveliness_of(key)
        if role == "planner":
            self.planner_alive = alive
            self.planner_lost |= not alive
        elif role == "vehicle":
            (self.vehicles_ready.add if alive else self.vehicles_ready.discard)(drone_id)
            if not alive and drone_id in self.host.joined and drone_id not in self.leaves:
                self.autopilot_left[drone_id] = "its vehicle vanished"
                self.leaves.append(drone_id)
        elif role == "view":
            (self.views.add if alive else self.views.discard)(token)
        elif role == "agent":
            if alive:
                self.live_tokens.add((drone_id, token))
                return
            self.live_tokens.discard((drone_id, token))
            self.dead_tokens.add(token)
            if self.tokens.get(drone_id) == token and drone_id not in self.leaves:
                self.leaves.append(drone_id)

    def _command(self, key: str, payload: bytes) -> None:
        drone_id = Keys.drone_of(key)
        cmd = self.gate.accept(Command, key, payload, drone_id=drone_id)
        if cmd is None:
            return
        h = self.host
        if drone_id in h.joined:  # a stranger's count is not ours to report
            self.agent_rejected[drone_id] = cmd.rejected
        verdict, why = self.barrier.command(drone_id, cmd, h.world.tick, h.joined)
        if verdict == Verdict.REJECT:
            self.gate.reject(key, why)
            return
        h.heard(drone_id, cmd.tick)
        if verdict == Verdict.LATE:
            self.late_commands += 1  # missed its tick: never replayed for it, but the newest word of its agent is
            h.hold_late(drone_id, cmd)  # what the drone flies until the next one comes (as an autopilot flies the
            # last setpoint it got)

    def _actuators(self, key: str, payload: bytes) -> None:
        """An emulated vehicle's rotor forces for this tick; a vehicle that left offboard flies its own failsafe,
        and its drone leaves the team (the hook opens) as when its agent is lost."""
        drone_id = Keys.drone_of(key)
        act = self.gate.accept(Command, key, payload, drone_id=drone_id)
        if act is None:
            return
        verdict, why = self.barrier.actuators(drone_id, act, self.host.world.ids)
        if verdict == Verdict.LATE:
            self.late_commands += 1
        elif verdict == Verdict.REJECT:
            self.gate.reject(key, why)
        elif act.status != "offboard" and drone_id in self.host.joined and drone_id not in self.leaves:
            self.autopilot_left[drone_id] = f"its autopilot left offboard for {act.status or 'another mode'}"
            self.leaves.append(drone_id)

    def _plan(self, payload: bytes) -> None:
        plan = self.gate.accept(Plan, self.keys.plan, payload, ids=set(self.host.world.ids))
        if plan is None:
            return
        verdict, why = self.barrier.take_plan(plan, self.host.world.tick)
        if verdict == Verdict.REJECT:
            self.gate.reject(self.keys.plan, why)
        elif verdict != Verdict.STALE:
            self.planner_rejected = plan.rejected
        if verdict == Verdict.NOW and self._states_held:
            self._send_states(plan)

    # --- between ticks ----------------------------------------------------------------------------------------
    def _boundary(self) -> None:
        """Apply what waited for the tick boundary: leaves, then joins."""
        h = self.host
        for drone_id in self.leaves:
            if drone_id in h.joined:
                why = self.autopilot_left.pop(drone_id, "agent lost")
                _LOG.info(f"{drone_id}: {why} at t = {h.t_s:.1f} s; rope released, failsafe holds and lands it")
                h.leave(drone_id, why)
        self.leaves = []
        for item in list(self.joins):  # each leaves the list before its reply: a signal between two keeps it right
            query, req, since = item
            if not req.token:  # without one its leaving could not be seen
                reply = JoinReply(ok=False, reason="a join needs the agent's liveliness token", run=h.run)
            elif req.token in self.dead_tokens:
                reply = JoinReply(ok=False, reason="the agent's liveliness token is already gone", run=h.run)
            elif self.opts.via_mavlink and req.id not in self.vehicles_ready:
                if time.perf_counter() - since < VEHICLE_WAIT_S:
                    continue  # its bridge arms its vehicle in offboard first
                reply = JoinReply(ok=False, reason=f"its MAVLink vehicle was not armed in offboard within "
                                                   f"{VEHICLE_WAIT_S:g} s", run=h.run)
            elif (req.id, req.token) not in self.live_tokens:
                if time.perf_counter() - since < TOKEN_WAIT_S:
                    continue  # its token may still be on its way
                reply = JoinReply(ok=False, reason="the agent's liveliness token was never seen", run=h.run)
            else:
                reply = h.admit(req)
            self.joins.remove(item)
            if reply.ok:
                self.tokens[req.id] = req.token
                _LOG.info(f"{req.id}: joined at t = {h.t_s:.1f} s (pid {req.pid})")
            else:
                _LOG.info(f"{req.id}: join refused: {reply.reason}")
            self._reply(query, reply)
        h.rejected_messages = min(self.gate.rejected + sum(self.agent_rejected.values()) + self.planner_rejected,
                                  2**31)

    def _wait(self, done: Callable[[], bool], timeout_s: float) -> bool:
        """Handle the inbox (boundary work included) until done() or timeout; False on timeout."""
        end = time.perf_counter() + timeout_s
        while not done():
            self._boundary()
            if done():
                break
            self._progress(force=True)
            left = end - time.perf_counter()
            if left <= 0:
                return False
            self._take(min(left, PROGRESS_EVERY_S))
        self._boundary()
        return True

    # --- the run ----------------------------------------------------------------------------------------------
    def _warm_physics(self) -> None:
        """Compile (or load from numba's cache) the physics before the clock starts, on a copy of the world: the first
        step would otherwise stall the first ticks of a realtime run by seconds on a fresh or loaded machine (a
        bridge's watchdog then stops the setpoints, and the vehicle fails safe)."""
        scratch = copy.deepcopy(self.host.world)
        if not scratch.ids:  # the team joins later: one of the scenario's drones flies (the kernel's types are the
            # same); without one the kernel loaded on the first tick, holding the GIL that Zenoh's callbacks wait on:
            # under load past the 1 s lease, and every agent lost the simhost as the team started
            first = self.s.drones[0] if self.s.drones else None
            vehicle = first.vehicle(self.s.vehicle) if first else self.s.vehicle
            scratch.add_drone("warm-up", vehicle, first.start if first else (0.0, 0.0, 0.0), hooked=False)
        scratch.step(np.zeros((len(scratch.ids), 4)))

    def run(self) -> Report:
        h, opts = self.host, self.opts
        with open_session(opts.zenoh, router=True) as z:
            _declarations = self._declare(z)  # noqa: F841 (kept alive for the session's life)
            from cooplift.zconfig import config_dict

            where = ", ".join(config_dict(opts.zenoh, router=True)["listen"]["endpoints"])
            _LOG.info(f"run {self.keys.run!r} listening on {where}"
                 + (f" (mutual TLS and access rules, {opts.zenoh.secure})" if opts.zenoh.secure else ""))
            t0 = None  # the flight's start (the wall time of a run that never flew is 0)
            try:
                if self._start():
                    t0 = self.pacer.t0 = time.perf_counter()
                    while h.outcome is None:
                        self._tick()
            except KeyboardInterrupt as exc:  # in start-up too: the report says so (t = 0), the code is 128 + N
                h.interrupt(getattr(exc, "signal_name", "SIGINT"))
            except Exception as exc:  # a bug: end the run with what was measured, not with a traceback
                _LOG.error(f"internal error: {type(exc).__name__}: {exc}")
                h.internal_error(f"in the simhost: {type(exc).__name__}: {exc}")
            self.wall_s = 0.0 if t0 is None else time.perf_counter() - t0
            report = self._end()
            self._let_views_finish()
            return report

    def _let_views_finish(self) -> None:
        """Before the session closes (which drops what its links have not sent): until every viewer, holding the
        run's last snapshot, has gone, or VIEWS_FINISH_S. Closing at once, the demo's recorder lagging on a loaded
        machine lost its last snapshot (1262 rows of 1263); one frozen past the lease is gone anyway."""
        end = time.perf_counter() + VIEWS_FINISH_S
        try:
            while self.views and (left := end - time.perf_counter()) > 0:
                self._take(left)
        except KeyboardInterrupt:  # a signal now ends the wait, not the report (it is noted, not obeyed)
            return
        if self.views:
            _LOG.warning(f"{len(self.views)} viewer(s) had not read the run's end within {VIEWS_FINISH_S:g} s: "
                         "their recordings may lack its last ticks")

    def _start(self) -> bool:
        """Warm the physics and wait for the planner and the initial team; False if the run ended meanwhile."""
        h, opts = self.host, self.opts
        # the router is up and the team is starting: compile meanwhile (before the session opened, a fresh install's
        # compile outlasted the launcher's connect timeout; after the team was up, it stalled the first realtime
        # ticks); join requests wait in the inbox
        try:
            self._warm_physics()
        except Exception as exc:  # a bug: the run ends at its start, with its report
            _LOG.error(f"internal error: {type(exc).__name__}: {exc}")
            h.internal_error(f"in the simhost's physics: {type(exc).__name__}: {exc}")
            return False
        initial = set(h.initial)
        vehicles = initial if opts.via_mavlink else set(opts.external)
        if not self._wait(lambda: self.planner_alive and initial <= h.joined and vehicles <= self.vehicles_ready,
                          opts.start_timeout_s):
            missing = sorted(initial - h.joined) + ([] if self.planner_alive else ["planner"]) + \
                [f"the vehicle of {i}" for i in sorted(vehicles - self.vehicles_ready)]
            h.end(Outcome.failed(f"not started: {', '.join(missing)} did not come up within "
                                 f"{opts.start_timeout_s:g} s"))
            return False
        return True

    def _tick(self) -> None:
        """One tick: publish the snapshot, gather what the barrier waits for (to the pacer's deadline), fly it."""
        h, b = self.host, self.barrier
        if not self._before_tick():
            return
        tick_start = time.perf_counter()
        self._mirror_external()
        snap = self._publish()
        b.open(snap.tick, h.team, h.joined, set(h.world.ids) & self.vehicles_ready if self.opts.via_mavlink else ())
        h.record()  # the last tick, now that this one is out
        self._gather(self.pacer.deadline(snap.tick, tick_start, planned=h.last_plan is not None))
        if self._planner_gone():
            return
        plan, missed = b.close(h.last_plan, snap.t_s)
        h.deadline_misses += missed  # the planner missed the deadline: its last references held, no events
        if plan is None:
            self.restarting = True  # nothing to hold yet: this tick starts again, unchanged
            return
        if h.plan(plan):
            return
        t_phys = time.perf_counter()
        self._fly()
        self._timing(tick_start, t_phys, time.perf_counter(), b.cmds)
        self._progress()
        self._serve_until(self.pacer.next_start(snap.tick, tick_start, time.perf_counter()))

    def _before_tick(self) -> bool:
        """The boundary work and the scheduled joins due now (lockstep); False if the run ended."""
        h, opts = self.host, self.opts
        if not self.restarting:
            self._boundary()
        due = tuple(h.due_joins()) if not (opts.clock == "realtime" or self.restarting) else ()
        self.restarting = False
        if due and not self._wait(lambda: not h.due_joins(), opts.join_timeout_s):
            h.end(Outcome.failed(f"scheduled joiner {', '.join(h.due_joins())} did not ask to join within "
                                 f"{opts.join_timeout_s:g} s"))
            return False
        return not self._planner_gone()

    def _mirror_external(self) -> None:
        h = self.host
        for drone_id, x in self.external_states.items():  # a real aircraft is where it says it is
            if drone_id in h.team:
                h.world.set_state(drone_id, x)
                h.refresh()

    def _planner_gone(self) -> bool:
        if self.planner_lost:
            self.host.end(Outcome.failed(self._lost("the planner")))
        return self.planner_lost

    def _gather(self, deadline: float) -> None:
        """Hand the inbox to the barrier until it is complete or the deadline passes."""
        b = self.barrier
        while not b.complete and not self.planner_lost and \
                (left := self.pacer.answers_due(deadline, self._states_out) - time.perf_counter()) > 0:
            self._take(left)
            b.forget(self.leaves, self.vehicles_ready)  # an agent that vanished is not waited for

    def _fly(self) -> None:
        """Step the physics on the commands (and, through MAVLink, the actuators) the barrier gathered."""
        h, b = self.host, self.barrier
        if self.opts.via_mavlink:
            h.deadline_misses += len(b.need_acts - b.acts.keys())
            h.step(b.cmds, b.acts, chunks=self.telemetry_chunks, on_chunk=self._publish_truth)
        else:
            h.step(b.cmds)

    def _serve_until(self, wall_s: float) -> None:
        """Until the next tick may start, only serve the inbox."""
        while self.host.outcome is None and (left := wall_s - time.perf_counter()) > 0:
            self._take(left)

    def _timing(self, start: float, phys: float, end: float, cmds: dict) -> None:
        slowest = max((c.step_ms for c in cmds.values()), default=0.0)
        t = self.timing
        t["tick_ms"].append((end - start) * 1e3)
        t["physics_ms"].append((end - phys) * 1e3)
        t["slowest_agent_ms"].append(slowest)
        t["messaging_ms"].append(max((phys - start) * 1e3 - slowest, 0.0))

    def _end(self) -> Report:
        h = self.host
        if self._stall_blamed():  # the sessions it cost expire one by one: their leaves are recorded too (each
            # leave builds its drone's failsafe controller: under load 0.5 s, so the lease alone was too short a wait)
            self._wait(lambda: h.joined <= set(self.leaves), STALL_BLAME_S)
        self._boundary()
        for query, _, _ in self.joins:
            self._reply(query, JoinReply(ok=False, reason="the mission has ended", run=h.run))
        report = msgspec.structs.replace(
            h.report(self.wall_s, mode="distributed", clock=self.opts.clock), late_commands=self.late_commands,
            external=list(self.opts.external) if self.opts.external else msgspec.UNSET,
            timing={k: _p50(v) for k, v in self.timing.items()})
        self._progress(force=True)
        return report


def _p50(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _put_kind():
    import zenoh

    return zenoh.SampleKind.PUT

