"""What a drone's simulated autopilot does when its offboard controller vanishes (pure).

Like PX4's loss-of-offboard failsafe: hold where it was, then land, here first moving out to clear the others. The
cargo hook has already released the rope, so the drone carries nothing. The autopilot's position controller is
whatever DroneController the simhost is given (the agents' MPC in cooplift's own runs).
"""

from __future__ import annotations

import numpy as np

from cooplift.state import POS

HOLD_S = 1.0  # hold position this long before moving
CLEAR_M = 1.0  # move out horizontally to at least this far from the box (or the team's centre) ...
OUTWARD_M = 0.5  # ... and at least this much farther out than it was, clear of the ring it leaves
SPEED_M_S = 0.3  # horizontal and vertical speed of the failsafe's moves
LANDED_Z_M = 0.02


def _smooth(s: float) -> tuple[float, float]:
    """C1 ramp and its derivative on s in [0, 1]."""
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s)


class Failsafe:
    """Hold, move out, descend, disarm: one drone's reference path from the moment its agent was lost."""

    def __init__(self, controller, pos_m, away_from_m, t_s: float) -> None:
        self.controller = controller
        self.hold = np.asarray(pos_m, dtype=float).copy()
        out = self.hold[:2] - np.asarray(away_from_m, dtype=float)[:2]
        r = float(np.linalg.norm(out))
        direction = out / r if r > 1e-6 else np.array([1.0, 0.0])
        centre = np.asarray(away_from_m, dtype=float)[:2]
        self.clear = np.array([*(centre + direction * max(r + OUTWARD_M, CLEAR_M)), self.hold[2]])
        self.ground = np.array([self.clear[0], self.clear[1], -0.05])  # a little below: it surely touches down
        self.t_move = t_s + HOLD_S
        self.move_s = max(1.5 * float(np.linalg.norm(self.clear - self.hold)) / SPEED_M_S, 1.0)
        self.t_down = self.t_move + self.move_s
        self.down_s = max(1.5 * (self.hold[2] + 0.05) / SPEED_M_S, 1.0)
        self.disarmed = False

    def reference(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(position [m], velocity [m/s]) world ENU at time t_s."""
        if t_s < self.t_down:
            a, b, t0, span = self.hold, self.clear, self.t_move, self.move_s
        else:
            a, b, t0, span = self.clear, self.ground, self.t_down, self.down_s
        s, ds = _smooth((t_s - t0) / span)
        return a + s * (b - a), ds / span * (b - a)

    def rotor_forces_n(self, state: np.ndarray, t_s: float) -> np.ndarray:
        """(4,) rotor forces for this tick; zero once it has landed (disarmed)."""
        if not self.disarmed and t_s >= self.t_down + self.down_s and state[POS][2] < LANDED_Z_M:
            self.disarmed = True
        if self.disarmed:
            return np.zeros(4)
        ref, vel = self.reference(t_s)
        return self.controller.step(state, ref, t_s, ref_vel_m_s=vel).rotor_forces_n
