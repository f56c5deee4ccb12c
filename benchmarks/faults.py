"""`cooplift bench faults`: the distributed mission with a fault injected, a seed per trial.

Each trial flies the scenario on the realtime clock (so a detection time is a wall-clock time) and, at a seeded random
moment of the cruise, hits a seeded random agent: SIGKILL (the process is gone: its Zenoh link closes) or SIGSTOP (it
is frozen: only the lease can tell, LEASE_MS in cooplift/zconfig.py). Measured from the run's report: whether the
mission completed, how long the simhost took to see the agent gone (wall s), the box's lowest point in the cruise and
how many drones the team lost.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import emit
from cooplift.wire import Phase

FAULTS = {"sigkill": signal.SIGKILL, "sigstop": signal.SIGSTOP}
TARGETS = {"sigkill": "detected <= 0.5 s, >= 19 of 20 complete with the box never below 0.5 m",
           "sigstop": "detected <= 1.25 s", "lossy": "mission ok, tracking <= 1.5x the clean run's"}


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def trial(kind: str, seed: int, scenario_path: Path, speed: float = 4.0, window_s: tuple = (2.0, 30.0),
          keep: Path | None = None) -> dict:
    """One seeded trial of a fault: its measured outcome (keep: write the run's report there too)."""
    from app.launcher import Launch, fly
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    rng = random.Random(seed)
    victim = rng.choice([d.id for d in scenario.drones])
    into_cruise_s = rng.uniform(*window_s)
    hit: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        port = _port()
        launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs", clock="realtime",
                        speed=speed, endpoint=f"tcp/127.0.0.1:{port}", run=f"faults-{kind}-{seed}-{port}",
                        trace_path=keep.with_suffix(".npz") if keep is not None else None)

        def on_progress(p) -> None:
            if "t_s" in hit or p.phase != Phase.CRUISE:
                return
            hit.setdefault("cruise_from_s", p.t_s)
            if p.t_s < hit["cruise_from_s"] + into_cruise_s:
                return
            child = next(c for c in launch.children if c.name == f"agent-{victim}")
            os.kill(child.proc.pid, FAULTS[kind])
            hit.update(t_s=p.t_s, wall=time.perf_counter())

        report, why = fly(launch, on_progress)
    if keep is not None and report is not None:
        keep.write_text(json.dumps(report, indent=1))
    if report is None:
        return {"fault": kind, "seed": seed, "victim": victim, "completed": False, "failure": why}
    left = report["drones"].get(victim, {}).get("left_at_s")
    return {"fault": kind, "seed": seed, "victim": victim, "at_s": hit.get("t_s"), "completed": bool(report["ok"]),
            "failure": report["failure"],
            "detected_s": None if left is None or "t_s" not in hit else (left - hit["t_s"]) / speed,
            "min_box_height_m": report["box"].get("min_height_cruise_m") if "box" in report else None,
            "drones_lost": sum(1 for d in report["drones"].values() if d.get("left_at_s") is not None)}


def lossy(seed: int, scenario_path: Path, link: dict | None = None) -> dict:
    """One agent's link through a BadLink (5 % of chunks stall a retransmission, 50 +- 20 ms each way) against the
    same mission clean, both on the realtime clock at 1x: completion and that drone's tracking, bad over clean."""
    from app.launcher import Launch, fly
    from benchmarks.proxy import BadLink
    from cooplift.scenario import load_scenario

    scenario = load_scenario(scenario_path)
    victim = random.Random(seed).choice([d.id for d in scenario.drones])
    out: dict = {"fault": "lossy", "seed": seed, "victim": victim}
    for name in ("clean", "bad"):
        port = _port()
        with tempfile.TemporaryDirectory() as tmp, BadLink(port, seed=seed, **(link or {})) as bad:
            launch = Launch(scenario, scenario_path, Path(tmp) / "report.json", Path(tmp) / "logs", clock="realtime",
                            endpoint=f"tcp/127.0.0.1:{port}", run=f"faults-lossy-{name}-{seed}-{port}",
                            agent_endpoints={victim: f"tcp/127.0.0.1:{bad.port}"} if name == "bad" else {})
            report, why = fly(launch)
        if report is None:
            return {**out, "completed": False, "failure": why}
        out[f"{name}_ok"] = bool(report["ok"])
        out[f"failure_{name}"] = report["failure"]
        out[f"tracking_{name}_m"] = report["drones"][victim]["tracking_rmse_m"]
        out[f"deadline_misses_{name}"] = report["deadline_misses"]
        if name == "bad":
            out["stalls"] = bad.stalls
            out["min_box_height_m"] = report["box"].get("min_height_cruise_m") if "box" in report else None
    out["completed"] = out["bad_ok"]
    out["tracking_ratio"] = out["tracking_bad_m"] / out["tracking_clean_m"]
    out["drones_lost"] = 0
    return out


def summarise(kind: str, trials: list[dict]) -> dict:
    det = [t["detected_s"] for t in trials if t.get("detected_s") is not None]
    low = [t["min_box_height_m"] for t in trials if t.get("min_box_height_m") is not None]
    extra = {"tracking_ratio_max": max(t.get("tracking_ratio", 0.0) for t in trials)} if kind == "lossy" else {}
    return {"fault": kind, "trials": len(trials), "completed": sum(t["completed"] for t in trials), **extra,
            "detected_p50_s": float(np.median(det)) if det else None, "detected_max_s": max(det, default=None),
            "undetected": len(trials) - len(det), "min_box_height_m": min(low, default=None),
            "drones_lost_max": max((t.get("drones_lost", 0) for t in trials), default=0), "target": TARGETS[kind]}


def run(json_path: str | None = None, quick: bool = False, trials: int | None = None) -> dict:
    from app.cli import DEFAULT_SCENARIO

    n = trials or (1 if quick else 20)
    rows, details = [], []
    for kind in FAULTS:
        results = [trial(kind, seed, DEFAULT_SCENARIO) for seed in range(n)]
        details += results
        rows.append(summarise(kind, results))
    scenario = DEFAULT_SCENARIO.parent / ("drones-only.toml" if quick else "paper-three.toml")
    results = [lossy(seed, scenario) for seed in range(1 if quick else max(1, n // 5))]
    details += results
    rows.append(summarise("lossy", results))
    return emit("faults", rows, json_path, notes={
        "setup": f"sigkill, sigstop: paper.toml (the hot-join included), realtime clock at 4x, one fault per trial "
                 f"at a seeded moment 2-30 s into the cruise on a seeded agent; detection = the simhost's leave event "
                 f"minus the fault, in wall seconds; lease {_lease_ms()} ms. lossy: paper-three.toml at 1x, one "
                 f"agent's TCP link through benchmarks/proxy.py (50 +- 20 ms each way, 5 % of chunks stall 200 ms), "
                 f"against the same run clean",
        "trials": details})


def _lease_ms() -> int:
    from cooplift.zconfig import LEASE_MS

    return LEASE_MS
