"""Disturbance observer (paper eq. 14-15): the rope's pull, unknown to the drone, estimated as a constant force.

Augmented model  [x; d]+ = [[A, Bd], [0, I]] [x; d] + [B; 0] u + [b; 0] + [Bd; 0] r,  measured y = x (C = [I 0]);
predictor form   z+ = Aa z + Ba u + ba + Bda r - L (C z - x),  with L placing eig(Aa - L C) at the given poles.

r is the known part of the thrust the hover model leaves out: the true thrust force T R(q) e_z minus the model's
(m g pitch, -m g roll, T). Without it a sideways force F reads as F m g / T, an under-read whenever a downward pull
makes T exceed m g; with it, d estimates the external force itself.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from pathlib import Path

import numpy as np

from agents.model import LinearModel
from cooplift.state import L_ANG, LIN_DIM, N_DIST, PITCH, ROLL
from cooplift.state import quat_to_rotation as _rot

AUG_DIM = LIN_DIM + N_DIST  # the constant-force model; the ramp model adds the force's rate (3 more states)


def augmented(model: LinearModel, ramp: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Aa, Ba, ba, Bda) of the disturbance-augmented model: [x; d] (15) or, ramp, [x; d; d_rate] (18) with
    d+ = d + dt d_rate, so a load that ramps is followed without lag."""
    n = AUG_DIM + (N_DIST if ramp else 0)
    Aa = np.eye(n)
    Aa[:LIN_DIM, :LIN_DIM] = model.A
    Aa[:LIN_DIM, LIN_DIM:AUG_DIM] = model.Bd
    if ramp:
        Aa[LIN_DIM:AUG_DIM, AUG_DIM:] = model.dt * np.eye(N_DIST)
        # the rate acts on x within the tick too: half a tick of it, as the force grows over the tick
        Aa[:LIN_DIM, AUG_DIM:] = 0.5 * model.dt * model.Bd
    Ba = np.vstack([model.B, np.zeros((n - LIN_DIM, model.B.shape[1]))])
    ba = np.r_[model.b, np.zeros(n - LIN_DIM)]
    Bda = np.vstack([model.Bd, np.zeros((n - LIN_DIM, N_DIST))])
    return Aa, Ba, ba, Bda


def observer_gain(model: LinearModel, poles) -> np.ndarray:
    """(15 or 18, 12) gain L with eig(Aa - L C) = poles (scipy place_poles on the dual system); 18 poles: the ramp
    model.

    The gain is cached on disk by its inputs: scipy.signal costs an agent process ~50 MB, so the simhost computes
    the gains of its scenario's vehicles once at start and agents on the same machine only load them."""
    poles = np.asarray(poles, dtype=float)
    Aa, _, _, _ = augmented(model, ramp=len(poles) > AUG_DIM)
    C = np.hstack([np.eye(LIN_DIM), np.zeros((LIN_DIM, len(Aa) - LIN_DIM))])
    path = _cache_dir() / f"observer-{hashlib.sha256(Aa.tobytes() + poles.tobytes()).hexdigest()[:32]}.npy"
    try:
        gain = np.load(path)
        if gain.shape == (len(Aa), LIN_DIM) and np.all(np.isfinite(gain)):
            return gain
    except (OSError, ValueError):
        pass
    from scipy.signal import place_poles  # only on a cache miss

    with warnings.catch_warnings():  # its robustness refinement may stop early; the placement is checked below
        warnings.simplefilter("ignore", UserWarning)
        gain = place_poles(Aa.T, C.T, poles).gain_matrix.T
    placed = np.sort_complex(np.linalg.eigvals(Aa - gain @ C))
    if not np.allclose(placed, np.sort_complex(poles.astype(complex)), atol=1e-6):
        raise ValueError(f"observer poles could not be placed at {poles.tolist()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
        np.save(tmp, gain)
        os.replace(tmp, path)
    except OSError:
        pass  # no cache: the next process computes it again
    return gain


def _cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cooplift"


def thrust_residual_n(x_lin: np.ndarray, quat: np.ndarray, thrust_n: float, mass_kg: float,
                      gravity: float) -> np.ndarray:
    """(3,) [N; world ENU] true thrust force minus what the hover model credits it with, at the measured attitude."""
    model_force = np.array([mass_kg * gravity * x_lin[PITCH], -mass_kg * gravity * x_lin[ROLL], thrust_n])
    return thrust_n * _rot(quat)[:, 2] - model_force


class DisturbanceObserver:
    """State and disturbance-force estimate of one drone, updated once per control tick."""

    def __init__(self, model: LinearModel, poles) -> None:
        self.Aa, self.Ba, self.ba, self.Bda = augmented(model, ramp=len(poles) > AUG_DIM)
        self.L = observer_gain(model, poles)
        self.z: np.ndarray | None = None  # (15,) [x_hat; d_hat] or, ramp, (18,) [x_hat; d_hat; d_rate_hat]

    @property
    def force_n(self) -> np.ndarray:
        """(3,) disturbance-force estimate [N; world ENU]."""
        return np.zeros(N_DIST) if self.z is None else self.z[LIN_DIM:AUG_DIM].copy()

    def reset(self, x_lin: np.ndarray) -> None:
        """Start at the measured state with zero force (the paper's initial estimate)."""
        self.z = np.r_[x_lin, np.zeros(len(self.Aa) - LIN_DIM)]

    def update(self, x_lin: np.ndarray, u_n: np.ndarray, residual_n: np.ndarray) -> None:
        """Predict the next tick from this tick's measurement x_lin (12,), applied input u_n (4,) and known
        residual force (3,)."""
        if self.z is None:
            self.reset(x_lin)
        innovation = self.z[:LIN_DIM] - x_lin
        innovation[L_ANG.stop - 1] = np.angle(np.exp(1j * innovation[L_ANG.stop - 1]))  # yaw error wrapped
        self.z = self.Aa @ self.z + self.Ba @ u_n + self.ba + self.Bda @ residual_n - self.L @ innovation

    def predict(self, x_lin: np.ndarray, inputs_n, residuals_n) -> tuple[np.ndarray, np.ndarray]:
        """The state (12,) and force (3,) after flying inputs_n (d, 4) [N] with these residual forces (d, 3) from
        the measured x_lin, the force (and, ramp, its rate) carried along as the model has them: what a command
        that takes effect d ticks from now must plan from. The estimate itself is unchanged."""
        z = np.r_[x_lin, self.z[LIN_DIM:]]
        for u_n, residual_n in zip(inputs_n, residuals_n, strict=True):
            z = self.Aa @ z + self.Ba @ u_n + self.ba + self.Bda @ residual_n
        return z[:LIN_DIM], z[LIN_DIM:AUG_DIM].copy()

    def coast(self, u_n: np.ndarray, residual_n: np.ndarray) -> None:
        """Predict one more tick without a measurement (a state that never arrived), from the applied input u_n."""
        self.z = self.Aa @ self.z + self.Ba @ u_n + self.ba + self.Bda @ residual_n
