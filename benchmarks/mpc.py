"""`cooplift bench mpc`: the whole controller step (observer + target + MPC) in closed loop on the nonlinear
simulator, side by side: our backends and the paper's way (CVXPY rebuilt every tick) and CVXPY with Parameters."""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import time

import numpy as np

from cooplift.agents.controller import Controller
from cooplift.agents.mpc import N_SLACK, Solution
from cooplift.benchmarks.common import emit
from cooplift.scenario import ControllerConfig, Sensors, Vehicle
from cooplift.world import World

G = 9.81
DT = 0.1


class CvxpyBackend:
    """The Backend interface over benchmarks.cvxpy_mpc (OSQP underneath, as the issue asks)."""

    def __init__(self, problem, rebuild: bool) -> None:
        from cooplift.benchmarks.cvxpy_mpc import CvxpyMPC

        self.problem = problem
        self.mpc = CvxpyMPC(problem, rebuild=rebuild, solver="OSQP", eps_abs=1e-5, eps_rel=1e-5, polishing=True,
                            max_iter=20000)

    def solve(self, w: np.ndarray) -> Solution:
        t0 = time.perf_counter()
        U, s, status = self.mpc.solve(w)
        ms = (time.perf_counter() - t0) * 1e3
        ok = status == "optimal" and U is not None
        n = self.problem.horizon
        U = U if ok else np.full((n, 4), np.nan)
        s = s if ok else np.zeros(N_SLACK)
        return Solution(U, np.full((n, 12), np.nan), s, ok, f"cvxpy:{status}", -1, ms)


def closed_loop(variant: str, horizon: int, ticks: int) -> dict:
    """Fly one drone from the ground to (1, 1, 1.5), then at half time to (-1, 0, 1), timing every step."""
    vehicle = Vehicle()
    backend = {"cooplift": "daqp", "cooplift_osqp": "osqp", "cooplift_lqr": "lqr"}.get(variant, "daqp")
    kalman = variant == "cooplift_kalman"  # the same step with the Kalman estimator on mocap (its extra states)
    ctl = Controller(vehicle, G, DT, ControllerConfig(horizon=horizon, backend=backend),
                     Sensors(preset="mocap").resolved() if kalman else None)
    if variant.startswith("cvxpy"):
        ctl.backend = CvxpyBackend(ctl.problem, rebuild=variant == "cvxpy_rebuild")
    world = World(DT, 0.001, G)
    world.add_drone("a", vehicle, (0.0, 0.0, 0.0))
    step_ms, solve_ms = [], []
    for k in range(ticks):
        target = (1.0, 1.0, 1.5) if k < ticks // 2 else (-1.0, 0.0, 1.0)
        state = world.state("a")
        t0 = time.perf_counter()
        out = ctl.step(state, target, k * DT, measured_t_s=k * DT) if kalman else ctl.step(state, target, k * DT)
        step_ms.append((time.perf_counter() - t0) * 1e3)
        solve_ms.append(out.solve_ms)
        world.step(out.rotor_forces_n[None, :])
    s = np.array(step_ms[1:])  # the first tick sets the solver up
    return {"variant": variant, "horizon": horizon, "ticks": ticks, "p50_ms": float(np.median(s)),
            "p99_ms": float(np.percentile(s, 99)), "max_ms": float(s.max()),
            "solver_p50_ms": float(np.median(solve_ms[1:])), "fallbacks": ctl.fallbacks,
            "soft_limit_ticks": ctl.soft_active_ticks}


_RSS_PROBE = """
import resource, sys
from cooplift.agents.controller import Controller
from cooplift.scenario import ControllerConfig, Vehicle
Controller(Vehicle(), 9.81, 0.1, ControllerConfig(horizon=int(sys.argv[1])))
rss_kb = [int(l.split()[1]) for l in open('/proc/self/status') if l.startswith('VmRSS:')][0]
print(rss_kb / 1024)
"""


def controller_rss_mb(horizon: int) -> float:
    """Resident memory of a fresh process that imported the agent code and built one controller."""
    out = subprocess.run([sys.executable, "-c", _RSS_PROBE, str(horizon)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip())


def run(json_path: str | None = None, ticks: int = 300, variants=None, horizons=(10, 20)) -> dict:
    variants = variants or ("cooplift", "cooplift_kalman", "cooplift_osqp", "cooplift_lqr", "cvxpy_param",
                            "cvxpy_rebuild")
    rows = []
    for horizon in horizons:
        group = [closed_loop(v, horizon, ticks) for v in variants]
        base = {r["variant"]: r for r in group}
        for r in group:
            for ref in ("cvxpy_rebuild", "cvxpy_param"):
                if ref in base and r["variant"] != ref:
                    r[f"speedup_p50_vs_{ref}"] = base[ref]["p50_ms"] / r["p50_ms"]
        if "cooplift_kalman" in base and "cooplift" in base:  # the estimator's cost, in the same run
            base["cooplift_kalman"]["p50_vs_observer"] = base["cooplift_kalman"]["p50_ms"] / base["cooplift"]["p50_ms"]
        rows += group
    rows.append({"variant": "memory", "horizon": max(horizons), "rss_mb": controller_rss_mb(max(horizons))})
    notes = {"targets": "horizon 20, cooplift: p50 <= 0.5 ms, p99 <= 1.5 ms, >= 200x faster than cvxpy_rebuild "
                        "at p50; rss <= 150 MB; cooplift_kalman p50_vs_observer <= 1.2",
             "loop": "one drone, ground -> (1, 1, 1.5), then (-1, 0, 1); whole Controller.step timed"}
    return emit("mpc", rows, json_path, notes)


if __name__ == "__main__":
    print(json.dumps(run(None, ticks=int(sys.argv[1]) if len(sys.argv) > 1 else 300), indent=2))


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench mpc` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    missing = [m for m in ("cvxpy", "clarabel") if importlib.util.find_spec(m) is None]
    if missing:
        return (f"bench mpc: the paper's CVXPY baseline needs {' and '.join(missing)}: "
                f"pip install 'cooplift[bench]' (make test installs it too)")
    run(args.json_path, ticks=10 if args.quick else 300)
    return None
