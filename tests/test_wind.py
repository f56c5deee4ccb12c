"""Wind: a seeded mean-plus-gusts model acting on every drone and the box through their drag areas; the observers
take it like the rope's pull, and the report says how much of their estimate was wind."""

from __future__ import annotations

import numpy as np
import pytest

from cooplift.app.local import run_local
from cooplift.scenario import ScenarioError, Wind, load_scenario, parse_scenario
from cooplift.simhost.host import Gusts
from cooplift.world import World
from tests.conftest import ROOT
from tests.goldens import assert_same_flight, golden

pytestmark = pytest.mark.slow

SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="module")
def windy():
    return run_local(load_scenario(SCENARIOS / "paper-wind.toml")).to_builtins()


def test_the_paper_team_completes_in_2_m_s_wind_with_gusts(windy):
    r = windy
    assert r["ok"], r["failure"]
    assert r["waypoints_reached"] == 5 and r["box"]["landed"]
    assert max(r["box"]["waypoint_errors_m"]) <= 0.15
    for d in r["drones"].values():
        assert d["tracking_rmse_m"] <= 0.05
        # the estimate follows rope + wind, and wind is a real part of it (2 m/s on a 32 g drone: ~10 mN)
        assert d["disturbance_rmse_vs_rope_and_wind_n"] <= 0.15 * d["mean_rope_tension_n"]
        assert 0.1 <= d["wind_share_of_estimate"] <= 0.6 and d["mean_wind_force_n"] > 0.005
    assert_same_flight(r, golden("paper-wind"))


def test_still_air_reports_no_wind_fields_and_flies_as_before():
    r = run_local(load_scenario(SCENARIOS / "paper-three.toml")).to_builtins()
    assert all("wind_share_of_estimate" not in d for d in r["drones"].values())


def test_gusts_have_the_asked_spread_and_correlation_and_repeat_with_the_seed():
    wind = Wind(velocity=(2.0, -1.0, 0.0), gust_std=0.5, gust_time_s=2.0)
    a, b = Gusts(wind, 0.1, seed=7), Gusts(wind, 0.1, seed=7)
    xs = np.array([a.next() for _ in range(40000)])
    assert np.array_equal(xs[:100], np.array([b.next() for _ in range(100)]))
    np.testing.assert_allclose(xs.mean(axis=0), [2.0, -1.0, 0.0], atol=0.05)
    np.testing.assert_allclose(xs.std(axis=0), [0.5, 0.5, 0.25], rtol=0.1)
    g = xs[:, 0] - 2.0
    lag1 = float(np.corrcoef(g[:-1], g[1:])[0, 1])
    assert abs(lag1 - np.exp(-0.1 / 2.0)) <= 0.01


def test_drag_is_half_rho_cda_v_squared_against_the_relative_air():
    """A drone held still in a 5 m/s wind feels 0.5 rho CdA v^2 along it; moving with the wind, none."""
    from cooplift.scenario import Vehicle

    v = Vehicle(mass=1.0, inertia=(0.01, 0.01, 0.02), arm=0.15, max_rotor_force=10.0, drag_area=0.04)
    world = World(0.01, 0.001, 9.81, air_density=1.2)
    world.add_drone("a", v, (0.0, 0.0, 1.0))
    r = world.step(world.hover_forces_n(), wind_m_s=(5.0, 0.0, 0.0))
    np.testing.assert_allclose(r.drag_force_mean_n[0], [0.5 * 1.2 * 0.04 * 25.0, 0.0, 0.0], rtol=0.02)
    still = World(0.01, 0.001, 9.81)  # no [wind]: no air at all
    still.add_drone("a", v, (0.0, 0.0, 1.0))
    assert not still.step(still.hover_forces_n(), wind_m_s=(5.0, 0.0, 0.0)).drag_force_mean_n.any()


@pytest.mark.parametrize("wind,needle", [
    ("velocity = [40.0, 0.0, 0.0]", "wind.velocity"),
    ("gust_std = -1.0", "wind.gust_std"),
    ("gust_time_s = 0.0", "wind.gust_time_s"),
    ("speed = 3.0", "wind.speed"),
])
def test_bad_wind_is_refused_naming_the_field(wind, needle):
    text = (SCENARIOS / "paper.toml").read_text().replace("[plan]", f"[wind]\n{wind}\n\n[plan]")
    with pytest.raises(ScenarioError, match=needle.replace(".", r"\.")):
        parse_scenario(text, "w.toml")


def test_a_windy_runs_recording_plots_the_wind(tmp_path):
    from cooplift.viewer.log import RunLog
    from tests.test_viewer import rows_per_entity, verify

    s = load_scenario(SCENARIOS / "paper-wind.toml")
    from cooplift.app.local import LocalMission

    mission = LocalMission(s)
    mission.log = RunLog.open(s, rrd=tmp_path / "wind.rrd")
    for _ in range(30):  # three seconds are enough to see it
        plan = mission.planner.step(mission.host.snapshot())
        mission.host.plan(plan)
        commands = {st.id: mission.agents[st.id].step(st, plan.ref(st.id)) for st in mission.host.states()}
        mission.log.tick(mission.host.snapshot(), plan, commands)
        mission.host.step(commands)
    mission.log.close()
    verify(tmp_path / "wind.rrd")
    rows = rows_per_entity(tmp_path / "wind.rrd")
    assert rows["/plots/wind/d1/x"] >= 29 and rows["/plots/wind/air_m_s/x"] >= 29


def test_plan_radii_can_be_set():
    text = (SCENARIOS / "paper.toml").read_text().replace("tolerance = 0.15", "tolerance = 0.15\nsettle_radius = 0.05\n"
                                                          "hook_radius = 0.08")
    from cooplift.planner.node import PlannerNode

    node = PlannerNode(parse_scenario(text, "p.toml"))
    assert node.planner.settle_radius_m == 0.05 and node.planner.hook_radius_m == 0.08
    default = PlannerNode(load_scenario(SCENARIOS / "paper.toml")).planner
    assert default.settle_radius_m == pytest.approx(0.03) and default.hook_radius_m == 0.1
