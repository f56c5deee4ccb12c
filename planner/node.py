"""The planner's role step: a world Snapshot in, a Plan out (every drone's Reference, the phase, the events).

It turns the simhost's join and leave events into team changes of the pure Planner and sees only the team (drones
whose failsafe has taken over are not its business)."""

from __future__ import annotations

import msgspec
import numpy as np

from cooplift.geometry import initial_hooks_of, lift_of, separation_m
from cooplift.planner.planner import Observation, Planner
from cooplift.scenario import Scenario
from cooplift.state import BOX_POS, BOX_VEL, DRONE_DIM, POS, VEL
from cooplift.wire import EventKind, Goal, GoalReply, Plan, Reference, Snapshot


def box_start(s: Scenario) -> tuple[float, float, float]:
    """The box's start, or without a payload the formation's virtual box under the drones' centroid."""
    if s.payload is not None:
        return s.payload.start
    c = np.mean([d.start for d in s.drones], axis=0)
    return float(c[0]), float(c[1]), 0.0


class PlannerNode:
    def __init__(self, scenario: Scenario) -> None:
        self.s = scenario
        p = scenario.payload
        self.rest = np.array([0.0, 0.0, p.rest_height_m if p is not None else 0.0])  # (a rigid payload's centre of
        # mass above its box point, the bottom centre, which the planner steers: on the ground it is at z = 0)
        plan = scenario.plan
        rigid = {}
        if p is not None and p.rigid:
            plan = msgspec.structs.replace(plan, waypoints=tuple(tuple((np.array(w) - self.rest).tolist())
                                                                 for w in plan.waypoints))
            rigid = dict(hook_points=np.array(scenario.hook_points()),
                         hook_of=initial_hooks_of(scenario),
                         rope_m={d.id: d.rope_length for d in scenario.drones if d.rope_length is not None})
        self.planner = Planner(plan, p, scenario.sim.gravity, scenario.sim.control_dt,
                               box_start(scenario), {d.id: np.array(d.start) for d in scenario.drones},
                               separation_m(scenario), lift_of(scenario), scenario.position_noise_m, **rigid)
        self.rejected = 0  # messages the process around it has rejected (reported in every Plan)

    def step(self, snap: Snapshot) -> Plan:
        p = self.planner
        for e in snap.events:
            if e.kind == EventKind.JOIN and e.id in snap.ids:
                pos = np.array(snap.states[snap.ids.index(e.id)][POS])
                try:
                    p.join(e.id, pos)
                except ValueError:  # the simhost admitted what the planner cannot fly: it stays on the ground
                    p.parked[e.id] = pos
            elif e.kind == EventKind.LEAVE and (e.id in p.ids or e.id in p.approaching):
                p.leave(e.id)
        team = [(i, x) for i, x, f in zip(snap.ids, snap.states, snap.failsafe, strict=True) if not f]
        ids, states = [i for i, _ in team], np.array([x for _, x in team]).reshape(-1, DRONE_DIM)
        box = None if snap.box is None else np.array(snap.box)
        pos, vel = dict(zip(ids, states[:, POS], strict=True)), dict(zip(ids, states[:, VEL], strict=True))  # (rows)
        obs = Observation(snap.t_s, pos, vel,
                          None if box is None else box[BOX_POS] - self.rest, None if box is None else box[BOX_VEL],
                          None if snap.box_attitude is None else np.array(snap.box_attitude))
        step = p.step(obs)
        refs = tuple(Reference(tick=snap.tick, t_s=snap.t_s, id=i, pos_m=tuple(r.tolist()),
                               vel_m_s=tuple(step.vels_m_s[i].tolist())) for i, r in step.refs_m.items())
        return Plan(tick=snap.tick, t_s=snap.t_s, phase=step.phase, waypoint=step.waypoint,
                    waypoints_total=len(p.waypoints), refs=refs, events=tuple(step.events), steady=step.steady,
                    done=step.done, rejected=self.rejected, heading_rad=p.heading if p.rigid else None)

    def missing(self, snap: Snapshot) -> list[str]:
        """Team drones the snapshot should hold (flown by agents) but does not, and that are not leaving in it."""
        team = set(snap.team)
        leaving = {e.id for e in snap.events if e.kind == EventKind.LEAVE}
        return sorted(i for i in self.planner.ids if i not in team and i not in leaving)

    def goal(self, goal: Goal) -> GoalReply:
        reason = self.planner.set_goal([np.array(w) - self.rest for w in goal.waypoints])
        return GoalReply(ok=reason is None, reason=reason)
