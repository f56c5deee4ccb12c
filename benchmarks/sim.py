"""`cooplift bench sim`: physics throughput, N drones hovering in a ring with a box hanging from them."""

from __future__ import annotations

import argparse
import time

import numpy as np

from cooplift.benchmarks.common import emit
from cooplift.scenario import Payload, Vehicle
from cooplift.world import World


def hanging_world(n: int, physics_dt: float, control_dt: float = 0.1, shape: str = "point") -> tuple[World, np.ndarray]:
    """N drones on a ring 1.5 m up holding a box at its static rope stretch; returns the world and hover forces.
    shape "box": a rigid 0.3 x 0.3 x 0.1 m box, each rope at its own hook on the top face (its torques, its corners'
    contact checks: the rigid body's whole cost)."""
    vehicle = Vehicle()
    rigid = dict(shape="box", size=(0.3, 0.3, 0.1)) if shape == "box" else {}
    payload = Payload(mass=0.01 * n / 3, start=(0.0, 0.0, 0.0), **rigid)
    world = World(control_dt, physics_dt, 9.81, payload, hooks=n)
    radius = 0.35 + 0.05 * n
    for i in range(n):
        a = 2 * np.pi * i / n
        world.add_drone(f"d{i}", vehicle, (radius * np.cos(a), radius * np.sin(a), 1.5), hooked=True)
    world.box[2] = 1.5 - np.sqrt(max(payload.rope_length**2 - radius**2, 0.0)) - 0.1
    forces = world.hover_forces_n()
    forces *= 1.0 + payload.mass / (vehicle.mass * n)  # carry a share of the box
    return world, forces


def measure(n: int, physics_dt: float, sim_seconds: float, shape: str = "point") -> dict:
    world, forces = hanging_world(n, physics_dt, shape=shape)
    world.step(forces)  # compile (or load the cache) outside the timing
    ticks = max(1, round(sim_seconds / world.control_dt))
    t0 = time.perf_counter()
    for _ in range(ticks):
        world.step(forces)
    wall = time.perf_counter() - t0
    simulated = ticks * world.control_dt
    substeps = ticks * world.substeps
    return {"drones": n, "payload": shape, "physics_dt": physics_dt, "realtime_factor": simulated / wall,
            "us_per_substep": wall / substeps * 1e6, "sim_seconds": simulated, "wall_seconds": wall}


def run(json_path: str | None = None, sim_seconds: float = 20.0) -> dict:
    rows = []
    for n in (3, 16, 64):  # the point box and the rigid one one after the other, at each size: their ratio holds
        point, box = measure(n, 0.001, sim_seconds), measure(n, 0.001, sim_seconds, "box")
        box["vs_point"] = box["realtime_factor"] / point["realtime_factor"]
        rows += [point, box]
    return emit("sim", rows, json_path, notes={"integrator": "RK4, ground projection (drones, a point box) and "
                                               "spring-damper corners (a rigid box), numba-compiled substep loop",
                                               "targets": "realtime_factor >= 200 (3 drones), >= 50 (64 drones); "
                                                          "a rigid box's vs_point >= 0.5"})


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench sim` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    run(args.json_path, sim_seconds=2.0 if args.quick else 20.0)
    return None
