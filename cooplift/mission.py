"""The mission in one process (`cooplift run --local`): simhost world + one controller per drone + the planner,
wired tick by tick with the same pure steps the distributed roles use, and the measured report (CONTRACT.md).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from agents.controller import Controller, DroneController
from cooplift.scenario import Scenario
from cooplift.state import POS, QUAT, VEL, quat_to_euler
from planner.formation import check_formations
from planner.planner import Observation, Planner, PlanStep
from simhost.world import TickResult, World

AIRBORNE_Z_M = 0.02
BOX_AIRBORNE_Z_M = 0.05
LOST_TILT_DEG = 60.0  # a drone tilted past this has lost control: the mission fails


@dataclass
class DroneLog:
    """Running sums for one drone's report entry."""

    joined_at_s: float | None
    hooked_at_s: float | None
    sq_track: float = 0.0
    n_track: int = 0
    max_tilt_deg: float = 0.0
    sq_dist: float = 0.0
    n_dist: int = 0
    tension_sum_n: float = 0.0
    share_sum: float = 0.0
    n_share: int = 0


@dataclass
class Recorder:
    """Everything the report needs, accumulated tick by tick (no per-tick history is kept).

    Load shares are taken while every drone of the team is hooked, the box is airborne and no formation change is
    in progress (a load being taken up or given back is not a share)."""

    drones: dict[str, DroneLog] = field(default_factory=dict)
    events: list[dict] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    step_ms: list[float] = field(default_factory=list)
    fallbacks: int = 0
    soft_limit_ticks: int = 0
    min_sep: float = np.inf
    box_max_z: float = 0.0
    waypoint_errors: list[float] = field(default_factory=list)
    segments: dict[tuple[str, ...], dict] = field(default_factory=dict)  # load shares per hooked team
    max_ref_speed: float = 0.0
    _last_refs: dict[str, np.ndarray] = field(default_factory=dict)

    def tick(self, t: float, world: World, plan: PlanStep, estimates: dict[str, np.ndarray],
             result: TickResult, cruising: bool, pos_at_ref: np.ndarray) -> None:
        """One tick, after the world stepped; pos_at_ref (N, 3) are the positions at the time of the references."""
        ids = world.ids
        pos = world.states[:, POS]
        airborne = pos[:, 2] > AIRBORNE_Z_M
        tension = np.linalg.norm(result.rope_force_mean_n, axis=1)
        hooked = [world.is_hooked(i) for i in ids]
        dt = world.control_dt
        for i in ids:
            if i in self._last_refs:
                self.max_ref_speed = max(self.max_ref_speed,
                                         float(np.linalg.norm(plan.refs_m[i] - self._last_refs[i])) / dt)
            self._last_refs[i] = plan.refs_m[i]
        for k, i in enumerate(ids):
            log = self.drones[i]
            if airborne[k]:
                log.sq_track += float(np.sum((pos_at_ref[k] - plan.refs_m[i]) ** 2))
                log.n_track += 1
                tilt = np.rad2deg(np.abs(quat_to_euler(world.states[k, QUAT])[:2]).max())
                log.max_tilt_deg = max(log.max_tilt_deg, float(tilt))
                if world.payload is not None:  # judged from 2 s after hooking (CONTRACT.md)
                    start = None if log.hooked_at_s is None else log.hooked_at_s + 2.0
                else:  # no rope: the estimate should read zero from 2 s after the drone starts
                    start = (log.joined_at_s or 0.0) + 2.0
                if start is not None and t >= start:
                    log.sq_dist += float(np.sum((estimates[i] - result.rope_force_mean_n[k]) ** 2))
                    log.n_dist += 1
                    log.tension_sum_n += float(tension[k])
        if airborne.any() and len(ids) > 1:
            d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
            either = airborne[:, None] | airborne[None, :]
            np.fill_diagonal(either, False)
            if either.any():
                self.min_sep = min(self.min_sep, float(d[either].min()))
        if world.payload is None:
            return
        self.box_max_z = max(self.box_max_z, float(world.box[2]))
        total = tension.sum()
        if all(hooked) and plan.steady and world.box[2] > BOX_AIRBORNE_Z_M and total > 0:
            shares = tension / total
            seg = self.segments.setdefault(tuple(ids), {"from_s": t, "n": 0, "sums": np.zeros(len(ids))})
            seg["to_s"], seg["n"], seg["sums"] = t, seg["n"] + 1, seg["sums"] + shares
            if cruising:
                for k, i in enumerate(ids):
                    self.drones[i].share_sum += float(shares[k])
                    self.drones[i].n_share += 1


def _observe(world: World) -> Observation:
    pos = {i: world.states[k, POS].copy() for k, i in enumerate(world.ids)}
    vel = {i: world.states[k, VEL].copy() for k, i in enumerate(world.ids)}
    box = world.box if world.payload is not None else None
    return Observation(world.t_s, pos, vel, None if box is None else box[:3].copy(),
                       None if box is None else box[3:].copy())


def _percentiles(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = np.array(values)
    return {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def _rms(sq: float, n: int) -> float | None:
    return float(np.sqrt(sq / n)) if n else None


class Trace:
    """Per-tick time series of a run (opt-in), saved as one .npz: for each body its times and states, and for each
    drone its reference, rotor forces, rope force (mean over the tick) and force estimate."""

    def __init__(self) -> None:
        self.series: dict[str, list] = {}

    def add(self, key: str, value) -> None:
        self.series.setdefault(key, []).append(np.array(value, dtype=float))

    def tick(self, t_after: float, world: World, plan: PlanStep, outputs: dict, result: TickResult) -> None:
        if world.payload is not None:
            self.add("box/t_s", t_after)
            self.add("box/state", world.box)
        for k, i in enumerate(world.ids):
            self.add(f"{i}/t_s", t_after)
            self.add(f"{i}/state", world.states[k])
            self.add(f"{i}/ref_m", plan.refs_m[i])
            self.add(f"{i}/rotor_forces_n", outputs[i].rotor_forces_n)
            self.add(f"{i}/rope_force_n", result.rope_force_mean_n[k])
            self.add(f"{i}/force_estimate_n", outputs[i].force_estimate_n)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.stack(v) for k, v in self.series.items()}


class LocalMission:
    """World, controllers and planner in one process; `run` flies the scenario and returns the report."""

    def __init__(self, scenario: Scenario, source: str = "<scenario>",
                 controller_factory: Callable[..., DroneController] = Controller, trace: bool = False) -> None:
        """controller_factory(vehicle, gravity, control_dt, controller_config) builds each drone's controller;
        trace keeps per-tick time series in self.trace (see Trace)."""
        self.trace = Trace() if trace else None
        check_formations(scenario, source)
        self.s = scenario
        self.make_controller = controller_factory
        self.world = World.from_scenario(scenario)
        g, dt = scenario.sim.gravity, scenario.sim.control_dt
        self.controllers = {d.id: controller_factory(d.vehicle(scenario.vehicle), g, dt, scenario.controller)
                            for d in scenario.drones}
        box_start = scenario.payload.start if scenario.payload else _centre(scenario)
        self.planner = Planner(scenario.plan, scenario.payload, g, dt, box_start,
                               {d.id: np.array(d.start) for d in scenario.drones})
        self.rec = Recorder(drones={d.id: DroneLog(None, 0.0 if scenario.payload else None)
                                    for d in scenario.drones})
        self._pending_events = list(scenario.events)

    @property
    def phase(self) -> str:
        return self.planner.phase

    @property
    def waypoint(self) -> int:
        """Index of the waypoint being approached."""
        return self.planner.wp

    def _apply_events(self, t: float) -> None:
        while self._pending_events and self._pending_events[0].at <= t + 1e-9:
            e = self._pending_events.pop(0).join
            vehicle = self.s.vehicle
            self.planner.join(e.id, np.array(e.start))  # first: it refuses before anything changes
            self.world.add_drone(e.id, vehicle, e.start, hooked=False)
            self.controllers[e.id] = self.make_controller(vehicle, self.s.sim.gravity, self.s.sim.control_dt,
                                                          self.s.controller)
            self.rec.drones[e.id] = DroneLog(t, None)
            self.rec.events.append({"t": round(t, 6), "kind": "join", "id": e.id})

    def _plan_events(self, t: float, plan: PlanStep) -> None:
        for ev in plan.events:
            if ev["kind"] == "hooked":
                if self.world.payload is not None:
                    self.world.hook(ev["id"])
                self.rec.drones[ev["id"]].hooked_at_s = t
            if ev["kind"] == "waypoint":
                self.rec.waypoint_errors.append(ev["error_m"])
            self.rec.events.append({"t": round(t, 6), **ev})

    def run(self, on_tick: Callable[[LocalMission, float], None] | None = None) -> dict:
        """Fly until done, failed, timed out or interrupted; returns the report."""
        world = self.world
        wall0 = time.perf_counter()
        n_ticks = round(self.s.sim.duration / self.s.sim.control_dt)
        try:
            ok, failure = self._fly(n_ticks, on_tick)
        except KeyboardInterrupt:  # Ctrl-C: stop, and still report what was measured
            ok, failure = False, f"interrupted at t = {world.t_s:.1f} s"
        return self._report(ok, failure, time.perf_counter() - wall0)

    def _fly(self, n_ticks: int, on_tick) -> tuple[bool, str | None]:
        s, world, rec = self.s, self.world, self.rec
        failure, ok = None, False
        for _ in range(n_ticks):
            t = world.t_s
            self._apply_events(t)
            plan = self.planner.step(_observe(world))
            self._plan_events(t, plan)
            if plan.done:
                ok = len(rec.waypoint_errors) == len(s.plan.waypoints)
                failure = None if ok else "the plan ended before every waypoint was reached"
                break
            forces, estimates, outputs = np.empty((len(world.ids), 4)), {}, {}
            pos_at_ref = world.states[:, POS].copy()  # where the drones were when given these references
            for k, i in enumerate(world.ids):
                out = self.controllers[i].step(world.states[k], plan.refs_m[i], t, ref_vel_m_s=plan.vels_m_s[i])
                forces[k] = out.rotor_forces_n
                estimates[i] = out.force_estimate_n
                outputs[i] = out
                rec.solve_ms.append(out.solve_ms)
                rec.step_ms.append(out.step_ms)
                rec.fallbacks += out.fallback
                rec.soft_limit_ticks += out.soft_violation > 1e-6
            result = world.step(forces)
            rec.tick(t, world, plan, estimates, result, plan.phase == "cruise", pos_at_ref)
            if self.trace is not None:
                self.trace.tick(world.t_s, world, plan, outputs, result)
            failure = self._check(world)
            if failure:
                break
            if on_tick:
                on_tick(self, world.t_s)
        else:
            failure = (f"timeout: waypoint {min(self.waypoint + 1, len(s.plan.waypoints))} of "
                       f"{len(s.plan.waypoints)} not reached within sim.duration = {s.sim.duration:g} s "
                       f"(phase {self.phase})" if self.waypoint < len(s.plan.waypoints)
                       else f"timeout: the mission did not finish {self.phase} within sim.duration = "
                            f"{s.sim.duration:g} s")
        return ok and failure is None, failure

    def _check(self, world: World) -> str | None:
        if not np.all(np.isfinite(world.states)) or not np.all(np.isfinite(world.box)):
            return f"non-finite state at t = {world.t_s:.1f} s"
        for k, i in enumerate(world.ids):
            tilt = np.rad2deg(np.abs(quat_to_euler(world.states[k, QUAT])[:2]).max())
            if tilt > LOST_TILT_DEG:
                return f"drone {i} lost control at t = {world.t_s:.1f} s (tilt {tilt:.0f} deg)"
        return None

    def _report(self, ok: bool, failure: str | None, wall_s: float) -> dict:
        s, world, rec = self.s, self.world, self.rec
        drones = {}
        for i, log in rec.drones.items():
            tension = log.tension_sum_n / log.n_dist if log.n_dist else None
            drones[i] = {
                "tracking_rmse_m": _rms(log.sq_track, log.n_track),
                "max_tilt_deg": log.max_tilt_deg,
                "load_share": log.share_sum / log.n_share if log.n_share else None,
                "disturbance_rmse_n": _rms(log.sq_dist, log.n_dist),
                "mean_rope_tension_n": tension,
                "joined_at_s": log.joined_at_s,
                "hooked_at_s": log.hooked_at_s,
            }
        final = {i: world.states[k].tolist() for k, i in enumerate(world.ids)}
        if world.payload is not None:
            final = {"box": world.box.tolist(), **final}
            box = {"max_height_m": rec.box_max_z, "final_position_m": world.box[:3].tolist(),
                   "waypoint_errors_m": rec.waypoint_errors, "landed": bool(world.box[2] <= 0.01)}
        else:
            box = {"virtual": True, "waypoint_errors_m": rec.waypoint_errors}
        return {
            "scenario": s.name, "mode": "local", "clock": "lockstep",
            "ok": ok, "failure": failure,
            "sim_time_s": world.t_s, "wall_time_s": wall_s,
            "realtime_factor": world.t_s / wall_s if wall_s > 0 else None,
            "waypoints_reached": len(rec.waypoint_errors), "waypoints_total": len(s.plan.waypoints),
            "box": box,
            "drones": drones,
            "min_separation_m": rec.min_sep if np.isfinite(rec.min_sep) else None,
            "max_reference_speed_m_s": rec.max_ref_speed,
            "solve_ms": _percentiles(rec.solve_ms),
            "step_ms": _percentiles(rec.step_ms),
            "solver_fallbacks": rec.fallbacks, "soft_limit_ticks": rec.soft_limit_ticks,
            "deadline_misses": 0, "rejected_messages": 0,
            "load_share_segments": [
                {"team": list(team), "from_s": seg["from_s"], "to_s": seg["to_s"],
                 "shares": dict(zip(team, (seg["sums"] / seg["n"]).tolist(), strict=True))}
                for team, seg in rec.segments.items()],
            "events": rec.events,
            "final_state": final,
        }


def _centre(s: Scenario) -> tuple[float, float, float]:
    """Without a payload, the formation's virtual box starts under the drones' centroid."""
    c = np.mean([d.start for d in s.drones], axis=0)
    return float(c[0]), float(c[1]), 0.0


def run_local(scenario: Scenario, on_tick=None,
              controller_factory: Callable[..., DroneController] = Controller) -> dict:
    return LocalMission(scenario, controller_factory=controller_factory).run(on_tick)
