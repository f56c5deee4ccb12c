"""Several machines, for real: the simhost, the planner and the agents each in a network namespace of their own
(made and removed here with `ip netns` and veth pairs on private test addresses), reachable only through the
simhost's Zenoh router, flying the paper mission with its scheduled hot-join across them. Skipped, with the reason,
where namespaces cannot be made (not root, no iproute2). With --secure: TLS with mutual authentication and the access
rules, the simhost's certificate naming its two addresses."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading

import pytest

from cooplift.benchmarks.netns import Hosts, cannot_make_namespaces, ip
from cooplift.security import make_certs
from tests.conftest import ROOT
from tests.goldens import assert_same_flight

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(300)]


@pytest.mark.skipif(cannot_make_namespaces() is not None, reason=str(cannot_make_namespaces()))
def test_the_mission_flies_across_network_namespaces_through_a_secured_router_with_its_hot_join(tmp_path,
                                                                                                  local_report,
                                                                                                  short_paper):
    hosts = Hosts(["planner", "agents"], cwd=ROOT)
    port, run = 7447, f"ns{os.getpid()}"
    sim_for = {h: f"tcp/{hosts.addr[h][0]}:{port}" for h in ("planner", "agents")}
    certs = tmp_path / "certs"
    make_certs(certs, ["d1", "d2", "d3", "d4"], hosts=[hosts.addr["planner"][0], hosts.addr["agents"][0]])
    zenoh = ["--run", run, "--secure", str(certs)]
    report = tmp_path / "report.json"
    try:
        sim = hosts.start("sim", "-m", "cooplift", "sim", str(short_paper), *zenoh,
                          "--listen", sim_for["planner"], "--listen", sim_for["agents"], "--report", str(report),
                          "--quiet", log=tmp_path / "sim.log")
        # nothing else crosses: the agents' namespace has no route to the planner's
        assert ip("-n", hosts.ns["agents"], "route", "get", hosts.addr["planner"][1]).returncode != 0
        watch = subprocess.Popen(["ip", "netns", "exec", hosts.ns["agents"], sys.executable, "-m",
                                  "tests.netns_watch", run, sim_for["agents"], str(certs)], stdout=subprocess.PIPE,
                                 text=True, start_new_session=True, cwd=ROOT)
        hosts.procs.append(watch)
        lines: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=lambda: [lines.put(ln) for ln in watch.stdout], daemon=True).start()
        first = json.loads(lines.get(timeout=120))  # the router is up (a loaded machine may take seconds): now the
        assert not first.get("ended")  # roles, whose connect gives up after 10 s
        hosts.start("planner", "-m", "cooplift", "planner", *zenoh, "--connect", sim_for["planner"],
                    log=tmp_path / "planner.log")
        for d in ("d1", "d2", "d3"):
            hosts.start("agents", "-m", "cooplift", "agent", "--id", d, *zenoh, "--connect", sim_for["agents"],
                        log=tmp_path / f"agent-{d}.log")
        joined = False
        while True:
            progress = json.loads(lines.get(timeout=120))
            if "d4" in progress.get("awaiting", ()) and not joined:  # the clock waits for the scheduled joiner
                hosts.start("agents", "-m", "cooplift", "agent", "--id", "d4", *zenoh, "--connect",
                            sim_for["agents"], log=tmp_path / "agent-d4.log")
                joined = True
            if progress.get("ended"):
                break
        logs = {p.name: p.read_text()[-500:] for p in tmp_path.glob("*.log")}
        assert sim.wait(timeout=60) == 0, logs
    finally:
        hosts.close()
    doc = json.loads(report.read_text())
    assert doc["ok"] and joined and any(e["kind"] == "join" and e["id"] == "d4" for e in doc["events"])
    want = local_report(short_paper)  # lockstep, on this machine: the very numbers of a local run
    fields = ("waypoints_reached", "box", "events", "final_state")
    assert_same_flight({f: doc[f] for f in fields}, {f: want[f] for f in fields}, exact=True)
    assert not hosts.left()
