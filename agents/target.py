"""Steady-state target (paper eq. 16) in closed form: no solver per tick.

    min u' R u   s.t.   (A - I) x + B u = -Bd d - b,   x[pos] = p_ref,   x[yaw] = yaw_ref

The paper's problem leaves yaw free (it changes nothing in the hover model), so its minimiser is not unique; we pin
yaw to the reference, which makes the equilibrium unique. The KKT system is factored once; a tick is one mat-vec.
"""

from __future__ import annotations

import numpy as np

from cooplift.agents.model import LinearModel
from cooplift.state import L_POS, LIN_DIM, N_DIST, N_INPUTS, YAW

N_TARGET_IN = 3 + 1 + N_DIST + 1  # (p_ref, yaw_ref, d, 1)


class SteadyStateTarget:
    def __init__(self, model: LinearModel, R: np.ndarray) -> None:
        nz = LIN_DIM + N_INPUTS
        E = np.zeros((LIN_DIM + 4, nz))
        E[:LIN_DIM, :LIN_DIM] = model.A - np.eye(LIN_DIM)
        E[:LIN_DIM, LIN_DIM:] = model.B
        E[LIN_DIM:LIN_DIM + 3, L_POS] = np.eye(3)
        E[LIN_DIM + 3, YAW] = 1.0
        # right-hand side as a linear map of w = (p_ref, yaw_ref, d, 1)
        S = np.zeros((E.shape[0], N_TARGET_IN))
        S[:LIN_DIM, 4:4 + N_DIST] = -model.Bd
        S[:LIN_DIM, -1] = -model.b
        S[LIN_DIM:LIN_DIM + 4, 0:4] = np.eye(4)
        H = np.zeros((nz, nz))
        H[LIN_DIM:, LIN_DIM:] = 2.0 * R
        kkt = np.block([[H, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
        rhs = np.vstack([np.zeros((nz, N_TARGET_IN)), S])
        self.map = np.linalg.solve(kkt, rhs)[:nz]  # (16, 8): w -> (x_inf, u_inf)

    def solve(self, p_ref_m: np.ndarray, yaw_ref_rad: float, force_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x_inf (12,), u_inf (4,)) holding the drone at p_ref [m; ENU] under the force estimate [N; ENU]."""
        z = self.map @ np.concatenate((p_ref_m, (yaw_ref_rad,), force_n, (1.0,)))
        return z[:LIN_DIM], z[LIN_DIM:]
