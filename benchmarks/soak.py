"""`cooplift bench soak`: a long realtime flight with one agent's link flapping (paused for FLAP_S every minute, less
than the lease, so the agent stays in the team): the resident memory of every process at the start and the end (its
growth), and the report complete (every waypoint reached, every drone in it, no drone lost).

The mission is paper-three's team with no box flying a circuit of waypoints, repeated to fill the time (how many
circuits: measured first by flying one and two circuits in one process)."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cooplift.benchmarks.common import emit
from cooplift.benchmarks.proxy import BadLink
from cooplift.ports import free_port

FLAP_S = 0.5
CIRCUIT = [(0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (1.0, 1.0, 1.2), (0.0, 1.0, 1.0)]


def scenario_text(circuits: int, duration_s: float) -> str:
    waypoints = ", ".join(f"[{x}, {y}, {z}]" for _ in range(circuits) for x, y, z in CIRCUIT)
    return (f'name = "soak"\n[sim]\ncontrol_dt = 0.1\nduration = {duration_s}\n'
            '[[drones]]\nid = "d1"\nstart = [0.0, 0.606, 0.0]\n[[drones]]\nid = "d2"\nstart = [-0.525, -0.303, 0.0]\n'
            '[[drones]]\nid = "d3"\nstart = [0.525, -0.303, 0.0]\n'
            f'[plan]\nwaypoints = [{waypoints}]\nland = false\n')


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def run(json_path: str | None = None, quick: bool = False, minutes: float | None = None) -> dict:
    from cooplift.app.launcher import Launch, fly
    from cooplift.app.local import run_local
    from cooplift.scenario import parse_scenario

    minutes = minutes or (1.0 if quick else 30.0)
    one, two = (run_local(parse_scenario(scenario_text(k, 600.0), "soak.toml")).sim_time_s for k in (1, 2))
    circuits = max(1, 1 + round((minutes * 60.0 - one) / (two - one)))  # the first includes the climb
    text = scenario_text(circuits, (one + (circuits - 1) * (two - one)) * 1.5 + 60.0)
    port = free_port()
    rss: dict[str, list] = {}
    with tempfile.TemporaryDirectory() as tmp, BadLink(port, delay_s=0.0, jitter_s=0.0, loss=0.0,
                                                       flap_every_s=60.0, flap_s=FLAP_S) as link:
        path = Path(tmp) / "soak.toml"
        path.write_text(text)
        launch = Launch(parse_scenario(text, str(path)), path, Path(tmp) / "report.json", Path(tmp) / "logs",
                        clock="realtime", endpoint=f"tcp/127.0.0.1:{port}", run=f"soak-{port}",
                        agent_endpoints={"d2": f"tcp/127.0.0.1:{link.port}"})
        marks = {"next": time.monotonic() + 30.0}  # the first sample after start-up

        def sample(_progress) -> None:
            if time.monotonic() < marks["next"]:
                return
            marks["next"] = time.monotonic() + 60.0
            for c in launch.children:
                value = _rss_mb(c.proc.pid)
                if value is not None:
                    rss.setdefault(c.name, []).append(value)

        t0 = time.monotonic()
        report, why = fly(launch, sample)
        report = None if report is None else report.to_builtins()  # read as JSON reads it
        wall = time.monotonic() - t0
    if report is None:
        raise RuntimeError(f"bench soak: the run failed: {why}")
    growth = {name: (v[-1] - v[0]) / v[0] for name, v in rss.items() if len(v) >= 2}
    row = {"minutes": wall / 60.0, "circuits": circuits, "ok": report["ok"], "failure": report["failure"],
           "waypoints": f"{report['waypoints_reached']}/{report['waypoints_total']}",
           "drones_in_report": len(report["drones"]),
           "drones_lost": sum(1 for d in report["drones"].values() if d.get("left_at_s") is not None),
           "deadline_misses": report["deadline_misses"], "rejected_messages": report["rejected_messages"],
           "rss_growth_max": max(growth.values(), default=None),
           "rss_growth_worst": max(growth, key=growth.get) if growth else None}
    return emit("soak", [row], json_path, notes={
        "setup": f"realtime 1x, paper drones without a box, d2's link through benchmarks/proxy.py paused {FLAP_S} s "
                 "every 60 s; RSS (VmRSS) of every process sampled every 60 s from 30 s after the start",
        "target": "RSS growth of every process < 10 %, nothing lost from the report",
        "rss_mb": rss})


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench soak` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    run(args.json_path, quick=args.quick, minutes=args.minutes)
    return None
