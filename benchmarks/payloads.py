"""`cooplift bench payloads`: does a team blind to its payload carry rigid bodies as RotorTM's informed controllers
do? Each scenario of scenarios/payloads/ flown locally (the distributed runtime flies the same numbers), measured
against issue 22's targets: completed, box waypoint errors within tolerance, the body's cruise tilt (at most 5 deg,
10 for a bar), and every team's load shares against the statics' prediction (within 0.02)."""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor

from cooplift.benchmarks.common import emit
from cooplift.scenario import SCENARIOS, load_scenario

PAYLOADS = ("box-four", "plate-three", "bar-two", "box-six", "box-join", "ropes-three-lengths")
TILT_LIMIT_DEG = {"bar-two": 10.0}  # (the rest: 5)
QUICK = ("bar-two",)


def fly(name: str) -> dict:
    """One payload scenario, measured: its row."""
    from cooplift.app.local import run_local

    s = load_scenario(SCENARIOS / "payloads" / f"{name}.toml")
    r = run_local(s)
    errors = r.box.waypoint_errors_m
    share_gap = max((abs(seg.shares[i] - seg.predicted[i]) for seg in r.load_share_segments or ()
                     if seg.predicted for i in seg.team), default=None)
    limit = TILT_LIMIT_DEG.get(name, 5.0)
    row = {"payload": name, "drones": s.largest_team, "mass_kg": s.payload.mass,
           "size_m": list(s.payload.size), "completed": r.ok and r.waypoints_reached == r.waypoints_total,
           "box_error_max_m": max(errors) if errors else None, "tolerance_m": s.plan.tolerance,
           "tilt_rms_deg": r.box.tilt_rms_deg, "tilt_max_deg": r.box.tilt_max_deg, "tilt_limit_deg": limit,
           "heading_error_max_deg": r.box.heading_error_max_deg, "share_error_max": share_gap,
           "tracking_rmse_m": max((d.tracking_rmse_m for d in r.drones.values() if d.tracking_rmse_m), default=None),
           "sim_time_s": r.sim_time_s, "wall_s": r.wall_time_s, "failure": r.failure}
    row["targets_met"] = bool(row["completed"] and row["box_error_max_m"] is not None
                              and row["box_error_max_m"] <= s.plan.tolerance
                              and (row["tilt_max_deg"] or 0.0) <= limit
                              and share_gap is not None and share_gap <= 0.02)
    return row


def run(json_path: str | None, quick: bool = False, workers: int | None = None) -> dict:
    with ProcessPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        rows = list(pool.map(fly, QUICK if quick else PAYLOADS))
    return emit("payloads", rows, json_path, notes={
        "targets": "every payload scenario completes, box waypoint errors within tolerance, cruise tilt <= 5 deg "
                   "(10 for the bar), shares within 0.02 of the statics' prediction",
        "flown": "local runs of scenarios/payloads/ (distributed == local is a test)"})


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench payloads` (the `cooplift.bench` entry point)."""
    run(args.json_path, quick=args.quick)
    return None
