"""The rerun log of a run, fed by wire messages only (snapshots, plans, commands), so a local run, the simhost and a
`cooplift view` process on any machine record the same thing. The timeline `sim_time` is simulation time.

Entities (world ENU, z up, metres):
    world/waypoints               the box waypoints (static)
    world/box                     the box
    world/drones/<id>             each drone's pose (Transform3D); .../body its arms and four rotors
    world/ropes                   every hooked rope, coloured by tension (yellow light to red at twice the share),
                                  labelled with its drone
    world/trails/<id>             where each drone has been (the last 60 s)
    world/refs                    every drone's reference now (labelled)
    world/plans                   every drone's MPC predicted path (labelled)
    plots/force/<id>/{x,y,z}/{estimate,rope}   the observer's force estimate against the true rope force [N]
    plots/rotors/<id>/{1..4}      rotor forces [N]
    plots/solve_ms/<id>           QP solve time
    plots/tension_n/<id>          rope tension
    plots/box/height_m            box height
    plots/box/tilt_deg            a rigid payload's tilt from level (world/box is then oriented, its size)
    plots/wind/<id>/{x,y,z}       with [wind]: the wind's drag on each drone [N]; plots/wind/air_m_s the wind
(grouped by quantity, then drone: a view's contents are a path prefix, which holds every drone, joiners too)
    events                        phase, waypoint, join, hook, leave, ... as text
"""

from __future__ import annotations

from collections import deque
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cooplift.airframe import rotor_positions_m
from cooplift.scenario import Scenario
from cooplift.state import BOX_POS, POS, QUAT, quat_to_rotation
from cooplift.wire import Command, Plan, Snapshot

TIMELINE = "sim_time"
TRAIL_POINTS = 120  # the trail keeps this many points, one every TRAIL_EVERY ticks (60 s at the paper's 0.1 s)
TRAIL_EVERY = 5
FLUSH_TICKS = 50  # time series are sent in columns of this many ticks (one call each, not one per sample)
SLACK_GREY = (150, 150, 150)


def tension_colour(tension_n: float, full_n: float) -> tuple[int, int, int]:
    """Slack: grey; taut: yellow (light load) to red (twice the static share or more)."""
    if tension_n <= 1e-9:
        return SLACK_GREY
    s = min(tension_n / (2.0 * full_n), 1.0) if full_n > 0 else 1.0
    return 255, int(220 * (1.0 - s)), 0


def ground_patch(scenario: Scenario, margin_m: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """The ground shown under the mission: every waypoint and start, plus a margin (centre, half sizes; x, y)."""
    points = [w[:2] for w in scenario.plan.waypoints] + [d.start[:2] for d in scenario.drones]
    points += [e.join.start[:2] for e in scenario.events]
    if scenario.payload is not None:
        points.append(scenario.payload.start[:2])
    xy = np.array(points, dtype=float)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def blueprint() -> rrb.Blueprint:
    """The 3D view beside the plots."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="/world", name="lift"),
        rrb.Vertical(
            rrb.TimeSeriesView(origin="/plots/force", name="force estimate vs rope [N]"),
            rrb.TimeSeriesView(origin="/plots", contents=["/plots/tension_n/**", "/plots/box/**"],
                               name="rope tensions [N], box height [m], tilt [deg]"),
            rrb.TimeSeriesView(origin="/plots/rotors", name="rotor forces [N]"),
            rrb.TimeSeriesView(origin="/plots/solve_ms", name="QP solve time [ms]"),
            rrb.TimeSeriesView(origin="/plots/wind", name="wind drag [N], wind [m/s]"),
            rrb.TextLogView(origin="/events", name="events"),
        ),
        column_shares=[3, 2]))


class RunLog:
    """Logs one run to a rerun RecordingStream (a file, a viewer, or both)."""

    def __init__(self, scenario: Scenario, rec: rr.RecordingStream) -> None:
        self.s, self.rec = scenario, rec
        self.trails: dict[str, deque] = {}
        self.arm: dict[str, float] = {}
        self.series: dict[str, tuple[list[float], list[float]]] = {}  # entity -> (times, values), not yet sent
        self._ticks = 0
        p = scenario.payload
        n = max(len(scenario.drones), 1)
        self.share_n = (p.mass * scenario.sim.gravity / n) if p is not None else 0.0
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        centre, half = ground_patch(scenario)
        rec.log("world/waypoints", rr.Points3D(scenario.plan.waypoints, radii=0.03, colors=(60, 200, 60),
                                               labels=[str(k + 1) for k in range(len(scenario.plan.waypoints))]),
                static=True)
        self.hook_points = np.zeros((0, 3))  # a rigid payload's attach points [m; body frame]
        if p is not None and p.rigid:  # an oriented box of its size, its ropes to their hooks
            self.hook_points = np.array(scenario.hook_points())
            rec.log("world/box", rr.Boxes3D(half_sizes=[tuple(c / 2 for c in p.size)], colors=(200, 140, 60)),
                    static=True)
        else:
            rec.log("world/box", rr.Boxes3D(half_sizes=[(0.05, 0.05, 0.05)], colors=(200, 140, 60)), static=True)
        rec.log("world/ground", rr.Boxes3D(centers=[(*centre, -0.005)], half_sizes=[(*half, 0.005)],
                                           colors=(90, 90, 90, 60)), static=True)

    @classmethod
    def open(cls, scenario: Scenario, rrd: str | Path | None = None, stream: str | None = None,
             recording_id: str | None = None) -> RunLog:
        """Log to an .rrd file, to a viewer's gRPC proxy (stream: rerun+http://HOST:PORT/proxy), or both."""
        rec = rr.RecordingStream("cooplift", recording_id=recording_id)
        sinks = ([rr.FileSink(str(rrd))] if rrd is not None else []) + ([rr.GrpcSink(stream)] if stream else [])
        if not sinks:
            raise ValueError("a RunLog needs an .rrd path or a viewer to stream to")
        rec.set_sinks(*sinks, default_blueprint=blueprint())
        return cls(scenario, rec)

    def _body(self, drone_id: str, arm_m: float) -> None:
        """A drone's arms and rotors in its own frame (static)."""
        rotors = rotor_positions_m(arm_m).tolist()
        base = f"world/drones/{drone_id}"
        self.rec.log(f"{base}/body", rr.LineStrips3D([[rotors[0], rotors[2]], [rotors[1], rotors[3]]],
                                                     radii=arm_m * 0.08, colors=(40, 120, 230)), static=True)
        self.rec.log(f"{base}/rotors", rr.Points3D(rotors, radii=arm_m * 0.45, colors=(230, 230, 240),
                                                   labels=["1", "2", "3", "4"]), static=True)

    def tick(self, snap: Snapshot, plan: Plan | None, commands: dict[str, Command]) -> None:
        """One tick: the world at its start, the plan and the commands made from it."""
        rec = self.rec
        rec.set_time(TIMELINE, duration=snap.t_s)
        for e in snap.events + (plan.events if plan is not None else ()):
            rec.log("events", rr.TextLog(_describe(e), level="INFO"))
        box = None if snap.box is None else np.array(snap.box[BOX_POS])
        hooks_w = None
        if box is not None and snap.box_attitude is not None:
            qw, qx, qy, qz = snap.box_attitude[:4]
            rotation = quat_to_rotation(np.array(snap.box_attitude[:4]))
            hooks_w = box + self.hook_points @ rotation.T
            self._column("world/box", snap.t_s, centers=box, quaternions=(qx, qy, qz, qw))  # rerun: xyzw
            self._scalar("plots/box/tilt_deg", snap.t_s, float(np.degrees(np.arccos(min(1.0, rotation[2, 2])))))
        elif box is not None:
            self._column("world/box", snap.t_s, centers=box)
        if box is not None:
            self._scalar("plots/box/height_m", snap.t_s, box[2])
        refs = {r.id: r for r in plan.refs} if plan is not None else {}
        ropes, rope_colours, rope_ids, plans, plan_ids = [], [], [], [], []
        for k, i in enumerate(snap.ids):
            x = snap.states[k]
            if i not in self.arm:
                self.arm[i] = self._arm(i)
                self._body(i, self.arm[i])
                self.trails[i] = deque(maxlen=TRAIL_POINTS)
            pos, (qw, qx, qy, qz) = x[POS], x[QUAT]
            self._column(f"world/drones/{i}", snap.t_s, translation=pos, quaternion=(qx, qy, qz, qw))  # rerun: xyzw
            trail = self.trails[i]
            if snap.tick % TRAIL_EVERY == 0:
                trail.append(pos)
                if len(trail) > 1:
                    rec.log(f"world/trails/{i}", rr.LineStrips3D([list(trail)], radii=0.004,
                                                                 colors=(120, 160, 255)))
            rope = snap.rope_force_n[k]
            tension = float(np.linalg.norm(rope))
            if box is not None:
                if snap.hooked[k]:
                    ropes.append([pos, box if hooks_w is None else hooks_w[snap.hooks[k]]])
                    rope_colours.append(tension_colour(tension, self.share_n))
                    rope_ids.append(i)
                self._scalar(f"plots/tension_n/{i}", snap.t_s, tension)
            cmd = commands.get(i)
            if cmd is None:
                continue
            if cmd.plan_pos_m:
                plans.append(cmd.plan_pos_m)
                plan_ids.append(i)
            for axis, est, true in zip("xyz", cmd.force_estimate_n, rope, strict=True):
                self._scalar(f"plots/force/{i}/{axis}/estimate", snap.t_s, est)
                self._scalar(f"plots/force/{i}/{axis}/rope", snap.t_s, true)
            for r, f in enumerate(cmd.rotor_forces_n, start=1):
                self._scalar(f"plots/rotors/{i}/{r}", snap.t_s, f)
            self._scalar(f"plots/solve_ms/{i}", snap.t_s, cmd.solve_ms)
        if snap.wind_force_n:  # the wind's part of what each observer estimates, and the wind itself
            for k, i in enumerate(snap.ids):
                for axis, f in zip("xyz", snap.wind_force_n[k], strict=True):
                    self._scalar(f"plots/wind/{i}/{axis}", snap.t_s, f)
            for axis, w in zip("xyz", snap.wind_m_s or (0.0, 0.0, 0.0), strict=True):
                self._scalar(f"plots/wind/air_m_s/{axis}", snap.t_s, w)
        # one entity each for all ropes, references and plans: a call per tick, not per drone; labels name drones
        if box is not None:
            rec.log("world/ropes", rr.LineStrips3D(ropes, radii=0.004, colors=rope_colours, labels=rope_ids,
                                                   show_labels=False))
        if refs:
            rec.log("world/refs", rr.Points3D([r.pos_m for r in refs.values()], radii=0.015, colors=(255, 80, 200),
                                              labels=list(refs), show_labels=False))
        if plans:
            rec.log("world/plans", rr.LineStrips3D(plans, radii=0.003, colors=(255, 200, 0), labels=plan_ids,
                                                   show_labels=False))
        self._ticks += 1
        if self._ticks % FLUSH_TICKS == 0:
            self._send_series()

    def _scalar(self, entity: str, t_s: float, value: float) -> None:
        self._column(entity, t_s, scalars=value)

    def _column(self, entity: str, t_s: float, **fields) -> None:
        """One sample of an entity sent later in columns (poses: Transform3D; box: Boxes3D; else Scalars)."""
        times, values = self.series.setdefault(entity, ([], {}))
        times.append(t_s)
        for name, v in fields.items():
            values.setdefault(name, []).append(v)

    def _send_series(self) -> None:
        for entity, (times, values) in self.series.items():
            if not times:
                continue
            if "translation" in values:
                columns = rr.Transform3D.columns(**values)
            elif "centers" in values:
                columns = rr.Boxes3D.columns(**values)
            else:
                columns = rr.Scalars.columns(**values)
            self.rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, duration=times)], columns=columns)
        self.series = {}

    def _arm(self, drone_id: str) -> float:
        d = next((d for d in self.s.drones if d.id == drone_id), None)
        return (d.vehicle(self.s.vehicle) if d is not None else self.s.vehicle).arm

    def close(self, timeout_s: float = 10.0) -> str | None:
        """Send the rest and close; returns what went wrong (a viewer that is gone or too slow), or None. A run is
        never held up by its viewer for longer than timeout_s."""
        self._send_series()
        problem = None
        try:
            self.rec.flush(timeout_sec=timeout_s)
        except Exception as exc:  # rerun raises its own error types; a viewer that went away is not a failed run
            problem = f"the viewer did not take the end of the run within {timeout_s:g} s ({exc})"
        self.rec.disconnect()
        return problem


def _describe(e) -> str:
    parts = [e.kind.value] + [f"{k} {getattr(e, k)}" for k in ("id", "phase", "index", "error_m", "reason")
                              if getattr(e, k) is not None]
    return f"t = {e.t:.1f} s: " + ", ".join(str(p) for p in parts)
