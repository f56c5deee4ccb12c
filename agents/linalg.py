"""The two dense matrix functions the controller needs at start-up, in numpy alone.

Why not scipy.linalg: importing it costs an agent 0.2-0.5 s of CPU and ~15 MB at every start (it pulls in scipy's
array-API layer), for two calls made once. Both are checked against scipy in tests/test_controller.py."""

from __future__ import annotations

import math

import numpy as np

TAYLOR_TERMS = 18  # for |X| <= 0.5 the remainder is below 0.5**19 / 19! ~ 1e-23: far under the double epsilon


def expm(M: np.ndarray) -> np.ndarray:
    """exp(M) by scaling and squaring a truncated Taylor series: exp(M) = exp(M / 2**s) ** (2**s)."""
    norm = float(np.abs(M).sum(axis=0).max())  # the 1-norm bounds every power's growth
    s = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    X = M / 2.0**s
    term, out = np.eye(len(M)), np.eye(len(M))
    for k in range(1, TAYLOR_TERMS + 1):
        term = term @ X / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def solve_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, rtol: float = 1e-14,
               max_iter: int = 64) -> np.ndarray:
    """The stabilising P of P = A'PA - A'PB (R + B'PB)^-1 B'PA + Q, by the structure-preserving doubling algorithm
    (Chu, Fan, Lin & Wang 2004): quadratic convergence, each step doubling the horizon of the Riccati recursion."""
    n = len(A)
    Ak, G, H = A.copy(), B @ np.linalg.solve(R, B.T), Q.copy()
    try:
        with np.errstate(over="raise", invalid="raise"):  # an unstabilisable mode grows H without bound
            for _ in range(max_iter):
                W = np.eye(n) + G @ H
                WA, WG = np.linalg.solve(W, Ak), np.linalg.solve(W, G)
                H_next = H + Ak.T @ H @ WA
                G, Ak = G + Ak @ WG @ Ak.T, Ak @ WA
                done = np.abs(H_next - H).max() <= rtol * np.abs(H_next).max()
                H = H_next
                if done:
                    return 0.5 * (H + H.T)
    except FloatingPointError:
        pass
    raise ArithmeticError(f"the Riccati equation did not converge in {max_iter} doublings (is (A, B) stabilisable?)")
