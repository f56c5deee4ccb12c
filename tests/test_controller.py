"""agents: linear model vs physics, observer, steady-state target, MPC backends vs CVXPY, fallback, validation."""

from __future__ import annotations

import numpy as np
import pytest

from cooplift.agents.controller import Controller, ControllerInputError
from cooplift.agents.model import continuous, discretize, hover_input, hover_model, with_rotor_lag
from cooplift.agents.mpc import W_D, W_UINF, W_VREF, W_X0, W_XINF, DaqpBackend, MPCProblem, OsqpBackend, Solution
from cooplift.agents.observer import augmented, observer_gain
from cooplift.agents.target import SteadyStateTarget
from cooplift.benchmarks import cvxpy_mpc
from cooplift.physics import drone_derivative
from cooplift.scenario import ControllerConfig, Sensors, Vehicle
from cooplift.state import (
    LIN_DIM,
    N_INPUTS,
    PITCH,
    PITCH_RATE,
    RATE,
    ROLL,
    ROLL_RATE,
    VEL,
    drone_at_rest,
    from_linear,
)
from cooplift.world import World
from tests.helpers import DT, G, V, fly


def _f12(x12: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The simhost physics seen in the linear model's coordinates: d/dt of (pos, vel, Z-Y-X Euler, body rates)."""
    x13 = from_linear(x12)
    out = np.zeros(13)
    drone_derivative(x13, u, V.mass, np.array(V.inertia), V.arm, V.kappa, np.zeros(3), G, out)
    roll, pitch = x12[6], x12[7]
    euler_rates = np.array([  # Z-Y-X Euler-angle rates from body rates
        [1, np.sin(roll) * np.tan(pitch), np.cos(roll) * np.tan(pitch)],
        [0, np.cos(roll), -np.sin(roll)],
        [0, np.sin(roll) / np.cos(pitch), np.cos(roll) / np.cos(pitch)],
    ]) @ x12[9:12]
    return np.r_[out[0:3], out[VEL], euler_rates, out[RATE]]


def test_continuous_model_is_the_jacobian_of_the_physics_at_hover():
    model = continuous(V, G)
    x0, u0 = np.r_[0, 0, 1.0, np.zeros(9)], hover_input(V, G)
    assert np.abs(_f12(x0, u0)).max() < 1e-12  # hover is an equilibrium of both
    h = 1e-6
    jx = np.column_stack([(_f12(x0 + h * e, u0) - _f12(x0 - h * e, u0)) / (2 * h) for e in np.eye(12)])
    ju = np.column_stack([(_f12(x0, u0 + h * e) - _f12(x0, u0 - h * e)) / (2 * h) for e in np.eye(4)])
    np.testing.assert_allclose(jx, model.A, atol=1e-6)
    np.testing.assert_allclose(ju, model.B, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.b + model.B @ u0, 0.0, atol=1e-12)


def test_zoh_and_euler_discretisations():
    c = continuous(V, G)
    euler = discretize(c, DT, "euler")
    np.testing.assert_allclose(euler.A, np.eye(12) + c.A * DT)
    np.testing.assert_allclose(euler.B, c.B * DT)
    zoh = discretize(c, DT, "zoh")
    # exact for the double integrator: z(dt) = z0 + vz dt + (F/m - g) dt^2 / 2
    assert zoh.B[2, 0] == pytest.approx(DT**2 / 2 / V.mass) and zoh.b[2] == pytest.approx(-G * DT**2 / 2)
    with pytest.raises(ValueError):
        discretize(c, DT, "rk4")


def test_the_rotor_lag_model_flies_a_tick_as_the_physics_does():
    """with_rotor_lag, discretised: the rotors' block is the exact first-order step (e^-dt/tau), and a level drone
    in the air, its rotors still and commanded 1.2x hover, ends the tick where the simulator's lagging rotors take it
    (its height and vertical speed within the physics' substep error); the hover model, lag-blind, is far off."""
    from cooplift.scenario import Vehicle
    from cooplift.state import LIN_DIM, VEL0

    tau = 0.04
    v = Vehicle(motor_time_constant_s=tau)
    lagged = discretize(with_rotor_lag(continuous(v, G), tau), DT)
    decay = np.exp(-DT / tau)
    np.testing.assert_allclose(lagged.A[LIN_DIM:, LIN_DIM:], decay * np.eye(4), atol=1e-14)
    np.testing.assert_allclose(lagged.B[LIN_DIM:], (1 - decay) * np.eye(4), atol=1e-14)
    u = np.full(4, 1.2 * v.mass * G / 4)
    x = np.zeros(13)
    x[2], x[6] = 5.0, 1.0
    w = World(DT, 0.001)
    w.add_drone("a", v, (0.0, 0.0, 5.0), state=x)
    w.rotor_forces_n[:] = 0.0
    w.step(u[None, :])
    z0 = np.r_[0, 0, 5.0, np.zeros(9), np.zeros(4)]
    model = lagged.step(z0, u)
    truth = (w.states[0, 2], w.states[0, VEL0 + 2])
    assert model[2] == pytest.approx(truth[0], abs=1e-6) and model[5] == pytest.approx(truth[1], abs=1e-6)
    np.testing.assert_allclose(model[LIN_DIM:], w.rotor_forces_n[0], rtol=1e-12)
    blind = hover_model(v, G, DT).step(z0[:LIN_DIM], u)
    assert abs(blind[5] - truth[1]) > 0.3, (blind[5], truth)


@pytest.mark.parametrize("backend", ["daqp", "osqp", "lqr"])
def test_the_mpc_with_rotor_states_plans_through_the_lag_on_every_backend(backend):
    """[controller] motor_states on lagging rotors: 16 states, the same outputs (the plan's 12 states), and DAQP and
    OSQP agree on the plan."""
    from cooplift.scenario import Vehicle

    v = Vehicle(motor_time_constant_s=0.05)
    ctl = Controller(v, G, DT, ControllerConfig(backend=backend, horizon=12))
    assert ctl.rotor_states and ctl.problem.n == 16
    out = ctl.step(drone_at_rest((0, 0, 1)), (0.3, 0, 1), 0.0)
    assert out.predicted_states.shape == (13, 12) and np.all(np.isfinite(out.predicted_states))
    assert not out.fallback and out.status.startswith(backend)
    if backend != "lqr":
        daqp = Controller(v, G, DT, ControllerConfig(horizon=12)).step(drone_at_rest((0, 0, 1)), (0.3, 0, 1), 0.0)
        np.testing.assert_allclose(out.planned_u_n, daqp.planned_u_n, atol=2e-3)
    hold = Controller(v, G, DT, ControllerConfig(backend=backend, horizon=12))  # at its reference: the rotors,
    for k in range(10):  # known to hold the weight, are commanded to keep on doing so (not spun up from zero)
        held = hold.step(drone_at_rest((0, 0, 1)), (0, 0, 1), k * DT).rotor_forces_n
    np.testing.assert_allclose(held, hover_input(v, G), rtol=0.01)
    blind = Controller(v, G, DT, ControllerConfig(backend=backend, horizon=12, motor_states=False))
    assert blind.problem.n == 12 and not Controller(V, G, DT).rotor_states  # (ideal rotors: no states to add)


def test_observer_poles_are_the_requested_ones():
    model = hover_model(V, G, DT)
    poles = np.arange(93, 108) / 130
    Aa, _, _, _ = augmented(model)
    C = np.hstack([np.eye(LIN_DIM), np.zeros((LIN_DIM, 3))])
    eig = np.linalg.eigvals(Aa - observer_gain(model, poles) @ C)
    np.testing.assert_allclose(np.sort(eig.real), poles, atol=1e-8)
    assert np.abs(eig.imag).max() < 1e-8
    ramp = ControllerConfig(disturbance_model="ramp").poles(DT)  # 18: the force's rate as 3 more states
    Aa, _, _, _ = augmented(model, ramp=True)
    C = np.hstack([np.eye(LIN_DIM), np.zeros((LIN_DIM, 6))])
    eig = np.linalg.eigvals(Aa - observer_gain(model, ramp) @ C)
    np.testing.assert_allclose(np.sort(eig.real), np.sort(ramp), atol=1e-6)


@pytest.mark.slow
def test_the_observer_gain_is_the_same_whichever_blas_kernel_computes_it():
    """The gain is built in closed form: OpenBLAS's generic kernels (as on another CPU) give it to the last bits.
    scipy's place_poles, used before, moved by up to 74 % here, so every golden was bound to one machine."""
    import os
    import subprocess
    import sys

    code = ("import sys; from agents.model import hover_model; from agents.observer import observer_gain;"
            "from cooplift.scenario import ControllerConfig, Vehicle;"
            "gain = observer_gain(hover_model(Vehicle(), 9.81, 0.1), ControllerConfig().poles(0.1));"
            "sys.stdout.write(gain.tobytes().hex())")
    gains = []
    for kernel in (None, "Prescott", "Sandybridge"):
        env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_CORETYPE"} | (
            {"OPENBLAS_CORETYPE": kernel} if kernel else {})
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
        gains.append(np.frombuffer(bytes.fromhex(out)))
    for g in gains[1:]:
        np.testing.assert_allclose(g, gains[0], rtol=0, atol=1e-12 * np.abs(gains[0]).max())


def test_the_ramp_model_follows_a_ramping_load_that_the_constant_model_lags():
    """A sideways pull growing at 2 % of the weight per second (a rope taking up its load): after the transient
    the ramp model's estimate has no lag (but the half tick over which the force grows); the constant model's trails
    by the ramp rate times its time constants."""
    rate = 0.02 * V.mass * G
    lags = {}
    for model in ("ramp", "constant"):
        cfg = ControllerConfig(disturbance_model=model)
        world = World(DT, 0.001, G)
        world.add_drone("a", V, (0.0, 0.0, 1.0))
        ctl = Controller(V, G, DT, cfg)
        for k in range(100):
            force = np.array([rate * k * DT, 0.0, 0.0])
            out = ctl.step(world.state("a"), (0.0, 0.0, 1.0), k * DT)
            world.step(out.rotor_forces_n[None, :], force[None, :])
        lags[model] = rate * 99 * DT - out.force_estimate_n[0]
    assert abs(lags["ramp"]) <= 0.6 * rate * DT, lags  # within half a tick (the force grows over the tick)
    assert lags["constant"] >= 0.5 * rate, lags  # half a second or more behind


@pytest.mark.parametrize("force_n", [(0.2 * V.mass * G, 0, 0),
                                     (0.2 * V.mass * G / np.sqrt(2), 0, -0.2 * V.mass * G / np.sqrt(2))],
                         ids=["sideways", "sideways-and-down"])
def test_observer_finds_a_constant_force_within_3_percent_in_3_s(force_n):
    run = fly((0, 0, 1), seconds=8, start=(0, 0, 1), force_n=force_n, onset_s=2.0)
    err = np.linalg.norm(run["est"] - force_n, axis=1) / np.linalg.norm(force_n)
    after = run["t"] >= 2.0 + 3.0 + DT  # the estimate at tick k was formed from measurements up to k - 1
    assert err[after].max() <= 0.03


def test_target_equals_cvxpy():
    model = hover_model(V, G, DT)
    R = 100 * np.eye(4)
    target = SteadyStateTarget(model, R)
    rng = np.random.default_rng(0)
    for _ in range(10):
        p, yaw, d = rng.uniform(-2, 2, 3), rng.uniform(-0.5, 0.5), rng.uniform(-0.06, 0.06, 3)
        x, u = target.solve(p, yaw, d)
        xr, ur = cvxpy_mpc.cvxpy_target(model, R, p, yaw, d)
        np.testing.assert_allclose(x, xr, atol=1e-8)
        np.testing.assert_allclose(u, ur, atol=1e-8)
        np.testing.assert_allclose(model.A @ x + model.B @ u + model.b + model.Bd @ d, x, atol=1e-12)


@pytest.fixture(scope="module")
def closed_loop_qps():
    """380 QPs from closed loops on the nonlinear simulator: a step from the ground to (1, 1, 1.5) under a sideways
    force and a step to (-1, 0, 1) (hard limits active on many ticks); a sudden push of half the weight (the
    softened limits in use); a reference moving at 0.3 m/s (v_ref != 0)."""
    runs = [
        fly((1, 1, 1.5), seconds=10, force_n=(0, 0.2 * V.mass * G, 0), record_w=True),
        fly((-1, 0, 1.0), seconds=10, start=(1, 1, 1.5), record_w=True),
        fly((0, 0, 1.5), seconds=12, start=(0, 0, 1.5), force_n=(0.5 * V.mass * G, 0, -0.3 * V.mass * G), onset_s=2.0,
            record_w=True),
        fly(lambda t: ((0.3 * t, 0.0, 1.0), (0.3, 0.0, 0.0)), seconds=6, start=(0, 0, 1.0), record_w=True),
    ]
    return runs[0]["ctl"].problem, [w for r in runs for w in r["ws"]]


@pytest.fixture(scope="module")
def reference_solutions(closed_loop_qps):
    problem, ws = closed_loop_qps
    ref = cvxpy_mpc.CvxpyMPC(problem, rebuild=False, solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11,
                             tol_feas=1e-11)
    return [ref.solve(w) for w in ws]


@pytest.mark.xdist_group("closed-loop-qps")  # one worker flies their fixture once
@pytest.mark.slow
def test_the_reference_qps_exercise_limits_slack_and_moving_references(closed_loop_qps, reference_solutions):
    _, ws = closed_loop_qps
    assert sum(s.max() > 1e-6 for _, s, _ in reference_solutions) >= 20  # softened limits in use
    assert sum(np.abs(w[W_VREF]).max() > 0 for w in ws) >= 50


@pytest.mark.parametrize("backend,tol_u,tol", [(DaqpBackend, 1e-6, 1e-6), (OsqpBackend, 1e-4, 5e-4)],
                         ids=["daqp", "osqp"])
@pytest.mark.xdist_group("closed-loop-qps")  # one worker flies their fixture once
@pytest.mark.slow
def test_backend_equals_cvxpy_clarabel(backend, tol_u, tol, closed_loop_qps, reference_solutions):
    """Clarabel at 1e-11 gaps is the truth. DAQP: the whole plan within 1e-6 N (it is exact to ~1e-9). OSQP (eps
    1e-5, polishing): u0 within 1e-4 N. Every plan respects every constraint within the solver's tolerance: DAQP's
    primal tolerance 1e-6; for OSQP 5e-4 rad (0.03 deg): eps 1e-5 bounds the residual eps_abs + eps_rel
    max(|A z|, |z|) of its scaled problem, where z includes the slack in units of 0.01 rad, so a row's residual grows
    with the violation it softens (~2e-4 seen here). The states checked are the solver's own."""
    problem, ws = closed_loop_qps
    solver = backend(problem)
    idx, lim, slack_of = problem.constrained_rows()
    every = 1 if backend is DaqpBackend else 2  # OSQP takes up to 12,900 iterations on some: every other state
    for w, (u_ref, _, status) in list(zip(ws, reference_solutions, strict=True))[::every]:
        assert status == "optimal"
        sol: Solution = solver.solve(w)
        assert sol.ok, sol.status
        if backend is DaqpBackend:
            np.testing.assert_allclose(sol.u_n, u_ref, atol=tol_u)
        np.testing.assert_allclose(sol.u_n[0], u_ref[0], atol=tol_u)
        assert sol.u_n.min() >= -tol and sol.u_n.max() <= problem.max_force_n + tol
        x = sol.states.reshape(-1)
        excess = np.abs(x[idx]) - lim - sol.slack[slack_of]
        assert excess.max() <= tol, excess.max()
        assert sol.slack.min() >= -tol


@pytest.mark.xdist_group("closed-loop-qps")  # one worker flies their fixture once
@pytest.mark.slow
def test_soft_limits_are_exact_when_the_hard_problem_is_feasible(closed_loop_qps):
    """The exact-penalty theorem, checked: where the hard-limited problem is feasible and the multipliers of each
    quantity's limits sum to less than the L1 weight, the softened problem has zero slack and the hard solution.
    (Close to infeasibility the multipliers grow without bound and no finite weight is exact; those QPs are counted,
    and there the softened problem trades a small violation for a bounded cost.)"""
    import cvxpy as cp

    from cooplift.agents.mpc import SLACK_LINEAR

    problem, ws = closed_loop_qps
    solver = DaqpBackend(problem)
    model = problem.model
    exact = near_boundary = 0
    data = {k: cp.Parameter(n) for k, n in (("x0", LIN_DIM), ("c", LIN_DIM), ("xinf", LIN_DIM), ("uinf", N_INPUTS),
                                            ("vref", 3))}
    prob, U, s, soft = cvxpy_mpc._mpc(problem, *data.values())  # built once (it was per QP: 25 s of the test)
    hard = cp.Problem(prob.objective, prob.constraints + [s == 0])
    for w in ws[::10]:
        for k, v in (("x0", w[W_X0]), ("c", model.b + model.Bd @ w[W_D]), ("xinf", w[W_XINF]),
                     ("uinf", w[W_UINF]), ("vref", w[W_VREF])):
            data[k].value = v
        hard.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        if hard.status != "optimal":
            continue
        mu = np.zeros(4)
        for con, j in soft:
            mu[j] += float(np.sum(np.abs(con.dual_value)))
        if mu.max() < 1e-6:
            continue  # no limit active: nothing to learn here
        if mu.max() >= 0.9 * SLACK_LINEAR:
            near_boundary += 1
            continue
        sol = solver.solve(w)
        assert sol.slack.max() <= 1e-7
        np.testing.assert_allclose(sol.u_n, U.value, atol=1e-6)
        exact += 1
    assert exact >= 5, (exact, near_boundary)


class _FailingBackend:
    """A backend whose solver always fails (to exercise the fallback path)."""

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem

    def solve(self, w):
        n = self.problem.horizon
        return Solution(np.full((n, 4), np.nan), np.full((n, 12), np.nan), np.zeros(4), False, "failed", 0, 0.0)


def test_fallback_shifts_the_last_plan_then_hovers_and_never_emits_garbage():
    ctl = Controller(V, G, DT)
    x = drone_at_rest((0, 0, 1))
    ctl.step(x, (0.5, 0, 1), 0.0)
    plan = ctl._plan.copy()
    ctl.backend = _FailingBackend(ctl.problem)
    outs = [ctl.step(x, (0.5, 0, 1), DT * (k + 1)) for k in range(ctl.cfg.horizon + 3)]
    assert all(o.fallback for o in outs) and ctl.fallbacks == len(outs)
    np.testing.assert_allclose(outs[0].rotor_forces_n, plan[1])
    np.testing.assert_allclose(outs[-1].rotor_forces_n, outs[-1].target_input)
    for o in outs:
        assert np.all(np.isfinite(o.rotor_forces_n))
        assert o.rotor_forces_n.min() >= 0 and o.rotor_forces_n.max() <= V.max_rotor_force


@pytest.mark.parametrize("bad", [
    dict(state=np.full(13, np.nan)), dict(state=np.zeros(12)), dict(ref_pos_m=(0, 0)),
    dict(ref_pos_m=(0, np.inf, 1)), dict(t_s=np.nan), dict(state="abc"), dict(state=np.r_[np.zeros(6), 2, 0, 0, 0,
                                                                                           np.zeros(3)])])
def test_bad_input_is_refused_and_leaves_the_controller_unchanged(bad):
    ctl = Controller(V, G, DT)
    good = dict(state=drone_at_rest((0, 0, 1)), ref_pos_m=(0, 0, 1), t_s=0.0)
    ctl.step(**good)
    z, ticks, last = ctl.observer.z.copy(), ctl.ticks, ctl._last
    with pytest.raises(ControllerInputError):
        ctl.step(**{**good, "t_s": DT, **bad})
    assert np.array_equal(ctl.observer.z, z) and ctl.ticks == ticks and ctl._last is last


def test_time_must_not_go_backwards():
    ctl = Controller(V, G, DT)
    ctl.step(drone_at_rest((0, 0, 1)), (0, 0, 1), 1.0)
    with pytest.raises(ControllerInputError, match="backwards"):
        ctl.step(drone_at_rest((0, 0, 1)), (0, 0, 1), 0.5)


@pytest.mark.parametrize(("backend", "tau_s", "estimator"), [
    ("daqp", 0.0, "observer"), ("daqp", 0.05, "observer"), ("lqr", 0.0, "observer"), ("lqr", 0.05, "observer"),
    ("daqp", 0.0, "kalman"), ("daqp", 0.05, "kalman")])
def test_the_lean_tick_gives_the_answers_of_the_tick_step_by_step_to_the_last_bit(backend, tau_s, estimator):
    """An on-time tick runs on floats gathered into a few vectors (Controller._on_time); step by step in numpy
    (lean = False) the same operations give the same answers, bit for bit, for 150 ticks on a moving reference under
    a pull, with ideal rotors and with the MPC's rotor states, on the observer and on the Kalman estimator (mocap).
    Each took its own way every tick."""
    vehicle = Vehicle(motor_time_constant_s=tau_s)
    cfg = ControllerConfig(backend=backend)
    sensors = Sensors(preset="mocap").resolved() if estimator == "kalman" else None
    lean, plain = Controller(vehicle, G, DT, cfg, sensors), Controller(vehicle, G, DT, cfg, sensors)
    assert (lean.kalman is None) == (estimator == "observer")
    plain.lean = False
    taken = []
    lean._on_time = lambda *args, way=lean._on_time: taken.append(1) or way(*args)
    plain._on_time = lambda *args: pytest.fail("the plain controller took the lean way")
    world = World(DT, 0.001, G)
    world.add_drone("a", vehicle, (0.0, 0.0, 0.0))
    for k in range(150):
        t, x = k * DT, world.state("a")
        ref, vel = (0.1 * t, 0.05 * t, 1.0), (0.1, 0.05, 0.0)
        a, b = lean.step(x, ref, t, ref_vel_m_s=vel), plain.step(x, ref, t, ref_vel_m_s=vel)
        for name in ("rotor_forces_n", "force_estimate_n", "target_state", "target_input", "predicted_states",
                     "planned_u_n", "estimate"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{name}, {k}")
        np.testing.assert_array_equal(lean.last_w, plain.last_w)
        np.testing.assert_array_equal(*((c.observer.z if c.kalman is None else c._z) for c in (lean, plain)))
        world.step(a.rotor_forces_n[None, :], np.array([[0.02, -0.01, -0.05]]))
    assert len(taken) == 149  # (every tick but the first)
    assert np.abs(a.force_estimate_n - (0.02, -0.01, -0.05)).max() < 5e-3  # (and the pull was found)


@pytest.mark.parametrize("backend", ["daqp", "osqp", "lqr"])
def test_controller_output_is_complete_for_every_backend(backend):
    """Conformance of every backend through the Controller: shapes, finiteness, diagnostics."""
    ctl = Controller(V, G, DT, ControllerConfig(backend=backend, horizon=12))
    out = ctl.step(drone_at_rest((0, 0, 1)), (0.3, 0, 1), 0.0)
    positions, nxt = out.plan_outline()  # (alone, before the states: what a command carries of them)
    assert out.rotor_forces_n.shape == (4,) and out.predicted_states.shape == (13, 12)
    np.testing.assert_allclose(positions, out.predicted_states[:, :3], rtol=0, atol=1e-12)
    np.testing.assert_allclose(nxt, out.predicted_states[1], rtol=0, atol=1e-12)
    assert out.force_estimate_n.shape == (3,) and out.target_state.shape == (12,) and out.target_input.shape == (4,)
    assert out.solve_ms >= 0 and out.step_ms >= out.solve_ms and out.status.startswith(backend) and not out.fallback
    assert np.all(np.isfinite(out.predicted_states))


def test_predicted_plan_respects_the_limits_in_a_step():
    out = Controller(V, G, DT).step(drone_at_rest((0, 0, 1)), (3, -2, 2), 0.0)
    lim_t, lim_r = np.deg2rad(15), np.deg2rad(10)
    assert np.abs(out.predicted_states[1:, [ROLL, PITCH]]).max() <= lim_t + 1e-6
    assert np.abs(out.predicted_states[1:-1, [ROLL_RATE, PITCH_RATE]]).max() <= lim_r + 1e-6


@pytest.mark.parametrize("name", ["paper.toml", "classes/crazyflie.toml", "classes/heavy.toml"])
def test_the_agents_own_expm_and_riccati_solver_equal_scipys(name):
    """agents/linalg.py (an agent starts without scipy) against scipy.linalg, on each class's hover model at its
    control period and at 1 s (a larger norm: more squarings); and on a random matrix."""
    import scipy.linalg as sl

    from cooplift.agents.controller import weights
    from cooplift.agents.linalg import expm, solve_dare
    from cooplift.scenario import load_scenario
    from tests.conftest import ROOT

    s = load_scenario(ROOT / "scenarios" / name)
    c = continuous(s.vehicle, G)
    inputs = np.hstack([c.B, c.b[:, None], c.Bd])
    block = np.zeros((LIN_DIM + inputs.shape[1],) * 2)
    block[:LIN_DIM, :LIN_DIM], block[:LIN_DIM, LIN_DIM:] = c.A, inputs
    for M in (block * s.sim.control_dt, block * 1.0, np.random.default_rng(0).normal(0.0, 3.0, (8, 8))):
        np.testing.assert_allclose(expm(M), sl.expm(M), rtol=0, atol=1e-13 * np.abs(sl.expm(M)).max())
    m = hover_model(s.vehicle, G, s.sim.control_dt)
    Q, R = weights(s.controller, s.vehicle, G)
    P = sl.solve_discrete_are(m.A, m.B, Q, R)
    np.testing.assert_allclose(solve_dare(m.A, m.B, Q, R), P, rtol=0, atol=1e-12 * np.abs(P).max())
    with pytest.raises(ArithmeticError, match="did not converge"):  # an unstabilisable pair: no solution
        solve_dare(np.diag([2.0, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))


def test_lqr_backend_is_the_infinite_horizon_lqr_law():
    """Unconstrained, with the Riccati terminal cost, the condensed problem's first input is u_inf - K (x0 - x_inf)
    with K the infinite-horizon LQR gain: an independent check of the condensed cost."""
    from scipy.linalg import solve_discrete_are

    from cooplift.agents.mpc import LqrBackend, pack_w

    ctl = Controller(V, G, DT)
    A, B, Q, R = ctl.model.A, ctl.model.B, ctl.problem.Q, ctl.problem.R
    P = solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    lqr = LqrBackend(ctl.problem)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x0 = np.r_[rng.normal(0, 0.05, 3) + (0, 0, 1), rng.normal(0, 0.02, 9)]
        x_inf, u_inf = ctl.target.solve(np.array([0, 0, 1.0]), 0.0, np.zeros(3))
        sol = lqr.solve(pack_w(x0, np.zeros(3), x_inf, u_inf))
        np.testing.assert_allclose(sol.u_n[0], u_inf - K @ (x0 - x_inf), atol=1e-9)
