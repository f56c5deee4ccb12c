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


class ClosedLoop:
    """One drone flown from the ground to (1, 1, 1.5), then at half time to (-1, 0, 1), every step timed."""

    def __init__(self, variant: str, horizon: int, ticks: int) -> None:
        realistic = variant == "cooplift_realistic"  # and on rotors that lag 72 ms (RotorPy's Crazyflie): the
        self.vehicle = Vehicle(motor_time_constant_s=0.072 if realistic else 0.0)  # MPC's 4 rotor states too
        backend = {"cooplift": "daqp", "cooplift_osqp": "osqp", "cooplift_lqr": "lqr"}.get(variant, "daqp")
        self.kalman = variant in ("cooplift_kalman", "cooplift_realistic")  # the Kalman estimator on mocap
        self.ctl = Controller(self.vehicle, G, DT, ControllerConfig(horizon=horizon, backend=backend),
                              Sensors(preset="mocap").resolved() if self.kalman else None)
        if variant.startswith("cvxpy"):
            self.ctl.backend = CvxpyBackend(self.ctl.problem, rebuild=variant == "cvxpy_rebuild")
        self.world = World(DT, 0.001, G)
        self.world.add_drone("a", self.vehicle, (0.0, 0.0, 0.0))
        self.variant, self.horizon, self.ticks = variant, horizon, ticks
        self.step_ms: list[float] = []
        self.solve_ms: list[float] = []

    def tick(self, k: int) -> None:
        target = (1.0, 1.0, 1.5) if k < self.ticks // 2 else (-1.0, 0.0, 1.0)
        state = self.world.state("a")
        t0 = time.perf_counter()
        if self.kalman:
            out = self.ctl.step(state, target, k * DT, measured_t_s=k * DT)
        else:
            out = self.ctl.step(state, target, k * DT)
        self.step_ms.append((time.perf_counter() - t0) * 1e3)
        self.solve_ms.append(out.solve_ms)
        self.world.step(out.rotor_forces_n[None, :])

    def row(self) -> dict:
        s = np.array(self.step_ms[1:])  # the first tick sets the solver up
        return {"variant": self.variant, "horizon": self.horizon, "ticks": self.ticks, "p50_ms": float(np.median(s)),
                "p99_ms": float(np.percentile(s, 99)), "max_ms": float(s.max()),
                "solver_p50_ms": float(np.median(self.solve_ms[1:])), "fallbacks": self.ctl.fallbacks,
                "soft_limit_ticks": self.ctl.soft_active_ticks,
                # the step over its solver's own time, and its p99 over its p50 (issue 23: at most 2 and 3)
                "p50_vs_solver": float(np.median(s) / np.median(self.solve_ms[1:])),
                "p99_vs_p50": float(np.percentile(s, 99) / np.median(s))}


def closed_loops(variants, horizon: int, ticks: int) -> list[dict]:
    """The variants flown side by side, a tick of each in turn: a machine that slows down mid-run slows them all
    alike, so their ratios hold (run one after the other, the ratio of two identical steps read 0.73 to 1.14)."""
    loops = [ClosedLoop(v, horizon, ticks) for v in variants]
    if not loops:
        return []
    for k in range(ticks):
        for loop in loops:
            loop.tick(k)
    return [loop.row() for loop in loops]


def closed_loop(variant: str, horizon: int, ticks: int) -> dict:
    """One variant alone."""
    return closed_loops([variant], horizon, ticks)[0]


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
    variants = variants or ("cooplift", "cooplift_kalman", "cooplift_realistic", "cooplift_osqp", "cooplift_lqr",
                            "cvxpy_param", "cvxpy_rebuild")
    rows = []
    for horizon in horizons:
        ours = [v for v in variants if not v.startswith("cvxpy")]  # (a CVXPY step between two of ours evicts the
        group = closed_loops(ours, horizon, ticks) + closed_loops(  # caches: the next step read 4.5 ms at p99)
            [v for v in variants if v.startswith("cvxpy")], horizon, ticks)
        base = {r["variant"]: r for r in group}
        for r in group:
            for ref in ("cvxpy_rebuild", "cvxpy_param"):
                if ref in base and r["variant"] != ref:
                    r[f"speedup_p50_vs_{ref}"] = base[ref]["p50_ms"] / r["p50_ms"]
        for extra in ("cooplift_kalman", "cooplift_realistic"):  # the estimator's (and rotors') cost, in the same run
            if extra in base and "cooplift" in base:
                base[extra]["p50_vs_observer"] = base[extra]["p50_ms"] / base["cooplift"]["p50_ms"]
        rows += group
    rows.append({"variant": "memory", "horizon": max(horizons), "rss_mb": controller_rss_mb(max(horizons))})
    notes = {"targets": "horizon 20, cooplift: p50 <= 0.5 ms, p99 <= 1.5 ms, >= 200x faster than cvxpy_rebuild "
                        "at p50; rss <= 150 MB; cooplift_kalman and cooplift_realistic p50_vs_observer <= 1.2; "
                        "issue 23: cooplift p50_vs_solver <= 2, p99_vs_p50 <= 3",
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
