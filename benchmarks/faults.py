"""`cooplift bench faults`: the distributed mission with a fault injected, a seed per trial.

The faults (CONTRACT.md's names):
- agent_kill, agent_freeze: at a seeded moment of the cruise a seeded agent is SIGKILLed (its Zenoh link closes) or
  SIGSTOPped (frozen: only the lease can tell, LEASE_MS in cooplift/zconfig.py); paper.toml on the realtime clock at
  4x, so that detection is a wall-clock time. Detection = the simhost's leave event minus the fault.
- sim_kill, planner_kill: the simhost or the planner SIGKILLed the same way. The mission cannot complete; what is
  measured is that the run ends with a clear failure and a report, and leaves no process behind. Detection = the
  run's end (sim_kill: the launcher returning; planner_kill: the simhost's report) minus the fault.
- slow_agent: a seeded agent's every step slowed past the tick's deadline (`cooplift agent --slow-ms`), on even
  seeds in lockstep (deadline 20 ms, steps +30 ms), on odd ones on the realtime clock at 4x (a 25 ms tick, steps
  +32.5 ms). Its commands come late: counted as misses, the drone flies the plan of its last one meanwhile.
- lossy_link: one agent's TCP link through benchmarks/proxy.py (50 +- 20 ms each way, 5 % of chunks stall 200 ms as
  a lost segment does) on the realtime clock at 1x, against the same run clean: completion and that drone's tracking.
- fuzz: 10,000 fuzzed messages on every key the processes read, and 200 bad queries, during the cruise of a
  lockstep run (benchmarks/fuzzing.py).
Every row: trials, missions completed, detection p50 / max [s], the box's lowest point in the cruise [m], drones
lost, crashes (a process that died of the fault's input, or a run without a report), orphans (processes of the run
alive after it).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from cooplift.app.launcher import processes_of
from cooplift.benchmarks.common import emit
from cooplift.ports import free_port
from cooplift.wire import Phase

SIGNALS = {"agent_kill": signal.SIGKILL, "agent_freeze": signal.SIGSTOP, "sim_kill": signal.SIGKILL,
           "planner_kill": signal.SIGKILL}
TARGETS = {"agent_kill": "detected <= 0.5 s, >= 19 of 20 complete with the box never below 0.5 m",
           "agent_freeze": "detected <= 1.25 s",
           "sim_kill": "a clear failure and a report every time, no orphans",
           "planner_kill": "a clear failure and a report every time, no orphans",
           "slow_agent": "misses counted, the team keeps the box up, the mission completes",
           "lossy_link": "mission ok, tracking <= 1.5x the clean run's",
           "fuzz": "0 crashes in 10,000"}
SPEED = 4.0  # simulated s per wall s of the realtime trials


def _outcome(kind: str, seed: int, victim: str, report: dict | None, why: str | None, run: str) -> dict:
    out = {"fault": kind, "seed": seed, "victim": victim, "report": report is not None,
           "orphans": len(processes_of(run))}
    if report is None:
        return {**out, "completed": False, "failure": why, "crashes": 1}
    return {**out, "completed": bool(report["ok"]), "failure": report["failure"],
            "min_box_height_m": (report.get("box") or {}).get("min_height_cruise_m"),
            "drones_lost": sum(1 for d in report["drones"].values() if d.get("left_at_s") is not None),
            "deadline_misses": report.get("deadline_misses")}


def trial(kind: str, seed: int, scenario_path: Path, speed: float = SPEED, window_s: tuple = (2.0, 30.0),
          keep: Path | None = None) -> dict:
    """One seeded trial of a signal fault (agent_kill, agent_freeze, sim_kill, planner_kill): its measured outcome
    (keep: write the run's report there too)."""
    from cooplift.app.launcher import Launch, fly
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    rng = random.Random(seed)
    agent = rng.choice([d.id for d in scenario.drones])
    victim = {"sim_kill": "sim", "planner_kill": "planner"}.get(kind, f"agent-{agent}")
    into_cruise_s = rng.uniform(*window_s)
    hit: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        run = f"faults-{kind.replace('_', '-')}-{seed}-{port}"
        launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs", clock="realtime",
                        speed=speed, endpoint=f"tcp/127.0.0.1:{port}", run=run,
                        trace_path=keep.with_suffix(".npz") if keep is not None else None)

        def on_progress(p) -> None:
            if "t_s" in hit or p.phase != Phase.CRUISE:
                return
            hit.setdefault("cruise_from_s", p.t_s)
            if p.t_s < hit["cruise_from_s"] + into_cruise_s:
                return
            child = next(c for c in launch.children if c.name == victim)
            os.kill(child.proc.pid, SIGNALS[kind])
            hit.update(t_s=p.t_s, wall=time.perf_counter())

        report, why = fly(launch, on_progress)
        report = None if report is None else report.to_builtins()  # read as JSON reads it
        ended = time.perf_counter()
    if keep is not None and report is not None:
        keep.write_text(json.dumps(report, indent=1))
    out = _outcome(kind, seed, victim, report, why, run)
    out["at_s"] = hit.get("t_s")
    if report is None or "t_s" not in hit:
        return {**out, "detected_s": None}
    if kind in ("agent_kill", "agent_freeze"):
        left = report["drones"].get(agent, {}).get("left_at_s")
        out["detected_s"] = None if left is None else (left - hit["t_s"]) / speed
    elif kind == "planner_kill":
        out["detected_s"] = (report["sim_time_s"] - hit["t_s"]) / speed
    else:
        out["detected_s"] = ended - hit["wall"]
    return out


def slow(seed: int, scenario_path: Path, deadline_ms: float = 20.0, over: float = 1.5, speed: float = SPEED) -> dict:
    """A seeded agent whose every step is slower than the tick's deadline: lockstep on even seeds (deadline_ms, the
    step `over` times it), realtime at `speed` on odd ones (the step 1.3 times the tick)."""
    from cooplift.app.launcher import Launch, fly
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    agent = random.Random(seed).choice([d.id for d in scenario.drones])
    lockstep = seed % 2 == 0
    tick_ms = scenario.sim.control_dt * 1e3 / speed
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        run = f"faults-slow-{seed}-{port}"
        launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs",
                        clock="lockstep" if lockstep else "realtime", speed=None if lockstep else speed,
                        deadline_ms=deadline_ms, endpoint=f"tcp/127.0.0.1:{port}", run=run,
                        agent_args={agent: ("--slow-ms", repr(over * deadline_ms if lockstep else 1.3 * tick_ms))})
        report, why = fly(launch)
        report = None if report is None else report.to_builtins()  # read as JSON reads it
    out = _outcome("slow_agent", seed, f"agent-{agent}", report, why, run)
    out["clock"] = "lockstep" if lockstep else "realtime"
    return out


def lossy(seed: int, scenario_path: Path, link: dict | None = None) -> dict:
    """One agent's link through a BadLink (5 % of chunks stall a retransmission, 50 +- 20 ms each way) against the
    same mission clean, both on the realtime clock at 1x: completion and that drone's tracking, bad over clean."""
    from cooplift.app.launcher import Launch, fly
    from cooplift.benchmarks.proxy import BadLink
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    agent = random.Random(seed).choice([d.id for d in scenario.drones])
    out: dict = {}
    for name in ("clean", "bad"):
        port = free_port()
        run = f"faults-lossy-{name}-{seed}-{port}"
        with tempfile.TemporaryDirectory() as tmp, BadLink(port, seed=seed, **(link or {})) as bad:
            launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs", clock="realtime",
                            endpoint=f"tcp/127.0.0.1:{port}", run=run,
                            agent_endpoints={agent: f"tcp/127.0.0.1:{bad.port}"} if name == "bad" else {})
            report, why = fly(launch)
            report = None if report is None else report.to_builtins()  # read as JSON reads it
        if report is None:
            return _outcome("lossy_link", seed, f"agent-{agent}", None, why, run)
        out[f"tracking_{name}_m"] = report["drones"][agent]["tracking_rmse_m"]
        out[f"deadline_misses_{name}"] = report["deadline_misses"]
        out[f"ok_{name}"] = bool(report["ok"])
        if name == "bad":
            out = {**out, **_outcome("lossy_link", seed, f"agent-{agent}", report, why, run), "stalls": bad.stalls}
    out["tracking_ratio"] = out["tracking_bad_m"] / out["tracking_clean_m"]
    return out


def fuzz(seed: int, scenario_path: Path) -> dict:
    """10,000 fuzzed messages and 200 bad queries during the cruise of a lockstep run."""
    from cooplift.app.launcher import Launch, fly
    from cooplift.benchmarks.fuzzing import fuzz_mission
    from cooplift.scenario import load_scenario
    from cooplift.wire import Keys
    from cooplift.zconfig import ZenohOptions, open_session

    scenario = load_scenario(scenario_path)
    sent: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        run = f"faults-fuzz-{seed}-{port}"
        endpoint = f"tcp/127.0.0.1:{port}"
        launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs",
                        endpoint=endpoint, run=run)

        def on_progress(p) -> None:
            if sent or p.phase != Phase.CRUISE:
                return
            with open_session(ZenohOptions(run=run, connect=(endpoint,))) as z:
                sent["n"] = fuzz_mission(z, Keys(run), [d.id for d in scenario.drones], random.Random(seed))

        report, why = fly(launch, on_progress)
        report = None if report is None else report.to_builtins()  # read as JSON reads it
    out = _outcome("fuzz", seed, "every key", report, why, run)
    out["messages"] = sent.get("n", 0)
    if report is not None:
        out["rejected_messages"] = report["rejected_messages"]
        out["crashes"] = sum(1 for e in report["events"] if e["kind"] == "leave")  # an agent that died of it
    return out


def summarise(kind: str, trials: list[dict]) -> dict:
    det = [t["detected_s"] for t in trials if t.get("detected_s") is not None]
    low = [t["min_box_height_m"] for t in trials if t.get("min_box_height_m") is not None]
    row = {"fault": kind, "trials": len(trials), "completed": sum(t["completed"] for t in trials),
           "detect_s_p50": float(np.median(det)) if det else None, "detect_s_max": max(det, default=None),
           "min_box_height_m": min(low, default=None),
           "drones_lost_max": max((t.get("drones_lost", 0) for t in trials), default=0),
           "crashes": sum(t.get("crashes", 0) for t in trials), "reports": sum(t["report"] for t in trials),
           "orphans": sum(t["orphans"] for t in trials), "target": TARGETS[kind]}
    if kind == "lossy_link":
        row["tracking_ratio_max"] = max((t.get("tracking_ratio", float("inf")) for t in trials), default=None)
    if kind in ("slow_agent", "lossy_link"):
        row["deadline_misses_max"] = max((t.get("deadline_misses") or 0 for t in trials), default=0)
    return row


def run(json_path: str | None = None, quick: bool = False, trials: int | None = None,
        faults: list[str] | None = None) -> dict:
    """Every fault (20 trials each; lossy_link a fifth, fuzz a tenth of that), or only `faults` (`trials` each)."""
    from cooplift.scenario import DEFAULT_SCENARIO

    n = trials or (1 if quick else 20)
    three = DEFAULT_SCENARIO.parent / "paper-three.toml"
    plan = [(kind, lambda seed, kind=kind: trial(kind, seed, DEFAULT_SCENARIO), n) for kind in SIGNALS]
    plan += [("slow_agent", lambda seed: slow(seed, DEFAULT_SCENARIO), n),
             ("lossy_link", lambda seed: lossy(seed, three), 1 if quick else max(1, n // 5)),
             ("fuzz", lambda seed: fuzz(seed, three), 1 if quick else max(1, n // 10))]
    if faults:
        plan = [(kind, one, trials or count) for kind, one, count in plan if kind in faults]
    rows, details = [], []
    for kind, one, count in plan:
        results = [one(seed) for seed in range(count)]
        details += results
        rows.append(summarise(kind, results))
    return emit("faults", rows, json_path, notes={"setup": __doc__.split("\n\n", 1)[1].strip(), "lease_ms": _lease_ms(),
                                                  "trials": details})


def _lease_ms() -> int:
    from cooplift.zconfig import LEASE_MS

    return LEASE_MS


def main(args: argparse.Namespace) -> str | None:
    """`cooplift bench faults` (the `cooplift.bench` entry point): returns why the input is wrong, or None once run."""
    if args.trials is not None and not 1 <= args.trials <= 1000:
        return f"--trials: {args.trials} must be 1-1000"
    unknown = sorted(set(args.fault or ()) - TARGETS.keys())
    if unknown:
        return f"--fault: unknown {', '.join(unknown)} (one of {', '.join(TARGETS)})"
    run(args.json_path, quick=args.quick, trials=args.trials, faults=args.fault)
    return None
