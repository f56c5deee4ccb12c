"""Benchmarks run and write the JSON of CONTRACT.md (their figures are judged in the closing notes, not here)."""

from __future__ import annotations

import json
import os

import pytest

from cooplift.app.cli import main
from cooplift.benchmarks.netns import cannot_make_namespaces, ip

pytestmark = [pytest.mark.network, pytest.mark.slow]


def test_bench_sim_writes_contract_json(tmp_path, capsys):
    path = tmp_path / "sim.json"
    assert main(["bench", "sim", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert doc["benchmark"] == "sim" and doc["machine"]["cpus"] >= 1
    shapes = [(r["drones"], r["payload"]) for r in doc["results"]]
    assert shapes == [(n, p) for n in (3, 16, 64) for p in ("point", "box")]
    for row in doc["results"]:
        assert row["physics_dt"] == 0.001 and row["realtime_factor"] > 0 and row["us_per_substep"] > 0
        assert row["payload"] == "point" or row["vs_point"] > 0  # the rigid box's speed as a ratio, same run
    assert "cooplift bench sim" in capsys.readouterr().out


def test_bench_mpc_writes_contract_json(tmp_path):
    path = tmp_path / "mpc.json"
    assert main(["bench", "mpc", "--quick", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["results"]
    variants = {(r["variant"], r.get("horizon")) for r in rows}
    for v in ("cooplift", "cooplift_osqp", "cvxpy_rebuild", "cvxpy_param"):
        assert {(v, 10), (v, 20)} <= variants
    for r in rows:
        if r["variant"] == "memory":
            assert r["rss_mb"] > 0
        else:
            assert 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"] and r["fallbacks"] == 0


def test_bench_swarm_writes_contract_json(tmp_path):
    path = tmp_path / "swarm.json"
    assert main(["bench", "swarm", "--quick", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["results"]
    assert [(r["variant"], r["drones"]) for r in rows] == [(v, n) for n in (3, 8) for v in ("cooplift", "floor",
                                                                                          "floor_work")]
    for r in (r for r in rows if r["variant"] == "cooplift"):
        for key in ("realtime_factor", "tick_ms_p50", "physics_ms_p50", "messaging_ms_p50", "slowest_agent_ms_p50",
                    "agent_rss_mb_max"):
            assert r[key] > 0, key
        assert r["physics_ms_p50"] < r["tick_ms_p50"]
    for ours, floor, work in zip(rows[::3], rows[1::3], rows[2::3], strict=True):  # the floors, in the same run:
        assert floor["realtime_factor"] > 0 and ours["vs_floor"] == ours["realtime_factor"] / floor["realtime_factor"]
        assert work["realtime_factor"] > 0  # messaging alone, and with the physics and the control
        assert ours["vs_floor_work"] == ours["realtime_factor"] / work["realtime_factor"]


@pytest.mark.skipif(cannot_make_namespaces() is not None, reason=str(cannot_make_namespaces()))
def test_bench_swarm_across_network_namespaces(tmp_path):
    """--hosts 1: agents in a namespace of their own (--quick: 4, the full benchmark 16), reachable only through the
    simhost's router; the same team on loopback beside it, and every namespace removed after."""
    path = tmp_path / "hosts.json"
    assert main(["bench", "swarm", "--hosts", "1", "--quick", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["results"]
    assert [(r["variant"], r["drones"]) for r in rows] == [("cooplift", 4), ("hosts", 4)]
    across = rows[1]
    assert across["hosts"] == 1 and across["agents_per_host"] == 4 and across["realtime_factor"] > 0
    assert across["vs_loopback"] == across["realtime_factor"] / rows[0]["realtime_factor"]
    mine = f"cl{os.getpid() % 100000}"  # (this process's: the netns test may be making its own meanwhile)
    assert not [n for n in ip("netns", "list").stdout.split() if n.startswith(mine)]


@pytest.mark.parametrize("k", ["0", "17"])
def test_bench_swarm_refuses_a_number_of_hosts_it_cannot_make(k, capsys):
    assert main(["bench", "swarm", "--hosts", k]) == 2
    err = capsys.readouterr().err
    assert "--hosts" in err and len(err.strip().splitlines()) == 1


def test_bench_mpc_without_its_baseline_says_what_to_install(monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "cvxpy" else real(name, *a))
    assert main(["bench", "mpc", "--quick"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cvxpy" in err and "cooplift[bench]" in err and len(err.splitlines()) == 1


def test_bench_bridge_writes_contract_json(tmp_path):
    path = tmp_path / "bridge.json"
    assert main(["bench", "bridge", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    rows = {r["metric"]: r for r in doc["results"]}
    assert set(rows) == {"setpoint_latency", "throughput", "mission"}
    assert 0 < rows["setpoint_latency"]["p50_ms"] <= rows["setpoint_latency"]["p99_ms"]
    assert rows["throughput"]["messages_per_s"] > 0 and rows["throughput"]["received"] <= rows["throughput"]["sent"]
    assert rows["mission"]["realtime_factor_direct"] > 0 and rows["mission"]["realtime_factor_mavlink"] > 0


def test_bench_faults_refuses_an_unknown_fault_in_one_line(capsys):
    assert main(["bench", "faults", "--fault", "lossy_link", "--fault", "meteor"]) == 2
    err = capsys.readouterr().err.strip()
    assert "meteor" in err and "lossy_link" in err and len(err.splitlines()) == 1


def test_bench_realism_writes_its_rows_and_a_picture(tmp_path):
    path = tmp_path / "realism.json"
    assert main(["bench", "realism", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    assert doc["benchmark"] == "realism" and len(doc["results"]) == 4
    names = ("vehicle", "sensors", "motor_time_constant_s", "mass_error", "estimator", "completed",
             "box_error_max_m", "tracking_rmse_m", "force_error_pct")  # (the names: other tools read them)
    assert all(all(k in row for k in names) for row in doc["results"])
    assert {r["estimator"] for r in doc["results"]} == {"kalman", "observer"}
    assert all(r["completed"] for r in doc["results"] if r["estimator"] == "kalman"), doc["results"]
    assert path.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_payloads_measures_a_rigid_payload_against_its_targets(tmp_path):
    """--quick flies the bar: its row says whether it met issue 22's targets, from the figures it measured."""
    path = tmp_path / "payloads.json"
    assert main(["bench", "payloads", "--quick", "--json", str(path)]) == 0
    doc = json.loads(path.read_text())
    (row,) = doc["results"]
    assert doc["benchmark"] == "payloads" and row["payload"] == "bar-two"
    assert row["completed"] and row["targets_met"], row
    assert row["box_error_max_m"] <= row["tolerance_m"] and row["tilt_max_deg"] <= row["tilt_limit_deg"]
    assert row["share_error_max"] <= 0.02


def test_the_floor_measures_zenoh_shared_memory():
    """`measure_floor(..., shm=True)`: every message of a tick really comes through Zenoh's shared memory (how
    docs/runtime.md measured it and left it off); the segments it leaves in /dev/shm removed after."""
    from pathlib import Path

    from cooplift.benchmarks.floor import WARM_TICKS
    from cooplift.benchmarks.swarm import measure_floor
    from cooplift.ports import free_port

    shm = Path("/dev/shm")
    before = set(shm.glob("*.zenoh"))
    try:
        row = measure_floor(3, 5, free_port(), shm=True)
    finally:
        for left in set(shm.glob("*.zenoh")) - before:  # (eclipse-zenoh/zenoh#2787: they outlive the processes)
            left.unlink(missing_ok=True)
    assert row["realtime_factor"] > 0 and row["received_in_shm"] >= (5 + WARM_TICKS) * (3 + 1)


@pytest.mark.parametrize("hop", ["queue", "pull"])
def test_the_floor_measures_where_an_agent_answers(hop):
    """`measure_floor(..., agent=...)` (docs/runtime.md): an agent that answers from its main thread, its state queued
    by the callback or pulled from Zenoh's channel, answers every tick."""
    from cooplift.benchmarks.swarm import measure_floor
    from cooplift.ports import free_port

    assert measure_floor(3, 5, free_port(), agent=hop)["realtime_factor"] > 0
