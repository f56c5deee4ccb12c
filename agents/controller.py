"""One drone's controller: observer + steady-state target + MPC (paper section III), one `step` per control tick.

The controller knows its own vehicle and nothing else: the box, its ropes and the other drones reach it only as the
force its observer estimates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cooplift.agents.kalman import KalmanEstimator
from cooplift.agents.linalg import solve_dare
from cooplift.agents.model import continuous, discretize, hover_input, hover_model, with_rotor_lag
from cooplift.agents.mpc import MPCProblem, Solution, free_response_map, make_backend, pack_w
from cooplift.agents.observer import DisturbanceObserver, thrust_residual_n
from cooplift.agents.target import SteadyStateTarget
from cooplift.airframe import motor_lag
from cooplift.scenario import ControllerConfig, SensorSpec, Vehicle
from cooplift.state import DRONE_DIM, L_ANG, LIN_DIM, N_INPUTS, QUAT, YAW, euler_to_quat, to_linear, wrap_rad


class ControllerInputError(ValueError):
    """A measurement or reference the controller refuses (its state is left unchanged)."""


@dataclass(frozen=True)
class ControlOutput:
    rotor_forces_n: np.ndarray  # (4,) to apply now [N], always finite and within [0, max_rotor_force]
    predicted_states: np.ndarray  # (N+1, 12) linear-model prediction x_0..x_N of the plan in use
    force_estimate_n: np.ndarray  # (3,) external force estimate [N; world ENU]
    target_state: np.ndarray  # (12,) steady-state target x_inf
    target_input: np.ndarray  # (4,) steady-state target u_inf [N]
    solve_ms: float  # QP solver time
    step_ms: float  # the whole step: observer + target + QP + bookkeeping
    iterations: int
    status: str
    fallback: bool  # the QP failed and the previous plan (or hover) was used
    soft_violation: float  # largest slack of the softened state limits [rad or rad/s]; 0 when none is violated
    planned_u_n: np.ndarray | None = None  # (N, 4) the plan's rotor forces u_0..u_{N-1} [N] (u_0 = rotor_forces_n):
    # the simhost flies the rest of it while no newer command comes
    estimate: np.ndarray | None = None  # (12,) the state it planned from (the measurement, or the Kalman estimate)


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
        self._gamma, self._free = free_response_map(self.problem)  # (the fallback plan's states: all n of them)
        self._hover = hover_input(vehicle, gravity)
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (x_lin, quat, u) of the last tick
        self._plan: np.ndarray | None = None  # (N, 4) last successful plan
        self._plan_age = 0
        self._t_s = -np.inf
        self._ref_vel: tuple[float, np.ndarray] | None = None  # (t_s, reference velocity) of the last step
        self.last_w: np.ndarray | None = None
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
        x13 = _vector("state", state, DRONE_DIM)
        ref = _vector("ref_pos_m", ref_pos_m, 3)
        ref_vel = np.zeros(3) if ref_vel_m_s is None else _vector("ref_vel_m_s", ref_vel_m_s, 3)
        flown = None if flown_u_n is None else _inputs("flown_u_n", flown_u_n)
        pending = np.zeros((0, 4)) if pending_u_n is None else _inputs("pending_u_n", pending_u_n)
        t_s, ref_yaw = _vector("t_s", [t_s], 1)[0], _vector("ref_yaw_rad", [ref_yaw_rad], 1)[0]
        if t_s < self._t_s:
            raise ControllerInputError(f"t_s: time went backwards ({t_s} < {self._t_s})")
        quat = x13[QUAT]
        if abs(math.hypot(*quat.tolist()) - 1.0) > 1e-6:
            raise ControllerInputError("state: quaternion must have unit norm")

        x = to_linear(x13)
        x[YAW] = ref_yaw + wrap_rad(float(x[YAW] - ref_yaw))  # yaw measured next to its reference
        m, g = self.vehicle.mass, self.gravity
        if self._last is not None:
            flown = [self._last[2]] if flown is None or not len(flown) else flown
        felt = self._through_motors(flown)  # what the rotors gave (their lag known from the vehicle)
        if self.kalman is not None:
            x, quat, force = self._kalman(x, quat, t_s, t_s if measured_t_s is None else float(measured_t_s), felt)
        elif self._last is None:
            self.observer.reset(x)
        else:
            x_prev, q_prev, _ = self._last
            self.observer.update(x_prev, felt[0], thrust_residual_n(x_prev, q_prev, felt[0].sum(), m, g))
            for u_gap in felt[1:]:  # ticks whose state never reached us: predicted, not corrected
                self.observer.coast(u_gap, thrust_residual_n(x_prev, q_prev, u_gap.sum(), m, g))
        if self.kalman is None:
            force = self.observer.force_n
        u_last = (flown[-1] if flown is not None else self._last[2]) if self._last is not None else self._hover
        d_model = force + thrust_residual_n(x, quat, u_last.sum(), m, g)  # what the hover model must be told
        x0 = x
        pending_felt, rotors_ahead = self._pending_through_motors(pending)
        if len(pending):  # what flies before this command does: plan from the state and force predicted after it
            residuals = [thrust_residual_n(x, quat, u.sum(), m, g) for u in pending_felt]
            if self.kalman is not None:
                z = self.kalman.predict(self._z, pending_felt, residuals)
                x0, force_ahead = self.kalman.state(z), self.kalman.force_n(z)
            else:
                x0, force_ahead = self.observer.predict(x, pending_felt, residuals)
            d_model = force_ahead + thrust_residual_n(x, quat, u_last.sum(), m, g)
        lead_s, ref_acc = self.dt * len(pending), self._ref_acc(ref_vel, t_s)  # the reference when it flies
        ref_ahead = ref + ref_vel * lead_s + 0.5 * ref_acc * lead_s**2  # (with its velocity alone it lags a
        vel_ahead = ref_vel + ref_acc * lead_s  # speeding reference by the lead: 1.74x the tracking error at 2 ticks)
        x_inf, u_inf = self.target.solve(ref_ahead, ref_yaw, d_model)
        if self.rotor_states:  # the rotors as they will be, heading for the target's forces
            w = pack_w(np.concatenate((x0, rotors_ahead)), d_model, np.concatenate((x_inf, u_inf)), u_inf, vel_ahead)
        else:
            w = pack_w(x0, d_model, x_inf, u_inf, vel_ahead)
        self.last_w = w  # the QP data of this tick (for checks against a reference solver)
        sol = self.backend.solve(w)
        u, plan, fallback = self._choose(sol, u_inf)
        if not self.rotor_states:
            u = self._ahead_of_motors(u)
        plan[0] = u
        states = sol.states if not fallback else (self._gamma @ plan.reshape(-1) + self._free @ w).reshape(
            -1, self.problem.n)[:, :LIN_DIM]
        predicted = np.vstack([x0, states])

        self._last = (x, quat.copy(), pending[0].copy() if len(pending) else u)
        self._t_s = t_s
        self._ref_vel = (t_s, ref_vel)
        self.ticks += 1
        violation = float(np.max(sol.slack, initial=0.0)) if sol.ok else 0.0
        self.soft_active_ticks += violation > 1e-6
        return ControlOutput(u, predicted, force, x_inf, u_inf, sol.solve_ms, (time.perf_counter() - t0) * 1e3,
                             sol.iterations, sol.status, fallback, violation, plan, x)

    def _lagged(self, rotors: np.ndarray, commands) -> tuple[list[np.ndarray], np.ndarray]:
        """(the mean rotor forces (4,) [N] over each tick of these commands, the rotors after them), from the
        rotors at `rotors`, through the vehicle's first-order motor lag (exact, as the simulator integrates it)."""
        decay, mean_gain = motor_lag(self.dt, self.vehicle.motor_time_constant_s)
        felt = []
        for u in commands:
            felt.append(rotors + mean_gain * (u - rotors))
            rotors = u + decay * (rotors - u)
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
        kf, m, g = self.kalman, self.vehicle.mass, self.gravity
        if self._last is not None:
            x_prev, q_prev, _ = self._last
            t_prev = self._t_s
            for k, u in enumerate(flown):
                kf.fly(t_prev + k * self.dt, u, thrust_residual_n(x_prev, q_prev, u.sum(), m, g))
        kf.measure(y, t_m_s)
        self._z = kf.now(t_s)
        x = kf.state(self._z)
        x[YAW] = y[YAW] + wrap_rad(float(x[YAW] - y[YAW]))
        return x, euler_to_quat(x[L_ANG]), kf.force_n(self._z)  # (the estimated attitude for the thrust's
        # direction: the measured one, 0.3 deg off on rtk, fed 0.5 % of the thrust as sideways noise to the plan)

    def _ref_acc(self, ref_vel: np.ndarray, t_s: float) -> np.ndarray:
        """The reference's acceleration [m/s^2; world ENU], from its velocity now and at the last step; none when
        its velocity jumped (a planner's phase change is not a motion to extrapolate)."""
        if self._ref_vel is None or t_s <= self._ref_vel[0]:
            return np.zeros(3)
        acc = (ref_vel - self._ref_vel[1]) / (t_s - self._ref_vel[0])
        return acc if math.hypot(*acc.tolist()) <= MAX_REF_ACC_M_S2 else np.zeros(3)

    def _choose(self, sol: Solution, u_inf: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """The input to apply and the plan it comes from; on a failed solve, shift the last plan, then hover."""
        fmax = self.vehicle.max_rotor_force
        if sol.ok:
            plan = np.minimum(np.maximum(sol.u_n, 0.0), fmax)
            self._plan, self._plan_age = plan, 0
            return plan[0].copy(), plan, False
        self.fallbacks += 1
        self._plan_age += 1
        if self._plan is not None and self._plan_age < len(self._plan):
            shifted = np.vstack([self._plan[self._plan_age:], np.repeat(self._plan[-1:], self._plan_age, axis=0)])
            return shifted[0].copy(), shifted, True
        hover = np.clip(u_inf if np.all(np.isfinite(u_inf)) else self._hover, 0.0, fmax)
        return hover, np.repeat(hover[None, :], self.cfg.horizon, axis=0), True
