"""A rigid payload ([payload] shape = "box"): its ropes at their hooks, its corners on the ground, the checks of
issue 22 against closed forms: the point limit, the compound pendulum, the static tilt, energy and angular momentum,
resting without creep, and Coulomb's threshold."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cooplift.scenario import Payload, ScenarioError, Vehicle, parse_scenario
from cooplift.state import BODY_QUAT, BODY_RATE, POS, VEL, quat_to_rotation
from cooplift.world import World

G = 9.81
ANCHOR = Vehicle(mass=1000.0, inertia=(3.0, 3.0, 6.0), arm=0.1, max_rotor_force=1e5)  # a fixed point, in effect


def _hanging(payload: Payload, hook_b, z_anchor: float = 50.0) -> World:
    """A box on one rope from a massive drone that holds itself (and the box's static pull) up: the box hangs at
    rest below it, the hook straight under the anchor, the rope stretched by the box's weight."""
    payload = Payload(**{**{f: getattr(payload, f) for f in payload.__struct_fields__}, "attach_points": (hook_b,)})
    w = World(0.1, 0.001, G, payload, hooks=1)
    x = np.zeros(13)
    x[2], x[6] = z_anchor, 1.0
    w.add_drone("anchor", ANCHOR, (0.0, 0.0, z_anchor), state=x)
    w.hook("anchor", 0)
    tilt = _static_tilt_rad(hook_b)
    w.body[BODY_QUAT] = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)  # about body y
    hook_w = quat_to_rotation(w.body[BODY_QUAT]) @ np.array(hook_b)
    drop = payload.rope_length + payload.mass * G / payload.rope_stiffness
    w.body[:3] = (0.0, 0.0, z_anchor - drop) - hook_w
    w.body[3:6] = 0.0
    return w


def _static_tilt_rad(hook_b) -> float:
    """The pitch at which the centre of mass hangs straight below a hook at (hx, 0, hz) [body frame]."""
    return math.atan2(-hook_b[0], hook_b[2])


def _hold(w: World, box_mass: float) -> np.ndarray:
    return np.full((1, 4), (ANCHOR.mass + box_mass) * G / 4)


def _pitch(w: World) -> float:
    r = quat_to_rotation(w.body[BODY_QUAT])
    return math.atan2(r[0, 2], r[2, 2])


BOX = Payload(mass=0.5, shape="box", size=(0.6, 0.4, 0.2), rope_length=0.5, rope_stiffness=4e4, rope_damping=0.0)


def test_a_box_hangs_at_the_statically_predicted_tilt():
    """Hung by an off-centre hook at the predicted tilt (the centre of mass straight under the hook) it stays
    there: the statics and the dynamics agree (and a level start is not where it rests: the tilt is real)."""
    hook = (0.25, 0.0, 0.1)
    w = _hanging(BOX, hook)
    tilt = _static_tilt_rad(hook)
    assert abs(math.degrees(tilt)) > 30
    for _ in range(100):  # 10 s
        w.step(_hold(w, BOX.mass))
    assert abs(_pitch(w) - tilt) < 1e-6, (_pitch(w), tilt)
    assert np.abs(w.body[BODY_RATE]).max() < 1e-6 and np.abs(w.body[VEL]).max() < 1e-6


def _pendulum_period_s(payload: Payload, hook_b) -> float:
    """The slower normal mode of the rope (l) and the body (its centre d below the hook, inertia I about the swing
    axis) hanging from a fixed point: det(K - w^2 M) = 0 with M = [[m l^2, m l d], [m l d, m d^2 + I]] and
    K = diag(m g l, m g d) (small angles; the rope's static stretch counted in l)."""
    m = payload.mass
    length = payload.rope_length + m * G / payload.rope_stiffness
    d = math.hypot(hook_b[0], hook_b[2])
    inertia = payload.principal_inertia[1]
    M = np.array([[m * length**2, m * length * d], [m * length * d, m * d * d + inertia]])
    K = np.diag([m * G * length, m * G * d])
    omega2 = np.linalg.eigvals(np.linalg.solve(M, K)).real
    return 2 * math.pi / math.sqrt(omega2.min()), M, K


def test_a_box_on_one_off_centre_rope_swings_as_the_compound_pendulum_does():
    """Started along the slow normal mode (1 deg), it swings with that mode's period to within 0.5 %."""
    hook = (0.25, 0.0, 0.1)
    period, M, K = _pendulum_period_s(BOX, hook)
    vals, vecs = np.linalg.eig(np.linalg.solve(M, K))
    mode = vecs[:, np.argmin(vals.real)].real
    mode = mode / np.abs(mode).max() * math.radians(1.0)  # (rope angle, body angle) from the vertical
    w = _hanging(BOX, hook)
    tilt = _static_tilt_rad(hook)
    length = BOX.rope_length + BOX.mass * G / BOX.rope_stiffness
    theta_rope, theta_body = mode
    w.body[BODY_QUAT] = (math.cos((tilt - theta_body) / 2), 0.0, math.sin((tilt - theta_body) / 2), 0.0)
    hook_w = quat_to_rotation(w.body[BODY_QUAT]) @ np.array(hook)
    anchor = w.state("anchor")[POS]
    w.body[:3] = anchor + length * np.array([math.sin(theta_rope), 0.0, -math.cos(theta_rope)]) - hook_w
    crossings, last, t = [], None, 0.0
    for _ in range(int(6 * period / 0.1) + 1):
        w.step(_hold(w, BOX.mass))
        t += 0.1
        x = w.body[0]
        if last is not None and last < 0.0 <= x:  # upward zero crossings of the box's x
            crossings.append(t - 0.1 * x / (x - last))
        last = x
    measured = np.diff(crossings).mean()
    assert len(crossings) >= 4 and measured == pytest.approx(period, rel=5e-3), (measured, period)


def _energy(w: World, p: Payload, thrust_n: float, z0_anchor: float) -> float:
    """Everything but the thrust's work, minus that work: constant for lossless ropes."""
    x = w.state("anchor")
    r = quat_to_rotation(w.body[BODY_QUAT])
    hook = w.body[:3] + r @ w.hook_points[0]
    stretch = max(np.linalg.norm(x[POS] - hook) - p.rope_length, 0.0)
    spin = w.body[BODY_RATE]
    return (0.5 * p.mass * w.body[3:6] @ w.body[3:6] + 0.5 * spin @ (np.array(p.principal_inertia) * spin)
            + p.mass * G * w.body[2] + 0.5 * p.rope_stiffness * stretch**2
            + 0.5 * ANCHOR.mass * x[VEL] @ x[VEL] + ANCHOR.mass * G * x[2] - thrust_n * (x[2] - z0_anchor))


def test_with_lossless_ropes_and_no_ground_the_energy_holds_to_1e_6():
    """A box swinging, bouncing and turning on an elastic rope high above the ground, undamped: the energy drifts
    by at most 1e-6 of what it exchanges (the largest kinetic energy) over 10 s; angular momentum is exchanged
    with the rope, so this checks the torques' arithmetic as well."""
    soft = Payload(mass=0.5, shape="box", size=(0.6, 0.4, 0.2), rope_length=0.5, rope_stiffness=450.0,
                   rope_damping=0.0)
    w = _hanging(soft, (0.25, 0.1, 0.1))
    w.body[3:6] = (0.3, -0.2, 0.1)
    w.body[BODY_RATE] = (0.4, -0.3, 0.6)
    thrust = float(_hold(w, soft.mass).sum())
    z0 = w.state("anchor")[2]
    e0, exchanged = _energy(w, soft, thrust, z0), 0.0
    drift = 0.0
    for _ in range(100):
        w.step(_hold(w, soft.mass))
        exchanged = max(exchanged, 0.5 * soft.mass * w.body[3:6] @ w.body[3:6])
        drift = max(drift, abs(_energy(w, soft, thrust, z0) - e0))
    assert exchanged > 0.01 and drift <= 1e-6 * exchanged, (drift, exchanged)


def test_a_free_box_keeps_its_angular_momentum():
    """Thrown tumbling with no rope taut (gravity acts at its centre): the world-frame angular momentum R J w is
    constant to 1e-9 while the body rates themselves wander (an asymmetric body's free motion)."""
    p = Payload(mass=2.0, shape="box", size=(0.8, 0.4, 0.2))
    w = World(0.1, 0.001, G, p)
    w.body[2] = 2000.0
    w.body[BODY_RATE] = (0.3, 2.0, 0.5)  # near the middle axis: it tumbles
    inertia = np.array(p.principal_inertia)

    def momentum() -> np.ndarray:
        return quat_to_rotation(w.body[BODY_QUAT]) @ (inertia * w.body[BODY_RATE])

    L0, rates0 = momentum(), w.body[BODY_RATE].copy()
    wandered = 0.0
    for _ in range(100):
        w.step(np.zeros((0, 4)))
        np.testing.assert_allclose(momentum(), L0, rtol=0, atol=1e-9 * np.linalg.norm(L0))
        wandered = max(wandered, float(np.abs(w.body[BODY_RATE] - rates0).max()))
    assert wandered > 0.5


def test_a_box_resting_on_the_ground_does_not_creep():
    """On its four bottom corners, nothing pulling: it moves less than 1e-6 m over 60 s, and stays level."""
    p = Payload(mass=1.5, shape="box", size=(0.6, 0.6, 0.3), start=(1.0, -2.0, 0.0))
    w = World(0.1, 0.001, G, p)
    start = w.body[:3].copy()
    for _ in range(600):
        w.step(np.zeros((0, 4)))
    assert np.linalg.norm(w.body[:3] - start) < 1e-6, w.body[:3] - start
    assert abs(w.body[2] - (0.15 - p.mass * G / (4 * p.contact(G)[0]))) < 1e-6
    assert np.abs(w.body[BODY_RATE]).max() < 1e-9


@pytest.mark.parametrize("fraction,slides", [(0.9, False), (1.1, True)])
def test_a_box_pushed_sideways_slides_only_past_the_coulomb_threshold(fraction, slides):
    """Pushed at its centre with 0.9 or 1.1 times mu m g for 2 s: below the threshold it holds (its corners' stick
    springs give under a millimetre); above, it slides, accelerating at about (1.1 - 1) mu g; let go, it stops where
    it got to (no spring back to where it stood)."""
    p = Payload(mass=1.0, shape="box", size=(0.6, 0.6, 0.3), friction=0.5)
    w = World(0.1, 0.001, G, p)
    for _ in range(5):  # settled on its corners
        w.step(np.zeros((0, 4)))
    x0 = w.body[0]
    push = (fraction * p.friction * p.mass * G, 0.0, 0.0)
    for _ in range(20):
        w.step(np.zeros((0, 4)), payload_force_n=push)
    moved = w.body[0] - x0
    if slides:
        expected = 0.5 * (fraction - 1.0) * p.friction * G * 2.0**2
        assert moved == pytest.approx(expected, rel=0.1), (moved, expected)
    else:
        assert 0.0 <= moved < 1e-3, moved
    for _ in range(20):  # let go: friction stops it where it got to (its corners stick there, not where they began)
        w.step(np.zeros((0, 4)))
    stopped = w.body[0] - x0
    assert abs(w.body[3]) < 1e-6 and (stopped >= moved - 1e-3 if slides else abs(stopped) < 1e-3), (stopped, moved)


def test_a_vanishing_box_hooked_at_its_centre_flies_the_point_mass():
    """Three drones hold the box up and carry it 2 m sideways on the same commands: a 1 mm box with every hook at
    its centre follows the point mass to 1e-9 m (its rotation never starts: no torque)."""
    from cooplift.agents.controller import Controller

    def world(p: Payload) -> World:
        w = World(0.1, 0.001, G, p, hooks=3)
        w.body[:3] = (0.0, 0.0, 1.0)
        for k in range(3):
            a = 2 * math.pi * k / 3
            w.add_drone(f"d{k}", Vehicle(), (0.4 * math.cos(a), 0.4 * math.sin(a), 1.0 + 0.9), hooked=True)
        return w

    point = world(Payload(mass=0.01, rope_length=1.0))
    tiny = world(Payload(mass=0.01, rope_length=1.0, shape="box", size=(1e-3, 1e-3, 1e-3),
                         attach_points=((0.0, 0.0, 0.0),) * 3))
    ctls = [Controller(Vehicle(), G, 0.1) for _ in range(3)]
    slots = [np.array([0.4 * math.cos(2 * math.pi * i / 3), 0.4 * math.sin(2 * math.pi * i / 3), 1.9])
             for i in range(3)]
    worst = 0.0
    for k in range(200):
        target = np.array([min(0.01 * k, 2.0), 0.0, 0.0])
        u = np.array([c.step(point.states[i], target + slots[i], 0.1 * k).rotor_forces_n for i, c in enumerate(ctls)])
        point.step(u)
        tiny.step(u)
        worst = max(worst, float(np.abs(point.body[:6] - tiny.body[:6]).max()))
    assert point.body[0] > 1.5  # it was carried
    assert worst < 1e-9, worst
    assert np.abs(tiny.body[BODY_RATE]).max() == 0.0


def _body_scenario(payload: str, drones: str = "") -> str:
    return f"""
name = "t"
[payload]
mass = 0.5
{payload}
[plan]
waypoints = [[0.0, 0.0, 1.5]]
[vehicle]
mass = 0.5
arm = 0.1
inertia = [0.002, 0.002, 0.004]
max_rotor_force = 5.0
{drones or '''[[drones]]
id = "a"
start = [0.5, 0.0, 0.0]
[[drones]]
id = "b"
start = [-0.5, 0.0, 0.0]'''}
"""


@pytest.mark.parametrize("payload,drones,message", [
    ('shape = "box"', "", "size: a box needs its size"),
    ('size = [0.6, 0.6, 0.3]', "", "size: only a rigid payload has one"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]\nattach_points = [[0.4, 0.0, 0.15]]', "", "attach_points[0]"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]\nattach_points = [[0.3, 0.0, 0.15]]', "", "1 hooks for a team of up to 2"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]',
     '[[drones]]\nid = "a"\nstart = [0.5, 0.0, 0.0]\nhook = 2\n[[drones]]\nid = "b"\nstart = [-0.5, 0.0, 0.0]',
     "drones[0].hook: 2 is not an attach point (there are 2)"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]',
     '[[drones]]\nid = "a"\nstart = [0.5, 0.0, 0.0]\nhook = 0\n[[drones]]\nid = "b"\nstart = [-0.5, 0.0, 0.0]\n'
     'hook = 0', "drones[1].hook: attach point 0 is taken by a"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]\nrope_length = 0.3', "", "drones[0].start: a starts"),
    ('shape = "box"\nsize = [0.6, 0.6, 0.3]\ncontact_stiffness = 1e8', "", "ground contact"),
    ('rope_length = 1.0', '[[drones]]\nid = "a"\nstart = [0.5, 0.0, 0.0]\nrope_length = 0.9\n[[drones]]\nid = "b"\n'
     'start = [-0.5, 0.0, 0.0]', "drones[0].rope_length: a drone's own rope or hook needs a rigid payload"),
])
def test_a_rigid_payload_that_cannot_be_built_is_refused_by_name(payload, drones, message):
    with pytest.raises(ScenarioError, match=message.replace("[", r"\[").replace("(", r"\(").replace(")", r"\)")):
        parse_scenario(_body_scenario(payload, drones), "t.toml")


def test_a_rigid_payload_is_read_with_its_defaults_and_summarised():
    """`shape = "box"` alone: a uniform solid's inertia, hooks evenly on the top face's ellipse (as many as the
    team), corners at its hull; `cooplift check`'s summary names the body."""
    from cooplift.scenario import summary

    s = parse_scenario(_body_scenario('shape = "box"\nsize = [0.6, 0.4, 0.2]'), "t.toml")
    p = s.payload
    assert p.principal_inertia == pytest.approx((0.5 * (0.16 + 0.04) / 12, 0.5 * (0.36 + 0.04) / 12,
                                                 0.5 * (0.36 + 0.16) / 12))
    np.testing.assert_allclose(p.hooks(2), [(0.3, 0.0, 0.1), (-0.3, 0.0, 0.1)], atol=1e-12)
    assert len(p.vertices()) == 8 and max(v[2] for v in p.vertices()) == 0.1
    assert "payload body: a box 0.6 x 0.4 x 0.2 m" in summary(s) and "2 hooks" in summary(s)


def _tilt_deg(body: np.ndarray) -> float:
    """The body's tilt from level (its z axis from the vertical) [deg]."""
    return math.degrees(math.acos(min(1.0, quat_to_rotation(body[BODY_QUAT])[2, 2])))


def _fly_watching_tilt(name: str):
    """payloads/NAME.toml flown locally, the body's tilt sampled at every cruise tick: (scenario, mission, report,
    tilts [deg])."""
    from cooplift.app.local import LocalMission
    from cooplift.scenario import SCENARIOS, load_scenario

    s = load_scenario(SCENARIOS / "payloads" / f"{name}.toml")
    mission = LocalMission(s)
    tilts: list[float] = []
    report = mission.run(lambda m, t: tilts.append(_tilt_deg(m.host.world.body)) if m.host.phase == "cruise"
                         else None)
    return s, mission, report, tilts


@pytest.mark.slow
def test_a_fourth_drone_joins_a_box_in_cruise_and_takes_the_free_corner():
    """payloads/box-join.toml: three drones lift a box by three of its four top corners, a fourth joins in cruise.
    The statics decide the shares (three corners of a square: the middle one carries nothing, the other two half
    each; four: a quarter each, within 0.02), the joiner's rope goes to the free corner, every waypoint is reached
    within tolerance, and the box stays within 5 deg of level in cruise while the load changes hands."""
    s, mission, report, tilts = _fly_watching_tilt("box-join")
    assert report.ok, report.failure
    assert max(report.box.waypoint_errors_m) <= s.plan.tolerance
    assert mission.host.world.hook_of("d4") == 3
    segments = {tuple(seg.team): seg.shares for seg in report.load_share_segments}
    three, four = segments[("d1", "d2", "d3")], segments[("d1", "d2", "d3", "d4")]
    assert abs(three["d1"] - 0.5) <= 0.02 and three["d2"] <= 0.02 and abs(three["d3"] - 0.5) <= 0.02, three
    assert all(abs(v - 0.25) <= 0.02 for v in four.values()), four
    assert tilts and max(tilts) <= 5.0, max(tilts)
    box = report.box  # the report says the same: tilt over the cruise, the shares against the statics' prediction
    assert box.tilt_max_deg == pytest.approx(max(tilts)) and 0 < box.tilt_rms_deg <= box.tilt_max_deg
    assert box.heading_error_max_deg < 1.0 and abs(np.linalg.norm(box.final_attitude) - 1.0) < 1e-9
    for seg in report.load_share_segments:
        assert all(abs(seg.shares[i] - seg.predicted[i]) <= 0.02 for i in seg.team), seg
    assert report.final_state["box"][6:10] == box.final_attitude


@pytest.mark.slow
def test_a_bar_carried_by_its_two_ends_completes_level():
    """payloads/bar-two.toml: a 2 m bar, one drone at each end: completed within tolerance, half the load each,
    within 10 deg of level in cruise, and set down flat where it rests on its corners."""
    s, mission, report, tilts = _fly_watching_tilt("bar-two")
    assert report.ok, report.failure
    assert max(report.box.waypoint_errors_m) <= s.plan.tolerance and report.box.landed
    assert all(abs(d.load_share - 0.5) <= 0.02 for d in report.drones.values())
    assert tilts and max(tilts) <= 10.0, max(tilts)
    assert _tilt_deg(mission.host.world.body) < 0.1  # set down flat, on its corners
    assert abs(mission.host.world.body[2] - s.payload.size[2] / 2) < 1e-3


def test_the_statics_share_a_body_by_its_hooks_and_refuse_what_cannot_hold_it_level():
    """body_shares: hooks at x = 1 and -0.5 m carry 1/3 and 2/3 of the weight (an off-centre hook carries more);
    body_formation leans each rope out with its hook and balances; a team whose hooks all lie to one side of the
    centre of mass is refused, by name, at `cooplift check`."""
    from cooplift.geometry import body_formation, body_shares

    p = Payload(mass=1.0, shape="box", size=(2.0, 0.2, 0.1))
    pulls = body_shares(p, np.array([[1.0, 0.0, 0.05], [-0.5, 0.0, 0.05]]), G)
    np.testing.assert_allclose(pulls, [G / 3, 2 * G / 3], rtol=1e-12)
    f = body_formation(p, {"a": np.array([1.0, 0.0, 0.05]), "b": np.array([-0.5, 0.0, 0.05])},
                       {"a": 1.0, "b": 1.0}, G)
    force = sum(f.tensions[i] * f.ropes[i] / np.linalg.norm(f.ropes[i]) for i in "ab")
    np.testing.assert_allclose(force, [0.0, 0.0, G], atol=1e-9)  # the ropes hold the weight, nothing sideways
    assert f.shares == pytest.approx({"a": 1 / 3, "b": 2 / 3})
    with pytest.raises(ValueError, match="cannot hold the box level"):
        body_shares(p, np.array([[1.0, 0.0, 0.05], [0.5, 0.1, 0.05]]), G)
    one_sided = _body_scenario('shape = "box"\nsize = [0.6, 0.6, 0.3]\nattach_points = [[0.3, 0.3, 0.15], '
                               '[0.3, -0.3, 0.15]]')
    from cooplift.geometry import check_formations

    with pytest.raises(ScenarioError, match=r"payload.attach_points: .*cannot hold the box level.*team of 2"):
        check_formations(parse_scenario(one_sided, "t.toml"), "t.toml")


@pytest.mark.slow
def test_a_box_is_turned_along_its_route():
    """[plan] heading = "route" on payloads/box-four.toml, a route east then north: the team turns the box to each
    leg's heading before flying it (30 deg a move), so it ends facing north (90 deg) to within 2 deg; held steady,
    its heading stays within 2 deg of the planned one, level within 5 deg, every waypoint within tolerance. Held
    (the default), it keeps facing east."""
    import msgspec

    from cooplift.app.local import run_local
    from cooplift.scenario import SCENARIOS, load_scenario

    s = load_scenario(SCENARIOS / "payloads" / "box-four.toml")
    route = ((0.0, 0.0, 2.5), (2.0, 0.0, 2.5), (2.0, 2.0, 2.5))

    def fly(heading: str):
        plan = msgspec.structs.replace(s.plan, heading=heading, waypoints=route)
        return run_local(msgspec.structs.replace(s, plan=plan, sim=msgspec.structs.replace(s.sim, duration=250.0)))

    def yaw_deg(report) -> float:
        r = quat_to_rotation(np.array(report.box.final_attitude))
        return math.degrees(math.atan2(r[1, 0], r[0, 0]))

    turned, held = fly("route"), fly("held")
    for r in (turned, held):
        assert r.ok, r.failure
        assert max(r.box.waypoint_errors_m) <= s.plan.tolerance and r.box.tilt_max_deg <= 5.0
        assert r.box.heading_error_max_deg <= 2.0
    assert abs(yaw_deg(turned) - 90.0) <= 2.0 and abs(yaw_deg(held)) <= 2.0, (yaw_deg(turned), yaw_deg(held))
