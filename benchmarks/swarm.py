"""`cooplift bench swarm`: the distributed runtime in lockstep, one process per drone, N drones lifting a box.

Per team size: the real-time factor of the ticking (simulated s per wall s, start-up excluded and given apart), the
simhost's per-tick breakdown (p50: the whole tick, physics, the slowest agent's own step, and the rest: messaging,
the planner and wake-ups), and each agent process's peak resident memory."""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

from cooplift.benchmarks.common import emit
from cooplift.geometry import check_formations
from cooplift.ports import free_port
from cooplift.scenario import parse_scenario

TEAMS = (3, 8, 16, 32, 64)
SPACING_M = 0.5


def scenario_text(n: int, duration_s: float) -> str:
    """N paper drones on the ground in a ring around a box of n x 3.3 g, ropes long enough for the ring."""
    rope_m = max(1.0, SPACING_M / (2 * math.sin(math.pi / n)) / math.sin(math.radians(40.0)))
    ring_m = 0.7 * rope_m
    drones = "".join(f'[[drones]]\nid = "d{k}"\nstart = [{ring_m * math.cos(2 * math.pi * k / n):.6f}, '
                     f'{ring_m * math.sin(2 * math.pi * k / n):.6f}, 0.0]\n' for k in range(n))
    return (f'name = "swarm-{n}"\n[sim]\ncontrol_dt = 0.1\nduration = {duration_s}\n'
            f'[payload]\nmass = {0.01 * n / 3:.6f}\nrope_length = {rope_m:.4f}\n'
            f'{drones}[plan]\nwaypoints = [[0.0, 0.0, 1.0]]\nland = false\n')


def measure(n: int, duration_s: float, port: int) -> dict:
    from cooplift.app.launcher import Launch, fly

    text = scenario_text(n, duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"swarm-{n}.toml"
        path.write_text(text)
        scenario = parse_scenario(text, str(path))
        check_formations(scenario, str(path))
        launch = Launch(scenario, path, Path(tmp) / "report.json", Path(tmp) / "logs",
                        endpoint=f"tcp/127.0.0.1:{port}", run=f"bench-swarm-{n}")
        t0 = time.perf_counter()
        report, why = fly(launch)
        report = None if report is None else report.to_builtins()  # read as JSON reads it
        total = time.perf_counter() - t0
    if report is None or "timing" not in report:  # (no timing: the launcher's report, its simhost measured nothing)
        raise RuntimeError(f"swarm of {n}: {why or report['failure']}")
    timing = report["timing"]
    agents = [p["peak_rss_mb"] for k, p in report["processes"].items() if k.startswith("agent-")]
    return {"drones": n, "realtime_factor": report["realtime_factor"], "tick_ms_p50": timing["tick_ms"],
            "physics_ms_p50": timing["physics_ms"], "messaging_ms_p50": timing["messaging_ms"],
            "slowest_agent_ms_p50": timing["slowest_agent_ms"],
            "agent_rss_mb_max": max((a for a in agents if a is not None), default=None),
            "sim_rss_mb": report["processes"]["sim"]["peak_rss_mb"], "sim_seconds": report["sim_time_s"],
            "startup_s": total - report["wall_time_s"], "deadline_misses": report["deadline_misses"],
            "phase_reached": next((e["phase"] for e in reversed(report["events"]) if e["kind"] == "phase"),
                                  "gather")}


def _let_stop(procs, timeout_s: float) -> None:
    """Wait up to timeout_s for these processes to exit by themselves."""
    import subprocess

    end = time.monotonic() + timeout_s
    try:
        for p in procs:
            p.wait(max(0.1, end - time.monotonic()))
    except subprocess.TimeoutExpired:
        pass


def measure_floor(n: int, ticks: int, port: int, express: bool = False, work: bool = False,
                  shm: bool = False, agent: str = "callback") -> dict:
    """The floor (cooplift.benchmarks.floor): the same processes and messages with no physics and no control
    (express: with express publishers instead of the default, batched ones; work: and the physics and a controller
    step a tick, variant floor_work; shm: Zenoh's shared memory, every put from a buffer of it; agent: where an
    agent answers its state, cooplift.benchmarks.floor.AGENT_HOPS)."""
    import json
    import subprocess
    import sys

    run, endpoint = f"bench-floor-{n}-{port}", f"tcp/127.0.0.1:{port}"
    base = [sys.executable, "-m", "cooplift.benchmarks.floor"]
    common = ["--run", run, "--endpoint", endpoint, "--drones", str(n), *(["--express"] if express else []),
              *(["--work"] if work else []), *(["--shm"] if shm else []), "--agent", agent]
    sim = subprocess.Popen([*base, "sim", *common, "--ticks", str(ticks)], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, start_new_session=True)
    peers = [subprocess.Popen([*base, "planner", *common], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    peers += [subprocess.Popen([*base, "agent", *common, "--id", f"d{k}"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL, start_new_session=True) for k in range(n)]
    try:
        out, err = sim.communicate(timeout=300)
        _let_stop(peers, 10.0)  # (they stop when the simhost's token goes; killed, they leave --shm's in /dev/shm)
    finally:
        for p in [sim, *peers]:
            p.kill()
            p.wait()
    if sim.returncode != 0:
        raise RuntimeError(f"floor of {n}: {err.strip().splitlines()[-1] if err.strip() else sim.returncode}")
    got = json.loads(out.strip().splitlines()[-1])
    return {"variant": "floor_work" if work else "floor", "drones": n, "realtime_factor": got["realtime_factor"],
            "tick_ms_mean": 1e3 * got["wall_s"] / got["ticks"],
            **({"received_in_shm": got["received_in_shm"]} if shm else {})}


PER_HOST = 16  # --hosts K: agents per network namespace
QUICK_PER_HOST = 4  # --hosts K --quick: the smoke test of the plumbing (the suite's), not a measurement


def measure_hosts(k: int, duration_s: float, per_host: int = PER_HOST) -> dict:
    """per_host K drones, their agents per_host to a network namespace ("host"), each namespace joined to the
    simhost's by a veth pair of its own (cooplift.benchmarks.netns), the simhost and the planner in theirs: every
    message between two hosts crosses the simhost's router, as on K machines (on this one's cores)."""
    import json

    from cooplift.benchmarks.netns import Hosts

    n, port = per_host * k, 7447  # (each namespace its own network: the port cannot collide)
    names = [f"h{j}" for j in range(1, k + 1)]
    with tempfile.TemporaryDirectory() as tmp:
        path, report = Path(tmp) / f"swarm-{n}.toml", Path(tmp) / "report.json"
        path.write_text(scenario_text(n, duration_s))
        check_formations(parse_scenario(path.read_text(), str(path)), str(path))
        hosts = Hosts(names)
        try:
            run, sim_for = f"bench-hosts-{k}", {h: f"tcp/{hosts.addr[h][0]}:{port}" for h in names}
            zenoh = ["--run", run]
            sim = hosts.start("sim", "-m", "cooplift", "sim", str(path), *zenoh, "--listen", f"tcp/127.0.0.1:{port}",
                              *[a for h in names for a in ("--listen", sim_for[h])], "--report", str(report),
                              "--quiet", log=Path(tmp) / "sim.log")
            hosts.start("sim", "-m", "cooplift", "planner", *zenoh, "--connect", f"tcp/127.0.0.1:{port}",
                        log=Path(tmp) / "planner.log")
            for j, h in enumerate(names):
                for d in range(per_host):
                    hosts.start(h, "-m", "cooplift", "agent", "--id", f"d{per_host * j + d}", *zenoh, "--connect",
                                sim_for[h], log=Path(tmp) / f"agent-{j}-{d}.log")
            code = sim.wait(timeout=600)
            if not report.exists():
                raise RuntimeError(f"--hosts {k}: the simhost exited {code} without a report: "
                                   f"{(Path(tmp) / 'sim.log').read_text()[-300:]}")
            doc = json.loads(report.read_text())
        finally:
            hosts.close()
    if "timing" not in doc or doc.get("realtime_factor") is None:
        raise RuntimeError(f"--hosts {k}: {doc.get('failure')}")
    return {"variant": "hosts", "drones": n, "hosts": k, "agents_per_host": per_host,
            "realtime_factor": doc["realtime_factor"], "tick_ms_p50": doc["timing"]["tick_ms"],
            "deadline_misses": doc["deadline_misses"], "status": doc["status"]}


def run(json_path: str | None = None, quick: bool = False, hosts: int | None = None) -> dict:
    teams = (3, 8) if quick else TEAMS
    rows = []
    if hosts is not None:  # the same team on loopback, then across the namespaces
        per_host = QUICK_PER_HOST if quick else PER_HOST
        ours = {"variant": "cooplift", **measure(per_host * hosts, 2.0 if quick else 30.0, free_port())}
        across = measure_hosts(hosts, 2.0 if quick else 30.0, per_host)
        across["vs_loopback"] = across["realtime_factor"] / ours["realtime_factor"]
        rows += [ours, across]
        teams = ()
    for n in teams:  # the runtime, then its floor right after it: their ratio holds across machines
        ours = {"variant": "cooplift", **measure(n, 2.0 if quick else 30.0, free_port())}
        floor = measure_floor(n, 20 if quick else 300, free_port())
        work = measure_floor(n, 20 if quick else 300, free_port(), work=True)
        ours["vs_floor"] = ours["realtime_factor"] / floor["realtime_factor"]
        ours["vs_floor_work"] = ours["realtime_factor"] / work["realtime_factor"]
        rows += [ours, floor, work]
    return emit("swarm", rows, json_path, notes={
        "setup": "lockstep, control_dt 0.1 s, physics_dt 1 ms, each agent its own process, simhost a Zenoh router "
                 "on loopback, every other role a client; realtime_factor over the ticking only",
        "targets": "3 drones >= 20x, 16 >= 4x, 32 >= 2x real time; agent RSS <= 100 MB; vs_floor >= 0.8 (issue 23)",
        "floor": "variant floor: the same processes, keys and message bytes in the same pattern per tick, no physics, "
                 "no control, no decoding (cooplift.benchmarks.floor); floor_work: and the physics of the N drones "
                 "in the simhost and a real controller step in each agent, every tick",
        "peers": "crazyswarm2 simulator 0.05x at 16 drones; gym-pybullet-drones 2.1x at 10 (REFERENCE.md)"})


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench swarm` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    hosts = getattr(args, "hosts", None)
    if hosts is not None:
        from cooplift.benchmarks.netns import cannot_make_namespaces

        if not 1 <= hosts <= 16:
            return f"--hosts: {hosts} is not 1 to 16 namespaces"
        why = cannot_make_namespaces()
        if why is not None:
            return f"--hosts: {why}"
    run(args.json_path, quick=args.quick, hosts=hosts)
    return None
