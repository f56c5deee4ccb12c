"""--secure: Zenoh over TLS with mutual authentication and the access rules, with real processes on loopback."""

from __future__ import annotations

import json
import os
import queue
import stat
import subprocess
import sys

import pytest

from cooplift import wire
from cooplift.security import make_certs
from cooplift.wire import Keys, Progress
from cooplift.zconfig import ZenohOptions, ZenohSetupError, open_session
from tests.goldens import assert_same_flight
from tests.helpers import free_port
from tests.test_distributed import processes_of

pytestmark = pytest.mark.timeout(180)


def test_certs_makes_a_ca_and_one_private_key_per_role(tmp_path):
    done = subprocess.run([sys.executable, "-m", "cooplift", "certs", str(tmp_path / "c"), "--drone", "d1"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    names = {p.name for p in (tmp_path / "c").iterdir()}
    for cn in ("sim", "planner", "view", "user", "agent-d1", "bridge-d1", "vehicle-d1"):
        assert {f"{cn}.pem", f"{cn}.key"} <= names
        assert stat.S_IMODE((tmp_path / "c" / f"{cn}.key").stat().st_mode) == 0o600
    assert "ca.pem" in names and stat.S_IMODE((tmp_path / "c" / "ca.key").stat().st_mode) == 0o600  # signs more


def _certs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cooplift", "certs", *args], capture_output=True, text=True,
                          timeout=60)


def _contents(folder) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_certs_refuses_a_folder_that_holds_certificates_adds_a_drone_with_the_kept_ca_and_starts_over_on_force(
        tmp_path):
    """One CA per folder: a second `cooplift certs` into it changes nothing and says what to do instead; `--drone ID`
    signs the new drone's certificates with the kept CA key and leaves every other file as it was."""
    from cooplift.security import verify

    folder = tmp_path / "c"
    assert _certs(str(folder), "--drone", "d1").returncode == 0
    before = _contents(folder)
    again = _certs(str(folder))
    assert again.returncode == 2 and again.stderr.count("\n") == 1, again.stderr
    assert "already holds certificates" in again.stderr and "--force" in again.stderr, again.stderr
    assert _contents(folder) == before
    added = _certs(str(folder), "--drone", "d1", "--drone", "d9")
    assert added.returncode == 0, added.stderr
    assert "d1 had theirs, left as they were" in added.stdout, added.stdout
    after = _contents(folder)
    assert {k: v for k, v in after.items() if k in before} == before
    assert set(after) - set(before) == {f"{r}-d9.{e}" for r in ("agent", "bridge", "vehicle") for e in ("pem", "key")}
    assert stat.S_IMODE((folder / "agent-d9.key").stat().st_mode) == 0o600
    verify(folder)  # the new ones are signed by the same CA
    forced = _certs(str(folder), "--force", "--drone", "d2")
    assert forced.returncode == 0, forced.stderr
    assert (folder / "ca.pem").read_bytes() != before["ca.pem"] and not (folder / "agent-d9.pem").exists()
    verify(folder)


def test_a_run_with_a_certificate_of_another_ca_is_refused_at_once_naming_it(tmp_path, short_drones):
    """A mixed folder (agent-d2's certificate from another `cooplift certs`): the run exits 2 before any process
    starts, naming the certificate (TLS alone refused it 10 s later, with no reason); so does the agent alone."""
    ours, other = tmp_path / "ours", tmp_path / "other"
    for folder in (ours, other):
        make_certs(folder, ["d1", "d2", "d3"])
    for ext in ("pem", "key"):
        (ours / f"agent-d2.{ext}").write_bytes((other / f"agent-d2.{ext}").read_bytes())
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(short_drones), "--secure", str(ours),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "agent-d2.pem was not signed by its ca.pem" in done.stderr, done.stderr
    assert not (tmp_path / "out").exists()  # nothing half-started
    agent = subprocess.run([sys.executable, "-m", "cooplift", "agent", "--id", "d2", "--secure", str(ours),
                            "--connect", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert agent.returncode == 2 and "agent-d2.pem was not signed" in agent.stderr, agent.stderr
    (ours / "agent-d1.key").write_bytes((other / "agent-d1.key").read_bytes())
    agent = subprocess.run([sys.executable, "-m", "cooplift", "agent", "--id", "d1", "--secure", str(ours),
                            "--connect", f"tcp/127.0.0.1:{free_port()}"], capture_output=True, text=True, timeout=60)
    assert agent.returncode == 2 and "agent-d1.key is not the key of agent-d1.pem" in agent.stderr, agent.stderr


@pytest.mark.network
@pytest.mark.slow
def test_a_secure_run_refuses_strangers_and_keeps_each_agent_to_its_own_keys(tmp_path, local_report, short_drones):
    certs, other = tmp_path / "certs", tmp_path / "other"
    make_certs(certs, ["d1", "d2", "d3"])
    make_certs(other, ["d1"])  # a CA of someone else's
    port = free_port()
    run, endpoint = f"s{os.getpid()}-{port}", f"tcp/127.0.0.1:{port}"
    report = tmp_path / "report.json"
    proc = subprocess.Popen([sys.executable, "-m", "cooplift", "run", str(short_drones),
                             "--secure", str(certs), "--speed", "2", "--quiet", "--listen", endpoint, "--run", run,
                             "--report", str(report)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    keys = Keys(run)
    try:
        progress: queue.SimpleQueue = queue.SimpleQueue()
        with open_session(ZenohOptions(run=run, connect=(endpoint,), secure=str(certs), identity="user")) as z:
            _sub = z.declare_subscriber(keys.progress, lambda s: progress.put(s.payload.to_bytes()))  # noqa: F841
            while True:  # flying
                msg, _ = wire.decode(Progress, progress.get(timeout=60))
                if msg is not None and msg.t_s > 2.0:
                    break
            # a valid agent d1: another drone's keys are closed to it, its own are not
            with open_session(ZenohOptions(run=run, connect=(endpoint,), secure=str(certs),
                                           identity="agent-d1")) as d1:
                for _ in range(20):
                    d1.put(keys.cmd("d2"), b"\x93forged")  # refused by the router: never reaches the simhost
                    d1.put(keys.ref("d1"), b"\x93forged")  # only the planner publishes references
                    d1.put(keys.world, b"\x93forged")
                for _ in range(5):
                    d1.put(keys.cmd("d1"), b"\x93mine")  # reaches the simhost, which rejects and counts it
            for _who, folder in (("a stranger with another CA's certificate", other), ("plain TCP", None)):
                with pytest.raises(ZenohSetupError):
                    open_session(ZenohOptions(run=run, connect=(endpoint,), secure=None if folder is None else
                                              str(folder), identity="agent-d1")).close()
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, 9)
            proc.wait()
    assert proc.returncode == 0, err[-2000:]
    doc = json.loads(report.read_text())
    assert doc["ok"] and doc["rejected_messages"] == 5, doc["rejected_messages"]
    want = local_report(short_drones)  # lockstep, on this machine: the very numbers of a local run
    fields = ("waypoints_reached", "events", "final_state")
    assert_same_flight({f: doc[f] for f in fields}, {f: want[f] for f in fields}, exact=True)
    assert not processes_of(run)


def _may(acl: dict, cn: str, flow: str, message: str, key: str) -> bool:
    """Whether the router's access rules let identity cn send (ingress) or be sent (egress) this message on key."""
    import zenoh

    subjects = {s["id"] for s in acl["subjects"] if cn in s["cert_common_names"]}
    ids = {r for p in acl["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    return any(r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]
               and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])
               for r in acl["rules"] if r["id"] in ids)


def test_the_access_rules_keep_a_bridge_to_its_own_drone(tmp_path):
    """A bridge publishes its own drone's state (from its autopilot's telemetry) and hears that drone's commands and
    references: nothing of another drone's, nothing the simhost or the planner publish."""
    from cooplift.security import access_control

    make_certs(tmp_path, ["d1", "d2"])
    acl, keys = access_control("r", tmp_path), Keys("r")
    every = [keys.world, keys.plan, keys.progress, keys.goal, keys.join, *(
        f(i) for i in ("d1", "d2") for f in (keys.state, keys.cmd, keys.ref, keys.truth, keys.actuators))]
    for me, other in (("d1", "d2"), ("d2", "d1")):
        cn = f"bridge-{me}"
        assert {k for k in every if _may(acl, cn, "ingress", "put", k)} == {keys.state(me)}, cn
        for flow, message in (("ingress", "declare_subscriber"), ("egress", "put")):
            assert {k for k in every if _may(acl, cn, flow, message, k)} == {keys.cmd(me), keys.ref(me)}, (cn, flow)
        assert _may(acl, cn, "ingress", "liveliness_token", keys.alive_vehicle(me))
        assert not _may(acl, cn, "ingress", "liveliness_token", keys.alive_vehicle(other))
        assert not _may(acl, cn, "ingress", "liveliness_token", keys.alive_agent(me, "t"))


@pytest.mark.network
@pytest.mark.slow
def test_the_router_drops_a_bridge_s_put_on_another_drone_s_state(tmp_path):
    """The same rule on a real router: the simhost's own session hears bridge-d1 on d1's state, never on d2's."""
    import time

    make_certs(tmp_path, ["d1", "d2"])
    port = free_port()
    run, endpoint = f"b{os.getpid()}-{port}", f"tcp/127.0.0.1:{port}"
    keys, heard = Keys(run), queue.SimpleQueue()
    with open_session(ZenohOptions(run=run, listen=(endpoint,), secure=str(tmp_path)), router=True) as sim:
        _sub = sim.declare_subscriber(f"{keys.prefix}/drone/*/state", lambda s: heard.put(str(s.key_expr)))  # noqa: F841
        with open_session(ZenohOptions(run=run, connect=(endpoint,), secure=str(tmp_path),
                                       identity="bridge-d1")) as bridge:
            got: set[str] = set()
            deadline = time.monotonic() + 30
            while keys.state("d1") not in got and time.monotonic() < deadline:
                bridge.put(keys.state("d2"), b"forged")  # sent first: had it passed, it would be heard first
                bridge.put(keys.state("d1"), b"mine")
                time.sleep(0.05)
                while not heard.empty():
                    got.add(heard.get())
            time.sleep(0.3)
            while not heard.empty():
                got.add(heard.get())
    assert got == {keys.state("d1")}, got
