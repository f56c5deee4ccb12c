"""One drone's controller: observer + steady-state target + MPC (paper section III), one `step` per control tick.

The controller knows its own vehicle and nothing else: the box, its ropes and the other drones reach it only as the
force its observer estimates.
"""

from __future__ import annotations

import math
import time
from typing import Protocol

import numpy as np

from cooplift.agents.kalman import KalmanEstimator
from cooplift.agents.linalg import solve_dare
from cooplift.agents.model import continuous, discretize, hover_input, hover_model, with_rotor_lag
from cooplift.agents.mpc import MPCProblem, Solution, _hover_rows, free_response_map, make_backend
from cooplift.agents.observer import (
    DisturbanceObserver,
    attitude_terms,
    residual_floats,
    residual_of,
    thrust_residual_n,
)
from cooplift.agents.target import SteadyStateTarget
from cooplift.airframe import motor_lag
from cooplift.scenario import ControllerConfig, SensorSpec, Vehicle
from cooplift.state import (
    DRONE_DIM,
    L_ANG,
    L_POS,
    LIN_DIM,
    N_DIST,
    N_INPUTS,
    PITCH,
    POS,
    QUAT,
    RATE,
    ROLL,
    VEL,
    YAW,
    euler_floats,
    quat_floats,
    wrap_rad,
)


class ControllerInputError(ValueError):
    """A measurement or reference the controller refuses (its state is left unchanged)."""


class ControlOutput:
    """One step's answer: the rotor forces to apply now and what they came from.

    rotor_forces_n (4,) to apply now [N], always finite and within [0, max_rotor_force]
    predicted_states (N+1, 12) linear-model prediction x_0..x_N of the plan in use (a zero-argument callable is
    taken too: it is called, once, when the states are first asked for; the step leaves them to be computed so)
    force_estimate_n (3,) external force estimate [N; world ENU]
    target_state (12,), target_input (4,) [N]: the steady-state target x_inf, u_inf
    solve_ms: the QP solver's time; step_ms: the whole step (observer + target + QP + bookkeeping)
    iterations, status: the solver's; fallback: the QP failed and the previous plan (or hover) was used
    soft_violation: largest slack of the softened state limits [rad or rad/s]; 0 when none is violated
    planned_u_n (N, 4): the plan's rotor forces u_0..u_{N-1} [N] (u_0 = rotor_forces_n), which the simhost flies
    while no newer command comes; estimate (12,): the state it planned from (the measurement, or the Kalman estimate)
    """

    __slots__ = ("rotor_forces_n", "_predicted", "force_estimate_n", "target_state", "target_input", "solve_ms",
                 "step_ms", "iterations", "status", "fallback", "soft_violation", "planned_u_n", "estimate")

    def __init__(self, rotor_forces_n: np.ndarray, predicted_states, force_estimate_n: np.ndarray,
                 target_state: np.ndarray, target_input: np.ndarray, solve_ms: float, step_ms: float,
                 iterations: int, status: str, fallback: bool, soft_violation: float,
                 planned_u_n: np.ndarray | None = None, estimate: np.ndarray | None = None) -> None:
        # (a plain slotted class: a frozen dataclass's __init__ alone took 5 % of the step)
        self.rotor_forces_n, self._predicted = rotor_forces_n, predicted_states
        self.force_estimate_n, self.target_state, self.target_input = force_estimate_n, target_state, target_input
        self.solve_ms, self.step_ms, self.iterations, self.status = solve_ms, step_ms, iterations, status
        self.fallback, self.soft_violation = fallback, soft_violation
        self.planned_u_n, self.estimate = planned_u_n, estimate

    @property
    def predicted_states(self) -> np.ndarray:
        if callable(self._predicted):
            self._predicted = self._predicted()
        return self._predicted

    def plan_outline(self) -> tuple[np.ndarray, np.ndarray]:
        """(the plan's positions x_0..x_N (N+1, 3) [m; world ENU], its next state x_1 (12,)): what a command
        carries of it, computed alone (a quarter of the states' rows) while the states are still to be."""
        if isinstance(self._predicted, _Prediction):
            return self._predicted.outline()
        states = self.predicted_states
        return states[:, L_POS], states[1]


class _Prediction:
    """A plan's predicted states, computed when first asked for: (u_0..u_{N-1}, raw) -> x_1..x_N is one mat-vec (raw:
    the step's raw vector, see Controller._fold_data; x_0 is its first 12)."""

    def __init__(self, ctl: Controller, u_n: np.ndarray, raw: np.ndarray) -> None:
        self.ctl, self.u_n, self.raw = ctl, u_n, raw

    def _data(self) -> np.ndarray:
        return np.concatenate((self.u_n.reshape(-1), self.raw))

    def __call__(self) -> np.ndarray:
        out = np.empty((len(self.u_n) + 1, LIN_DIM))
        out[0] = self.raw[:LIN_DIM]
        out[1:] = (self.ctl._predict @ self._data()).reshape(-1, LIN_DIM)
        return out

    def outline(self) -> tuple[np.ndarray, np.ndarray]:
        rows = self.ctl._outline @ self._data()  # (x_0's position passed through first: no stacking)
        return rows[:-LIN_DIM].reshape(-1, 3), rows[-LIN_DIM:]


class DroneController(Protocol):
    """What the mission needs of a drone's controller; implement it to fly your own (see README)."""

    def step(self, state: np.ndarray, ref_pos_m, t_s: float, ref_yaw_rad: float = 0.0,
             ref_vel_m_s=None) -> ControlOutput:
        """Measured state (13,), reference position (3,) [m; world ENU], time [s], reference velocity (3,)
        [m/s; world ENU] or None -> ControlOutput.

        On a late link the agent also passes, as keywords, flown_u_n (the rotor forces the drone flew, tick by tick,
        since the last step) and pending_u_n (those it will fly before this command does); a controller without
        them still flies, only without latency compensation (see Controller.step)."""
        ...


def _vector(name: str, value, size: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ControllerInputError(f"{name}: must be {size} numbers") from None
    if arr.shape != (size,):
        raise ControllerInputError(f"{name}: must have shape ({size},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ControllerInputError(f"{name}: must be finite, got {arr.tolist()}")
    return arr


def weights(cfg: ControllerConfig, vehicle: Vehicle, gravity: float) -> tuple[np.ndarray, np.ndarray]:
    """(Q (12, 12), R (4, 4)) from the per-unit diagonal weights of the config (R scaled to the vehicle's hover
    force unless absolute)."""
    q = np.repeat([cfg.q_pos, cfg.q_vel, cfg.q_angle, cfg.q_rate], 3)
    return np.diag(q), cfg.input_weight(vehicle, gravity) * np.eye(N_INPUTS)


_NO_INPUTS = np.zeros((0, N_INPUTS))
_ONE = (1.0,)


def _checked(state, ref_pos_m, ref_vel_m_s, t_s, ref_yaw_rad) -> tuple[list, list, list, float, float]:
    """(state (13), ref_pos_m (3), ref_vel_m_s (3) as lists of floats, t_s, ref_yaw_rad), checked: one sum tells
    that all are finite (a NaN or an infinity makes it so); only a refused input is looked at part by part, to name
    what is wrong."""
    try:
        x13, ref = _floats(state), _floats(ref_pos_m)
        vel = [0.0, 0.0, 0.0] if ref_vel_m_s is None else _floats(ref_vel_m_s)
        t, yaw = float(t_s), float(ref_yaw_rad)
        fine = len(x13) == DRONE_DIM and len(ref) == len(vel) == 3 and \
            math.isfinite(sum(x13) + sum(ref) + sum(vel) + t + yaw)
    except (TypeError, ValueError, OverflowError):
        fine = False
    if not fine:  # (raises, naming the first input that is wrong; a finite sum that overflowed passes)
        x13, ref = _vector("state", state, DRONE_DIM).tolist(), _vector("ref_pos_m", ref_pos_m, 3).tolist()
        vel = [0.0, 0.0, 0.0] if ref_vel_m_s is None else _vector("ref_vel_m_s", ref_vel_m_s, 3).tolist()
        t, yaw = float(_vector("t_s", [t_s], 1)[0]), float(_vector("ref_yaw_rad", [ref_yaw_rad], 1)[0])
    return x13, ref, vel, t, yaw


def _floats(value) -> list:
    return value.tolist() if isinstance(value, np.ndarray) else [float(c) for c in value]


def _linear(p: list, ref_yaw: float, weight_n: float) -> tuple[list, tuple, tuple]:
    """(the linear-model state as 12 floats with its yaw taken next to the reference's, the attitude quaternion as
    floats, its residual terms: observer.attitude_terms) of a drone's state (13 floats), whose quaternion must have
    unit norm."""
    quat = qw, qx, qy, qz = tuple(p[QUAT])
    if abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) > 1e-6:
        raise ControllerInputError("state: quaternion must have unit norm")
    roll, pitch, yaw = euler_floats(qw, qx, qy, qz)
    lin = [*p[POS], *p[VEL], roll, pitch, ref_yaw + wrap_rad(yaw - ref_yaw), *p[RATE]]  # (the L_ layout)
    return lin, quat, attitude_terms(qw, qx, qy, qz, roll, pitch, weight_n)


def _inputs(name: str, value) -> np.ndarray:
    """(n, 4) rotor forces [N], finite."""
    try:
        arr = np.asarray(value, dtype=float).reshape(-1, 4)
    except (TypeError, ValueError) as exc:
        raise ControllerInputError(f"{name}: expected (n, 4) rotor forces [N]") from exc
    if not np.isfinite(arr).all():
        raise ControllerInputError(f"{name}: must be finite")
    return arr


LEAD_LIMIT = 0.1  # the motor compensation's lead, at most this fraction of the hover force per rotor: unbounded, it
# amplified each tick's change 1.8x (the heavy class at 50 ms) and rang the stiff ropes' 10 Hz mode at lift-off
MAX_REF_ACC_M_S2 = 0.5  # a reference accelerating faster than this jumped (the planner's are 0.1-0.3 m/s^2)


class Controller:
    def __init__(self, vehicle: Vehicle, gravity: float, dt: float, cfg: ControllerConfig | None = None,
                 sensors: SensorSpec | None = None) -> None:
        cfg = cfg or ControllerConfig()
        sensors = sensors or SensorSpec()
        self.cfg, self.vehicle, self.gravity, self.dt = cfg, vehicle, gravity, dt
        self.model = hover_model(vehicle, gravity, dt, cfg.discretization)  # (the estimators' and the target's)
        tau = vehicle.motor_time_constant_s
        self.rotor_states = cfg.motor_states and tau > 0.0  # the MPC plans the commands through the rotors' lag
        plan_model = self.model
        Q, R = weights(cfg, vehicle, gravity)
        if self.rotor_states:  # (always exact: Euler's step of a lag shorter than half a tick is unstable)
            plan_model = discretize(with_rotor_lag(continuous(vehicle, gravity), tau), dt, "zoh")
            Q = np.block([[Q, np.zeros((LIN_DIM, N_INPUTS))], [np.zeros((N_INPUTS, LIN_DIM + N_INPUTS))]])
        P = solve_dare(plan_model.A, plan_model.B, Q, R)  # infinite-horizon LQR cost-to-go as terminal
        self.problem = MPCProblem(plan_model, Q, R, 0.5 * (P + P.T), cfg.horizon, vehicle.max_rotor_force,
                                  np.deg2rad(cfg.max_tilt_deg), np.deg2rad(cfg.max_rate_deg_s))
        self.backend = make_backend(cfg.backend, self.problem)
        self.observer = DisturbanceObserver(self.model, cfg.poles(dt))
        self.estimator = cfg.estimator_for(sensors)
        self.kalman = KalmanEstimator(vehicle, gravity, dt, cfg, sensors) if self.estimator == "kalman" else None
        self._z: np.ndarray | None = None  # the Kalman estimate now
        self._rotors: np.ndarray | None = None  # with a motor lag: the rotor forces now, as the lag has them [N]
        self.target = SteadyStateTarget(self.model, R)
        self._hover = hover_input(vehicle, gravity)
        self._weight_n = vehicle.mass * gravity
        self._lag = motor_lag(dt, tau) if tau > 0.0 else (0.0, 1.0)  # (decay, mean gain) of the rotors over a tick
        self.lean = True  # an on-time tick on floats (False: the same numbers in numpy steps)
        self._fold_data()
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (x_lin, quat, u) of the last tick
        self._prev: tuple[list, tuple, list] | None = None  # the same as floats: (x_lin, attitude_terms, u)
        self._z_floats: tuple[np.ndarray | None, list] = (None, [])  # (observer.z, as floats) after a lean tick
        self._plan: np.ndarray | None = None  # (N, 4) last successful plan
        self._plan_age = 0
        self._t_s = -np.inf
        self._ref_vel: tuple[float, np.ndarray] | None = None  # (t_s, reference velocity) of the last step
        self._raw = None  # the last step's raw vector (see _fold_data)
        self.ticks = 0
        self.fallbacks = 0  # ticks on which the QP failed
        self.soft_active_ticks = 0  # ticks on which a softened tilt or rate limit was in use

    def step(self, state: np.ndarray, ref_pos_m, t_s: float, ref_yaw_rad: float = 0.0,
             ref_vel_m_s=None, *, flown_u_n=None, pending_u_n=None, measured_t_s=None) -> ControlOutput:
        """Measured drone state (13,) (layout cooplift.state), reference position [m; world ENU], time [s],
        optionally the reference's velocity [m/s; world ENU] (a moving reference is then tracked without lag) ->
        rotor forces and diagnostics. Non-finite or wrongly shaped input raises ControllerInputError.

        Latency (both default to an on-time link): flown_u_n (g, 4) [N] the rotor forces the drone flew over each
        of the g ticks since the last step (default: this controller's last output, once), for the observer;
        pending_u_n (d, 4) [N] those it will fly over the next d ticks before this command takes effect: the plan
        then starts from the state and force the observer's model predicts d ticks ahead, against the reference
        extrapolated d ticks ahead (with its velocity and the acceleration between the last two).

        measured_t_s: when the state was measured (its latency; default t_s); the Kalman estimator uses it, the
        observer takes the state as it comes."""
        t0 = time.perf_counter()
        x13, ref, ref_vel, t_s, ref_yaw = _checked(state, ref_pos_m, ref_vel_m_s, t_s, ref_yaw_rad)
        if t_s < self._t_s:
            raise ControllerInputError(f"t_s: time went backwards ({t_s} < {self._t_s})")
        if self._folded_for is not self.backend:  # (a backend swapped in after construction: benchmarks, tests)
            self._fold_data()
        if flown_u_n is None and pending_u_n is None and self._last is not None and self.lean:
            return self._on_time(t0, x13, ref, ref_vel, t_s, ref_yaw, measured_t_s)
        flown = None if flown_u_n is None else _inputs("flown_u_n", flown_u_n)
        pending = _NO_INPUTS if pending_u_n is None else _inputs("pending_u_n", pending_u_n)
        x_list, quat, terms = _linear(x13, ref_yaw, self._weight_n)  # yaw measured next to its reference
        x = np.array(x_list)
        if self._last is not None:
            flown = [self._last[2]] if flown is None or not len(flown) else flown
        felt = self._through_motors(flown)  # what the rotors gave (their lag known from the vehicle)
        force = None
        if self.kalman is not None:
            x, quat, force = self._kalman(x, quat, t_s, t_s if measured_t_s is None else float(measured_t_s), felt)
            terms = attitude_terms(*quat, float(x[ROLL]), float(x[PITCH]), self._weight_n)
        u_last = (flown[-1] if flown is not None else self._last[2]) if self._last is not None else self._hover
        r = residual_of(terms, sum(u_last.tolist()))
        pending_felt, rotors_ahead = self._pending_through_motors(pending)
        data, force, x0, self._raw = self._tick_data(x, quat, felt, r, pending, pending_felt, rotors_ahead,
                                                     ref, ref_yaw, ref_vel, t_s, force)
        sol = self.backend.solve_data(data) if self._n_data else self.backend.solve(data)
        return self._answer(t0, sol, data[self._x_inf], data[self._u_inf], x, x0, quat, (x.tolist(), terms), force,
                            t_s, ref_vel, pending[0].copy() if len(pending) else None)

    def _on_time(self, t0: float, x13: list, ref: list, ref_vel: list, t_s: float, ref_yaw: float,
                 measured_t_s) -> ControlOutput:
        """step() of an on-time tick (no ticks flown or pending given): what _observe (or _kalman) and _tick_data
        do, the same operations on the same numbers (the same answers to the last bit), each vector gathered in one
        list of floats: on the observer two mat-vecs (its update; the target and the solver's vectors) and a third
        of the numpy calls before the solve."""
        x_list, quat, terms = _linear(x13, ref_yaw, self._weight_n)
        x_prev, terms_prev, u_prev = self._prev  # (the last tick's, as floats)
        if self.vehicle.motor_time_constant_s > 0.0:  # what the rotors gave over the last tick (they move on)
            felt = self._through_motors([self._last[2]])
        else:
            felt = [self._last[2]]
        if self.kalman is not None:
            x, quat, force = self._kalman(np.array(x_list), quat, t_s,
                                          t_s if measured_t_s is None else float(measured_t_s), felt)
            terms = attitude_terms(*quat, float(x[ROLL]), float(x[PITCH]), self._weight_n)
            x_list, (f_x, f_y, f_z) = x.tolist(), force.tolist()
        else:
            f_x, f_y, f_z, force = self._observed(x_prev, terms_prev, felt[0].tolist())
        r_x, r_y, r_z = residual_of(terms, sum(u_prev))
        rotors = self._rotors.tolist() if self.rotor_states else []  # (the MPC's own states of them)
        raw = np.array(x_list + rotors + [f_x + r_x, f_y + r_y, f_z + r_z, *ref, ref_yaw, *ref_vel, 1.0])
        data = self._data @ raw
        sol = self.backend.solve_data(data) if self._n_data else self.backend.solve(data)
        x = raw[:LIN_DIM]
        self._raw = raw
        return self._answer(t0, sol, data[self._x_inf], data[self._u_inf], x, x, quat, (x_list, terms), force, t_s,
                            ref_vel, None)

    def _observed(self, x_prev: list, terms_prev: tuple, felt: list) -> tuple[float, float, float, np.ndarray]:
        """DisturbanceObserver.update told of the last tick (its state, attitude terms and the rotor forces felt
        over it, as floats): the force estimate as floats and as an array."""
        z_then, z = self._z_floats  # (the observer's state, and as floats)
        if z_then is not self.observer.z:  # (set from outside since)
            z = self.observer.z.tolist()
        z_now = self.observer.update_floats(z, x_prev, felt, residual_of(terms_prev, sum(felt)))
        self._z_floats = z_now, (z := z_now.tolist())
        return *z[LIN_DIM:LIN_DIM + N_DIST], z_now[LIN_DIM:LIN_DIM + N_DIST]

    def _answer(self, t0: float, sol: Solution, x_inf: np.ndarray, u_inf: np.ndarray, x: np.ndarray,
                x0: np.ndarray, quat: tuple, floats: tuple[list, tuple], force: np.ndarray, t_s: float, ref_vel,
                next_u: np.ndarray | None) -> ControlOutput:
        """The step's output from its solution, the tick remembered (floats: x and its attitude_terms; next_u: what
        the drone flies next, if not this command: a late link's first pending command)."""
        u, plan, fallback = self._choose(sol, u_inf)
        if not self.rotor_states and self.vehicle.motor_time_constant_s > 0.0:
            u = self._ahead_of_motors(u)
            plan[0] = u
        predicted = self._prediction(x0, sol, plan, fallback, self._raw)
        next_u = u if next_u is None else next_u
        self._last = (x, quat, next_u)
        self._prev = (*floats, next_u.tolist())
        self._t_s = t_s
        self._ref_vel = (t_s, ref_vel)
        self.ticks += 1
        violation = max(0.0, *sol.slack.tolist()) if sol.ok else 0.0
        self.soft_active_ticks += violation > 1e-6
        return ControlOutput(u, predicted, force, x_inf, u_inf, sol.solve_ms, (time.perf_counter() - t0) * 1e3,
                             sol.iterations, sol.status, fallback, violation, plan, x)

    def _fold_data(self) -> None:
        """Fold the target and the per-tick data w into one map of raw = (x0 (n), d (3), p_ref (3), yaw_ref,
        v_ref (3), 1) (x0 with the rotors' forces after the hover model's 12 when the MPC models their lag),
        w = _W raw; a tick's data = _data raw is w, or a backend's own vectors of w (DaqpBackend.data_map) and the
        targets x_inf, u_inf."""
        lay, n = self.problem.w, self.problem.n
        d, ref, yaw, vel, one = n, n + 3, n + 6, n + 7, n + 10
        target = np.zeros((LIN_DIM + N_INPUTS, n + 11))  # raw -> (x_inf, u_inf)
        target[:, [*range(ref, ref + 3), yaw, *range(d, d + 3), one]] = self.target.map  # (its inputs' order)
        W = np.zeros((lay.dim, n + 11))
        W[lay.x0, :n] = np.eye(n)
        W[lay.d, d:d + 3] = np.eye(N_DIST)
        W[lay.x_inf] = target[:n]  # with the rotors' states: (x_inf, u_inf), the rotors heading for the target's
        W[lay.u_inf] = target[LIN_DIM:]  # forces
        W[lay.v_ref, vel:vel + 3] = np.eye(3)
        W[-1, one] = 1.0
        self._W, targets = W, slice(lay.x_inf.start, lay.u_inf.stop)  # (x_inf (n), u_inf (4)) in w
        if hasattr(self.backend, "solve_data"):  # its own vectors, and the targets: w itself only when asked
            own = self.backend.data_map()
            self._data, self._n_data = np.vstack([own @ W, W[targets]]), len(own)
        else:
            self._data, self._n_data = W, 0
        at = self._n_data or targets.start  # where the targets sit in a tick's data: the hover model's x_inf, u_inf
        self._x_inf, self._u_inf = slice(at, at + LIN_DIM), slice(at + n, at + n + N_INPUTS)
        gamma, m = (_hover_rows(self.problem, a) for a in free_response_map(self.problem))
        self._predict = np.hstack([gamma, m @ W])  # (u_0..u_{N-1}, raw) -> the hover model's x_1..x_N, and (x_0's
        steps = np.arange(self.problem.horizon)[:, None] * LIN_DIM  # position, then every position, and all of x_1)
        self._outline = np.vstack([np.eye(3, self._predict.shape[1], gamma.shape[1]), self._predict[
            np.r_[(steps + np.arange(L_POS.start, L_POS.stop)).reshape(-1), np.arange(LIN_DIM)]]])
        self._folded_for = self.backend

    def _tick_data(self, x, quat, felt, r, pending, pending_felt, rotors_ahead, ref, ref_yaw, ref_vel, t_s,
                   force) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(data, force estimate, the state planned from, raw) of any tick: the observer (or the Kalman estimate, force
        given) told of the ticks flown, and with a late link the state, force and reference carried on over the
        pending ticks."""
        if self.kalman is None:
            force = self._observe(x, felt)
        d_model = (force + r).tolist()  # what the hover model must be told
        x0 = x
        if len(pending):  # what flies before this command does: plan from the state and force predicted after it
            residuals = [thrust_residual_n(x, quat, u.sum(), self.vehicle.mass, self.gravity) for u in pending_felt]
            if self.kalman is not None:
                z = self.kalman.predict(self._z, pending_felt, residuals)
                x0, force_ahead = self.kalman.state(z), self.kalman.force_n(z)
            else:
                x0, force_ahead = self.observer.predict(x, pending_felt, residuals)
            d_model = (force_ahead + r).tolist()
            ref, ref_vel = np.array(ref), np.array(ref_vel)
            lead_s, ref_acc = self.dt * len(pending), self._ref_acc(ref_vel, t_s)  # the reference when it flies
            ref = ref + ref_vel * lead_s + 0.5 * ref_acc * lead_s**2  # (with its velocity alone it lags a speeding
            ref_vel = ref_vel + ref_acc * lead_s  # reference by the lead: 1.74x the tracking error at 2 ticks)
        rotors = (rotors_ahead,) if self.rotor_states else ()  # the rotors as they will be
        raw = np.concatenate((x0, *rotors, d_model, ref, (ref_yaw,), ref_vel, _ONE))
        return self._data @ raw, force, x0, raw

    def _observe(self, x: np.ndarray, felt) -> np.ndarray:
        """The observer told of this tick's measurement x (12,) and the rotor forces felt since the last: its force
        estimate (3,) [N; world ENU]."""
        if self._last is None:
            self.observer.reset(x)
            return self.observer.force_n
        x_prev, q_prev, _ = self._last
        self.observer.update(x_prev, felt[0], self._residual(x_prev, q_prev, felt[0]))
        for u_gap in felt[1:]:  # ticks whose state never reached us: predicted, not corrected
            self.observer.coast(u_gap, np.array(self._residual(x_prev, q_prev, u_gap)))
        return self.observer.force_n

    def _residual(self, x_lin: np.ndarray, quat: tuple, u_n: np.ndarray) -> tuple[float, float, float]:
        """thrust_residual_n of these rotor forces at this attitude, as floats."""
        return residual_floats(*quat, float(x_lin[ROLL]), float(x_lin[PITCH]), sum(u_n.tolist()), self._weight_n)

    @property
    def last_w(self) -> np.ndarray | None:
        """The QP data w of the last step (for checks against a reference solver)."""
        return None if self._raw is None else self._W @ self._raw

    def _prediction(self, x0: np.ndarray, sol: Solution, plan: np.ndarray, fallback: bool, raw):
        """The plan's predicted states x_0..x_N (N+1, 12): the solver's own, or a _Prediction that computes them
        from the inputs it planned (a failed solve: the plan flown instead) when they are first asked for."""
        if sol.states is not None and not fallback:
            return np.vstack([x0, sol.states])
        return _Prediction(self, plan if fallback else sol.u_n, raw)

    def _lagged(self, rotors: np.ndarray, commands) -> tuple[list[np.ndarray], np.ndarray]:
        """(the mean rotor forces (4,) [N] over each tick of these commands, the rotors after them), from the
        rotors at `rotors`, through the vehicle's first-order motor lag (exact, as the simulator integrates it)."""
        decay, mean_gain = self._lag
        felt = []
        for u in commands:
            gap = rotors - u
            felt.append(rotors - mean_gain * gap)
            rotors = u + decay * gap
        return felt, rotors

    def _through_motors(self, flown):
        """The mean rotor forces over each tick flown, the rotors then moved on past them; the commands themselves
        when the rotors have no lag."""
        if flown is None or self.vehicle.motor_time_constant_s <= 0.0:
            return flown
        if self._rotors is None:
            self._rotors = np.asarray(flown[0], dtype=float).copy()
        felt, self._rotors = self._lagged(self._rotors, flown)
        return felt

    def _pending_through_motors(self, pending: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(the mean rotor forces over each pending tick, the rotors after them (4,) [N]), nothing changed; the
        commands themselves and None on ideal rotors."""
        if self.vehicle.motor_time_constant_s <= 0.0:
            return pending, None
        rotors = self._hover if self._rotors is None else self._rotors  # (first step: as good a guess as any)
        if not len(pending):  # (an on-time link)
            return pending, rotors
        return self._lagged(rotors, pending)

    def _ahead_of_motors(self, u: np.ndarray) -> np.ndarray:
        """The command (4,) [N] whose first-order response flies the planned forces u as its mean over the coming
        tick, from where the rotors are now: the lag inverted over one tick (its gain g = 1 - tau/dt (1 - e^-dt/tau)
        on the step), within the rotors' limits. The plan is unchanged; the rotors deliver it a tick at a time."""
        tau = self.vehicle.motor_time_constant_s
        if tau <= 0.0 or not self.cfg.motor_compensation or self._rotors is None:
            return u
        _, gain = motor_lag(self.dt, tau)
        lead = (u - self._rotors) * (1.0 / gain - 1.0)
        bound = LEAD_LIMIT * self._hover
        return np.clip(u + np.clip(lead, -bound, bound), 0.0, self.vehicle.max_rotor_force)

    def _kalman(self, y: np.ndarray, quat: np.ndarray, t_s: float, t_m_s: float,
                flown) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(state (12,), attitude quaternion, force (3,)) estimated now from the measurement y (12,) (attitude
        quat) of t_m_s, the ticks flown since the last step told to the filter first."""
        kf = self.kalman
        if self._last is not None:
            x_prev, q_prev, _ = self._last
            t_prev = self._t_s
            for k, u in enumerate(flown):
                kf.fly(t_prev + k * self.dt, u, self._residual(x_prev, q_prev, u))
        kf.measure(y, t_m_s)
        self._z = kf.now(t_s)
        x = kf.state(self._z)
        x[YAW] = y[YAW] + wrap_rad(float(x[YAW] - y[YAW]))
        quat = quat_floats(*x[L_ANG].tolist())  # (the estimated attitude for the thrust's direction: the
        return x, quat, kf.force_n(self._z)  # measured one, 0.3 deg off on rtk, fed 0.5 % of the thrust as sideways
        # noise to the plan)

    def _ref_acc(self, ref_vel: np.ndarray, t_s: float) -> np.ndarray:
        """The reference's acceleration [m/s^2; world ENU], from its velocity now and at the last step; none when
        its velocity jumped (a planner's phase change is not a motion to extrapolate)."""
        if self._ref_vel is None or t_s <= self._ref_vel[0]:
            return np.zeros(3)
        acc = (ref_vel - np.asarray(self._ref_vel[1])) / (t_s - self._ref_vel[0])
        return acc if math.hypot(*acc.tolist()) <= MAX_REF_ACC_M_S2 else np.zeros(3)

    def _choose(self, sol: Solution, u_inf: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The input to apply and the plan it comes from; on a failed solve, shift the last plan, then hover."""
        fmax = self.vehicle.max_rotor_force
        if sol.ok:
            plan = np.minimum(np.maximum(sol.u_n, 0.0), fmax)  # (np.clip's wrapper: twice the time, the same numbers)
            self._plan, self._plan_age = plan, 0
            return plan[0], plan, False  # (a view: the plan is new every tick, and only its first row is ever set)
        self.fallbacks += 1
        self._plan_age += 1
        if self._plan is not None and self._plan_age < len(self._plan):
            shifted = np.vstack([self._plan[self._plan_age:], np.repeat(self._plan[-1:], self._plan_age, axis=0)])
            return shifted[0].copy(), shifted, True
        hover = np.clip(u_inf if np.all(np.isfinite(u_inf)) else self._hover, 0.0, fmax)
        return hover, np.repeat(hover[None, :], self.cfg.horizon, axis=0), True
