"""The demo as a user runs it, from a plain (non-editable) install and another folder: the scenarios ship as package
data, and the launcher's children find the installed code."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from tests.goldens import assert_same_flight
from tests.helpers import free_port
from tests.test_viewer import rows_per_entity, verify

pytestmark = [pytest.mark.network, pytest.mark.slow]

SUBPACKAGES = ["app.cli", "agents.process", "simhost.process", "planner.process", "bridge.process",
               "bridge.vehicle_process", "viewer.process", "benchmarks.swarm"]


@pytest.mark.timeout(600)
@pytest.mark.xdist_group("installed")
def test_a_plain_install_runs_the_demo_from_another_folder_and_flies_the_local_runs_very_numbers(tmp_path, local_report,
                                                                                               installed_site):
    """One process per drone over Zenoh (on a free port here), lockstep. Every flown figure and the final state equal
    those of a --local run of the checkout made in this session, to the last bits (EXACT): the transport adds nothing
    and loses nothing. (One test for both: the demo's distributed mission is the suite's costliest run.)"""
    site = installed_site
    added = sorted(p.name for p in site.iterdir())
    assert added[0] == "bin" and added[1] == "cooplift" and re.fullmatch(r"cooplift-[\w.]+\.dist-info", added[2]), added
    assert len(added) == 3, added  # one import namespace: nothing but cooplift lands in site-packages
    assert (site / "cooplift" / "scenarios" / "paper.toml").is_file()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = "import sys\n" + "".join(f"import cooplift.{p}\n" for p in SUBPACKAGES) + \
        "print(*(m.__file__ for n, m in sys.modules.items() if n.startswith('cooplift')))"
    where = subprocess.run([sys.executable, "-c", code], cwd=elsewhere, env=env, capture_output=True, text=True,
                           check=True).stdout.split()
    assert len(where) > len(SUBPACKAGES) and all(w.startswith(str(site)) for w in where)  # the installed copy only
    r = subprocess.run([sys.executable, "-m", "cooplift", "demo", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                       cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    latest = elsewhere / "runs" / "latest"
    assert latest.is_symlink() and (latest / "report.json").is_file()
    assert (latest / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (latest / "trace.npz").is_file()
    report = json.loads((latest / "report.json").read_text())
    assert report["ok"] and report["scenario"] == "paper-lift" and report["mode"] == "distributed"
    assert report["clock"] == "lockstep" and report["deadline_misses"] == 0 and report["rejected_messages"] == 0
    assert_same_flight(report, local_report("paper.toml"), exact=True)
    pids = {i: d["pid"] for i, d in report["drones"].items()}
    assert set(pids) == {"d1", "d2", "d3", "d4"} and len(set(pids.values())) == 4
    assert (latest / "logs" / "agent-d4.log").is_file()
    assert "had not read the run's end" not in (latest / "logs" / "sim.log").read_text()  # the recorder stopped there
    verify(latest / "recording.rrd")  # recorded by a `cooplift view` process
    rows = rows_per_entity(latest / "recording.rrd")
    assert rows["/world/drones/d1"] == round(report["sim_time_s"] / 0.1) + 1 and rows["/world/drones/d4"] > 0
    assert "waypoints 5/5" in r.stdout and "report:" in r.stdout and "open it with: rerun" in r.stdout
