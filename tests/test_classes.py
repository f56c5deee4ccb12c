"""One controller and planner for every size of drone: the shipped vehicle classes (scenarios/classes) fly to
completion with the default [controller], and the scale-free weights give the same closed loop on every vehicle."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from cooplift.agents.controller import Controller
from cooplift.app.local import run_local
from cooplift.scenario import ControllerConfig, load_scenario, parse_scenario
from cooplift.world import World
from tests.conftest import ROOT
from tests.goldens import assert_same_flight, golden

CLASSES = ROOT / "scenarios" / "classes"
NAMES = ("crazyflie", "racer250", "f450", "heavy")
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def unloaded(path) -> str:
    """The same scenario with a box of 2 % of the mass: the same team, formation and path, next to no load."""
    text = path.read_text()
    mass = float(re.search(r"\[payload\]\nmass = ([0-9.e-]+)", text).group(1))
    return re.sub(r"(\[payload\]\nmass = )[0-9.e-]+", rf"\g<1>{mass * 0.02:.6g}", text)


def mean_tracking(report: dict) -> float:
    return float(np.mean([d["tracking_rmse_m"] for d in report["drones"].values()]))


# each class's tests on one worker, which flies it once
@pytest.fixture(scope="module", params=[pytest.param(n, marks=pytest.mark.xdist_group(f"class-{n}")) for n in NAMES])
def flown(request):
    path = CLASSES / f"{request.param}.toml"
    scenario = load_scenario(path)
    bare = run_local(parse_scenario(unloaded(path), str(path)))
    return request.param, scenario, run_local(scenario).to_builtins(), bare.to_builtins()


def test_every_class_completes_within_tolerance_with_equal_shares(flown):
    name, scenario, report, _ = flown
    assert report["ok"], f"{name}: {report['failure']}"
    assert report["waypoints_reached"] == len(scenario.plan.waypoints) and report["box"]["landed"]
    assert max(report["box"]["waypoint_errors_m"]) <= scenario.plan.tolerance
    for d in report["drones"].values():
        assert abs(d["load_share"] - 1 / 3) <= 0.02, (name, d["load_share"])
    assert report["solver_fallbacks"] == 0


def test_every_class_flies_its_golden_report(flown):
    """Every figure as in tests/golden/classes, within the tolerances of tests/goldens.py (regenerate only on purpose,
    with the commit saying why: `cooplift run scenarios/classes/NAME.toml --local --report
    tests/golden/classes/NAME.json`)."""
    name, _, report, _ = flown
    assert_same_flight(report, golden(f"classes/{name}"))


def test_tracking_with_the_box_is_no_worse_than_1_2x_without(flown):
    """The box's pull, taken up and given back over seconds, is a ramp the observer's ramp model follows."""
    name, _, report, bare = flown
    assert bare["ok"], bare["failure"]
    assert mean_tracking(report) <= 1.2 * mean_tracking(bare), name


def _settling_s(scenario_path, dt: float, cfg: ControllerConfig) -> float:
    """Seconds until a drone hovering at 1 m stays within 1 cm of a reference 5 cm to the side."""
    v = load_scenario(scenario_path).vehicle
    world = World(dt, 0.001, 9.81)
    world.add_drone("a", v, (0.0, 0.0, 1.0))
    ctl, goal, inside = Controller(v, 9.81, dt, cfg), np.array([0.05, 0.0, 1.0]), None
    for k in range(round(8.0 / dt)):
        world.step(ctl.step(world.state("a"), goal, k * dt).rotor_forces_n[None, :])
        near = np.linalg.norm(world.state("a")[:3] - goal) <= 0.01
        inside = (inside if inside is not None else (k + 1) * dt) if near else None
    assert inside is not None
    return inside


@pytest.mark.parametrize("dt", [0.02, 0.05, 0.1])
def test_the_default_weights_give_every_vehicle_the_same_closed_loop(dt):
    """From a 27 g Crazyflie to a 2.5 kg quad, the same [controller] settles a small step in the same time (within
    10 %); with one absolute input weight (r_force = 100 per N^2, the paper's) the heavy quad is far lazier."""
    paths = [ROOT / "scenarios" / "paper.toml"] + [CLASSES / f"{n}.toml" for n in NAMES]
    times = [_settling_s(p, dt, ControllerConfig()) for p in paths]
    assert max(times) <= 1.1 * min(times), times
    absolute = ControllerConfig(r_force=100.0)
    assert _settling_s(CLASSES / "heavy.toml", dt, absolute) >= 1.3 * _settling_s(paths[0], dt, absolute)


def test_observer_time_constants_keep_their_meaning_at_any_control_dt():
    cfg = ControllerConfig()
    for dt in (0.02, 0.05, 0.1):
        taus = sorted(-dt / math.log(p) for p in cfg.poles(dt))
        np.testing.assert_allclose([taus[0], taus[-1]], cfg.observer_time_constants_s, rtol=1e-12)
    explicit = ControllerConfig(observer_poles=tuple(0.5 + 0.01 * k for k in range(18)))
    assert explicit.poles(0.02) == explicit.poles(0.1) == explicit.observer_poles


def test_a_box_too_heavy_for_the_formation_is_refused_naming_the_mass_and_the_rope():
    """The ropes narrow until a drone holding its share tilts at most geometry.TILT_BUDGET of its limit; when the
    slots' spacing will not let them, the team is refused (the scenario check and the join desk share this rule)."""
    import msgspec

    from cooplift.geometry import lift_of, separation_m, team_problem

    racer = load_scenario(CLASSES / "racer250.toml")
    short = msgspec.structs.replace(racer.payload, rope_length=0.6)
    field, why = team_problem(3, short, racer.sim.gravity, separation_m(racer), lift_of(racer))
    assert field == "payload.mass" and re.search(r"a box of 2\.4 kg tilts .* lengthen payload\.rope_length to >= "
                                                 r"1\.\d+ m", why), why
    assert team_problem(3, racer.payload, racer.sim.gravity, separation_m(racer), lift_of(racer)) is None


def test_a_heavy_box_narrows_the_ropes_slows_the_load_transfers_and_damps_the_swing():
    from cooplift.geometry import TILT_BUDGET, lift_of, rope_angle_deg
    from cooplift.planner.planner import LOAD_RATE, LOAD_S, Planner

    racer, paper = load_scenario(CLASSES / "racer250.toml"), load_scenario(ROOT / "scenarios" / "paper-three.toml")
    lift = lift_of(racer)
    angle = rope_angle_deg(3, racer.payload, lift)
    share = racer.payload.mass / 3
    tilt = math.degrees(math.atan(math.tan(math.radians(angle)) * share / (lift.drone_mass_kg + share)))
    assert angle < 25.0 and tilt == pytest.approx(TILT_BUDGET * racer.controller.max_tilt_deg, rel=1e-6)
    assert rope_angle_deg(3, paper.payload, lift_of(paper)) == 25.0  # a light box keeps the default
    for s, slow in ((racer, True), (paper, False)):
        p = Planner(s.plan, s.payload, s.sim.gravity, s.sim.control_dt, s.payload.start,
                    {d.id: np.array(d.start) for d in s.drones}, lift=lift_of(s))
        p._assign_slots()
        want = p.formation.tension_n / (LOAD_RATE * lift_of(s).drone_mass_kg * s.sim.gravity)
        assert p.load_s == (pytest.approx(want) if slow else LOAD_S)
        assert p.swing_damping is slow
