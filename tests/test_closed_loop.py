"""Closed loop on the nonlinear simulator, one drone, no rope (the controller issue's acceptance tests)."""

from __future__ import annotations

import numpy as np
import pytest

from cooplift.scenario import ControllerConfig
from tests.helpers import G, V, fly

TARGET = np.array([1.0, 1.0, 1.5])


def _overshoot_m(pos: np.ndarray, start: np.ndarray, target: np.ndarray) -> float:
    """How far the drone went past the target along the direction of travel."""
    e = (target - start) / np.linalg.norm(target - start)
    return max(0.0, float(((pos - target) @ e).max()))


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_from_the_ground_to_a_point(backend):
    run = fly(TARGET, seconds=12, cfg=ControllerConfig(backend=backend))
    err = np.linalg.norm(run["pos"] - TARGET, axis=1)
    assert err[run["t"] >= 8.0].max() <= 0.05
    assert _overshoot_m(run["pos"], np.zeros(3), TARGET) <= 0.20
    assert run["tilt_deg"].max() <= 16.0
    assert run["ctl"].fallbacks == 0


def test_constant_sideways_force_leaves_no_steady_offset():
    """20 % of the weight, horizontal and across the direction of travel, from the ground on."""
    force = 0.2 * V.mass * G * np.array([1.0, -1.0, 0.0]) / np.sqrt(2)
    run = fly(TARGET, seconds=15, force_n=force)
    err = np.linalg.norm(run["pos"] - TARGET, axis=1)
    assert err[run["t"] >= 10.0].max() <= 0.01
    np.testing.assert_allclose(run["est"][-1], force, atol=1e-3 * np.linalg.norm(force))
    assert run["ctl"].fallbacks == 0


def test_the_limits_are_real_the_unconstrained_baseline_breaks_them():
    """The same step with the lqr backend (same cost, no limits) tilts past 15 deg and spins far past 10 deg/s;
    the MPC stays within both (to the soft-limit tolerance)."""
    rates = {}
    for backend in ("daqp", "lqr"):
        run = fly(TARGET, seconds=6, cfg=ControllerConfig(backend=backend))
        rates[backend] = max(np.rad2deg(np.abs(o.predicted_states[0][9:11]).max()) for o in run["outs"])
        if backend == "lqr":
            assert run["tilt_deg"].max() > 16.0
        else:
            assert run["tilt_deg"].max() <= 15.0 + 1.0
    assert rates["daqp"] <= 10.0 + 0.5 and rates["lqr"] > 50.0
