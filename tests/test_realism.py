"""Flying as on hardware: the sensors' noise, rate and latency (cooplift/sensors.py), the Kalman estimator
(agents/kalman.py) and the controller model's error ([uncertainty]).

Statistics are checked on 20,000 draws: a standard deviation is then within 2 % of its setting with a margin of 4
sigma (its relative spread is 1 / sqrt(2 n) = 0.5 %)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from cooplift.agents.controller import Controller
from cooplift.agents.kalman import KalmanEstimator, KalmanModel
from cooplift.agents.model import hover_input
from cooplift.benchmarks.common import cut_route
from cooplift.scenario import (
    SENSOR_PRESETS,
    ControllerConfig,
    Sensors,
    SensorSpec,
    Uncertainty,
    Vehicle,
    load_scenario,
)
from cooplift.sensors import SensorModel
from cooplift.state import POS, QUAT, RATE, VEL, drone_at_rest, quat_to_euler
from tests.conftest import ROOT
from tests.goldens import assert_same_flight
from tests.helpers import free_port

N = 20_000
DT = 0.01


def _draws(spec: SensorSpec, truth=None, n: int = N, seed: int = 7, drone: str = "d1"):
    model = SensorModel(spec, drone, seed)
    x = drone_at_rest((1.0, 2.0, 3.0)) if truth is None else truth
    out, fresh = [], 0
    for k in range(n):
        fresh += model.advance(k * DT, x)
        out.append(model.last[1])
    return model, np.array(out), fresh


@pytest.mark.parametrize("preset", [p for p in SENSOR_PRESETS if p != "ideal"])
def test_each_preset_draws_the_noise_it_names(preset):
    spec = Sensors(preset=preset, rate_hz=1e3, pos_correlation_s=0.0).resolved()  # a measurement every draw,
    model, xs, fresh = _draws(spec)  # the position white: each std seen on its own
    assert fresh == N
    truth = drone_at_rest((1.0, 2.0, 3.0))
    np.testing.assert_allclose(np.std(xs[:, POS] - truth[POS], axis=0), spec.pos_std_m, rtol=0.02)
    np.testing.assert_allclose(np.std(xs[:, VEL], axis=0), spec.vel_std_m_s, rtol=0.02)
    att = np.array([quat_to_euler(q) for q in xs[:, QUAT]])
    np.testing.assert_allclose(np.std(att, axis=0), math.radians(spec.att_std_deg), rtol=0.02)
    steps = np.diff(xs[:, RATE], axis=0)  # white noise differenced: 2 sigma^2, plus the bias walk's sigma_w^2 dt
    want = 2 * math.radians(spec.rate_std_deg_s) ** 2 + math.radians(spec.gyro_bias_walk_deg_s) ** 2 * DT
    np.testing.assert_allclose(np.var(steps, axis=0), want, rtol=0.04)


def test_the_gyro_bias_random_walks_at_its_rate():
    spec = SensorSpec(preset="test", gyro_bias_walk_deg_s=0.5)
    finals = [SensorModel(spec, f"d{k}", 3) for k in range(400)]
    for m in finals:
        for k in range(101):  # 1 s
            m.advance(k * DT, drone_at_rest((0.0, 0.0, 1.0)))
    bias = np.array([m.bias_rad_s for m in finals])
    # after 1 s a random walk of 0.5 deg/s/sqrt(s) has spread 0.5 deg/s (400 x 3 samples: 4 sigma = 8 %)
    assert np.std(bias) == pytest.approx(math.radians(0.5), rel=0.08)


def test_a_correlated_position_error_has_its_correlation_time_and_its_spread():
    spec = SensorSpec(pos_std_m=(0.5, 0.5, 0.7), pos_correlation_s=0.5)
    _, xs, _ = _draws(spec, n=100_000)
    err = xs[:, 0] - 1.0
    lag = round(0.5 / DT)
    rho = np.corrcoef(err[:-lag], err[lag:])[0, 1]
    assert rho == pytest.approx(math.exp(-1.0), abs=0.05)  # 200 correlation times: +-0.05 covers 4 sigma
    assert np.std(err) == pytest.approx(0.5, rel=0.1)


def test_a_measurement_rate_below_the_call_rate_holds_the_last_one():
    spec = SensorSpec(pos_std_m=(0.01,) * 3, rate_hz=7.0)
    _, xs, fresh = _draws(spec, n=1000)  # 10 s at 100 calls per second
    assert fresh == pytest.approx(70, abs=1)
    changes = np.count_nonzero(np.any(np.diff(xs, axis=0) != 0, axis=1))
    assert changes == fresh - 1


def test_latency_measures_the_past_interpolated_between_samples():
    spec = SensorSpec(latency_s=0.037)
    model = SensorModel(spec, "d1", 0)
    for k in range(100):
        t = k * DT
        x = drone_at_rest((2.0 * t, 0.0, 1.0))
        x[VEL] = (2.0, 0.0, 0.0)
        model.advance(t, x)
        t_m, meas = model.last
        assert t_m == pytest.approx(max(t - 0.037, 0.0), abs=1e-12)
        assert meas[0] == pytest.approx(2.0 * t_m, abs=1e-12)


def test_the_noise_is_the_seeds_and_the_drones_own():
    spec = Sensors(preset="mocap").resolved()
    _, a, _ = _draws(spec, n=200)
    _, b, _ = _draws(spec, n=200)
    _, c, _ = _draws(spec, n=200, drone="d2")
    _, d, _ = _draws(spec, n=200, seed=8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, d)


def test_a_preset_is_overridden_field_by_field():
    spec = Sensors(preset="rtk", latency_s=0.0, att_std_deg=1.0).resolved()
    rtk = SENSOR_PRESETS["rtk"]
    assert spec.latency_s == 0.0 and spec.att_std_deg == 1.0 and spec.pos_std_m == rtk["pos_std_m"]
    assert Sensors().resolved().ideal and not Sensors(preset="mocap").resolved().ideal


def test_the_simhost_sends_each_agent_its_measurement_and_keeps_the_truth(tmp_path):
    from cooplift.planner.node import PlannerNode
    from cooplift.simhost.host import SimHost

    s = load_scenario(REALISTIC / "paper-mocap.toml")
    host, planner = SimHost(s), PlannerNode(s)
    errors = []
    for _ in range(200):  # 20 s on the ground, rotors off (no agent has joined)
        snap = host.snapshot()
        for msg in host.states():
            truth = np.array(snap.states[snap.ids.index(msg.id)])
            assert msg.measured_t_s == pytest.approx(max(snap.t_s - 0.01, 0.0), abs=1e-9)
            errors.append(np.array(msg.state)[POS] - truth[POS])
        host.plan(planner.step(snap))
        host.step({})
    # on the ground the truth is still, so the error is the noise alone (600 draws: 4 sigma is 12 %)
    assert np.std(errors, axis=0) == pytest.approx([5e-4] * 3, rel=0.12)
    assert host.world.state("d1")[2] == pytest.approx(0.0, abs=1e-9)  # the world itself is not noisy


# --- the Kalman estimator ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("preset", ["mocap", "rtk", "gps"])
@pytest.mark.parametrize("disturbance", ["constant", "ramp"])
def test_the_kalman_gain_is_the_riccati_solution_scipy_finds(preset, disturbance):
    cfg = ControllerConfig(disturbance_model=disturbance)
    spec = Sensors(preset=preset).resolved()
    model = KalmanModel(Vehicle(), 9.81, cfg, spec)
    interval = 0.1 * spec.every_ticks(0.1)
    K, P = model.gain(interval)
    F, _ = model.over(interval)
    Q = model.noise_over(interval)
    want = scipy.linalg.solve_discrete_are(F.T, model.C.T, Q, model.R)
    np.testing.assert_allclose(P, want, rtol=1e-6, atol=1e-12 * np.abs(want).max())
    np.testing.assert_allclose(K, want @ model.C.T @ np.linalg.inv(model.C @ want @ model.C.T + model.R),
                               rtol=1e-6, atol=1e-9)
    assert np.abs(np.linalg.eigvals((np.eye(model.n) - K @ model.C) @ F)).max() < 1.0  # the error dies out


def test_the_process_noise_is_van_loans():
    model = KalmanModel(Vehicle(), 9.81, ControllerConfig(), Sensors(preset="mocap").resolved())
    h = 0.1
    ts = np.linspace(0.0, h, 2001)  # Q(h) = int_0^h e^{A s} Qc e^{A' s} ds by the trapezoid rule
    terms = [scipy.linalg.expm(model.A * s) @ model.Qc @ scipy.linalg.expm(model.A * s).T for s in ts]
    want = scipy.integrate.trapezoid(terms, ts, axis=0)
    np.testing.assert_allclose(model.noise_over(h), want, rtol=1e-5, atol=1e-14)


def _hovering_kalman(spec: SensorSpec, force_n, seconds: float = 20.0, dt: float = 0.1):
    """A drone held still by its rotors against its weight and an external force that a measurement cannot see:
    the filter's force estimate must converge to it."""
    v = Vehicle()
    kf = KalmanEstimator(v, 9.81, dt, ControllerConfig(disturbance_model="constant"), spec)
    u = hover_input(v, 9.81)
    rng = np.random.default_rng(1)
    residual = np.zeros(3)
    y = np.zeros(12)
    y[2] = 1.0
    estimates = []
    for k in range(round(seconds / dt)):
        t = k * dt
        if k:
            kf.fly(t - dt, u, residual - np.asarray(force_n))  # (the force is what the drone meets but was not told)
        noise = np.r_[np.asarray(spec.pos_std_m) * rng.standard_normal(3), np.zeros(9)]
        kf.measure(y + noise, t)
        estimates.append(kf.force_n(kf.now(t)))
    return np.array(estimates)


def test_a_steady_force_is_found_through_the_noise():
    spec = Sensors(preset="mocap").resolved()
    force = np.array([0.01, -0.005, -0.02])  # N: a third of the weight, pulling down and aside
    est = _hovering_kalman(spec, force, seconds=30.0)
    late = est[-100:]  # the last 10 s
    np.testing.assert_allclose(late.mean(axis=0), force, atol=1e-3)
    assert late.std(axis=0).max() < 2e-3  # the noise filtered to under 1 % of the weight


def test_an_estimator_is_chosen_by_the_sensors_and_can_be_named():
    ideal, mocap = SensorSpec(), Sensors(preset="mocap").resolved()
    assert Controller(Vehicle(), 9.81, 0.1).estimator == "observer"
    assert Controller(Vehicle(), 9.81, 0.1, sensors=mocap).estimator == "kalman"
    assert Controller(Vehicle(), 9.81, 0.1, ControllerConfig(estimator="observer"), mocap).estimator == "observer"
    assert Controller(Vehicle(), 9.81, 0.1, ControllerConfig(estimator="kalman"), ideal).kalman is not None


def test_the_model_error_is_exactly_its_size_with_a_drawn_sign():
    u = Uncertainty(mass=0.1, inertia=0.2, thrust=0.05, arm=0.1)
    v = Vehicle()
    models = [u.model_of(v, 0, f"d{k}") for k in range(20)]
    for model, gain in models:
        assert abs(model.mass / v.mass - 1) == pytest.approx(0.1)
        assert all(abs(j / j0 - 1) == pytest.approx(0.2) for j, j0 in zip(model.inertia, v.inertia, strict=True))
        assert abs(gain - 1) == pytest.approx(0.05) and abs(model.arm / v.arm - 1) == pytest.approx(0.1)
    assert len({m.mass for m, _ in models}) == 2  # both signs drawn
    assert u.model_of(v, 0, "d1") == u.model_of(v, 0, "d1")
    assert Uncertainty().model_of(v, 0, "d1") == (v, 1.0)
    assert msgspec.structs.asdict(models[0][0]).keys() == msgspec.structs.asdict(v).keys()


# --- whole runs ---------------------------------------------------------------------------------------------------
REALISTIC = ROOT / "scenarios" / "realistic"


@pytest.fixture(scope="module")
def short_mocap(tmp_path_factory) -> Path:
    """realistic/paper-mocap.toml to the end of its first leg of cruise: the lift, d4's join (its own noise stream)
    and a waypoint, all on mocap, 72 ms rotors and the Kalman filter."""
    return cut_route(REALISTIC / "paper-mocap.toml", [(0.0, 0.0, 1.5), (1.06, 0.44, 1.5)],
                     tmp_path_factory.mktemp("short"), land=False)


@pytest.mark.slow
@pytest.mark.network
@pytest.mark.timeout(240)
def test_a_noisy_run_repeats_itself_and_the_distributed_one_flies_it_to_the_last_bit(short_mocap, tmp_path,
                                                                                      local_report):
    from cooplift.app.local import run_local

    local = local_report(short_mocap)
    assert local["status"] == "completed", local["failure"]
    assert all(d["estimator"] == "kalman" and d["sensors"] == "mocap" for d in local["drones"].values())
    assert 0 < local["drones"]["d1"]["estimate_rmse_pos_m"] < 5e-3  # noisy, and filtered
    assert_same_flight(run_local(load_scenario(short_mocap)).to_builtins(), local, exact=True)
    port, report = free_port(), tmp_path / "distributed.json"
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(short_mocap), "--quiet", "--listen",
                           f"tcp/127.0.0.1:{port}", "--run", f"noisy{port}", "--report", str(report)],
                          capture_output=True, text=True, timeout=200)
    assert done.returncode == 0, done.stderr[-2000:]
    assert_same_flight(json.loads(report.read_text()), local, exact=True)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-mocap", "f450-rtk"])
def test_the_realistic_scenarios_complete_within_tolerance(name, local_report):
    r = local_report(REALISTIC / f"{name}.toml")
    tolerance = load_scenario(REALISTIC / f"{name}.toml").plan.tolerance
    assert r["status"] == "completed", r["failure"]
    assert max(r["box"]["waypoint_errors_m"]) < tolerance
    assert all(d["estimate_rmse_pos_m"] > 0 for d in r["drones"].values() if d["tracking_rmse_m"] is not None)


def test_an_agent_is_told_its_model_and_its_sensors_while_the_world_flies_the_truth():
    from cooplift.simhost.host import SimHost
    from cooplift.wire import JoinRequest

    s = load_scenario(REALISTIC / "f450-rtk.toml")
    host = SimHost(s)
    reply = host.admit(JoinRequest(id="d2"))
    assert abs(reply.vehicle.mass / s.vehicle.mass - 1) == pytest.approx(0.1)
    assert host.world.vehicles["d2"].mass == s.vehicle.mass
    assert reply.sensors == s.sensors.resolved() and reply.sensors.preset == "rtk"
    assert SimHost(load_scenario(ROOT / "scenarios" / "paper.toml")).admit(JoinRequest(id="d1")).sensors is None


def test_the_emulated_autopilot_flies_and_reports_the_noisy_estimate_its_sensors_give():
    from cooplift.bridge.vehicle_process import _estimator

    truth = drone_at_rest((1.0, 2.0, 3.0))
    ideal = _estimator(load_scenario(ROOT / "scenarios" / "paper.toml"), "d1")
    assert ideal(0.0, truth) is truth
    gps = _estimator(load_scenario(REALISTIC / "heavy-gps.toml"), "d1")
    seen = np.array([gps(0.02 * k, truth)[POS] for k in range(500)])
    assert 0.05 < np.abs(seen - truth[POS]).mean() < 2.0  # off by the preset's ~0.5 m, drifting
    assert not np.array_equal(seen[0], seen[-1])


def test_check_names_the_sensors_and_the_model_error(capsys):
    from cooplift.app.cli import main

    assert main(["check", str(REALISTIC / "f450-rtk.toml")]) == 0
    out = capsys.readouterr().out
    assert "sensors: rtk (position noise up to 41.2 mm, latency 50 ms), estimator kalman" in out
    assert "model error: mass 10%" in out
    assert main(["check", str(ROOT / "scenarios" / "paper.toml")]) == 0
    assert "sensors" not in capsys.readouterr().out
