"""The measured report of a run (CONTRACT.md), built from the wire messages alone: snapshots, plans and commands.

The local and the distributed runs feed the same Recorder the same messages, so their reports agree. Per tick:
`snapshot(s_k)` (join and leave events), `plan(p_k)` (the planner's events), then, once the world has stepped,
`tick(s_k, p_k, commands_k, s_k+1)` (the figures). Nothing per tick is kept but running sums; `Trace` keeps the
time series when asked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec
import numpy as np

from cooplift.airframe import motor_lag
from cooplift.geometry import body_shares
from cooplift.report import BoxReport, DroneReport, Outcome, Percentiles, Report, ShareSegment
from cooplift.scenario import Scenario
from cooplift.state import POS, QUAT, quat_floats, quat_to_rotation
from cooplift.wire import Clock, Command, Event, EventKind, Mode, Phase, Plan, Snapshot

AIRBORNE_Z_M = 0.02
BOX_AIRBORNE_Z_M = 0.05
ESTIMATE_GRACE_S = 2.0  # the force estimate is judged from this long after hooking (CONTRACT.md)


@dataclass
class DroneLog:
    """Running sums for one drone's report entry."""

    joined_at_s: float | None
    hooked_at_s: float | None
    left_at_s: float | None = None
    sq_track: float = 0.0
    n_track: int = 0
    max_tilt_deg: float = 0.0
    sq_dist: float = 0.0
    n_dist: int = 0
    tension_sum_n: float = 0.0
    sq_ext: float = 0.0  # with wind: against rope + drag, what the observer is meant to see
    wind_sum_n: float = 0.0  # |drag| and |rope + drag| summed over the judged ticks
    ext_sum_n: float = 0.0
    share_sum: float = 0.0
    n_share: int = 0
    sq_model: float = 0.0  # with [uncertainty]: against what the drone's model misses (see tick)
    sq_est_pos: float = 0.0  # the controller's state estimate against the truth, over the airborne ticks
    sq_est_att: float = 0.0
    n_est: int = 0


def tilts_deg(quats: np.ndarray) -> np.ndarray:
    """(n,) largest of |roll|, |pitch| [deg] of each (w, x, y, z) attitude in quats (n, 4)."""
    w, x, y, z = np.asarray(quats, dtype=float).T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    return np.rad2deg(np.maximum(np.abs(roll), np.abs(pitch)))


def attitude_error_deg(rpy_rad, quat) -> float:
    """[deg] the angle of the rotation from the truth (w, x, y, z) to the estimate (roll, pitch, yaw)."""
    w, x, y, z = quat_floats(*map(float, rpy_rad))  # (on floats: a tick records it for every drone)
    qw, qx, qy, qz = map(float, quat)
    return math.degrees(2.0 * math.acos(min(abs(w * qw + x * qx + y * qy + z * qz), 1.0)))


def _percentiles(values: list[float]) -> Percentiles:
    if not values:
        return Percentiles()
    a = np.array(values)
    return Percentiles(p50=float(np.median(a)), p99=float(np.percentile(a, 99)), max=float(a.max()))


def _rms(sq: float, n: int) -> float | None:
    return float(np.sqrt(sq / n)) if n else None


@dataclass
class Recorder:
    """Everything the report needs, accumulated tick by tick.

    Load shares are taken while every drone of the team is hooked, the box is airborne and no formation change is
    in progress (a load being taken up or given back is not a share)."""

    scenario: Scenario
    drones: dict[str, DroneLog] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    fallbacks: int = 0
    soft_limit_ticks: int = 0
    min_sep: float = np.inf
    box_max_z: float = 0.0
    box_min_cruise_z: float | None = None  # the box's lowest point in the cruise phase [m]
    waypoint_errors: list[float] = field(default_factory=list)
    segments: dict[tuple[str, ...], dict] = field(default_factory=dict)  # load shares per hooked team
    max_ref_speed: float = 0.0
    _last_refs: dict[str, np.ndarray] = field(default_factory=dict)
    _models: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    _thrust: dict[str, float] = field(default_factory=dict)  # with a motor lag: each drone's total rotor force [N]
    tilt_sq_sum: float = 0.0  # a rigid payload's tilt in the cruise [deg^2], summed over ticks
    tilt_n: int = 0
    tilt_max: float = 0.0
    heading_max: float = 0.0

    def __post_init__(self) -> None:
        self.waypoints_total = len(self.scenario.plan.waypoints)  # a goal sent at run time may change it
        hooked_at = 0.0 if self.scenario.payload is not None else None
        self.drones = {d.id: DroneLog(None, hooked_at) for d in self.scenario.drones}

    def _event(self, e: Event) -> None:
        self.events.append({"t": round(e.t, 6), **{k: v for k, v in msgspec.to_builtins(e).items() if k != "t"}})

    def snapshot(self, s: Snapshot) -> None:
        """The simhost's events of this tick (join, leave)."""
        for e in s.events:
            if e.kind == EventKind.JOIN:
                self.drones[e.id] = DroneLog(s.t_s, None)
            elif e.kind == EventKind.LEAVE and e.id in self.drones:
                self.drones[e.id].left_at_s = s.t_s
            self._event(e)

    def plan(self, p: Plan) -> None:
        """The planner's events of this tick."""
        self.waypoints_total = p.waypoints_total
        for e in p.events:
            if e.kind == EventKind.HOOKED and e.id in self.drones:
                self.drones[e.id].hooked_at_s = p.t_s
            elif e.kind == EventKind.WAYPOINT:
                self.waypoint_errors.append(e.error_m)
            self._event(e)

    def tick(self, before: Snapshot, plan: Plan, commands: dict[str, Command], after: Snapshot) -> None:
        """One tick: the world was `before` when the plan and the commands were made and is `after` now."""
        for c in commands.values():
            self.solve_ms.append(c.solve_ms)
            self.step_ms.append(c.step_ms)
            self.fallbacks += c.fallback
            self.soft_limit_ticks += c.soft_violation > 1e-6
        t, dt = before.t_s, self.scenario.sim.control_dt
        refs = dict(zip([r.id for r in plan.refs], np.array([r.pos_m for r in plan.refs]).reshape(-1, 3),
                        strict=True))  # (rows of one array: per-drone arrays were most of a tick at 64 drones)
        states = np.array(after.states).reshape(-1, 13)
        truth_of = dict(zip(before.ids, before.states, strict=True))  # (ids.index per drone: N^2 at 64 drones)
        pos = states[:, POS]
        airborne = pos[:, 2] > AIRBORNE_Z_M
        rope = np.array(after.rope_force_n).reshape(-1, 3)
        tension = np.linalg.norm(rope, axis=1)
        drag = np.array(after.wind_force_n).reshape(-1, 3) if after.wind_force_n else None
        self._ref_speeds(refs, dt)
        payload = self.scenario.payload is not None
        tilts = tilts_deg(states[:, QUAT]).tolist()
        judged = [(k, i) for k, i in enumerate(after.ids) if airborne[k] and i in refs]
        at_ref = np.array([truth_of[i][POS] for _, i in judged]).reshape(-1, 3)  # (where each was at the ref's tick)
        track = np.sum((at_ref - np.array([refs[i] for _, i in judged]).reshape(-1, 3)) ** 2, axis=1).tolist()
        for (k, i), sq_track, pos_at_ref in zip(judged, track, at_ref, strict=True):
            log = self.drones[i]
            log.sq_track += sq_track
            log.n_track += 1
            log.max_tilt_deg = max(log.max_tilt_deg, tilts[k])
            c = commands.get(i)
            if c is not None and c.estimate_pos_m is not None and c.estimate_att_rad is not None:
                e_x, e_y, e_z = c.estimate_pos_m
                p_x, p_y, p_z = pos_at_ref.tolist()
                d_x, d_y, d_z = e_x - p_x, e_y - p_y, e_z - p_z
                log.sq_est_pos += d_x * d_x + d_y * d_y + d_z * d_z
                log.sq_est_att += attitude_error_deg(c.estimate_att_rad, truth_of[i][QUAT]) ** 2
                log.n_est += 1
            if payload:  # judged from ESTIMATE_GRACE_S after hooking (CONTRACT.md)
                start = None if log.hooked_at_s is None else log.hooked_at_s + ESTIMATE_GRACE_S
            else:  # no rope: the estimate should read zero from ESTIMATE_GRACE_S after the drone starts
                start = (log.joined_at_s or 0.0) + ESTIMATE_GRACE_S
            if start is not None and t >= start and c is not None:
                self._judge_estimate(log, i, c, truth_of[i], rope[k], float(tension[k]),
                                     None if drag is None else drag[k])
        if airborne.any() and len(after.ids) > 1:
            d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
            either = airborne[:, None] | airborne[None, :]
            np.fill_diagonal(either, False)
            if either.any():
                self.min_sep = min(self.min_sep, float(d[either].min()))
        if not payload:
            return
        self.box_max_z = max(self.box_max_z, float(after.box[2]))
        if plan.phase == Phase.CRUISE:
            z = float(after.box[2])
            self.box_min_cruise_z = z if self.box_min_cruise_z is None else min(self.box_min_cruise_z, z)
        team = [k for k, f in enumerate(after.failsafe) if not f]
        ids = tuple(after.ids[k] for k in team)
        total = tension[team].sum()
        lifted = after.box[2] - self.scenario.payload.rest_height_m > BOX_AIRBORNE_Z_M  # (its lowest point)
        body = after.box_attitude is not None
        if body:
            self._body_tick(after, plan)
            pull = np.maximum(-np.asarray(after.rope_force_n, dtype=float)[team, 2], 0.0)  # (what holds the weight:
            total = pull.sum()  # the statics' shares are of it)
        if all(after.hooked[k] for k in team) and plan.steady and lifted and total > 0:
            shares = pull / total if body else tension[team] / total
            seg = self.segments.setdefault(ids, {"from_s": t, "n": 0, "sums": np.zeros(len(ids))})
            if body and "predicted" not in seg:
                seg["predicted"] = self._predicted_shares(after, team)
            seg["to_s"], seg["n"], seg["sums"] = t, seg["n"] + 1, seg["sums"] + shares
            if plan.phase == Phase.CRUISE:
                for k, i in enumerate(ids):
                    self.drones[i].share_sum += float(shares[k])
                    self.drones[i].n_share += 1

    def _ref_speeds(self, refs: dict[str, np.ndarray], dt: float) -> None:
        """The fastest any reference has moved from one tick to the next (max_ref_speed)."""
        for i, r in refs.items():
            if i in self._last_refs:
                self.max_ref_speed = max(self.max_ref_speed, float(np.linalg.norm(r - self._last_refs[i])) / dt)
            self._last_refs[i] = r

    def _judge_estimate(self, log: DroneLog, drone_id: str, c: Command, truth, rope_n: np.ndarray,
                        tension_n: float, drag_n: np.ndarray | None) -> None:
        """A drone's force estimate against the rope's pull (and the wind's, the model's error) over a tick."""
        estimate = np.array(c.force_estimate_n)
        log.sq_dist += float(np.sum((estimate - rope_n) ** 2))
        log.n_dist += 1
        log.tension_sum_n += tension_n
        if self._model_error(drone_id) is not None:
            missed = self._missed_n(drone_id, c, truth, rope_n + (drag_n if drag_n is not None else 0.0))
            log.sq_model += float(np.sum((estimate - missed) ** 2))
        if drag_n is not None:
            external = rope_n + drag_n
            log.sq_ext += float(np.sum((estimate - external) ** 2))
            log.wind_sum_n += float(np.linalg.norm(drag_n))
            log.ext_sum_n += float(np.linalg.norm(external))

    def _body_tick(self, after: Snapshot, plan: Plan) -> None:
        """A rigid payload's tilt and heading in the cruise, and its attitude now."""
        q = np.asarray(after.box_attitude[:4])
        if plan.phase != Phase.CRUISE:
            return
        r = quat_to_rotation(q)
        tilt = float(np.degrees(np.arccos(np.clip(r[2, 2], -1.0, 1.0))))
        yaw = float(np.arctan2(r[1, 0], r[0, 0]))
        self.tilt_sq_sum += tilt * tilt
        self.tilt_n += 1
        self.tilt_max = max(self.tilt_max, tilt)
        if plan.steady:  # (against the heading the planner holds it at; a turn in progress is not an error)
            held = plan.heading_rad or 0.0
            error = abs(float(np.degrees(np.arctan2(np.sin(yaw - held), np.cos(yaw - held)))))
            self.heading_max = max(self.heading_max, error)

    def _predicted_shares(self, after: Snapshot, team: list[int]) -> dict[str, float]:
        """The statics' shares (geometry.body_shares) of the body's weight for this team's hooks."""
        p = self.scenario.payload
        points = np.array(self.scenario.hook_points())
        hooks = [after.hooks[k] for k in team]
        try:
            pulls = body_shares(p, points[hooks], self.scenario.sim.gravity)
        except ValueError:  # (no level hold for this team: nothing to predict)
            return {}
        return {after.ids[k]: float(v / pulls.sum()) for k, v in zip(team, pulls, strict=True)}

    def _model_error(self, drone_id: str) -> tuple[float, float, float] | None:
        """(model mass / true mass, true rotor force / commanded, its motor time constant [s]) of a drone whose
        model is off, else None."""
        s = self.scenario
        if not (s.uncertainty.mass or s.uncertainty.thrust):
            return None
        if drone_id not in self._models:
            true = s.vehicles().get(drone_id, s.vehicle)
            model, gain = s.uncertainty.model_of(true, s.sim.seed, drone_id)
            self._models[drone_id] = (model.mass / true.mass, gain, true.motor_time_constant_s)
        return self._models[drone_id]

    def _missed_n(self, drone_id: str, cmd: Command, truth, external_n: np.ndarray) -> np.ndarray:
        """(3,) [N; world ENU] the force a drone's model must be told to explain its true acceleration: the
        external force seen through the wrong mass, plus the thrust the wrong rotor gain adds
        (m_model a_true - T R e_z + m_model g e_z, a_true from the truth, T the commanded rotor force through the
        motor lag; = external_n with no model error)."""
        ratio, gain, _ = self._model_error(drone_id)
        axis = quat_to_rotation(np.asarray(truth)[QUAT])[:, 2]
        felt = self._felt_thrust_n(drone_id, cmd)  # (the controller's model knows the lag: it is told this too)
        return ratio * (external_n + gain * felt * axis) - felt * axis

    def _felt_thrust_n(self, drone_id: str, cmd: Command) -> float:
        """[N] the total rotor force over the tick the command flew, through the vehicle's motor lag (its mean,
        as the simulator integrates it; the controller's own model of the lag does the same)."""
        tau = self._model_error(drone_id)[2]
        total = float(np.sum(cmd.rotor_forces_n))
        if tau <= 0.0:
            return total
        decay, mean_gain = motor_lag(self.scenario.sim.control_dt, tau)
        now = self._thrust.get(drone_id, total)
        self._thrust[drone_id] = total + decay * (now - total)
        return now + mean_gain * (total - now)

    def report(self, final: Snapshot, outcome: Outcome, wall_s: float, *, mode: Mode, clock: Clock,
               pids: dict[str, int] | None = None) -> Report:
        """The report (CONTRACT.md), with the world as it is in `final`."""
        s = self.scenario
        drones = {}
        for i, log in self.drones.items():
            entry = DroneReport(
                tracking_rmse_m=_rms(log.sq_track, log.n_track), max_tilt_deg=log.max_tilt_deg,
                load_share=log.share_sum / log.n_share if log.n_share else None,
                disturbance_rmse_n=_rms(log.sq_dist, log.n_dist),
                mean_rope_tension_n=log.tension_sum_n / log.n_dist if log.n_dist else None,
                joined_at_s=log.joined_at_s, hooked_at_s=log.hooked_at_s,
                estimate_rmse_pos_m=_rms(log.sq_est_pos, log.n_est),
                estimate_rmse_att_deg=_rms(log.sq_est_att, log.n_est),
                sensors=s.sensors_of(i).preset, estimator=s.controller.estimator_for(s.sensors_of(i)))
            if s.wind is not None:  # the observer sees rope and wind as one force: how much of it was wind
                entry.disturbance_rmse_vs_rope_and_wind_n = _rms(log.sq_ext, log.n_dist)
                entry.mean_wind_force_n = log.wind_sum_n / log.n_dist if log.n_dist else None
                entry.wind_share_of_estimate = log.wind_sum_n / log.ext_sum_n if log.ext_sum_n > 0 else None
            if self._model_error(i) is not None:
                entry.disturbance_rmse_vs_model_n = _rms(log.sq_model, log.n_dist)
            if log.left_at_s is not None:
                entry.left_at_s = log.left_at_s
            if pids is not None and i in pids:
                entry.pid = pids[i]
            drones[i] = entry
        final_state = {i: list(x) for i, x in zip(final.ids, final.states, strict=True)}
        if s.payload is not None:
            final_state = {"box": list(final.box), **final_state}
            box = BoxReport(waypoint_errors_m=self.waypoint_errors, max_height_m=self.box_max_z,
                            min_height_cruise_m=self.box_min_cruise_z, final_position_m=list(final.box[:3]),
                            landed=bool(final.box[2] - s.payload.rest_height_m <= 0.01))
            if final.box_attitude is not None:
                rms = float(np.sqrt(self.tilt_sq_sum / self.tilt_n)) if self.tilt_n else None
                box = msgspec.structs.replace(
                    box, tilt_rms_deg=rms, tilt_max_deg=self.tilt_max if self.tilt_n else None,
                    heading_error_max_deg=self.heading_max if self.tilt_n else None,
                    final_attitude=list(final.box_attitude[:4]))
                final_state["box"] = list(final.box) + list(final.box_attitude)
        else:
            box = BoxReport(waypoint_errors_m=self.waypoint_errors, virtual=True)
        return Report(
            scenario=s.name, mode=mode, clock=clock,
            ok=outcome.ok, failure=outcome.failure, status=outcome.status, signal=outcome.signal,
            sim_time_s=final.t_s, wall_time_s=wall_s, realtime_factor=final.t_s / wall_s if wall_s > 0 else None,
            waypoints_reached=len(self.waypoint_errors), waypoints_total=self.waypoints_total,
            box=box, drones=drones,
            min_separation_m=self.min_sep if np.isfinite(self.min_sep) else None,
            max_reference_speed_m_s=self.max_ref_speed,
            solve_ms=_percentiles(self.solve_ms), step_ms=_percentiles(self.step_ms),
            solver_fallbacks=self.fallbacks, soft_limit_ticks=self.soft_limit_ticks,
            deadline_misses=final.deadline_misses, rejected_messages=final.rejected_messages,
            load_share_segments=[
                ShareSegment(team=list(team), from_s=seg["from_s"], to_s=seg["to_s"],
                             shares=dict(zip(team, (seg["sums"] / seg["n"]).tolist(), strict=True)),
                             **({"predicted": seg["predicted"]} if seg.get("predicted") else {}))
                for team, seg in self.segments.items()],
            events=self.events, final_state=final_state)


class Trace:
    """Per-tick time series of a run (opt-in), saved as one .npz: for each body its times and states (a rigid
    payload's attitude too, box/attitude), and for each drone its reference, rotor forces, rope force (mean over the
    tick) and force estimate."""

    def __init__(self) -> None:
        self.series: dict[str, list] = {}

    def add(self, key: str, value) -> None:
        self.series.setdefault(key, []).append(np.array(value, dtype=float))

    def tick(self, plan: Plan, commands: dict[str, Command], after: Snapshot) -> None:
        if after.box is not None:
            self.add("box/t_s", after.t_s)
            self.add("box/state", after.box)
        if after.box_attitude is not None:  # a rigid payload: quaternion (w, x, y, z) and body rates [rad/s]
            self.add("box/attitude", after.box_attitude)
        for k, i in enumerate(after.ids):
            ref, cmd = plan.ref(i), commands.get(i)
            if ref is None or cmd is None:  # a drone its failsafe flies: no reference, no agent command
                continue
            self.add(f"{i}/t_s", after.t_s)
            self.add(f"{i}/state", after.states[k])
            self.add(f"{i}/ref_m", ref.pos_m)
            self.add(f"{i}/rotor_forces_n", cmd.rotor_forces_n)
            self.add(f"{i}/rope_force_n", after.rope_force_n[k])
            self.add(f"{i}/force_estimate_n", cmd.force_estimate_n)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.series.items()}
