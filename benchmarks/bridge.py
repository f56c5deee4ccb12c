"""`cooplift bench bridge`: what the MAVLink path costs.

- setpoint_latency: an agent's command into the bridge -> SET_ATTITUDE_TARGET over UDP on loopback -> the emulated
  vehicle's parser, checks and attitude controller -> rotor forces; p50/p99 over many commands, one at a time.
- throughput: commands one bridge converts and sends per second, counted where the vehicle receives them.
- mission: a scenario flown distributed, direct and --via-mavlink (lockstep), and the real-time factor of each.
"""

from __future__ import annotations

import argparse
import queue
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from cooplift.benchmarks.common import cut_route, emit
from cooplift.bridge.link import AUTOPILOT_COMPONENT, ONBOARD_COMPONENT, Reader, open_link
from cooplift.bridge.process import Bridge
from cooplift.bridge.vehicle import Autopilot
from cooplift.bridge.vehicle_process import VehicleNode
from cooplift.ports import free_port
from cooplift.scenario import Vehicle
from cooplift.state import drone_at_rest
from cooplift.wire import Command

G = 9.81
DT = 0.1


def _pair():
    """A bridge and an emulated vehicle (armed, in offboard) on a fresh UDP port of loopback."""
    port = free_port("udp")
    vehicle = Vehicle()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    vconn = open_link(f"udpin:127.0.0.1:{port}", 1, AUTOPILOT_COMPONENT)
    reader = Reader(vconn, 1, inbox.put).start()
    ap = Autopilot(vehicle, G, DT)
    ap.armed, ap.mode = True, "offboard"
    node = VehicleNode(ap, vconn, 1, "d1", G)
    bconn = open_link(f"udpout:127.0.0.1:{port}", 1, ONBOARD_COMPONENT)
    bridge = Bridge(bconn, "d1", target=1, log=lambda m: None)
    bridge.fly(vehicle, G, DT, publish=None)
    bridge.seen_vehicle = True  # paired directly: no heartbeat exchange to wait for
    return bridge, node, inbox, reader, (vconn, bconn)


def _command(tick: int) -> Command:
    f = Vehicle().mass * G / 4
    return Command(tick=tick, id="d1", rotor_forces_n=(f, f * 1.01, f, f * 0.99), next_att_rad=(0.01, -0.02, 0.3),
                   next_rate_rad_s=(0.0, 0.1, 0.0))


def latency(samples: int) -> dict:
    bridge, node, inbox, reader, conns = _pair()
    state = drone_at_rest((0.0, 0.0, 1.0))
    out = []
    try:
        for k in range(samples + 50):
            t0 = time.perf_counter()
            bridge.on_command(_command(k), time.monotonic())
            _, frame = inbox.get(timeout=2.0)
            node.handle(frame, time.monotonic())
            forces = node.ap.actuate(state, k * DT, node.latest)
            t1 = time.perf_counter()
            assert np.all(np.isfinite(forces))
            if k >= 50:  # warm-up excluded
                out.append((t1 - t0) * 1e3)
    finally:
        reader.stop()
        for c in conns:
            c.close()
    return {"metric": "setpoint_latency", "p50_ms": float(np.percentile(out, 50)),
            "p99_ms": float(np.percentile(out, 99)), "samples": len(out)}


def throughput(seconds: float) -> dict:
    bridge, node, inbox, reader, conns = _pair()
    received = [0]
    stop = threading.Event()

    def count() -> None:
        while not stop.is_set():
            try:
                _, frame = inbox.get(timeout=0.1)
            except queue.Empty:
                continue
            node.handle(frame, time.monotonic())
            received[0] += 1

    counter = threading.Thread(target=count, daemon=True)
    counter.start()
    t0 = time.perf_counter()
    k = 0
    while time.perf_counter() - t0 < seconds:
        bridge.on_command(_command(k), time.monotonic())
        k += 1
    elapsed = time.perf_counter() - t0
    end = time.monotonic() + 2.0
    while received[0] < k and time.monotonic() < end:
        time.sleep(0.01)  # let the last datagrams land before counting
    stop.set()
    counter.join(1.0)
    reader.stop()
    for c in conns:
        c.close()
    return {"metric": "throughput", "messages_per_s": received[0] / elapsed, "sent": k, "received": received[0]}


def mission(scenario_path: Path) -> dict:
    from cooplift.app.launcher import Launch, fly
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    row = {"metric": "mission", "scenario": scenario.name}
    for name, via in (("direct", False), ("mavlink", True)):
        port = free_port()
        with tempfile.TemporaryDirectory() as tmp:
            launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs",
                            endpoint=f"tcp/127.0.0.1:{port}", run=f"bench-bridge-{name}-{port}", via_mavlink=via)
            report, why = fly(launch)
            report = None if report is None else report.to_builtins()  # read as JSON reads it
        if report is None or not report["ok"]:
            raise RuntimeError(f"bench bridge: the {name} run failed: {why or report['failure']}")
        row[f"realtime_factor_{name}"] = report["realtime_factor"]
        row[f"wall_s_{name}"] = report["wall_time_s"]
        row[f"box_error_max_m_{name}"] = max(e["error_m"] for e in report["events"] if e["kind"] == "waypoint")
    return row


def _one_drone(path: Path) -> Path:
    """The scenario file at path with its first drone alone (its other [[drones]] tables cut from the text)."""
    text = path.read_text()
    first = text.index("[[drones]]")
    rest = text.index("[[drones]]", first + 1)
    path.write_text(text[:rest] + text[text.index("[plan]", rest):])
    return path


def run(json_path: str | None = None, quick: bool = False) -> dict:
    from cooplift.scenario import DEFAULT_SCENARIO

    scenarios = DEFAULT_SCENARIO.parent
    with tempfile.TemporaryDirectory() as tmp:  # --quick: one drone, no box, to 1 m and down (a smoke test)
        route = _one_drone(cut_route(scenarios / "drones-only.toml", [(0.0, 0.0, 1.0)], Path(tmp))) if quick else \
            scenarios / "paper-three.toml"
        rows = [latency(200 if quick else 5000), throughput(0.5 if quick else 5.0), mission(route)]
    return emit("bridge", rows, json_path, notes={
        "setup": "loopback UDP, MAVLink 2 unsigned, pymavlink 2.4.50; latency and throughput in one process (the "
                 "bridge's send and the vehicle's receive, parse, checks and attitude controller); mission: "
                 "lockstep, one process per role, a bridge and an emulated vehicle per drone",
        "targets": "setpoint stream >= 20 Hz per drone (PX4 needs > 2 Hz)"})


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench bridge` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    run(args.json_path, quick=args.quick)
    return None
