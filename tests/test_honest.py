"""Every accepted scenario flies or fails honestly (issue 12): drawn from the documented valid ranges, a scenario is
refused by `check` with the field named, or it flies to completion or to a named failure in bounded time."""

from __future__ import annotations

import math
import re
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cooplift.app.local import run_local
from cooplift.geometry import check_formations
from cooplift.scenario import ScenarioError, parse_scenario

pytestmark = pytest.mark.slow

NAMED_FAILURES = ("timeout: ", "collision ", "controller of ", "the simulation diverged", "the plan ended")
LOST = re.compile(r"^drone \S+ lost control at t = ")


def log_uniform(lo: float, hi: float):
    return st.floats(0.0, 1.0).map(lambda u: lo * (hi / lo) ** u)


@st.composite
def scenarios(draw) -> str:
    control_dt = draw(st.sampled_from([0.02, 0.05, 0.1, 0.2, 0.25]))
    physics_dt = control_dt / draw(st.sampled_from([k for k in (2, 5, 10, 20, 50, 100) if control_dt / k <= 0.01]))
    mass = draw(log_uniform(0.01, 5.0))
    arm = draw(log_uniform(0.02, 0.5))
    j = mass * arm**2 * draw(log_uniform(0.1, 3.0))
    n = draw(st.integers(1, 4))
    rope = draw(log_uniform(0.3, 5.0))
    ring = 0.8 * rope
    drones = "".join(f'[[drones]]\nid = "d{k}"\nstart = [{ring * math.cos(2 * math.pi * k / n):.3f}, '
                     f'{ring * math.sin(2 * math.pi * k / n):.3f}, 0.0]\n' for k in range(n))
    payload = "" if draw(st.booleans()) else (
        f"[payload]\nmass = {mass * draw(log_uniform(0.05, 2.0)):.6g}\nrope_length = {rope:.4g}\n"
        f"rope_stiffness = {draw(log_uniform(1e-2, 1e4)):.6g}\nrope_damping = {draw(log_uniform(1e-4, 10.0)):.6g}\n")
    return (f'name = "drawn"\n[sim]\ncontrol_dt = {control_dt}\nphysics_dt = {physics_dt:.10g}\n'
            f"duration = {draw(st.floats(0.25, 4.0)):.3f}\ngravity = {draw(log_uniform(1.0, 30.0)):.4g}\n"
            f"[vehicle]\nmass = {mass:.6g}\narm = {arm:.4g}\ninertia = [{j:.6g}, {j:.6g}, {2 * j:.6g}]\n"
            f"kappa = {draw(log_uniform(0.001, 0.2)):.4g}\n"
            f"max_rotor_force = {mass * 9.81 * draw(log_uniform(0.2, 3)):.6g}\n"
            f"{payload}[controller]\nhorizon = {draw(st.integers(2, 60))}\n"
            f"max_tilt_deg = {draw(st.floats(1.0, 45.0)):.3f}\nmax_rate_deg_s = {draw(log_uniform(1.0, 720.0)):.4g}\n"
            f"q_pos = {draw(log_uniform(1e-3, 1e3)):.4g}\nr_force = {draw(log_uniform(1e-3, 1e4)):.4g}\n"
            f"{drones}[plan]\nwaypoints = [[0.0, 0.0, {draw(st.floats(0.5, 3.0)):.3f}]]\n")


@settings(max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(scenarios())
def test_a_drawn_scenario_is_refused_by_name_or_flies_to_a_named_end(text):
    try:
        s = parse_scenario(text, "drawn.toml")
        check_formations(s, "drawn.toml")
    except ScenarioError as exc:
        assert re.match(r"^drawn\.toml: [\w\[\].]+: \S", str(exc)) or "invalid TOML" in str(exc), str(exc)
        return
    t0 = time.perf_counter()
    report = run_local(s).to_builtins()
    wall = time.perf_counter() - t0
    failure = report["failure"]
    assert report["ok"] or failure.startswith(NAMED_FAILURES) or LOST.match(failure), failure
    assert wall < 60.0 + 2.0 * s.sim.duration, f"{wall:.1f} s wall for {s.sim.duration} s simulated"
