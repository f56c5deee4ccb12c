"""The MPC and target problems written in CVXPY: the reference for tests and the paper's baseline in benchmarks.

Agents never import this module (CVXPY is a test/benchmark dependency only).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from cooplift.agents.mpc import SLACK_LINEAR, SLACK_QUADRATIC, W_D, W_UINF, W_VREF, W_X0, W_XINF, MPCProblem
from cooplift.state import L_POS, LIN_DIM, N_INPUTS, PITCH, PITCH_RATE, ROLL, ROLL_RATE, YAW

_LIMITED = (ROLL, PITCH, ROLL_RATE, PITCH_RATE)


def _mpc(problem: MPCProblem, x0, c, x_inf, u_inf, v_ref):
    """Problem over X (N+1 states), U, s with data given as constants (rebuild) or Parameters (values set later);
    returns (problem, U, s, [(softened limit constraint, its slack index)]).

    The costs are written as quad_form(X, Q) - 2 (Q r) @ X: the form that stays DPP-compliant, so the
    parametrised problem compiles once (REFERENCE.md, the CVXPY recompilation trap). r_k = x_inf + (k dt v, v, 0, 0)."""
    N, A, B = problem.horizon, problem.model.A, problem.model.B
    X = cp.Variable((N + 1, LIN_DIM))
    U = cp.Variable((N, N_INPUTS))
    s = cp.Variable(4)
    cons = [X[0] == x0, U >= 0, U <= problem.max_force_n, s >= 0]
    cost = SLACK_LINEAR * cp.sum(s) + SLACK_QUADRATIC * cp.sum_squares(s)
    soft = []  # (softened limit, index of its slack)
    for k in range(N):
        cons.append(X[k + 1] == A @ X[k] + B @ U[k] + c)
        cost += cp.quad_form(U[k], problem.R) - 2 * (problem.R @ u_inf) @ U[k]
    for k in range(1, N + 1):
        W = problem.P if k == N else problem.Q
        ramp = np.zeros((LIN_DIM, 3))
        ramp[0:3], ramp[3:6] = k * problem.model.dt * np.eye(3), np.eye(3)
        cost += cp.quad_form(X[k], W) - 2 * (W @ (x_inf + ramp @ v_ref)) @ X[k]
        for j, state in enumerate(_LIMITED):
            if j >= 2 and k == N:
                continue  # rate limits on steps 1..N-1
            limit = problem.max_tilt_rad if j < 2 else problem.max_rate_rad_s
            soft.append((cp.abs(X[k, state]) <= limit + s[j], j))
    return cp.Problem(cp.Minimize(cost), cons + [c for c, _ in soft]), U, s, soft


class CvxpyMPC:
    """The MPC in CVXPY. rebuild=True builds a new problem every solve (the paper's way); False builds it once
    with Parameters and only sets their values."""

    def __init__(self, problem: MPCProblem, rebuild: bool, solver: str = "CLARABEL", **solver_opts) -> None:
        self.problem, self.rebuild, self.solver, self.opts = problem, rebuild, solver, solver_opts
        if not rebuild:
            self.p_x0 = cp.Parameter(LIN_DIM)
            self.p_c = cp.Parameter(LIN_DIM)
            self.p_xinf = cp.Parameter(LIN_DIM)
            self.p_uinf = cp.Parameter(N_INPUTS)
            self.p_vref = cp.Parameter(3)
            self.prob, self.U, self.s, _ = _mpc(problem, self.p_x0, self.p_c, self.p_xinf, self.p_uinf, self.p_vref)

    def solve(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
        """(U (N, 4), s (4,), status) for the per-tick data w of agents.mpc."""
        model = self.problem.model
        x0, d, x_inf, u_inf, v_ref = w[W_X0], w[W_D], w[W_XINF], w[W_UINF], w[W_VREF]
        c = model.b + model.Bd @ d
        if self.rebuild:
            prob, U, s, _ = _mpc(self.problem, x0, c, x_inf, u_inf, v_ref)
        else:
            self.p_x0.value, self.p_c.value, self.p_xinf.value, self.p_uinf.value = x0, c, x_inf, u_inf
            self.p_vref.value = v_ref
            prob, U, s = self.prob, self.U, self.s
        prob.solve(solver=self.solver, **self.opts)
        return U.value, s.value, prob.status


def cvxpy_target(model, R, p_ref, yaw_ref, d) -> tuple[np.ndarray, np.ndarray]:
    """Paper eq. (16) (with yaw pinned, as agents.target does) solved by CVXPY + Clarabel."""
    x = cp.Variable(LIN_DIM)
    u = cp.Variable(N_INPUTS)
    cons = [(model.A - np.eye(LIN_DIM)) @ x + model.B @ u == -model.Bd @ d - model.b, x[L_POS] == p_ref,
            x[YAW] == yaw_ref]
    cp.Problem(cp.Minimize(cp.quad_form(u, R)), cons).solve(solver="CLARABEL", tol_gap_abs=1e-12,
                                                            tol_gap_rel=1e-12, tol_feas=1e-12)
    return x.value, u.value
