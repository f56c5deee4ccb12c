"""The simulation host's step (pure: no clock, no transport): the world, join admission, hooks, the failsafe of a
drone whose agent vanished, the failure checks and the recorder, all driven by wire messages.

One tick k, in this order (the local runner and the simhost process both follow it):
    admit(JoinRequest) / leave(id)   between ticks; the change shows in the next snapshot's events
    snapshot() -> Snapshot k         and states() -> each drone's DroneState k
    plan(Plan k)                     the planner's events recorded, its hooks carried out; done ends the run
    step({id: Command k})            the world advances; a drone without a command holds its last one
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from cooplift.geometry import team_problem_of
from cooplift.recorder import Recorder, Trace, tilts_deg
from cooplift.report import Outcome, Report, Status
from cooplift.scenario import START_GAP_M, Scenario, Wind
from cooplift.sensors import SensorModel
from cooplift.simhost.failsafe import Failsafe
from cooplift.state import BOX_DIM, DRONE_DIM, POS, QUAT, RATE, VEL
from cooplift.wire import (
    Clock,
    Command,
    DroneState,
    Event,
    EventKind,
    JoinReply,
    JoinRequest,
    Mode,
    Phase,
    Plan,
    Snapshot,
)
from cooplift.world import World

_LOG = logging.getLogger("cooplift.sim")

LOST_TILT_DEG = 60.0  # a drone tilted past this has lost control: the mission fails
MAX_FALLBACKS = 20  # this many solver failures in a row and a drone's controller has failed: the mission fails
DIVERGED = (1e4, 1e3, 1e4)  # |position| [m], |velocity| [m/s], |body rate| [rad/s] beyond which the state diverged
_STATE_BOUND = np.full(DRONE_DIM, np.finfo(float).max)  # |x| of a drone's state within these: not diverged
_STATE_BOUND[POS], _STATE_BOUND[VEL], _STATE_BOUND[RATE] = DIVERGED  # (a quaternion only finite)
_UPRIGHT_COS = 0.51  # cos(tilt) = cos(roll) cos(pitch) above this: both within 59.3 deg, none past LOST_TILT_DEG
ENDED_PHASES = (Phase.SETDOWN, Phase.LANDING, Phase.DONE)


class Gusts:
    """The wind of a run, tick by tick: its mean plus first-order filtered Gaussian noise (a Gauss-Markov process
    with correlation time gust_time_s; vertical gusts at half the horizontal spread), seeded: every run of a
    scenario meets the same wind, local and distributed alike."""

    def __init__(self, wind: Wind, dt: float, seed: int) -> None:
        self.mean = np.asarray(wind.velocity, dtype=float)
        self.a = float(np.exp(-dt / wind.gust_time_s))
        self.std = wind.gust_std * np.array([1.0, 1.0, 0.5])
        self.rng = np.random.default_rng([seed, 0x57494E44])  # its own stream: "WIND"
        self.gust = self.std * self.rng.standard_normal(3)  # stationary from the start
        self.last = self.mean.copy()

    def next(self) -> np.ndarray:
        """The wind over the coming tick [m/s; world ENU]."""
        self.last = self.mean + self.gust
        self.gust = self.a * self.gust + np.sqrt(1.0 - self.a**2) * self.std * self.rng.standard_normal(3)
        return self.last


class SimHost:
    """The world of one run and everything that changes it between and at ticks.

    failsafe_factory(vehicle, gravity, control_dt, controller_config) builds the position controller of a drone's
    simulated autopilot, used when its agent is lost; without one such a drone's rotors stop."""

    def __init__(self, scenario: Scenario, run: str = "local", failsafe_factory: Callable | None = None,
                 trace: bool = False) -> None:
        self.s, self.run = scenario, run
        self.clock = "lockstep"  # told to joining agents (the simhost process sets its own)
        self.ref_in_state = False  # told to joining agents too: their states carry their references (SimProcess)
        self._spans: tuple[tuple, np.ndarray] = ((), np.zeros(0))  # (world ids, their rotor spans [m])
        self.world = World.from_scenario(scenario)
        self.rec = Recorder(scenario)
        self.trace = Trace() if trace else None
        self.make_failsafe = failsafe_factory
        self.initial = {d.id: d for d in scenario.drones}
        self.joined: set[str] = set()  # drones an agent has claimed
        self.pids: dict[str, int] = {}
        self.failsafes: dict[str, Failsafe] = {}
        self.scheduled = list(scenario.events)  # joins the scenario asks for, in time order
        self.n_ticks = round(scenario.sim.duration / scenario.sim.control_dt)
        self.deadline_misses = 0
        self.rejected_messages = 0  # the count from every process, kept current by the runner
        self.phase, self.waypoint = Phase.GATHER, 0
        self.outcome: Outcome | None = None  # how the run ended, once it has
        self._events: list[Event] = []  # join and leave of this tick
        self._snap: Snapshot | None = None  # this tick's, built on demand
        self._rope: dict[str, tuple] = {}  # each drone's rope force, mean over the last tick [N; world ENU]
        self._drag: dict[str, tuple] = {}  # the wind's drag on each drone, mean over the last tick [N; world ENU]
        self.wind = Gusts(scenario.wind, scenario.sim.control_dt, scenario.sim.seed) if scenario.wind else None
        self._plan: Plan | None = None
        self._held: dict[str, tuple] = {}  # each drone's last command: its plan's rotor forces, n rows of 4 [N],
        self._held_tick: dict[str, int] = {}  # row 0 for the tick it is for (this), the rest for the ticks after
        self._heard: dict[str, tuple[int, int]] = {}  # (tick it is for, first tick that could fly it) of the newest
                                                       # command from each drone's agent (see heard)
        self._fallbacks: dict[str, int] = {}  # solver failures in a row, per drone
        self.sensors: dict[str, SensorModel] = {}  # each drone's, where they are not ideal
        self.thrust_gain: dict[str, float] = {}  # the true rotors' force per commanded force, where not 1
        self.defer_record = False  # step() leaves its tick to record() (see there)
        self._unrecorded: tuple | None = None
        for i in self.world.ids:
            self._fit(i)

    def _fit(self, drone_id: str) -> None:
        """A drone entering the world: its sensors take their first measurement, its true rotors their gain."""
        spec = self.s.sensors_of(drone_id)
        if not spec.ideal:
            self.sensors[drone_id] = SensorModel(spec, drone_id, self.s.sim.seed)
            self.sensors[drone_id].advance(self.world.t_s, self.world.state(drone_id))
        _, gain = self.s.uncertainty.model_of(self.world.vehicles[drone_id], self.s.sim.seed, drone_id)
        if gain != 1.0:
            self.thrust_gain[drone_id] = gain

    # --- between ticks --------------------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.world.t_s

    @property
    def team(self) -> list[str]:
        """The drones flown by agents."""
        return [i for i in self.world.ids if i not in self.failsafes]

    @property
    def last_plan(self) -> Plan | None:
        return self._plan

    def due_joins(self) -> list[str]:
        """Scheduled joiners whose time has come and who have not joined yet."""
        return [e.join.id for e in self.scheduled if e.at <= self.world.t_s + 1e-9]

    def admit(self, req: JoinRequest) -> JoinReply:
        """Admit a drone or refuse it with a reason (the running mission is not affected by a refusal)."""
        reason = self._refusal(req)
        if reason is not None:
            return JoinReply(ok=False, reason=reason, run=self.run, id=req.id)
        if req.id in self.initial:
            vehicle = self.initial[req.id].vehicle(self.s.vehicle)
        else:
            vehicle = self.s.vehicle
            start = req.start
            event = next((e for e in self.scheduled if e.join.id == req.id), None)
            if start is None:  # a scheduled joiner started without --start takes the scenario's position
                start = event.join.start
            self.world.add_drone(req.id, vehicle, start, hooked=False)
            self._fit(req.id)
            self._events.append(Event(t=self.world.t_s, kind=EventKind.JOIN, id=req.id))
            self._snap = None
            if event is not None:
                self.scheduled.remove(event)
        self.joined.add(req.id)
        if req.pid is not None:
            self.pids[req.id] = req.pid
        model, _ = self.s.uncertainty.model_of(vehicle, self.s.sim.seed, req.id)  # what its controller believes
        sensors = self.sensors.get(req.id)
        return JoinReply(ok=True, run=self.run, id=req.id, tick=self.world.tick, t_s=self.world.t_s,
                         vehicle=model, controller=self.s.controller, gravity=self.s.sim.gravity,
                         control_dt=self.s.sim.control_dt, clock=self.clock, ref_in_state=self.ref_in_state,
                         sensors=None if sensors is None else sensors.spec)

    def _refusal(self, req: JoinRequest) -> str | None:
        if self.outcome is not None:
            return "the mission has ended"
        if req.id == "box":
            return "id 'box' is reserved for the payload"
        if req.id in self.joined or req.id in self.failsafes:
            pid = self.pids.get(req.id)
            return f"id {req.id!r} is taken" + (f" (flown by agent pid {pid})" if pid else "")
        if req.id in self.initial:
            return None
        if req.id in self.world.ids:
            return f"id {req.id!r} is taken"
        scheduled = any(e.join.id == req.id for e in self.scheduled)
        if req.start is None and not scheduled:
            return f"drone {req.id!r} is not in the scenario: give its start position (--start X,Y,Z)"
        if req.start is not None and req.start[2] < 0:
            return f"start z = {req.start[2]} is below the ground"
        n = len(self.team) + 1
        problem = team_problem_of(self.s, n)
        if problem:
            return f"a team of {n} cannot fly in formation: {problem[1]}"
        start = req.start if req.start is not None else next(e.join.start for e in self.scheduled
                                                             if e.join.id == req.id)
        gap = max(START_GAP_M, 2 * max(v.span_m for v in [*self.world.vehicles.values(), self.s.vehicle]))
        for i in self.world.ids:
            d = float(np.linalg.norm(np.asarray(start) - self.world.state(i)[POS]))
            if d < gap:
                return f"start {tuple(start)} is {d:.2f} m from {i}; a drone must appear at least {gap:.2f} m away"
        return None

    def leave(self, drone_id: str, reason: str) -> None:
        """A drone's agent is gone: the hook releases its rope and its autopilot's failsafe holds, then lands it."""
        if drone_id not in self.world.ids or drone_id in self.failsafes:
            return
        w = self.world
        if w.payload is not None and w.is_hooked(drone_id):
            w.release(drone_id)
        vehicle = w.vehicles[drone_id]
        team = [i for i in self.team if i != drone_id]
        centre = w.box[:3] if w.payload is not None else (
            np.mean([w.state(i)[POS] for i in team], axis=0) if team else w.state(drone_id)[POS])
        controller = None if self.make_failsafe is None else self.make_failsafe(
            vehicle, self.s.sim.gravity, self.s.sim.control_dt, self.s.controller)
        self.failsafes[drone_id] = Failsafe(controller, w.state(drone_id)[POS], centre, w.t_s)
        self.joined.discard(drone_id)
        self._events.append(Event(t=w.t_s, kind=EventKind.LEAVE, id=drone_id, reason=reason))
        self._snap = None

    # --- one tick -------------------------------------------------------------------------------------------
    def refresh(self) -> None:
        """The world was changed from outside (an external drone's measured state): rebuild the snapshot."""
        self._snap = None

    def snapshot(self) -> Snapshot:
        """The world at the start of this tick, with the join and leave events applied before it."""
        if self._snap is None:
            w = self.world
            self._snap = Snapshot(
                tick=w.tick, t_s=w.t_s, ids=tuple(w.ids), states=tuple(map(tuple, w.states.tolist())),
                hooked=tuple(w.is_hooked(i) for i in w.ids), failsafe=tuple(i in self.failsafes for i in w.ids),
                rope_force_n=tuple(self._rope.get(i, (0.0, 0.0, 0.0)) for i in w.ids),
                box=tuple(w.box.tolist()) if w.payload is not None else None, events=tuple(self._events),
                **({} if not w.rigid else dict(
                    box_attitude=tuple(w.body[BOX_DIM:].tolist()),
                    hooks=tuple(-1 if w.hook_of(i) is None else w.hook_of(i) for i in w.ids))),
                deadline_misses=self.deadline_misses, rejected_messages=self.rejected_messages,
                **({} if self.wind is None else dict(
                    wind_m_s=tuple(self.wind.last.tolist()),
                    wind_force_n=tuple(self._drag.get(i, (0.0, 0.0, 0.0)) for i in w.ids))))
        return self._snap

    def states(self) -> list[DroneState]:
        """Each team drone's own state message for this tick."""
        s = self.snapshot()
        return [DroneState(tick=s.tick, t_s=s.t_s, id=i, flew_cmd_tick=self._held_tick.get(i),
                           heard_cmd=self._heard.get(i), **self._measured(i, x))
                for i, x, f in zip(s.ids, s.states, s.failsafe, strict=True) if not f]

    def _measured(self, drone_id: str, truth: tuple) -> dict:
        """A drone's state for its message: its measurement, or on ideal sensors the truth itself."""
        model = self.sensors.get(drone_id)
        if model is None:
            return {"state": truth}
        t_m, x = model.last
        return {"state": tuple(x.tolist()), "measured_t_s": t_m}

    def heard(self, drone_id: str, cmd_tick: int) -> None:
        """A command for cmd_tick came from this drone's agent now (early, on time or late): the agent learns from
        its state which tick could first fly it, so that it can send them early enough (its lead)."""
        if cmd_tick > self._heard.get(drone_id, (-1, 0))[0]:  # (the first arrival of a tick's command counts)
            self._heard[drone_id] = (cmd_tick, self.world.tick)

    def plan(self, plan: Plan) -> bool:
        """Take the planner's answer for this tick: record its events, hook the ropes it hooks. True if the plan
        is done (the run has then ended)."""
        self.record()  # (the last tick's first)
        self._plan = plan
        self.phase, self.waypoint = plan.phase, plan.waypoint
        self.rec.snapshot(self.snapshot())
        self.rec.plan(plan)
        for e in plan.events:
            if e.kind == EventKind.HOOKED and self.world.payload is not None and e.id in self.world.ids:
                self._hook(e.id, e.hook)
        if plan.done:
            ok = len(self.rec.waypoint_errors) == plan.waypoints_total
            self.outcome = Outcome(Status.COMPLETED) if ok else \
                Outcome.failed("the plan ended before every waypoint was reached")
        return plan.done

    def _hook(self, drone_id: str, hook: int | None) -> None:
        """Tie a drone's rope to the hook the planner named; one that is taken or not there is refused (logged),
        and the nearest free one taken instead, if there is one (the run goes on)."""
        try:
            self.world.hook(drone_id, hook)
        except ValueError as exc:
            _LOG.warning(f"hooking {drone_id}: {exc}")
            if hook is not None:
                self._hook(drone_id, None)

    def step(self, commands: dict[str, Command], actuators: dict[str, Command] | None = None, chunks: int = 1,
             on_chunk=None) -> Snapshot:
        """Advance one tick with these commands (a team drone without one holds its last: a deadline miss).

        actuators: the rotor forces of drones flown through MAVLink, from their (emulated) autopilots; they drive
        those drones whatever the agent commanded (its command then only carries the diagnostics). chunks and
        on_chunk: see World.step."""
        w, before = self.world, self.snapshot()
        forces = np.zeros((len(w.ids), 4))
        t = w.t_s
        actuators = actuators or {}
        for k, i in enumerate(w.ids):
            if i in actuators:
                self._held[i] = (actuators[i].rotor_forces_n,)
                forces[k] = self._held[i][0]
                if i in commands:
                    self._fallbacks[i] = self._fallbacks.get(i, 0) + 1 if commands[i].fallback else 0
            elif i in self.failsafes:
                fs = self.failsafes[i]
                forces[k] = fs.rotor_forces_n(w.states[k], t) if fs.controller is not None else 0.0
            elif i in commands:
                self.heard(i, commands[i].tick)  # (a process that heard it arrive has already said when)
                self._hold(i, commands[i])
                forces[k] = self._held[i][0]
                self._fallbacks[i] = self._fallbacks.get(i, 0) + 1 if commands[i].fallback else 0
            else:
                self.deadline_misses += 1
                forces[k] = self._flies(i, w.tick)
            if i in self.thrust_gain:
                forces[k] = forces[k] * self.thrust_gain[i]
        result = w.step(forces, wind_m_s=None if self.wind is None else self.wind.next(), chunks=chunks,
                        on_chunk=on_chunk)
        self._rope = dict(zip(w.ids, map(tuple, result.rope_force_mean_n.tolist()), strict=True))
        self._drag = dict(zip(w.ids, map(tuple, result.drag_force_mean_n.tolist()), strict=True))
        self._events, self._snap = [], None
        for i, model in self.sensors.items():
            if i in w.ids:
                model.advance(w.t_s, w.state(i))
        failure = self._check() or self._failed_controller(commands)
        after = self.snapshot()
        self._unrecorded = (before, self._plan, commands, after)
        if not self.defer_record:
            self.record()
        if failure:
            self.outcome = Outcome.failed(failure)
        elif w.tick >= self.n_ticks:
            self.outcome = Outcome.failed(self._timeout())
        return after

    def record(self) -> None:
        """Record the tick that step() flew, if not yet done (with defer_record, the simhost process does it once
        the next tick is out, while the planner and the agents work on it: the order of what is recorded stays)."""
        if self._unrecorded is None:
            return
        before, plan, commands, after = self._unrecorded
        self._unrecorded = None
        self.rec.tick(before, plan, commands, after)
        if self.trace is not None:
            self.trace.tick(plan, commands, after)

    def hold_late(self, drone_id: str, cmd: Command) -> None:
        """A command that came after its tick: the drone flies its plan from the next tick on, if it is newer than
        what it holds (a slow link then delays the commands instead of losing them)."""
        if cmd.tick > self._held_tick.get(drone_id, -1):
            self._hold(drone_id, cmd)

    def _hold(self, drone_id: str, cmd: Command) -> None:
        self._held[drone_id] = (cmd.rotor_forces_n, *cmd.plan_u_n)  # (as decoded: an array of them cost 30 us)
        self._held_tick[drone_id] = cmd.tick

    def _flies(self, drone_id: str, tick: int) -> np.ndarray:
        """What a drone without a command for this tick flies: its last command's plan, at this tick (as packetized
        predictive control does; its last entry past the plan's end); nothing before its first command."""
        plan = self._held.get(drone_id)
        if plan is None:
            return np.zeros(4)
        return np.array(plan[min(max(tick - self._held_tick.get(drone_id, tick), 0), len(plan) - 1)])

    def end(self, outcome: Outcome) -> None:
        """End the run this way, unless it has already ended."""
        if self.outcome is None:
            self.outcome = outcome

    def interrupt(self, signal_name: str = "SIGINT") -> None:
        self.end(Outcome.interrupted(signal_name, self.world.t_s))

    def internal_error(self, what: str) -> None:
        self.end(Outcome.internal(what, self.world.t_s))

    def _check(self) -> str | None:
        """The physical failures, the integrator's first: a blown-up state is not a drone's fault. Each has a test
        of a few array operations that passes on every tick of a flight; only a tick that fails it is looked at
        closely (the checks cost a fifth of the simhost's step at 16 drones when each was made every tick)."""
        w = self.world
        x = w.states
        if not ((np.abs(x) <= _STATE_BOUND).all() and (np.abs(w.box) <= DIVERGED[0]).all()):  # (NaN fails it too)
            failure = self._diverged()
            if failure is not None:
                return failure
        qx, qy = x[:, QUAT.start + 1], x[:, QUAT.start + 2]
        if not (1.0 - 2.0 * (qx * qx + qy * qy) > _UPRIGHT_COS).all():  # cos of the tilt of the body's z axis
            for i, tilt in zip(w.ids, tilts_deg(x[:, QUAT]).tolist(), strict=True):
                if tilt > LOST_TILT_DEG:
                    return f"drone {i} lost control at t = {w.t_s:.1f} s (tilt {tilt:.0f} deg)"
        return self._collision()

    def _diverged(self) -> str | None:
        """Why the state diverged (which drone, or the box), if it did."""
        w = self.world
        x = w.states
        limits = np.array(DIVERGED)
        worst = np.column_stack([np.abs(x[:, POS]).max(axis=1), np.abs(x[:, VEL]).max(axis=1),
                                 np.abs(x[:, RATE]).max(axis=1)]) if len(x) else np.zeros((0, 3))
        bad = ~np.all(np.isfinite(x), axis=1) | np.any(worst > limits, axis=1)
        if bad.any() or not np.all(np.isfinite(w.box)) or np.abs(w.box).max() > DIVERGED[0]:
            who = f"drone {w.ids[int(np.argmax(bad))]}" if bad.any() else "the box"
            return (f"the simulation diverged at t = {w.t_s:.1f} s ({who}'s state is non-finite or beyond "
                    f"{DIVERGED[0]:g} m, {DIVERGED[1]:g} m/s): the RK4 integrator at physics_dt = {w.physics_dt:g} s "
                    f"cannot follow it; a smaller physics_dt, softer ropes or a heavier box")
        return None

    def _collision(self) -> str | None:
        """Two drones closer than a rotor span (either in the air) have collided."""
        w = self.world
        if len(w.ids) < 2:
            return None
        pos = w.states[:, POS]
        ids = tuple(w.ids)
        if self._spans[0] != ids:  # (the team's rotor spans, until a drone joins)
            self._spans = ids, np.array([w.vehicles[i].span_m for i in ids])
        span = self._spans[1]
        apart = pos[:, None, :] - pos[None, :, :]
        reach = 1.01 * float(span.max())  # (none closer than this but each to itself: no pair is looked at closely)
        if np.count_nonzero(np.einsum("ijk,ijk->ij", apart, apart) < reach * reach) == len(pos):
            return None
        d = np.linalg.norm(apart, axis=2)
        airborne = pos[:, 2] > 0.02
        hit = (d < np.maximum(span[:, None], span[None, :])) & (airborne[:, None] | airborne[None, :])
        np.fill_diagonal(hit, False)
        if not hit.any():
            return None
        a, b = np.argwhere(hit)[0]
        why = self._noise_blame(w.ids[a], w.ids[b], float(max(span[a], span[b])))
        return f"collision {w.ids[a]}-{w.ids[b]} at t = {w.t_s:.1f} s (centres {d[a, b]:.3f} m apart){why}"

    def _noise_blame(self, a: str, b: str, span_m: float) -> str:
        """Why two drones that collided could not help it, when their sensors are to blame: the distance between
        two estimates each off by sigma is off by sqrt(2) sigma, and 3 of those beyond the clearance between their
        references (their spacing less a rotor span) is a collision waiting to happen."""
        noise = max(self.s.sensors_of(i).position_noise_m for i in (a, b))
        refs = {} if self._plan is None else {r.id: np.array(r.pos_m) for r in self._plan.refs}
        if noise == 0 or a not in refs or b not in refs:
            return ""
        clearance = float(np.linalg.norm(refs[a] - refs[b])) - span_m
        if 3 * math.sqrt(2) * noise < clearance:
            return ""
        return (f": the position estimates' noise ({noise:.2f} m per drone) exceeds the formation's clearance "
                f"({clearance:.2f} m)")

    def _failed_controller(self, commands: dict[str, Command]) -> str | None:
        for i, n in self._fallbacks.items():
            if n >= MAX_FALLBACKS and i in commands:
                return (f"controller of {i} failed: {n} consecutive solver failures at t = {self.world.t_s:.1f} s "
                        f"(last status: {commands[i].status or 'unknown'})")
        return None

    def _timeout(self) -> str:
        n = self.rec.waypoints_total
        if self.waypoint < n:
            why = (f"timeout: waypoint {min(self.waypoint + 1, n)} of {n} not reached within sim.duration = "
                   f"{self.s.sim.duration:g} s (phase {self.phase})")
        else:
            why = f"timeout: the mission did not finish {self.phase} within sim.duration = {self.s.sim.duration:g} s"
        noise, settle = self.s.position_noise_m, self.s.plan.tolerance
        if noise > 0.2 * settle:  # the planner's settle radius had to widen for it (planner.NOISE_SETTLE)
            why += (f"; the drones' position estimates are off by {noise:.2f} m (their sensors' noise), against a "
                    f"waypoint tolerance of {settle:g} m")
        return why + "".join(f"; {i} joined at t = {log.joined_at_s:.1f} s and is not hooked yet, "
                             f"{self._distance_to_team(i):.1f} m away" for i, log in self.rec.drones.items()
                             if i in self.joined and log.joined_at_s is not None and log.hooked_at_s is None)

    def _distance_to_team(self, drone_id: str) -> float:
        w = self.world
        centre = w.box[:3] if w.payload is not None else np.mean([w.state(i)[POS] for i in self.team], axis=0)
        return float(np.linalg.norm(w.state(drone_id)[POS] - centre))

    def report(self, wall_s: float, *, mode: Mode, clock: Clock) -> Report:
        self.record()
        outcome = self.outcome if self.outcome is not None else Outcome.failed("the run did not end")
        self._snap = None  # the counts as they are now
        final = self.snapshot()
        if final.events:  # joins and leaves after the last tick (the run ended on them): recorded too
            self.rec.snapshot(final)
        return self.rec.report(final, outcome, wall_s, mode=mode, clock=clock,
                               pids=self.pids if mode == "distributed" else None)

