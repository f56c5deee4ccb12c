"""The motion planner (pure): box waypoints in, one reference position per drone out, every control tick.

It moves a reference point for the box along the waypoints with bounded speed and acceleration; every drone's
reference is its formation slot around that point. It sees drone positions and the box (to advance, to hook joiners
and to correct heights) but never tells a drone about the others or the box: a drone gets only its reference.

Phases: gather (drones rise to slack slots around the box on the ground) -> liftoff (the ropes take the load over
LOAD_S, then the box reference rises to the first waypoint) -> cruise (the other waypoints) -> setdown (the box to the
ground under the last waypoint, then the ropes are let slack) -> landing (drones land clear of the box) -> done.
A waypoint is reached when the box reference is there, the box is within tolerance and the team has been settled
for settle_s. Loads change slowly on purpose: each drone's observer sees its rope only as an unknown force, and a
force that ramps over seconds is one it can follow.

A join re-forms the team in two steps while the box reference is brought to rest: N+1 slots are assigned by
minimum squared travel; the carrying drones hold where they are while the joiner flies to the slack version of its
slot and hooks there (rope slack, so nothing jerks); then every drone moves to its N+1 loaded slot in one
synchronised straight-line move over LOAD_S, the joiner taking up its share as the others give theirs, and the
cruise resumes once the team has settled. A joiner far away (FAR_JOIN_M) first flies in alone, outside the
formation, while the team carries on; the re-form starts once it is near.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import msgspec
import numpy as np

from cooplift.geometry import (
    MIN_SEPARATION_M,
    SLACK_M,
    BodyFormation,
    Formation,
    Lift,
    body_formation,
    formation,
    nearest_free_hook,
    rope_angle_deg,
    slack_offset,
    virtual_payload,
)
from cooplift.planner.formation import Shaper, assign, smoothstep
from cooplift.scenario import COORD_LIMIT_M, Payload, Plan
from cooplift.state import wrap_rad
from cooplift.wire import Event, EventKind, Phase

ACCEL_M_S2 = 0.1  # box-reference acceleration limit: gentle, the box is a pendulum
LOAD_S = 10.0  # a rope takes up (or gives up) its load over at least this long
LOAD_RATE = 0.05  # ... and at most this fraction of its drone's weight per second (slower for a heavy box: the
# observer's error, and with it the drone's sag, grows with the load's rate; the shipped classes' shares of
# 0.37-0.44 of a drone's weight keep LOAD_S)
NOISE_SETTLE = 2.0  # the worst drone's mean distance from its reference, in its sensors' position noise: its
# estimate is off by ~1.6 sigma on average (the mean norm of a 3-D Gaussian), and the worst of a team more
SETTLE_FRACTION = 0.2  # settled: every drone within this fraction of plan.tolerance of its reference and the box
# drifting slower than that per second, both on average over settle_s (the paper's 0.15 m: 3 cm and 3 cm/s). The
# box's drift is its mean velocity, not its mean speed: a box that swings in gusts about a point is on station.
HOOK_RADIUS_M = 0.1  # a joiner hooks when this close to its slot (or the tolerance, if tighter)
SETDOWN_DEPTH_M = 0.05  # the box reference goes this far below ground so the box surely rests
LANDED_Z_M = 0.02
LANDING_RADIUS_M = 0.6  # drones land at least this far from the box (or a slot spacing, if wider)
SLACK_MARGIN = 3.0  # a slack slot leaves at least this many times the measured tracking error (RMS) of slack
TRACK_WINDOW_S = 5.0  # the tracking error is measured over about this long (exponential average)
CREEP_MARGIN_M = 0.02  # while the box is on the ground its reference creeps (stretch + this) per LOAD_S
HEIGHT_GAIN_1_S = 0.2  # integral gain of the height correction from the observed box
HEIGHT_LIMIT_M = 0.3
FAR_JOIN_M = 5.0  # a joiner farther than this (or 3 rope lengths) from the box flies in alone while the team carries
# on, and joins the formation once this close (the team held the box for the whole flight in: minutes from 30 m)
APPROACH_SPEED = 3.0  # ... at this many times plan.speed (it carries nothing)
SWING_SHARE = 0.5  # the planner damps the box's swing once each drone's share of it is this fraction of its mass
SWING_ZETA = 0.2  # ... to this damping ratio of the box's pendulum


TURN_STEP_RAD = np.deg2rad(30.0)  # the payload turned this far per formation move, at most ([plan] heading "route")


def _yaw(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation about the vertical by angle_rad."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Observation:
    """What the planner sees at one tick (world ENU)."""

    t_s: float
    drone_pos_m: dict[str, np.ndarray]
    drone_vel_m_s: dict[str, np.ndarray]
    box_pos_m: np.ndarray | None  # None when there is no payload
    box_vel_m_s: np.ndarray | None
    box_attitude: np.ndarray | None = None  # a rigid payload: quaternion (w, x, y, z) and body rates [rad/s]


@dataclass(frozen=True)
class PlanStep:
    refs_m: dict[str, np.ndarray]  # reference position per drone [m; world ENU]
    vels_m_s: dict[str, np.ndarray]  # the references' velocities [m/s; world ENU]
    phase: Phase
    waypoint: int  # index of the waypoint being approached; len(waypoints) once all are reached
    events: list[Event] = field(default_factory=list)  # phase, liftoff, waypoint, hooked, parked, box_landed, landed
    done: bool = False
    steady: bool = True  # no formation change (join, load take-up or release) is in progress


class Planner:
    def __init__(self, plan: Plan, payload: Payload | None, gravity: float, dt: float, box_start_m,
                 drone_starts_m: dict[str, np.ndarray], min_separation_m: float = MIN_SEPARATION_M,
                 lift: Lift | None = None, position_noise_m: float = 0.0, hook_points=None,
                 hook_of: dict[str, int] | None = None, rope_m: dict[str, float] | None = None) -> None:
        """min_separation_m: neighbouring slots at least this far apart (geometry.separation_m: from the vehicles'
        size); lift: the lightest drone and the tilt limit, which bound the ropes' angle (geometry.lift_of);
        position_noise_m: the worst drone's position noise (Scenario.position_noise_m), below which no drone can
        hold its reference, so the settle radius is at least NOISE_SETTLE times it.
        A rigid payload (its box point: the bottom centre, level): hook_points (H, 3) [m; body frame], hook_of the
        initial team's hooks (geometry.initial_hooks), rope_m each drone's own rope length (the rest: the
        payload's); each slot then sits above its drone's hook (geometry.body_formation)."""
        self.plan, self.payload, self.gravity, self.dt = plan, payload, gravity, dt
        self.rigid = payload is not None and payload.rigid
        self.hook_points = np.zeros((0, 3)) if hook_points is None else np.asarray(hook_points, dtype=float)
        self.hook_of: dict[str, int] = dict(hook_of or {})
        self.rope_m: dict[str, float] = dict(rope_m or {})
        self.separation_m = min_separation_m
        self.lift = lift
        self.settle_radius_m = plan.settle_radius or max(SETTLE_FRACTION * plan.tolerance,
                                                         NOISE_SETTLE * position_noise_m)
        self.hook_radius_m = plan.hook_radius or min(HOOK_RADIUS_M, plan.tolerance)
        self.landing_radius_m = max(LANDING_RADIUS_M, min_separation_m)
        self.box = Shaper(box_start_m, plan.speed, ACCEL_M_S2)
        self.waypoints = [np.asarray(w, dtype=float) for w in plan.waypoints]
        self.phase = Phase.GATHER
        self.wp = 0
        self.ids: list[str] = list(drone_starts_m)
        self.pending: set[str] = set()  # joined but not hooked yet
        self.parked: dict[str, np.ndarray] = {}  # joined too late to take part: held on the ground
        self.approaching: dict[str, np.ndarray] = {}  # joined far away, flying in alone: its reference
        self.formation: Formation | None = None
        self._slot: dict[str, np.ndarray] = {}  # loaded slot offset of each drone (relative to the box reference)
        self._refs = {i: np.asarray(p, dtype=float) for i, p in drone_starts_m.items()}
        self._off_from: dict[str, np.ndarray] = {}
        self._off_to: dict[str, np.ndarray] = {}
        self._move_rows: tuple[tuple, np.ndarray, np.ndarray] | None = None  # (ids, from, to - from) as rows
        self._t0, self._duration, self._t = 0.0, 0.0, 0.0
        self._then: tuple[dict[str, np.ndarray], float] | None = None  # the move that follows this one
        self._settled_since: float | None = None
        self._track_ms = 0.0  # mean square tracking error of the team [m^2], averaged over ~TRACK_WINDOW_S
        self._window: deque = deque(maxlen=max(1, round(plan.settle_s / dt) + 1))  # (worst error, box velocity)
        self._z_corr = 0.0
        self._sw, self._sw_v = np.zeros(3), np.zeros(3)  # the whole formation's swing-damping offset [m], its rate
        self._sw_lp: np.ndarray | None = None  # the box's swing, low-passed (what the damper leaves alone)
        self._sw_ref_vel = np.zeros(3)  # the box reference's velocity at the last tick
        self._box_left_ground = payload is None
        self._released = False
        self._await_settle = False  # after a team change: hold the box until the team has settled
        self._hold_at: np.ndarray | None = None  # where the box reference is brought to rest while holding
        self._events: list[Event] = []
        self._queued: list[Event] = []  # reported with the next step
        self._body_motion = (0.0, 0.0)  # a rigid payload's tilt and spin, at its farthest corner (_corner_motion)
        self.heading = 0.0  # [rad] a rigid payload's heading the slots hold it at (it starts at 0)
        self._heading_goal = 0.0  # [plan] heading = "route": the next leg's, turned to TURN_STEP_RAD a move
        self._reform(loaded=set())

    # --- team changes ---------------------------------------------------------------------------------------
    def join(self, drone_id: str, pos_m) -> None:
        """A drone joins (on the ground at pos_m): re-form around the box with one more slot. Once the box is
        being set down the team no longer changes: a late joiner stays parked where it is."""
        if drone_id in self.ids or drone_id in self.parked or drone_id in self.approaching:
            raise ValueError(f"drone {drone_id!r} is already in the team")
        if self.phase in (Phase.SETDOWN, Phase.LANDING, Phase.DONE):
            self.parked[drone_id] = np.asarray(pos_m, dtype=float)
            self._queued.append(Event(t=self._t, kind=EventKind.PARKED, id=drone_id))
            return
        if self.rigid:  # the nearest free hook, as the body rests level at its reference
            hooks_w = self.box.pos + self._rest + self.hook_points @ _yaw(self.heading).T
            self.hook_of[drone_id] = nearest_free_hook(hooks_w, set(self.hook_of.values()), np.asarray(pos_m))
        try:
            self._formation(len(self.ids) + 1 + len(self.approaching), extra=drone_id)  # raises before any change
        except ValueError:
            self.hook_of.pop(drone_id, None)
            raise
        if self._far(np.asarray(pos_m, dtype=float)):
            self.approaching[drone_id] = np.asarray(pos_m, dtype=float)
            return
        self._join_now(drone_id, pos_m)

    def _far(self, pos_m: np.ndarray) -> bool:
        return float(np.linalg.norm((pos_m - self.box.pos)[:2])) > self.far_join_m

    @property
    def far_join_m(self) -> float:
        return max(FAR_JOIN_M, 3.0 * self.geometry_payload.rope_length)

    def _approach(self, obs: Observation) -> None:
        """Fly each far joiner's reference in, at APPROACH_SPEED x plan.speed, towards a point on the ray from the
        box to it, 0.8 far_join_m out and at the team's height (its path stays outside the formation); it joins once
        its drone is within far_join_m. Once the box is being set down it lands where it is, parked."""
        ended = self.phase in (Phase.SETDOWN, Phase.LANDING, Phase.DONE)
        for i, ref in list(self.approaching.items()):
            pos = obs.drone_pos_m.get(i, ref)
            if ended:
                del self.approaching[i]
                self.parked[i] = np.array([ref[0], ref[1], 0.0])
                self._events.append(Event(t=self._t, kind=EventKind.PARKED, id=i))
            elif not self._far(pos):
                del self.approaching[i]
                self._join_now(i, ref)
            else:
                out = (ref - self.box.pos)[:2]
                target = self.box.pos + np.r_[out / np.linalg.norm(out) * 0.8 * self.far_join_m, 0.0]
                target[2] = self.box.pos[2] + float(np.mean([o[2] for o in self._slot.values()]))
                step = target - ref
                dist = float(np.linalg.norm(step))
                self.approaching[i] = ref + step * min(1.0, APPROACH_SPEED * self.plan.speed * self.dt / dist) \
                    if dist > 0 else ref

    def _join_now(self, drone_id: str, pos_m) -> None:
        self.ids.append(drone_id)
        self.pending.add(drone_id)
        self._refs[drone_id] = np.asarray(pos_m, dtype=float)
        if self.phase == Phase.GATHER or (self.phase == Phase.LIFTOFF and not self._box_left_ground):
            self._reform(loaded=set())  # the box is on the ground: all re-form at slack slots, synchronised
            return
        self._assign_slots()
        now = self._current_offsets()
        self._move_to({i: self._slack(i, self._slot[i]) if i in self.pending else now[i] for i in self.ids})

    def set_goal(self, waypoints) -> str | None:
        """New box waypoints replacing those not reached yet; the reason if refused (nothing changes then)."""
        if self.phase in (Phase.SETDOWN, Phase.LANDING, Phase.DONE):
            return f"too late for new waypoints: the mission is in {self.phase}"
        new = [np.asarray(w, dtype=float) for w in waypoints]
        if not new:
            return "a goal needs at least one waypoint"
        far = [(k, axis, float(v)) for k, w in enumerate(new) for axis, v in zip("xyz", w, strict=True)
               if not abs(v) <= COORD_LIMIT_M]  # the scenario's own bound: a goal passes the checks a file does
        if far:
            k, axis, v = far[0]
            return f"waypoint {k} has {axis} = {v:g}; coordinates must be within {COORD_LIMIT_M:g} m (as in a scenario)"
        low = [k for k, w in enumerate(new) if w[2] <= 0]
        if low:
            return f"waypoint {low[0]} has z = {new[low[0]][2]:g}; box waypoints must be above the ground"
        self.waypoints = self.waypoints[:self.wp] + new
        self._settled_since = None
        return None

    def leave(self, drone_id: str) -> None:
        """A drone leaves: the others re-form around the box, taking up its share over LOAD_S while the box is
        held, and the plan resumes once they have settled."""
        self.hook_of.pop(drone_id, None)  # (its hook is free again)
        if self.approaching.pop(drone_id, None) is not None:
            return  # it never was in the formation
        self.ids.remove(drone_id)
        self.pending.discard(drone_id)
        self._refs.pop(drone_id, None)
        if self.ids:
            carrying = self.phase not in (Phase.GATHER, Phase.LANDING, Phase.DONE) and self._box_left_ground
            self._reform(set(self.ids) - self.pending if carrying else set(), min_s=self.load_s)
            self._await_settle = True

    def _geometry(self, n: int) -> Payload:
        """The payload whose formation n drones fly (without a box: a virtual one, sized for the ring)."""
        return self.payload if self.payload is not None else virtual_payload(n, self.gravity, self.separation_m)

    def _formation(self, n: int, extra: str | None = None) -> Formation | BodyFormation:
        """The formation of n drones (a rigid payload: the team's and `extra`'s hooks)."""
        payload = self._geometry(n)
        lift = self.lift if self.payload is not None else None
        angle = rope_angle_deg(n, payload, lift)
        if not self.rigid:
            return formation(n, payload, self.gravity, angle, self.separation_m)
        team = [*self.ids, *self.approaching, *([extra] if extra else [])]
        return body_formation(payload, {i: self.hook_points[self.hook_of[i]] for i in team},
                              {i: self._rope(i) for i in team}, self.gravity, angle, self.separation_m)

    def _rope(self, drone_id: str) -> float:
        """[m] a drone's own rope length (unstretched)."""
        return self.rope_m.get(drone_id, self.geometry_payload.rope_length)

    @property
    def _rest(self) -> np.ndarray:
        """A rigid payload's centre of mass above its box point (its bottom centre) when level."""
        return np.array([0.0, 0.0, self.payload.size[2] / 2 if self.rigid else 0.0])

    def _anchor(self, drone_id: str) -> np.ndarray:
        """Where a drone's rope is tied, from the box point (a point payload: the point itself)."""
        if not self.rigid:
            return np.zeros(3)
        return self._rest + _yaw(self.heading) @ self.hook_points[self.hook_of[drone_id]]

    @property
    def geometry_payload(self) -> Payload:
        return self._geometry(len(self.ids))

    def _assign_slots(self) -> None:
        """Slots for the current team, assigned by minimum total squared travel from where the drones are going."""
        self.formation = self._formation(len(self.ids))
        if self.rigid:  # each drone's slot is above its own hook, the body at its heading
            turn = _yaw(self.heading)
            self._slot = {i: turn @ o for i, o in self.formation.offsets().items() if i in self.ids}
            return
        goals = self.formation.offsets()
        now = self._current_offsets()
        slot = assign(np.array([now[i] for i in self.ids]), goals)
        self._slot = {i: goals[slot[k]] for k, i in enumerate(self.ids)}

    def _reform(self, loaded: set[str], min_s: float = 1.0) -> None:
        """New slots for the current team; drones in `loaded` go to their loaded slot, the others to a slack one."""
        self._assign_slots()
        self._move_to({i: self._slot[i] if i in loaded else self._slack(i, self._slot[i]) for i in self.ids}, min_s)

    def _slack(self, drone_id: str, offset: np.ndarray, slack_m: float | None = None) -> np.ndarray:
        """The slot with this drone's rope slack (slack_m short of its length; None: slack_m of the team)."""
        anchor = self._anchor(drone_id)
        return anchor + slack_offset(offset - anchor, self._rope(drone_id),
                                     self.slack_m if slack_m is None else slack_m)

    @property
    def slack_m(self) -> float:
        """How much shorter than the rope a slack slot is: SLACK_M, or three times the team's measured tracking
        error (RMS over the last TRACK_WINDOW_S) if that is more, so a team that tracks loosely does not pull its
        ropes taut at what should be slack slots."""
        return max(SLACK_M, SLACK_MARGIN * float(np.sqrt(self._track_ms)))

    def _current_offsets(self) -> dict[str, np.ndarray]:
        lift = np.array([0.0, 0.0, self._z_corr])
        return {i: self._refs[i] - self.box.pos - lift - self._sw for i in self.ids}

    def _take_up(self, loaded: dict[str, np.ndarray]) -> None:
        """The ropes take the load over LOAD_S of tension, not of travel: first to where each rope is just taut
        (quickly: nothing pulls yet), then to the loaded slots over LOAD_S. On a stiff rope the whole load comes in
        its last centimetre of stretch, which a single move would cross in a fraction of a second."""
        self._move_to({i: self._slack(i, loaded[i], 0.0) for i in self.ids})
        self._then = ({i: loaded[i] for i in self.ids}, self.load_s)

    def _move_to(self, targets: dict[str, np.ndarray], min_s: float = 1.0) -> None:
        """Synchronised straight-line moves of every drone's offset to its target (one smoothstep for all)."""
        self._then = None
        self._off_from = self._current_offsets()
        self._off_to = {i: targets.get(i, self._off_from[i]) for i in self.ids}
        self._move_rows = None  # (as rows: _move)
        travel = max(np.linalg.norm(self._off_to[i] - self._off_from[i]) for i in self.ids)
        self._t0, self._duration = self._t, max(1.5 * travel / self.plan.speed, min_s)  # smoothstep: 1.5x mean
        self._settled_since = None

    def _move(self) -> tuple[np.ndarray, np.ndarray]:
        """The move's offsets from and to (as to - from) of every drone, rows in `ids` order: stacked once a move
        (and again if the team changed without one)."""
        if self._move_rows is None or self._move_rows[0] != tuple(self.ids):
            self._move_rows = (tuple(self.ids), np.array([self._off_from[i] for i in self.ids]).reshape(-1, 3),
                               np.array([self._off_to[i] - self._off_from[i] for i in self.ids]).reshape(-1, 3))
        return self._move_rows[1], self._move_rows[2]

    def _offsets(self) -> np.ndarray:
        """Every drone's offset now (rows in `ids` order), along the move."""
        start, travel = self._move()
        return start + smoothstep((self._t - self._t0) / self._duration) * travel

    def _offset_rates(self) -> np.ndarray:
        s = min(max((self._t - self._t0) / self._duration, 0.0), 1.0)
        return 6.0 * s * (1.0 - s) / self._duration * self._move()[1]

    @property
    def moving(self) -> bool:
        """A formation move is in progress (or one is queued after it)."""
        return self._t < self._t0 + self._duration or self._then is not None

    def _next_move(self) -> None:
        """Start the queued move once the current one has ended."""
        if self._then is not None and self._t >= self._t0 + self._duration:
            targets, min_s = self._then
            self._move_to(targets, min_s)

    # --- one tick -------------------------------------------------------------------------------------------
    def step(self, obs: Observation) -> PlanStep:
        self._t = obs.t_s
        self._approach(obs)
        self._next_move()
        self._events, self._queued = [msgspec.structs.replace(e, t=obs.t_s) for e in self._queued], []
        self._turn()
        holding = bool(self.pending) or self.moving or self._await_settle or self.turning
        if holding and self._hold_at is None:
            self._hold_at = self.box.stopping_point(self.dt)  # brake smoothly, along the way it was going
        elif not holding:
            self._hold_at = None
        self.box.speed = self._box_speed()
        self.box.step(self._box_target(), self.dt)
        box_obs, box_vel = self._observed_box(obs)
        self._body_motion = self._corner_motion(obs)
        if self.phase == Phase.CRUISE and not holding and self.box.at_rest and self.payload is not None:
            err = self.box.pos[2] - box_obs[2]
            self._z_corr = float(np.clip(self._z_corr + HEIGHT_GAIN_1_S * err * self.dt, -HEIGHT_LIMIT_M,
                                         HEIGHT_LIMIT_M))
        lift = np.array([0.0, 0.0, self._z_corr])
        self._damp_swing(box_obs)
        refs = self.box.pos + self._offsets() + lift + self._sw  # (rows in `ids` order: one array, not one a drone)
        self._refs = dict(zip(self.ids, refs, strict=True))
        hooked = self._hook(obs, box_obs)
        errors = self._errors(obs, refs)
        self._measure_tracking(errors)
        settled = self._settled(errors, box_vel)
        if self._await_settle and settled and not self.moving:
            self._await_settle = False
        self._advance(obs, box_obs, settled and not holding and not hooked)
        vels = dict(zip(self.ids, self.box.vel + self._offset_rates() + self._sw_v, strict=True))
        refs = dict(zip(self.ids, refs.copy(), strict=True))
        for i, p in [*self.parked.items(), *self.approaching.items()]:
            refs[i], vels[i] = p.copy(), np.zeros(3)
        return PlanStep(refs, vels, self.phase, self.wp, self._events,
                        self.phase == Phase.DONE, not (self.pending or self.moving))

    def _within_reach(self, box_obs: np.ndarray) -> bool:
        """A joiner's slack slot is placed about the box as planned; where the box hangs lower than planned (the
        team that carries it lost a drone, and its ropes stretch more) that slot can be beyond the rope's reach, and
        the joiner would wait there forever: it moves in to a slack rope's length from the box as it hangs. True if
        it had to."""
        if self.payload is None or not self._box_left_ground:
            return False
        now = self._current_offsets()
        targets, far = dict(now), False
        for i in self.pending:
            reach, hook = self._rope(i) - self.slack_m, box_obs + self._anchor(i)
            d = self._refs[i] - hook
            r = float(np.linalg.norm(d))
            if r > reach + self.hook_radius_m:
                targets[i] = now[i] + (hook + d * (reach / r)) - self._refs[i]
                far = True
        if far:
            self._move_to(targets)
        return far

    @property
    def swing_damping(self) -> bool:
        """Whether the planner damps the box's swing: when each drone's share of the box is at least SWING_SHARE of
        its own mass (below that the drones' closed loop damps it themselves)."""
        if self.payload is None or self.lift is None or self.formation is None:
            return False
        return self.payload.mass / self.formation.n >= SWING_SHARE * self.lift.drone_mass_kg

    def _damp_swing(self, box_obs: np.ndarray) -> None:
        """Move the whole formation with the box's swing, as a crane operator does: the ring's velocity is
        c = 2 SWING_ZETA w0 times the box's swing about it (w0 = sqrt(g / h), the pendulum of the ring's height h),
        so the ring accelerates with the box's velocity relative to it, which damps the pendulum. The swing is the
        box's horizontal offset from its reference, less the quasi-static lag a h / g the reference's acceleration a
        causes and high-passed over one period (so a steady offset moves nothing); the ring's offset leaks back to
        zero over one period. Without it the mode loses its damping as the box outweighs the drones (F450 with a
        2.4 kg box: it grows with a time constant of ~20 s; racer250 on 13 deg ropes: to 0.5 m of swing)."""
        vel = self.box.vel.copy()
        acc, self._sw_ref_vel = (vel - self._sw_ref_vel) / self.dt, vel
        if not self.swing_damping:
            return
        h = self.formation.height_m
        w0 = np.sqrt(self.gravity / h)
        period = 2 * np.pi / w0
        if not self._box_left_ground or self._released or box_obs[2] < 2 * LANDED_Z_M:  # no swing: let go smoothly
            self._sw_lp = None
            self._sw_v = -self._sw / period
            self._sw = self._sw + self._sw_v * self.dt
            return
        swing = box_obs - self.box.pos + acc * h / self.gravity - self._sw
        swing[2] = 0.0
        self._sw_lp = swing.copy() if self._sw_lp is None else self._sw_lp + min(self.dt / period, 1.0) * (
            swing - self._sw_lp)
        self._sw_v = 2 * SWING_ZETA * w0 * (swing - self._sw_lp) - self._sw / period
        self._sw = self._sw + self._sw_v * self.dt

    @property
    def load_s(self) -> float:
        """How long a rope takes to take up (or give up) its load: LOAD_S, or longer where that would change its
        tension faster than LOAD_RATE of its drone's weight per second."""
        if self.payload is None or self.lift is None or self.formation is None:
            return LOAD_S
        weight_n = self.lift.drone_mass_kg * self.gravity
        return max(LOAD_S, self.formation.tension_n / (LOAD_RATE * weight_n))

    @property
    def _stretch_m(self) -> float:
        """How far each rope stretches under its static share of the box."""
        return self.formation.tension_n / self.geometry_payload.rope_stiffness

    def _creep_m_s(self) -> float:
        """How fast the box reference moves while the box is on the ground and the ropes bear on it: the stretch
        that carries the box over LOAD_S, so the ropes take up (or give up) its weight gently however stiff they
        are (a few millimetres of tracking error are most of a stiff rope's stretch)."""
        return min(self.plan.speed, (self._stretch_m + CREEP_MARGIN_M) / self.load_s)

    def _box_speed(self) -> float:
        if self.payload is None:
            return self.plan.speed
        if self.phase == Phase.LIFTOFF and not self._box_left_ground:
            return self._creep_m_s()
        braking_m = self.plan.speed**2 / (2.0 * ACCEL_M_S2)  # slowed to a creep by the time the band is reached
        if self.phase == Phase.SETDOWN and self.box.pos[2] <= self._ground_band_m() + braking_m:
            return self._creep_m_s()
        return self.plan.speed

    def _ground_band_m(self) -> float:
        """Below this box-reference height a setdown creeps: the box may touch within the ropes' stretch (and the
        drones' tracking error) of the ground."""
        return 2.0 * self._stretch_m + CREEP_MARGIN_M

    def _box_target(self) -> np.ndarray:
        if self._hold_at is not None:
            return self._hold_at
        if self.phase in (Phase.GATHER, Phase.LANDING, Phase.DONE) or self._released:
            return self.box.pos
        if self.phase in (Phase.LIFTOFF, Phase.CRUISE):
            return self.waypoints[self.wp]
        last = self.waypoints[-1]
        return np.array([last[0], last[1], -SETDOWN_DEPTH_M])  # setdown

    def _observed_box(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """The box (position, velocity) as seen, or without a payload the formation's centre as the drones fly it
        and their mean velocity."""
        if obs.box_pos_m is not None:
            return obs.box_pos_m, np.asarray(obs.box_vel_m_s, dtype=float)
        centre = np.mean([obs.drone_pos_m[i] - (self._refs[i] - self.box.pos) for i in self.ids], axis=0)
        return centre, np.mean([obs.drone_vel_m_s[i] for i in self.ids], axis=0)

    def _hook(self, obs: Observation, box_obs: np.ndarray) -> bool:
        """Hook pending joiners that wait at their slack slot with the rope slack; then (unless still gathering,
        when all wait at slack slots anyway) the whole team moves to its loaded slots over LOAD_S, and the box
        waits until it has settled."""
        if self.moving or self._within_reach(box_obs):
            return False
        ready = [i for i in sorted(self.pending)
                 if np.linalg.norm(obs.drone_pos_m[i] - self._refs[i]) < self.hook_radius_m
                 and (self.payload is None
                      or np.linalg.norm(obs.drone_pos_m[i] - box_obs - self._anchor(i)) <= self._rope(i))]
        for i in ready:
            self.pending.discard(i)
            self._events.append(Event(t=self._t, kind=EventKind.HOOKED, id=i, hook=self.hook_of.get(i)))
        if ready and not self.pending and self.phase != Phase.GATHER:  # while gathering all are at slack slots already
            self._assign_slots()  # from where the drones are now, so the synchronised paths do not cross
            self._move_to({i: self._slot[i] for i in self.ids}, min_s=self.load_s)
            self._await_settle = True
        return bool(ready)

    def _errors(self, obs: Observation, refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(each drone's squared distance from its reference [m^2], whether it is off the ground), in `ids` order."""
        pos = np.array([obs.drone_pos_m[i] for i in self.ids]).reshape(-1, 3)
        return np.sum((pos - refs) ** 2, axis=1), pos[:, 2] > LANDED_Z_M

    def _measure_tracking(self, errors: tuple[np.ndarray, np.ndarray]) -> None:
        """The team's mean square tracking error, averaged over ~TRACK_WINDOW_S (for slack_m). On the ground a
        drone does not track (it waits for lift): that is not an error of the team's."""
        square_m2, airborne = errors
        if airborne.any():
            a = min(self.dt / TRACK_WINDOW_S, 1.0)
            self._track_ms += a * (float(np.mean(square_m2[airborne])) - self._track_ms)

    def _settled(self, errors: tuple[np.ndarray, np.ndarray], box_vel: np.ndarray) -> bool:
        """Settled: over the last settle_s, every drone within settle_radius_m of its reference and the box's mean
        velocity below settle_radius_m per second, on average (so gusts that shake the team for a moment do not
        reset the count)."""
        err = float(np.sqrt(errors[0].max()))
        tilt_m, spin_m_s = self._body_motion
        if self._settled_since is None:  # reset by a phase change or a formation move: a new window
            self._settled_since = self._t
            self._window.clear()
        self._window.append((max(err, tilt_m), box_vel, spin_m_s))
        if self._t - self._settled_since < self.plan.settle_s:
            return False
        errors, vels, spins = zip(*self._window, strict=True)
        drift = float(np.linalg.norm(np.mean(vels, axis=0))) + float(np.mean(spins))
        return float(np.mean(errors)) < self.settle_radius_m and drift < self.settle_radius_m

    @property
    def turning(self) -> bool:
        """The team is turning the payload to the next leg's heading ([plan] heading = "route")."""
        return abs(wrap_rad(self._heading_goal - self.heading)) > 1e-9

    def _aim(self, wp: int) -> None:
        """[plan] heading = "route": the leg to waypoint wp sets the heading to turn the payload to first (a leg
        that is mostly vertical keeps the heading)."""
        if not (self.rigid and self.plan.heading == "route") or not 0 < wp < len(self.waypoints):
            return
        leg = self.waypoints[wp] - self.waypoints[wp - 1]
        if float(np.hypot(leg[0], leg[1])) > self.plan.tolerance:
            self._heading_goal = float(np.arctan2(leg[1], leg[0]))

    def _turn(self) -> None:
        """Turn the slots about the box by at most TURN_STEP_RAD a move towards the goal heading, once the last
        move has ended (straight-line moves of a ring turned by more would pass near its centre)."""
        if not self.turning or self.moving:
            return
        self.heading += float(np.clip(wrap_rad(self._heading_goal - self.heading), -TURN_STEP_RAD, TURN_STEP_RAD))
        if not self.turning:
            self.heading = self._heading_goal
        self._assign_slots()
        self._move_to({i: self._slot[i] for i in self.ids}, min_s=self.load_s)
        self._await_settle = True

    def _corner_motion(self, obs: Observation) -> tuple[float, float]:
        """A rigid payload's tilt and spin as its farthest corner moves with them: (how far the tilt lifts or drops
        it [m], how fast the spin moves it [m/s]); they count in the settle rule as a drone's error and the box's
        drift do. (0, 0) for a point payload."""
        if obs.box_attitude is None or not self.rigid:
            return 0.0, 0.0
        reach = float(np.linalg.norm(self.payload.size)) / 2
        q = np.asarray(obs.box_attitude[:4])
        tilt = 2.0 * float(np.arctan2(np.hypot(q[1], q[2]), abs(q[0])))  # (from level, whatever the heading)
        return tilt * reach, float(np.linalg.norm(obs.box_attitude[4:])) * reach

    def _advance(self, obs: Observation, box_obs: np.ndarray, settled: bool) -> None:
        if not self._box_left_ground and box_obs[2] > 0.02:
            self._box_left_ground = True
            self._events.append(Event(t=self._t, kind=EventKind.LIFTOFF))
        if self.phase == Phase.GATHER:
            if settled:
                self._set_phase(Phase.LIFTOFF)
                self._take_up(self._slot)
        elif self.phase in (Phase.LIFTOFF, Phase.CRUISE):
            target = self.waypoints[self.wp]
            error = float(np.linalg.norm(box_obs - target))
            if settled and self.box.at_rest and np.allclose(self.box.pos, target) and error <= self.plan.tolerance:
                self._events.append(Event(t=self._t, kind=EventKind.WAYPOINT, index=self.wp, error_m=error))
                self.wp += 1
                self._aim(self.wp)
                if self.wp == len(self.waypoints):
                    self._set_phase(Phase.SETDOWN if self.plan.land else Phase.DONE)
                elif self.phase == Phase.LIFTOFF:
                    self._set_phase(Phase.CRUISE)
        elif self.phase == Phase.SETDOWN:
            on_ground = box_obs[2] <= 0.01 if self.payload is not None else True
            if not self._released and settled and self.box.at_rest and on_ground:
                self._events.append(Event(t=self._t, kind=EventKind.BOX_LANDED))
                self._released = True
                self._move_to({i: self._slack(i, self._slot[i]) for i in self.ids}, min_s=self.load_s)
            elif self._released and settled:
                self._start_landing()
        elif self.phase == Phase.LANDING:
            down = all(obs.drone_pos_m[i][2] < LANDED_Z_M and np.linalg.norm(obs.drone_vel_m_s[i]) < 0.1
                       for i in self.ids)
            if not self.moving and down:
                self._events.append(Event(t=self._t, kind=EventKind.LANDED))
                self._set_phase(Phase.DONE)

    def _start_landing(self) -> None:
        """Land every drone radially outward of its slot, at least LANDING_RADIUS_M from the box, on the ground."""
        self._set_phase(Phase.LANDING)
        targets = {}
        for i, off in self._current_offsets().items():
            r = float(np.linalg.norm(off[:2]))
            direction = off[:2] / r if r > 1e-6 else np.array([1.0, 0.0])  # a lone drone above: land beside it
            radial = direction * max(r, self.landing_radius_m)
            targets[i] = np.array([radial[0], radial[1], -self.box.pos[2] - self._z_corr])
        self._move_to(targets)

    def _set_phase(self, phase: Phase) -> None:
        self.phase = phase
        self._settled_since = None
        self._events.append(Event(t=self._t, kind=EventKind.PHASE, phase=phase))
