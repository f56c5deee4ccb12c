"""planner: formation statics, slot assignment, smooth bounded references, phases, hot-join (pure, no world)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift.geometry import formation
from cooplift.planner.formation import Shaper, assign
from cooplift.planner.planner import Observation, Planner
from cooplift.scenario import Payload, Plan

G = 9.81


@pytest.mark.parametrize("n", [1, 2, 3, 4, 8])
def test_slots_hold_the_box_in_static_equilibrium(n):
    p = Payload()
    f = formation(n, p, G)
    offsets = f.offsets()
    lengths = np.linalg.norm(offsets, axis=1)
    np.testing.assert_allclose(lengths, p.rope_length + f.tension_n / p.rope_stiffness)
    pull = (p.rope_stiffness * (lengths - p.rope_length))[:, None] * offsets / lengths[:, None]
    np.testing.assert_allclose(pull.sum(axis=0), [0, 0, p.mass * G], atol=1e-12)  # ropes carry exactly the box
    assert f.separation_m >= 0.5


def test_assignment_minimises_total_squared_travel():
    rng = np.random.default_rng(1)
    current, goals = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    best = assign(current, goals)


    cost = min(sum(((current[i] - goals[p[i]]) ** 2).sum() for i in range(5)) for p in itertools.permutations(range(5)))
    assert sum(((current[i] - goals[best[i]]) ** 2).sum() for i in range(5)) == pytest.approx(cost)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-5, 5), min_size=3, max_size=3))
def test_shaper_is_bounded_smooth_and_arrives(target):
    sh = Shaper((0, 0, 0), 0.3, 0.1)
    prev_v = np.zeros(3)
    for _ in range(2000):
        before = sh.pos.copy()
        sh.step(np.array(target), 0.1)
        v = (sh.pos - before) / 0.1
        assert np.linalg.norm(v) <= 0.3 + 1e-9
        # it brakes in time: within 25 % of the limit on every step (only the arrival step, which lands exactly on
        # the target, needs that margin)
        assert np.linalg.norm(v - prev_v) <= 1.25 * 0.1 * 0.1
        prev_v = v
    np.testing.assert_allclose(sh.pos, target, atol=1e-9)
    assert sh.at_rest


def _fly_ideally(planner: Planner, box_lag: bool = True, ticks: int = 3000, joins=None):
    """Drones sit exactly on their references; the box follows the planner's box reference (or stays put
    while the ropes are slack). Returns the list of PlanSteps."""
    steps, pos = [], {i: r.copy() for i, r in planner._refs.items()}
    box = planner.box.pos.copy()
    for k in range(ticks):
        t = k * 0.1
        for at, i, start in joins or []:
            if abs(t - at) < 1e-9:
                planner.join(i, start)
                pos[i] = np.array(start, dtype=float)
        vel = {i: np.zeros(3) for i in pos}
        obs = Observation(t, pos, vel, box.copy(), np.zeros(3))
        step = planner.step(obs)
        steps.append(step)
        pos = {i: r.copy() for i, r in step.refs_m.items()}
        if planner.phase not in ("gather",) and not (planner.phase == "liftoff" and planner.moving):
            box = planner.box.pos.copy() if planner.box.pos[2] > 0 else np.r_[planner.box.pos[:2], 0.0]
        if step.done:
            break
    return steps


def test_phases_run_in_order_and_references_never_jump():
    plan = Plan(waypoints=((0, 0, 1.5), (1, 0, 1.5)), settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    steps = _fly_ideally(planner)
    assert steps[-1].done and planner.wp == 2
    phases = [e.phase for s in steps for e in s.events if e.kind == "phase"]
    assert phases == ["liftoff", "cruise", "setdown", "landing", "done"]
    for prev, cur in zip(steps, steps[1:], strict=False):
        for i in cur.refs_m:
            assert np.linalg.norm(cur.refs_m[i] - prev.refs_m[i]) <= plan.speed * 0.1 + 1e-9
    for r in steps[-1].refs_m.values():
        assert r[2] == pytest.approx(0.0, abs=1e-9)  # landed ...
        assert np.linalg.norm(r[:2] - [1, 0]) >= 0.6 - 1e-9  # ... clear of the box


@pytest.mark.parametrize("join_s", [0.0, 3.0, 6.0, 12.0, 20.0, 26.0])  # gather, liftoff (ground, rising), cruise
def test_join_reforms_hooks_the_joiner_and_keeps_drones_apart(join_s):
    plan = Plan(waypoints=((0, 0, 1.5), (1, 0, 1.5)), settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    steps = _fly_ideally(planner, joins=[(join_s, "d", (2.0, -1.0, 0.0))])
    events = [e for s in steps for e in s.events]
    assert [e.id for e in events if e.kind == "hooked"] == ["d"]
    assert steps[-1].done and planner.formation.n == 4
    for s in steps:
        ids = list(s.refs_m)
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                assert np.linalg.norm(s.refs_m[ids[a]] - s.refs_m[ids[b]]) > 0.3


@pytest.mark.parametrize("join_s,dist_m", [(0.0, 30.0), (26.0, 12.0), (26.0, 30.0)])  # gathering, cruising
def test_a_far_joiner_flies_in_alone_while_the_team_carries_on_and_hooks_once_near(join_s, dist_m):
    """Far away, the team does not wait for it (it held the box for the whole flight in: minutes from 30 m); its
    reference comes in at three times the plan's speed, outside the formation, and it joins, hooks and carries once
    near. One still on its way when the box is set down lands where it is, parked."""
    plan = Plan(waypoints=((0, 0, 1.5), (1, 0, 1.5), (2, 0, 1.5)), settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    alone = _fly_ideally(Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts), ticks=4000)
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    steps = _fly_ideally(planner, ticks=4000, joins=[(join_s, "far", (dist_m, 0.0, 0.0))])
    events = [e for s in steps for e in s.events]
    wps = lambda ss: [e.t for s in ss for e in s.events if e.kind == "waypoint"]  # noqa: E731
    assert steps[-1].done and not planner.approaching
    arrives_s = join_s + (dist_m - 4.0) / (3 * plan.speed)  # to 0.8 x 5 m (3 ropes of 1 m are less) at 0.9 m/s
    if arrives_s < wps(alone)[-1]:
        hooked = next(e.t for e in events if e.kind == "hooked" and e.id == "far")
        assert hooked > arrives_s - 1.0 and planner.formation.n == 4  # it flew in first, then joined
        assert [t for t in wps(steps) if t < arrives_s - 1.0] == [t for t in wps(alone) if t < arrives_s - 1.0]
    else:  # the team carried on to the end without it
        assert wps(steps) == wps(alone) and [e.id for e in events if e.kind == "parked"] == ["far"]
        assert steps[-1].refs_m["far"][2] == 0.0 and planner.formation.n == 3
    for s in steps:
        ids = list(s.refs_m)
        for a in range(len(ids)):
            for b in range(a + 1, len(ids)):
                assert np.linalg.norm(s.refs_m[ids[a]] - s.refs_m[ids[b]]) > 0.3


def test_planner_refuses_a_duplicate_join():
    planner = Planner(Plan(waypoints=((0, 0, 1),)), None, G, 0.1, (0, 0, 0), {"a": np.zeros(3)})
    with pytest.raises(ValueError):
        planner.join("a", (1, 1, 0))


def test_a_join_after_setdown_began_is_parked_and_the_landing_completes():
    plan = Plan(waypoints=((0, 0, 1.5),), settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    pos = {i: p.copy() for i, p in starts.items()}
    box, events, joined = np.zeros(3), [], False
    for k in range(4000):
        if planner.phase == "setdown" and not joined:
            planner.join("late", (2.0, 2.0, 0.0))
            pos["late"], joined = np.array([2.0, 2.0, 0.0]), True
        step = planner.step(Observation(k * 0.1, pos, {i: np.zeros(3) for i in pos}, box, np.zeros(3)))
        events += step.events
        pos = {i: r.copy() for i, r in step.refs_m.items()}
        box = np.r_[planner.box.pos[:2], max(planner.box.pos[2], 0.0)] if planner.phase != "gather" else box
        if step.done:
            break
    assert step.done and ("parked", "late") in [(e.kind, e.id) for e in events]
    np.testing.assert_allclose(step.refs_m["late"], [2.0, 2.0, 0.0])


def test_a_join_the_ropes_cannot_space_out_is_refused_before_anything_changes():
    tight = Payload(rope_length=0.05, rope_stiffness=100.0)
    planner = Planner(Plan(waypoints=((0, 0, 1),)), tight, G, 0.1, (0, 0, 0), {"a": np.zeros(3)})
    with pytest.raises(ValueError, match="no formation"):
        planner.join("b", (1, 1, 0))
    assert planner.ids == ["a"] and not planner.pending


def test_a_drone_leaving_mid_cruise_re_forms_the_rest_smoothly():
    plan = Plan(waypoints=((0, 0, 1.5), (3, 0, 1.5)), settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0]),
              "d": np.array([0, -0.4, 0])}
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    pos, box, prev = {i: p.copy() for i, p in starts.items()}, np.zeros(3), None
    for k in range(3000):
        if planner.phase == "cruise" and "d" in planner.ids:
            planner.leave("d")
            pos.pop("d")
        step = planner.step(Observation(k * 0.1, pos, {i: np.zeros(3) for i in pos}, box, np.zeros(3)))
        if prev is not None:
            for i in step.refs_m:
                assert np.linalg.norm(step.refs_m[i] - prev[i]) <= plan.speed * 0.1 + 1e-9
        prev, pos = step.refs_m, {i: r.copy() for i, r in step.refs_m.items()}
        box = np.r_[planner.box.pos[:2], max(planner.box.pos[2], 0.0)] if planner.phase != "gather" else box
        if step.done:
            break
    assert step.done and planner.formation.n == 3 and set(step.refs_m) == {"a", "b", "c"}


def test_a_team_that_tracks_loosely_gets_more_slack():
    """Slack slots leave three times the team's measured tracking error of slack (RMS over ~5 s), never less
    than 5 cm: drones 8 cm off their references would pull 5-cm-slack ropes taut."""
    plan = Plan(waypoints=((0, 0, 1.5),))
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    tight, loose = (Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts) for _ in range(2))
    off = np.array([0.0, 0.08, 0.0])
    for k in range(300):
        for planner, error in ((tight, np.zeros(3)), (loose, off)):
            refs = dict(planner._refs)
            pos = {i: r + error for i, r in refs.items()}
            planner.step(Observation(k * 0.1, pos, {i: np.zeros(3) for i in pos}, np.zeros(3), np.zeros(3)))
    assert tight.slack_m == pytest.approx(0.05)
    assert loose.slack_m == pytest.approx(3 * 0.08, rel=0.1)


def test_a_waypoint_is_not_reached_while_the_box_drifts_and_is_once_it_stops():
    """Settled needs the box's mean velocity below settle_radius per second as well as the team on its references:
    a team exactly on its references under a box that creeps away (a steady wind, say) has not arrived."""
    plan = Plan(waypoints=((0, 0, 1.5), (1, 0, 1.5)), tolerance=0.5, settle_radius=0.03, settle_s=0.5)
    starts = {"a": np.array([0.3, 0, 0]), "b": np.array([-0.3, 0, 0]), "c": np.array([0, 0.4, 0])}
    planner = Planner(plan, Payload(), G, 0.1, (0, 0, 0), starts)
    drift_m_s = np.array([0.05, 0.0, 0.0])  # above settle_radius per second; 0.3 m over 6 s, within tolerance
    pos, box, offset = {i: p.copy() for i, p in starts.items()}, np.zeros(3), np.zeros(3)
    arrived = stopped = reached = None
    for k in range(3000):
        t = k * 0.1
        drifting = planner.phase == "liftoff" and planner.box.pos[2] > 1.0 and stopped is None
        vel = drift_m_s if drifting else np.zeros(3)
        step = planner.step(Observation(t, pos, {i: np.zeros(3) for i in pos}, box + offset, vel))
        if arrived is None and planner.box.at_rest and np.allclose(planner.box.pos, plan.waypoints[0]):
            arrived = t
        if any(e.kind == "waypoint" for e in step.events):
            reached = t
            break
        offset = offset + vel * 0.1
        if arrived is not None and stopped is None and t >= arrived + 3.0:
            stopped = t
        assert arrived is None or all(np.array_equal(pos[i], r) for i, r in step.refs_m.items())  # on them exactly
        pos = {i: r.copy() for i, r in step.refs_m.items()}
        box = np.r_[planner.box.pos[:2], max(planner.box.pos[2], 0.0)] if planner.phase != "gather" else box
    assert arrived is not None and reached is not None, (arrived, reached)
    assert stopped is not None and reached >= stopped, \
        f"reached at t = {reached:.1f} s, the box drifting until {stopped} s (its reference there at {arrived:.1f} s)"
    assert reached <= stopped + plan.settle_s + 0.2 and planner.wp == 1
