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
from tests.conftest import ROOT
from tests.helpers import free_port
from tests.test_distributed import processes_of
from tests.test_mission import assert_same_report

pytestmark = pytest.mark.timeout(180)


def test_certs_makes_a_ca_and_one_private_key_per_role(tmp_path):
    done = subprocess.run([sys.executable, "-m", "app.cli", "certs", str(tmp_path / "c"), "--drone", "d1"],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    names = {p.name for p in (tmp_path / "c").iterdir()}
    for cn in ("sim", "planner", "view", "user", "agent-d1", "bridge-d1", "vehicle-d1"):
        assert {f"{cn}.pem", f"{cn}.key"} <= names
        assert stat.S_IMODE((tmp_path / "c" / f"{cn}.key").stat().st_mode) == 0o600
    assert "ca.pem" in names and "ca.key" not in names  # the CA's key is not kept: nobody can mint more


def test_a_secure_run_refuses_strangers_and_keeps_each_agent_to_its_own_keys(tmp_path):
    certs, other = tmp_path / "certs", tmp_path / "other"
    make_certs(certs, ["d1", "d2", "d3"])
    make_certs(other, ["d1"])  # a CA of someone else's
    port = free_port()
    run, endpoint = f"s{os.getpid()}-{port}", f"tcp/127.0.0.1:{port}"
    report = tmp_path / "report.json"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "run", str(ROOT / "scenarios" / "drones-only.toml"),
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
    want = json.loads((ROOT / "tests" / "golden" / "drones-only.json").read_text())
    for field in ("waypoints_reached", "events", "final_state"):
        assert_same_report({"x": doc[field]}, {"x": want[field]}, path=field)
    assert not processes_of(run)
