"""`cooplift bench realism`: does the paper's method survive the world a real team flies in?

The paper scenario and each vehicle class flown locally (the same physics and controllers as a distributed run)
under noisy sensors ([sensors] presets and multiples of their noise), lagging rotors ([vehicle]
motor_time_constant_s) and a controller model off the truth ([uncertainty] mass), with either estimator. Each row
is one measured run; the picture (a heat map per vehicle, noise against model error) shows where the method keeps
flying and where it stops.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import msgspec

from cooplift.benchmarks.common import emit
from cooplift.scenario import SCENARIOS, SENSOR_PRESETS, Scenario, Sensors, Uncertainty, load_scenario

# Each vehicle's own rotor time constant, with its source (first-order lag of the rotor's thrust):
#   paper, crazyflie  0.072 s  RotorPy's crazyflie_params.py tau_m (Crazyflie 2.0, brushed motors)
#   racer250          0.005 s  RotorPy's hummingbird_params.py tau_m (a 0.5 kg brushless quad, as the racer is)
#   f450              0.05 s   PX4's SIH_T_TAU default (the quadx airframe of its simulation-in-hardware, ~1 kg)
#   heavy             0.05 s   the same: no open source gives a figure for heavy-lift rotors; the sweep goes to 4x
VEHICLES: dict[str, tuple[str, float]] = {
    "paper": ("paper.toml", 0.072),
    "crazyflie": ("classes/crazyflie.toml", 0.072),
    "racer250": ("classes/racer250.toml", 0.005),
    "f450": ("classes/f450.toml", 0.05),
    "heavy": ("classes/heavy.toml", 0.05),
}
NOISE_LEVELS = [("ideal", 1.0), ("mocap", 1.0), ("mocap", 3.0), ("mocap", 10.0), ("rtk", 1.0), ("rtk", 3.0),
                ("gps", 1.0)]
MASS_ERRORS = [0.0, 0.1, 0.2, 0.3]
LAG_MULTIPLES = [0.0, 1.0, 2.0, 4.0]
_SCALED = ("pos_std_m", "vel_std_m_s", "att_std_deg", "rate_std_deg_s", "gyro_bias_walk_deg_s")


def sensors(preset: str, scale: float) -> Sensors:
    """A preset with its noise (not its rate or latency) scaled."""
    fields = {k: v for k, v in SENSOR_PRESETS[preset].items() if k in _SCALED}
    scaled = {k: tuple(c * scale for c in v) if isinstance(v, tuple) else v * scale for k, v in fields.items()}
    return Sensors(preset=preset, **scaled) if scale != 1.0 else Sensors(preset=preset)


def label(preset: str, scale: float) -> str:
    return preset if scale == 1.0 else f"{preset} x{scale:g}"


def cell(vehicle: str, preset: str, scale: float, tau_s: float, mass_error: float, estimator: str,
         quick: bool = False) -> dict:
    """The settings of one run (a row's keys before its figures)."""
    return {"vehicle": vehicle, "sensors": label(preset, scale), "preset": preset, "noise_scale": scale,
            "motor_time_constant_s": tau_s, "mass_error": mass_error, "estimator": estimator, "quick": quick}


def scenario_of(c: dict) -> Scenario:
    s = load_scenario(SCENARIOS / VEHICLES[c["vehicle"]][0])
    if c["quick"]:  # the lift and a first leg: a smoke test of the benchmark itself
        s = msgspec.structs.replace(s, plan=msgspec.structs.replace(s.plan, waypoints=s.plan.waypoints[:2],
                                                                     land=False), events=())
    r = msgspec.structs.replace
    return r(s, sensors=sensors(c["preset"], c["noise_scale"]), uncertainty=Uncertainty(mass=c["mass_error"]),
             vehicle=r(s.vehicle, motor_time_constant_s=c["motor_time_constant_s"]),
             controller=r(s.controller, estimator=c["estimator"]))


def _force_rmse(d) -> float | None:
    """The force estimate's error against what the drone's model misses (its rope, with a wrong model also the
    model's error: the estimator is meant to see both)."""
    model = d.disturbance_rmse_vs_model_n
    return d.disturbance_rmse_n if model is msgspec.UNSET else model


def fly(c: dict, s: Scenario | None = None) -> dict:
    """One run, measured: its row (s: the scenario to fly instead of the cell's own)."""
    from cooplift.app.local import run_local

    s = s or scenario_of(c)
    report = run_local(s)
    drones = [d for d in report.drones.values() if d.tracking_rmse_m is not None]
    force = [100 * _force_rmse(d) / d.mean_rope_tension_n for d in drones
             if _force_rmse(d) is not None and d.mean_rope_tension_n]
    errors = report.box.waypoint_errors_m
    return {**{k: v for k, v in c.items() if k not in ("preset", "quick")},
            "completed": report.ok and report.waypoints_reached == report.waypoints_total,
            "box_error_max_m": max(errors) if errors else None, "tolerance_m": s.plan.tolerance,
            "tracking_rmse_m": max((d.tracking_rmse_m for d in drones), default=None),
            "force_error_pct": max(force) if force else None,
            "estimate_rmse_pos_m": max((d.estimate_rmse_pos_m or 0.0 for d in drones), default=None),
            "max_tilt_deg": max((d.max_tilt_deg or 0.0 for d in drones), default=None),
            "failure": report.failure, "wall_s": report.wall_time_s}


def cells(vehicles, quick: bool) -> list[dict]:
    """The sweep: per vehicle, noise x model error at the vehicle's own lag (the heat map), its lag from 0 to 4x
    under mocap, and the estimators side by side where the targets are set."""
    out = []
    for v in vehicles:
        tau = VEHICLES[v][1]
        if quick:
            out += [cell(v, "mocap", 1.0, tau, 0.1, e, True) for e in ("kalman", "observer")]
            continue
        for preset, scale in NOISE_LEVELS:
            for e in MASS_ERRORS:
                out.append(cell(v, preset, scale, tau, e, "observer" if preset == "ideal" else "kalman"))
        out += [cell(v, "mocap", 1.0, tau * k, 0.1, "kalman") for k in LAG_MULTIPLES if k != 1.0]
        out += [cell(v, "mocap", 1.0, tau, 0.1, "observer"), cell(v, "ideal", 1.0, 0.0, 0.0, "kalman")]
    return out


def plot(rows: list[dict], path: Path) -> None:
    """One heat map per vehicle: the noise level down, the mass error across; each cell the box's largest
    waypoint error over its tolerance, or a cross where the run did not complete."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    vehicles = list(dict.fromkeys(r["vehicle"] for r in rows))
    levels = [label(p, s) for p, s in NOISE_LEVELS]
    fig, axes = plt.subplots(1, len(vehicles), figsize=(2.6 * len(vehicles) + 1.2, 4.2), squeeze=False)
    image = None
    for ax, v in zip(axes[0], vehicles, strict=True):
        tau = VEHICLES[v][1]
        grid = np.full((len(levels), len(MASS_ERRORS)), np.nan)
        for r in rows:
            if (r["vehicle"] == v and r["motor_time_constant_s"] == tau and r["sensors"] in levels
                    and r["mass_error"] in MASS_ERRORS
                    and r["estimator"] == ("observer" if r["sensors"] == "ideal" else "kalman")):
                i, j = levels.index(r["sensors"]), MASS_ERRORS.index(r["mass_error"])
                ratio = r["box_error_max_m"] / r["tolerance_m"] if r["box_error_max_m"] is not None else 9.0
                grid[i, j] = ratio if r["completed"] else 9.0
                ax.text(j, i, f"{ratio:.2f}" if r["completed"] else "x", ha="center", va="center", fontsize=7,
                        color="white" if not r["completed"] or ratio > 0.6 else "black")
        image = ax.imshow(np.minimum(grid, 1.2), cmap="viridis", vmin=0.0, vmax=1.2, aspect="auto")
        ax.set_title(f"{v} (motors {tau * 1e3:g} ms)", fontsize=9)
        ax.set_xticks(range(len(MASS_ERRORS)), [f"{e:.0%}" for e in MASS_ERRORS], fontsize=8)
        ax.set_yticks(range(len(levels)), levels if ax is axes[0][0] else [], fontsize=8)
        ax.set_xlabel("mass error of the model", fontsize=8)
    fig.colorbar(image, ax=axes[0].tolist(), label="box waypoint error / tolerance (x: not completed)",
                 shrink=0.9)
    fig.suptitle("cooplift bench realism: noise x model error at each vehicle's motor lag (Kalman estimator; "
                 "the ideal row: the paper's observer)",
                 fontsize=10)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


QUICK_VEHICLES = ("paper", "f450")  # --quick: a smoke test of the benchmark, not a sweep


def run(json_path: str | None, quick: bool = False, vehicles=None, workers: int | None = None) -> dict:
    todo = cells(vehicles or (QUICK_VEHICLES if quick else list(VEHICLES)), quick)
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        rows = list(pool.map(fly, todo))
    doc = emit("realism", rows, json_path, notes={
        "settings": "local runs (the distributed runtime flies the same numbers); sensors from sim.seed = the "
                    "scenario's; mass_error: each drone's model off by exactly that, sign drawn per drone",
        "targets": "mocap, the class's motor lag, 10 % mass error: completes, box errors within tolerance, force "
                   "error <= 10 % of the rope tension, kalman clearly better than observer; rtk: completes"})
    if json_path:
        picture = Path(json_path).with_suffix(".png")
        plot(rows, picture)
        print(f"wrote {picture}")
    return doc


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench realism` (the `cooplift.bench` entry point)."""
    run(args.json_path, quick=args.quick)
    return None
