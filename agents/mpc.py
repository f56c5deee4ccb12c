"""The MPC of paper eq. (17), built once per controller, with two solver backends behind one small interface.

    min  sum_{k=1}^{N-1} |x_k - r_k|_Q^2 + |x_N - r_N|_P^2 + sum_{k=0}^{N-1} |u_k - u_inf|_R^2
         + w1 sum(s) + w2 |s|^2
    s.t. x_{k+1} = A x_k + B u_k + c,   c = b + Bd d   (d held constant over the horizon)
         0 <= u_k <= F_max
         |roll_k|, |pitch_k| <= tilt_max + s_angle   (k = 1..N)
         |roll rate_k|, |pitch rate_k| <= rate_max + s_rate   (k = 1..N-1)
         s >= 0   (one slack per limited quantity, shared over the horizon)

The state limits are softened with an exact penalty (w1 exceeds the multipliers met in flight), so the problem stays
feasible when a rope jerk pushes the drone past a limit, and is the hard-constrained problem whenever that one is
feasible. The state reference r_k = x_inf + (k dt v, v, 0, 0) extends the paper's static target x_inf along the
reference velocity v (zero for a fixed point, which is exactly eq. 17): a reference moving at constant speed is then
tracked without lag. The per-tick data is w = (x0, d, x_inf, u_inf, v, 1): every vector the solvers need is one
mat-vec of it.

Backends: `DaqpBackend`, the condensed problem (inputs and slacks only) with the dual active-set solver DAQP,
warm-started through its model update (fast default); `OsqpBackend`, the sparse problem (states and inputs) with
OSQP (the general path, any horizon). Both return the same `Solution`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple, Protocol

import numpy as np

from cooplift.agents.model import LinearModel
from cooplift.state import LIN_DIM, N_DIST, N_INPUTS, PITCH, PITCH_RATE, ROLL, ROLL_RATE

N_SLACK = 4  # roll, pitch, roll rate, pitch rate


class WLayout(NamedTuple):
    """Where the parts of the per-tick data w = (x0, d, x_inf, u_inf, v_ref, 1) sit, for a model of n states (the
    hover model's 12, or 16 with the rotors' lag: cooplift.agents.model.with_rotor_lag)."""

    x0: slice
    d: slice
    x_inf: slice
    u_inf: slice
    v_ref: slice
    dim: int


@lru_cache
def w_layout(n: int) -> WLayout:
    x0 = slice(0, n)
    d = slice(n, n + N_DIST)
    x_inf = slice(d.stop, d.stop + n)
    u_inf = slice(x_inf.stop, x_inf.stop + N_INPUTS)
    v_ref = slice(u_inf.stop, u_inf.stop + 3)
    return WLayout(x0, d, x_inf, u_inf, v_ref, v_ref.stop + 1)


W_X0, W_D, W_XINF, W_UINF, W_VREF, W_DIM = w_layout(LIN_DIM)  # the hover model's
SLACK_LINEAR = 1e5  # w1: exact-penalty weight per unit of violation [cost / rad or rad/s]
SLACK_QUADRATIC = 1e2  # w2: keeps the Hessian positive definite
# DAQP's active-set iterations per solve: our missions need at most 14, closed-loop steps a few dozen; the default
# (10000) let an ill-posed problem spend seconds on one tick, where the cap makes it fail fast and fall back
DAQP_ITER_LIMIT = 500


@dataclass(frozen=True)
class MPCProblem:
    """Everything that defines the QP except the per-tick vector w."""

    model: LinearModel  # n states: the hover model's 12, the rotors' 4 after them when the lag is modelled
    Q: np.ndarray  # (n, n)
    R: np.ndarray  # (4, 4)
    P: np.ndarray  # (n, n) terminal weight
    horizon: int
    max_force_n: float
    max_tilt_rad: float
    max_rate_rad_s: float

    @property
    def n(self) -> int:
        return self.model.A.shape[0]

    @property
    def w(self) -> WLayout:
        return w_layout(self.n)

    def constrained_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Indices into the stacked states X = (x_1..x_N) of the limited quantities, their limits and slack index."""
        idx, lim, slack = [], [], []
        for k in range(1, self.horizon + 1):
            for j, (state, limit) in enumerate(((ROLL, self.max_tilt_rad), (PITCH, self.max_tilt_rad),
                                                (ROLL_RATE, self.max_rate_rad_s), (PITCH_RATE, self.max_rate_rad_s))):
                if j >= 2 and k == self.horizon:
                    continue  # rate limits on steps 1..N-1 (paper)
                idx.append((k - 1) * self.n + state)
                lim.append(limit)
                slack.append(j)
        return np.array(idx), np.array(lim), np.array(slack)

    def stage_weights(self) -> np.ndarray:
        """(N*n, N*n) block diagonal of Q (steps 1..N-1) and P (step N)."""
        out = np.kron(np.eye(self.horizon), self.Q)
        out[-self.n:, -self.n:] = self.P
        return out


class Solution(NamedTuple):  # (a tuple: a frozen dataclass took 4 us to build, a tenth of the solve)
    u_n: np.ndarray  # (N, 4) planned rotor forces [N]
    states: np.ndarray | None  # (N, 12) predicted hover-model states x_1..x_N of the plan (the rotors' states not
    # kept; the solver's own for the sparse problem); None from DaqpBackend.solve_data
    slack: np.ndarray  # (4,) violation of (roll, pitch, roll rate, pitch rate) limits [rad, rad/s]
    ok: bool
    status: str
    iterations: int
    solve_ms: float  # wall time of the solver call alone


class Backend(Protocol):
    problem: MPCProblem

    def solve(self, w: np.ndarray) -> Solution:
        """Solve for the per-tick data w = (x0, d, x_inf, u_inf, v_ref, 1) (problem.w.dim,)."""
        ...


def prediction_matrices(model: LinearModel, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """X = Phi x0 + Gamma U + Lambda c for X = (x_1..x_N), U = (u_0..u_{N-1}): (Phi, Gamma, Lambda)."""
    n, m = model.A.shape[0], N_INPUTS
    A, B = model.A, model.B
    Phi = np.zeros((horizon * n, n))
    Gamma = np.zeros((horizon * n, horizon * m))
    Lam = np.zeros((horizon * n, n))
    power = np.eye(n)
    acc = np.zeros((n, n))
    for k in range(horizon):
        acc = acc + power  # sum_{j<=k} A^j
        power = A @ power  # A^(k+1)
        Phi[k * n:(k + 1) * n] = power
        Lam[k * n:(k + 1) * n] = acc
        for j in range(k + 1):
            Gamma[k * n:(k + 1) * n, j * m:(j + 1) * m] = np.linalg.matrix_power(A, k - j) @ B
    return Phi, Gamma, Lam


def reference_map(problem: MPCProblem) -> np.ndarray:
    """(N*n, w.dim) map of w to the stacked state reference r_1..r_N, r_k = x_inf + (k dt v, v, 0, 0)."""
    N, dt, n, w = problem.horizon, problem.model.dt, problem.n, problem.w
    out = np.zeros((N * n, w.dim))
    for k in range(1, N + 1):
        rows = slice((k - 1) * n, k * n)
        out[rows, w.x_inf] = np.eye(n)
        out[rows.start:rows.start + 3, w.v_ref] = k * dt * np.eye(3)
        out[rows.start + 3:rows.start + 6, w.v_ref] = np.eye(3)
    return out


def free_response_map(problem: MPCProblem) -> tuple[np.ndarray, np.ndarray]:
    """(Gamma, M) with X = Gamma U + M w: the predicted states as a map of the per-tick data."""
    model, N = problem.model, problem.horizon
    Phi, Gamma, Lam = prediction_matrices(model, N)
    M = np.zeros((N * problem.n, problem.w.dim))
    M[:, problem.w.x0] = Phi
    M[:, problem.w.d] = Lam @ model.Bd
    M[:, -1] = Lam @ model.b
    return Gamma, M


def _hover_rows(problem: MPCProblem, stacked: np.ndarray) -> np.ndarray:
    """The rows of a map to the stacked states X that give the hover model's 12 of each step (the plan's report
    needs no more, and with rotor states a quarter of the mat-vec is saved)."""
    rows = (np.arange(problem.horizon)[:, None] * problem.n + np.arange(LIN_DIM)).reshape(-1)
    return stacked if problem.n == LIN_DIM else np.ascontiguousarray(stacked[rows])


def condensed_cost(problem: MPCProblem) -> tuple[np.ndarray, np.ndarray]:
    """(H (4N, 4N), F (4N, w.dim)): the cost in the inputs U alone is 0.5 U' H U + (F w)' U + const."""
    N = problem.horizon
    Gamma, M = free_response_map(problem)
    Qbar = problem.stage_weights()
    Rbar = np.kron(np.eye(N), problem.R)
    H = Gamma.T @ Qbar @ Gamma + Rbar
    F = Gamma.T @ Qbar @ (M - reference_map(problem))  # deviation of the free response from the reference
    F[:, problem.w.u_inf] -= Rbar @ np.tile(np.eye(N_INPUTS), (N, 1))
    return 0.5 * (H + H.T), F


_DAQP_STATUS = {flag: f"daqp:{flag}" for flag in range(-8, 3)}


class DaqpBackend:
    """Condensed QP in z = (U, s), solved by DAQP; H and A built once, f and bounds updated per tick."""

    def __init__(self, problem: MPCProblem) -> None:
        import daqp  # noqa: PLC0415  (optional at import time of this module)

        self.problem = problem
        nu = problem.horizon * N_INPUTS
        Gamma, M = free_response_map(problem)
        Hu, Fu = condensed_cost(problem)
        self.H = np.zeros((nu + N_SLACK, nu + N_SLACK))
        self.H[:nu, :nu] = Hu
        self.H[nu:, nu:] = SLACK_QUADRATIC * np.eye(N_SLACK)
        self.F = np.zeros((nu + N_SLACK, problem.w.dim))  # f = F w
        self.F[:nu] = Fu
        self.F[nu:, -1] = 0.5 * SLACK_LINEAR
        idx, lim, slack = problem.constrained_rows()
        G = Gamma[idx]
        T = np.zeros((len(idx), N_SLACK))
        T[np.arange(len(idx)), slack] = 1.0
        self.A = np.vstack([np.hstack([G, -T]), np.hstack([-G, -T])])
        self.lim = np.r_[lim, lim]
        self.lower = np.r_[np.zeros(nu + N_SLACK), np.full(len(self.lim), -1e30)]
        self.upper_bounds = np.r_[np.full(nu, problem.max_force_n), np.full(N_SLACK, 1e30)]
        # a tick's data = data_map w = (lim - y, lim + y, f), y = M[idx] w the limited quantities' free response
        # (the limits in w's 1 column): the bounds that change are one copy, the constant ones kept apart
        y_map, one = M[idx], np.eye(1, problem.w.dim, problem.w.dim - 1)
        self._data_map = np.vstack([lim[:, None] * one - y_map, lim[:, None] * one + y_map, self.F])
        self._upper = np.concatenate((self.upper_bounds, self.lim))  # every tick's bounds, written in place
        self._nb, self._n_lim, self._n_data = len(self.upper_bounds), len(self.lim), len(self._data_map)
        self.Gamma, self.M = _hover_rows(problem, Gamma), _hover_rows(problem, M)
        self.model = daqp.Model()
        self.model.settings = {"iter_limit": DAQP_ITER_LIMIT}
        self._set_up = False
        self.nu = nu

    def data_map(self) -> np.ndarray:
        """(2 limits + nf, w.dim): w -> (the softened limits' bounds, f), what a tick gives DAQP as one mat-vec of
        w (the controller folds it into its own: Controller._data)."""
        return self._data_map

    def solve(self, w: np.ndarray) -> Solution:
        sol = self.solve_data(self._data_map @ w)
        states = (self.Gamma @ sol.u_n.reshape(-1) + self.M @ w).reshape(-1, LIN_DIM)
        return Solution(sol.u_n, states, sol.slack, sol.ok, sol.status, sol.iterations, sol.solve_ms)

    def solve_data(self, data: np.ndarray) -> Solution:
        """Solve for data = data_map() @ w (anything after it ignored: the controller's targets); the plan's states
        are left to the caller (Solution.states None: the controller computes them when asked)."""
        upper, f = self._upper, data[self._n_lim:self._n_data]
        upper[self._nb:] = data[:self._n_lim]
        t0 = time.perf_counter()
        if not self._set_up:
            self.model.setup(self.H, f, self.A, upper, self.lower)
            self._set_up = True
        else:
            self.model.update(f=f, bupper=upper)
        z, _, flag, info = self.model.solve()
        dt_ms = (time.perf_counter() - t0) * 1e3
        ok = flag >= 1 and math.isfinite(z @ z)  # (a NaN or an infinity in z makes it one; so would |z| > 1e154)
        status = _DAQP_STATUS.get(flag) or f"daqp:{flag}"
        return Solution(z[:self.nu].reshape(-1, N_INPUTS), None, z[self.nu:], ok, status,
                        int(info.get("iterations", -1)) if isinstance(info, dict) else -1, dt_ms)


class OsqpBackend:
    """Sparse QP in z = (X, U, s), solved by OSQP; matrices built once, q and the dynamics rows updated per tick."""

    def __init__(self, problem: MPCProblem, eps: float = 1e-5, max_iter: int = 20000, slack_unit: float = 1e-2) -> None:
        import osqp  # noqa: PLC0415
        import scipy.sparse as sp  # noqa: PLC0415  (not at import: an agent on DAQP starts without scipy)

        self.slack_unit = slack_unit
        self.problem = problem
        N, n, m = problem.horizon, problem.n, N_INPUTS
        A, B = problem.model.A, problem.model.B
        nx, nu = N * n, N * m
        self.nx, self.nu = nx, nu
        nz = nx + nu + N_SLACK
        Qbar = sp.csc_matrix(problem.stage_weights())
        P = sp.block_diag([Qbar, sp.kron(sp.eye(N), problem.R), SLACK_QUADRATIC * slack_unit**2 * sp.eye(N_SLACK)],
                          format="csc")
        # dynamics: x_{k+1} - A x_k - B u_k = c  (x_0 given: first row block = A x0 + c)
        Ax = sp.eye(nx) - sp.kron(sp.eye(N, k=-1), A)
        Au = -sp.kron(sp.eye(N), B)
        Aeq = sp.hstack([Ax, Au, sp.csc_matrix((nx, N_SLACK))])
        Abox = sp.hstack([sp.csc_matrix((nu + N_SLACK, nx)), sp.eye(nu + N_SLACK)])
        idx, lim, slack = problem.constrained_rows()
        S = sp.csc_matrix((np.ones(len(idx)), (np.arange(len(idx)), idx)), shape=(len(idx), nx))
        T = sp.csc_matrix((np.full(len(idx), slack_unit), (np.arange(len(idx)), slack)), shape=(len(idx), N_SLACK))
        Asoft = sp.vstack([sp.hstack([S, sp.csc_matrix((len(idx), nu)), -T]),
                           sp.hstack([-S, sp.csc_matrix((len(idx), nu)), -T])])
        Acon = sp.vstack([Aeq, Abox, Asoft], format="csc")
        self.n_eq = nx
        # equality right-hand side as a map of w: first block A x0 + b + Bd d, the rest b + Bd d
        lay = problem.w
        E = np.zeros((nx, lay.dim))
        E[:n, lay.x0] = A
        E[:, lay.d] = np.tile(problem.model.Bd, (N, 1))
        E[:, -1] = np.tile(problem.model.b, N)
        self.E = E
        # q as a map of w: -Qbar r, -Rbar 1 u_inf, w1 / 2
        Fq = np.zeros((nz, lay.dim))
        Fq[:nx] = -(Qbar @ reference_map(problem))
        Fq[nx:nx + nu, lay.u_inf] = -np.kron(np.eye(N), problem.R) @ np.tile(np.eye(m), (N, 1))
        Fq[nx + nu:, -1] = 0.5 * SLACK_LINEAR * slack_unit
        self.Fq = Fq
        inf = np.inf
        self.l = np.r_[np.zeros(nx), np.zeros(nu + N_SLACK), np.full(2 * len(idx), -inf)]
        self.u = np.r_[np.zeros(nx), np.full(nu, problem.max_force_n), np.full(N_SLACK, inf), np.r_[lim, lim]]
        self.solver = osqp.OSQP()
        self._setup_args = (P, np.zeros(nz), Acon, self.l, self.u)
        # a fixed adaptive-rho interval: the default adapts on measured setup time, which makes runs irreproducible;
        # rho 1 (was 0.1, interval 100): the test's climb under a sideways pull left 11 of 380 QPs unsolved at 20,000
        # iterations, with rho 1 and interval 50 every one converges (at most 12,900)
        self._setup_kw = dict(eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=True, verbose=False,
                              warm_starting=True, adaptive_rho_interval=50, rho=1.0)
        self.solver.setup(*self._setup_args, **self._setup_kw)
        self._last_x: np.ndarray | None = None

    def _shifted(self, x: np.ndarray) -> np.ndarray:
        """The last solution moved one step on (the usual MPC warm start): x_2..x_N, x_N; u_1..u_{N-1}, u_{N-1}."""
        n, m = self.problem.n, N_INPUTS
        X, U = x[:self.nx], x[self.nx:self.nx + self.nu]
        return np.concatenate([X[n:], X[-n:], U[m:], U[-m:], x[self.nx + self.nu:]])

    def solve(self, w: np.ndarray) -> Solution:
        rhs = self.E @ w
        self.l[:self.n_eq] = rhs
        self.u[:self.n_eq] = rhs
        q = self.Fq @ w
        t0 = time.perf_counter()
        self.solver.update(q=q, l=self.l, u=self.u)
        if self._last_x is not None:
            self.solver.warm_start(x=self._shifted(self._last_x))
        res = self.solver.solve(raise_error=False)
        dt_ms = (time.perf_counter() - t0) * 1e3
        status = str(res.info.status)
        ok = res.info.status_val == 1 and res.x is not None and bool(np.all(np.isfinite(res.x)))
        self._last_x = res.x.copy() if ok else None
        x = res.x if res.x is not None else np.full(self.nx + self.nu + N_SLACK, np.nan)
        states = x[:self.nx].reshape(-1, self.problem.n)[:, :LIN_DIM]
        return Solution(x[self.nx:self.nx + self.nu].reshape(-1, N_INPUTS), states,
                        x[self.nx + self.nu:] * self.slack_unit, ok,
                        f"osqp:{status}", int(res.info.iter), dt_ms)


class LqrBackend:
    """The same cost without the inequality constraints: U = -H^-1 F w, one mat-vec per tick, then clipped to the
    rotor limits. With the Riccati terminal cost this is exactly the infinite-horizon LQR (plus the target and the
    reference feed-forward): the baseline that shows what the tilt and rate limits cost and buy."""

    def __init__(self, problem: MPCProblem) -> None:
        self.problem = problem
        H, F = condensed_cost(problem)
        self.K = -np.linalg.solve(H, F)  # (4N, w.dim)
        self.Gamma, self.M = (_hover_rows(problem, a) for a in free_response_map(problem))

    def solve(self, w: np.ndarray) -> Solution:
        t0 = time.perf_counter()
        u = np.clip(self.K @ w, 0.0, self.problem.max_force_n)
        dt_ms = (time.perf_counter() - t0) * 1e3
        states = (self.Gamma @ u + self.M @ w).reshape(-1, LIN_DIM)
        ok = bool(np.all(np.isfinite(u)))
        return Solution(u.reshape(-1, N_INPUTS), states, np.zeros(N_SLACK), ok, "lqr", 0, dt_ms)


BACKENDS = {"daqp": DaqpBackend, "osqp": OsqpBackend, "lqr": LqrBackend}


def make_backend(name: str, problem: MPCProblem) -> Backend:
    try:
        return BACKENDS[name](problem)
    except KeyError:
        raise ValueError(f"unknown MPC backend {name!r} ({', '.join(BACKENDS)})") from None


def pack_w(x0: np.ndarray, d: np.ndarray, x_inf: np.ndarray, u_inf: np.ndarray,
           v_ref: np.ndarray | None = None) -> np.ndarray:
    """The per-tick data vector (w_layout(len(x0)).dim,)."""
    return np.concatenate([x0, d, x_inf, u_inf, np.zeros(3) if v_ref is None else v_ref, (1.0,)])
