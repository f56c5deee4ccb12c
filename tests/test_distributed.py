"""Layer (d): the distributed runtime with real processes over real Zenoh sessions on loopback.

Every run listens on its own free port with its own run id, multicast scouting off; the tests wait on Zenoh
messages (the simhost's progress) with timeouts, never on sleeps, and every process they start is gone at the end
(checked by run id)."""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh

from cooplift import wire
from cooplift.app.launcher import processes_of
from cooplift.wire import Keys, Progress
from cooplift.zconfig import ZenohOptions, open_session
from tests.conftest import ROOT
from tests.goldens import assert_same_flight
from tests.helpers import free_port, reap

SCENARIOS = ROOT / "scenarios"
pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(240)]


def cli(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cooplift", *args], capture_output=True, text=True,
                          timeout=timeout)


class Launched:
    """`cooplift run` as a user starts it, plus a Zenoh session of the test's own to watch and poke the run."""

    def __init__(self, tmp_path: Path, scenario: Path, *extra: str) -> None:
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.run = f"t{os.getpid()}-{self.port}"
        self.report = tmp_path / "report.json"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "cooplift", "run", str(scenario), "--quiet", "--listen", self.endpoint,
             "--run", self.run, "--report", str(self.report), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        self.progress: queue.SimpleQueue = queue.SimpleQueue()
        self.session = open_session(ZenohOptions(run=self.run, connect=(self.endpoint,)))
        self.keys = Keys(self.run)
        self._sub = self.session.declare_subscriber(self.keys.progress,
                                                    lambda s: self.progress.put(s.payload.to_bytes()))

    def wait_for(self, done, timeout_s: float = 60.0) -> Progress:
        """The first progress message for which done(p) holds."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                msg, _ = wire.decode(Progress, self.progress.get(timeout=1.0))
            except queue.Empty:
                assert self.proc.poll() is None, f"the launcher exited: {self.proc.communicate()}"
                continue
            if msg is not None and done(msg):
                return msg
        raise AssertionError("the run never reached the awaited state")

    def latest(self, timeout_s: float = 60.0) -> Progress:
        """The newest progress message: what has queued up so far, or the next one."""
        last = self.wait_for(lambda p: True, timeout_s)
        while True:
            try:
                msg, _ = wire.decode(Progress, self.progress.get_nowait())
            except queue.Empty:
                return last
            last = msg or last

    def finish(self, timeout_s: float = 180.0) -> tuple[int, dict]:
        _, err = self.proc.communicate(timeout=timeout_s)
        self.err = err
        self.close()
        assert self.report.is_file(), err
        return self.proc.returncode, json.loads(self.report.read_text())

    def logs(self) -> str:
        """The run's logs (for a failure's message: what each process said)."""
        folder = self.report.with_name(self.report.stem + "-logs")
        return "\n".join(f"--- {f.name}\n{f.read_text(errors='replace')[-3000:]}" for f in sorted(folder.glob("*.log")))

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()
        reap(self.proc)


def _pids_of(run: str, needle: str) -> list[int]:
    """The run's processes whose command line holds needle (" sim ", "--id d2")."""
    return [p for p in processes_of(run)
            if needle in Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")]


def _lone_simhost(tmp_path: Path, prefix: str, stdout=subprocess.PIPE) -> tuple[subprocess.Popen, int, str, Path]:
    """`cooplift sim` alone (no planner, no agents: it waits in start-up), returned once its progress says it is up:
    (process, port, run id, its report's path)."""
    port, report = free_port(), tmp_path / "report.json"
    run = f"{prefix}{os.getpid()}-{port}"
    sim = subprocess.Popen([sys.executable, "-m", "cooplift", "sim", str(SCENARIOS / "drones-only.toml"), "--quiet",
                            "--listen", f"tcp/127.0.0.1:{port}", "--run", run, "--report", str(report)],
                           stdout=stdout, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        with open_session(ZenohOptions(run=run, connect=(f"tcp/127.0.0.1:{port}",))) as z:
            seen: queue.SimpleQueue = queue.SimpleQueue()
            progress = z.declare_subscriber(Keys(run).progress, lambda s: seen.put(s.payload.to_bytes()))
            seen.get(timeout=60)  # it publishes progress while it waits for its team
            progress.undeclare()
    except BaseException:
        reap(sim)
        raise
    return sim, port, run, report


@pytest.fixture
def launched(tmp_path):
    runs: list[Launched] = []

    def start(scenario: Path, *extra: str) -> Launched:
        runs.append(Launched(tmp_path, scenario, *extra))
        return runs[-1]

    yield start
    for r in runs:
        killed = r.proc.poll() is None
        r.close()
        deadline = time.monotonic() + (5.0 if killed else 0.0)  # a launcher that ended itself left no one behind
        while processes_of(r.run) and time.monotonic() < deadline:
            time.sleep(0.1)  # only after a killed launcher: its children die of PR_SET_PDEATHSIG
        assert processes_of(r.run) == [], "processes of the run outlived it"


# distributed == local on the whole paper mission: tests/test_mission.py's demo test (the demo is that run)


def test_hot_join_from_another_terminal_and_a_taken_id(launched, short_cruise):
    """A three-drone run, paced at 4x; once the team is airborne, a separately started `cooplift agent` joins, hooks
    and takes a quarter of the load; a second agent with a taken id is refused with the reason, and the mission is
    unaffected. (Three waypoints, no set-down: the joiner has 35 s of simulated time, 9 s of wall time, to come.
    Lockstep: on the realtime clock at 4x, beside a CPU hog, the late ticks once brought two drones together.)"""
    run = launched(short_cruise, "--speed", "4")
    run.wait_for(lambda p: p.phase == "liftoff")
    joiner = subprocess.Popen([sys.executable, "-m", "cooplift", "agent", "--id", "d4", "--start", "2,-1,0",
                               "--connect", run.endpoint, "--run", run.run], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        run.wait_for(lambda p: p.drones == 4)
        taken = cli("agent", "--id", "d2", "--connect", run.endpoint, "--run", run.run)
        assert taken.returncode == 2 and "taken" in taken.stderr and len(taken.stderr.strip().splitlines()) == 1
        code, report = run.finish()
    finally:
        try:
            joiner.communicate(timeout=30)
        finally:
            reap(joiner)
    assert code == 0, report["failure"]
    kinds = [(e["kind"], e.get("id")) for e in report["events"]]
    assert ("join", "d4") in kinds and ("hooked", "d4") in kinds
    assert set(report["drones"]) == {"d1", "d2", "d3", "d4"}
    assert report["drones"]["d4"]["pid"] == joiner.pid
    four = next(s for s in report["load_share_segments"] if len(s["team"]) == 4)["shares"]
    assert all(abs(v - 0.25) <= 0.02 for v in four.values()), four


def test_a_viewer_started_late_and_stopped_early_changes_nothing(launched, tmp_path, local_report, short_paper):
    """`cooplift view` joins a lockstep run (paced at 2.5x so there is time) mid-flight and is stopped (Ctrl-C)
    before the end: its recording is valid and starts late, and the report still equals the --local run's."""
    from tests.test_viewer import rows_per_entity, verify

    run = launched(short_paper, "--speed", "2.5")  # lockstep, but slow enough to join and leave (56 s: 22 s)
    run.wait_for(lambda p: p.t_s >= 5.0)
    rrd = tmp_path / "late.rrd"
    alive: queue.SimpleQueue = queue.SimpleQueue()
    watch = run.session.liveliness().declare_subscriber(run.keys.alive_views, lambda s: alive.put(str(s.key_expr)))
    view = subprocess.Popen([sys.executable, "-m", "cooplift", "view", "--rrd", str(rrd), "--connect", run.endpoint,
                             "--run", run.run], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        alive.get(timeout=60)  # it is recording
        since = run.latest().t_s
        run.wait_for(lambda p: p.t_s >= since + 8.0)
        assert run.latest().t_s < 50.0, "the run is nearly over: the viewer could not be stopped before its end"
        view.send_signal(signal.SIGINT)
        _, err = view.communicate(timeout=30)
        assert view.returncode == 130 and "wrote" in err, err
        code, report = run.finish()
    finally:
        watch.undeclare()
        reap(view)
    assert code == 0, report["failure"]
    assert_same_flight(report, local_report(short_paper), exact=True)
    verify(rrd)
    frames = rows_per_entity(rrd)["/world/drones/d1"]
    assert 0 < frames < round(report["sim_time_s"] / 0.1) - 100  # it joined after 5 s and left before the end


def test_the_simhost_keeps_its_session_until_its_viewers_have_read_the_end(launched, short_drones):
    """A viewer stops once it holds the run's last snapshot; the simhost closes its session (which drops what
    its links have not sent yet) only once every viewer has gone. Here the test's own token stands for a viewer
    that is late: the simhost waits for it, and ends at once when it goes. (Closing at once, the demo's recorder
    once lost its last snapshot on a loaded machine: 1262 rows of 1263.)"""
    run = launched(short_drones)
    sim_gone: queue.SimpleQueue = queue.SimpleQueue()
    watch = run.session.liveliness().declare_subscriber(
        run.keys.alive_sim, lambda s: sim_gone.put(s.kind) if s.kind == zenoh.SampleKind.DELETE else None)
    viewer = run.session.liveliness().declare_token(run.keys.alive_view("late"))
    try:
        run.wait_for(lambda p: p.ended, timeout_s=120.0)
        with pytest.raises(queue.Empty):  # (up to simhost.process.VIEWS_FINISH_S, 10 s, it would wait)
            sim_gone.get(timeout=3.0)
        assert run.proc.poll() is None
    finally:
        viewer.undeclare()
        watch.undeclare()
    code, report = run.finish(timeout_s=60.0)
    assert code == 0 and report["ok"], report["failure"]


def test_a_recorder_behind_at_the_run_s_end_still_records_every_tick(launched, tmp_path, short_drones, local_report):
    """The launcher's recorder (--rrd) frozen (SIGSTOP) over the run's end, well within the 1 s lease, so that the last
    snapshots and the end reach it together: its recording still holds every tick to the last. It used to stop as
    soon as it heard of the end, and zenoh-python hands each subscription's messages over on a thread of its own:
    the end came with snapshots still to come (the demo on CI: 1262 and 1255 rows of 1263)."""
    from tests.test_viewer import rows_per_entity, verify

    end_s = local_report(short_drones)["sim_time_s"]  # (lockstep: the distributed run ends at the very tick)
    rrd = tmp_path / "behind.rrd"
    run = launched(short_drones, "--rrd", str(rrd), "--speed", "5")  # 0.3 s of wall time is 1.5 s of the run
    run.wait_for(lambda p: p.t_s >= end_s - 1.5)
    view = _pids_of(run.run, " view ")
    assert len(view) == 1, view
    os.kill(view[0], signal.SIGSTOP)
    try:
        frozen = time.monotonic()
        while time.monotonic() - frozen < 0.6:  # until the end is out (or 0.6 s: the lease is 1 s)
            try:
                msg, _ = wire.decode(Progress, run.progress.get(timeout=0.05))
            except queue.Empty:
                continue
            if msg is not None and msg.ended:
                break
    finally:
        os.kill(view[0], signal.SIGCONT)
    code, report = run.finish()
    assert code == 0 and report["sim_time_s"] == end_s, report["failure"]
    verify(rrd)
    assert rows_per_entity(rrd)["/world/drones/d1"] == round(end_s / 0.1) + 1


def _garbage(drone_id: str) -> list[tuple[str, bytes]]:
    """Malformed messages for every key the processes read: bytes, NaN, wrong shapes, a wrong version."""
    keys = Keys("X")
    state = [0.0] * 13
    state[6] = 1.0
    nan_state = [float("nan")] * 13
    pack = msgspec.msgpack.encode
    bad_cmds = [b"\xc1garbage", pack({"version": 1, "tick": 0, "id": drone_id, "rotor_forces_n": [float("nan")] * 4}),
                pack({"version": 1, "tick": 0, "id": drone_id, "rotor_forces_n": [0.1] * 7}),
                pack({"version": 99, "tick": 0, "id": drone_id, "rotor_forces_n": [0.1] * 4})]
    bad_states = [b"", pack({"version": 1, "tick": 0, "t_s": 0.0, "id": drone_id, "state": nan_state}),
                  pack({"version": 1, "tick": 0, "t_s": 0.0, "id": drone_id, "state": state[:5]}),
                  pack({"version": 7, "tick": 0, "t_s": 0.0, "id": drone_id, "state": state})]
    ref = {"version": 1, "tick": 0, "t_s": 0.0, "id": drone_id, "pos_m": [0.0, 0.0, 1.0]}
    bad_refs = [{**ref, "pos_m": [float("inf")] * 3}, {**ref, "pos_m": [1.0]}, {**ref, "version": 2},
                {**ref, "id": "d2"}]  # (in lockstep a drone's reference comes in its state)
    bad_states += [pack({"version": 1, "tick": 0, "t_s": 0.0, "id": drone_id, "state": state, "ref": r})
                   for r in bad_refs]
    bad_world = [b"nonsense", pack({"version": 1, "tick": 0, "t_s": 0.0, "ids": ["a"], "states": [],
                                    "hooked": [], "failsafe": [], "rope_force_n": []})]
    return ([(keys.cmd(drone_id), b) for b in bad_cmds] + [(keys.state(drone_id), b) for b in bad_states]
            + [(keys.world, b) for b in bad_world]
            + [(keys.plan, b"\x93\x01\x02")])


def test_bad_messages_are_rejected_counted_and_survived(launched, short_drones):
    run = launched(short_drones, "--speed", "2")  # paced: the garbage must land while the run still flies
    run.wait_for(lambda p: p.t_s > 1.0)
    sent = 0
    for key, payload in _garbage("d1"):
        run.session.put(key.replace("cooplift/X/", f"{run.keys.prefix}/"), payload)
        sent += 1
    code, report = run.finish()
    assert code == 0, report["failure"]
    assert report["rejected_messages"] == sent, (report["rejected_messages"], sent)
    assert report["waypoints_reached"] == 1


def test_an_agent_killed_mid_cruise_leaves_and_the_rest_carry_on(launched, short_three):
    """Paced (--speed 2) as the signal tests are: unpaced, a loaded machine delivered the 'cruise' progress after the
    short mission had ended, and d2's agent was gone before the test could kill it."""
    run = launched(short_three, "--speed", "2")
    run.wait_for(lambda p: p.phase == "cruise")
    victims = _pids_of(run.run, "--id d2")
    assert len(victims) == 1
    os.kill(victims[0], signal.SIGKILL)
    code, report = run.finish()
    assert code == 0, report["failure"]
    leave = [e for e in report["events"] if e["kind"] == "leave"]
    assert [e["id"] for e in leave] == ["d2"] and report["drones"]["d2"]["left_at_s"] > 20.0
    assert report["waypoints_reached"] == report["waypoints_total"] == 2
    assert any(s["team"] == ["d1", "d3"] for s in report["load_share_segments"])


def test_the_realtime_clock_keeps_to_the_wall_clock_and_takes_goals(launched, tmp_path):
    """On the wall clock, a bad goal is refused and a good one accepted; then Ctrl-C. The mission is far longer than
    the goals take (each `cooplift goal` is a Python start, seconds on a loaded machine: with a 10 s mission the
    last one once found the run over), so the run ends by the signal, however slow the machine."""
    run = launched(SCENARIOS / "drones-only.toml", "--clock", "realtime")
    run.wait_for(lambda p: p.t_s > 0.5)
    bad = cli("goal", "1,1,-1", "--connect", run.endpoint, "--run", run.run)
    assert bad.returncode == 2 and "above the ground" in bad.stderr, bad.stderr
    far = cli("goal", "1e6,0,1.5", "--connect", run.endpoint, "--run", run.run)  # a scenario refuses it too
    assert far.returncode == 2 and "x = 1e+06" in far.stderr and "within 10000 m" in far.stderr, far.stderr
    wild = cli("goal", "1e7,0,1.5", "--connect", run.endpoint, "--run", run.run)  # refused on the wire: says why
    assert wild.returncode == 2 and "malformed goal: " in wild.stderr and "1e+06" in wild.stderr, wild.stderr
    good = cli("goal", "0.5,0.5,1.0", "1,1,1", "--connect", run.endpoint, "--run", run.run)
    assert good.returncode == 0 and "accepted" in good.stdout, good.stderr
    accepted = run.latest().t_s
    run.wait_for(lambda p: p.t_s > accepted + 3.0)  # seconds more of flight on the wall clock
    run.proc.send_signal(signal.SIGINT)
    code, report = run.finish(timeout_s=60.0)
    assert code == 130 and report["status"] == "interrupted", (code, report["failure"])
    assert report["clock"] == "realtime" and report["sim_time_s"] > 3.0
    assert report["wall_time_s"] >= report["sim_time_s"] - 0.5, report  # never ahead of the wall clock
    assert report["waypoints_total"] == 2  # the goal replaced the scenario's five waypoints
    # deadline misses: 0 here unloaded, some beside a CPU hog; how many is the machine's speed, so this test does
    # not judge them (tests/test_faults.py's slow agent does: its misses must be counted)
    print(f"deadline misses in realtime: {report['deadline_misses']} of {3 * round(report['sim_time_s'] / 0.1)}")


# The signal tests pace the lockstep clock (--speed 2): the signal must reach a run still flying, however late a
# loaded machine delivers the progress message the test waits for (unpaced, the mission could end first: exit 0).
SIGNALLED = [(phase, sig) for phase in ("start-up", "flight") for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)]


@pytest.mark.parametrize("phase,sig", [*SIGNALLED, ("teardown", signal.SIGINT), ("teardown", signal.SIGTERM)],
                         ids=lambda v: v if isinstance(v, str) else signal.Signals(v).name)
def test_a_signal_to_the_launcher_exits_128_plus_n_in_every_phase(launched, short_drones, phase, sig):
    """The README's codes (130 Ctrl-C, 143 SIGTERM, 129 SIGHUP) in every phase of a run, each with a report:
    - start-up (the simhost's progress says tick 0: it waits for the team): the simhost's own report at t = 0 (it
      was exit 1 with a 'lost simhost' report: the simhost died of the launcher's stop outside its run loop);
    - flight: every child stopped, the report says by which signal (once: 'by SIGTERM by SIGTERM' was seen);
    - teardown (the simhost has written its report; the launcher stops the rest and plots the trace): the mission's
      own report stands, completed, and the command still exits 128 + N (it exited 0)."""
    name = signal.Signals(sig).name
    if phase == "start-up":
        run = launched(short_drones)
        run.wait_for(lambda p: p.tick == 0 and not p.ended)  # (a run that ended at its start says tick 0 too)
    elif phase == "flight":  # paced (--speed 2): the signal must reach a run still flying, however late a loaded
        run = launched(short_drones, "--speed", "2")  # machine delivers the progress awaited (unpaced: exit 0)
        run.wait_for(lambda p: p.t_s > 1.0)
        children = processes_of(run.run)
        assert len(children) >= 5  # simhost, planner, three agents
    else:
        run = launched(short_drones, "--trace")
        end = time.monotonic() + 120.0
        while not run.report.is_file() and run.proc.poll() is None and time.monotonic() < end:
            time.sleep(0.005)  # polls for the simhost's report (written atomically at the end of its run)
    run.proc.send_signal(sig)
    got, report = run.finish(timeout_s=60.0)
    assert got == 128 + sig, (got, report["failure"], run.err)
    by = "" if name == "SIGINT" else f" by {name}"
    if phase == "teardown":
        assert report["status"] == "completed" and report["ok"], report["failure"]
        assert f"interrupted{by} after the mission ended (its report is complete)" in run.err, run.err
        return
    assert (report["status"], report["signal"]) == ("interrupted", name), (report["failure"], run.err, run.logs())
    if phase == "start-up":
        assert report["sim_time_s"] == 0.0 and report["failure"] == f"interrupted{by} at t = 0.0 s", report["failure"]
    else:
        assert report["failure"].startswith(f"interrupted{by} at t = ") and report["failure"].count(" by ") <= 1
        assert all(not Path(f"/proc/{p}").exists() or _zombie(p) for p in children)


def test_a_simhost_signalled_while_it_waits_for_its_team_writes_its_report(tmp_path):
    """`cooplift sim` alone (no planner, no agents: it waits in start-up) and SIGTERM: exit 143 and a report."""
    sim, port, run, report = _lone_simhost(tmp_path, "w")
    try:
        goal = cli("goal", "1,1,1", "--connect", f"tcp/127.0.0.1:{port}", "--run", run)
        assert goal.returncode == 2 and "no planner is running" in goal.stderr, goal.stderr  # not "within 10 s"
        sim.send_signal(signal.SIGTERM)
        _, err = sim.communicate(timeout=60)
    finally:
        reap(sim)
    assert sim.returncode == 143, err
    doc = json.loads(report.read_text())
    assert (doc["status"], doc["signal"], doc["wall_time_s"]) == ("interrupted", "SIGTERM", 0.0), doc


def test_a_launcher_killed_with_sigkill_still_leaves_the_simhosts_report(launched, short_drones):
    """kill -9 of the launcher: its children get SIGTERM from the kernel (PR_SET_PDEATHSIG), the simhost ends the run
    and writes its report where the launcher asked, however many signals come after the first (several did, and one
    landing while the report was written lost it)."""
    run = launched(short_drones, "--speed", "2")
    run.wait_for(lambda p: p.t_s > 2.0)
    os.kill(run.proc.pid, signal.SIGKILL)
    end = time.monotonic() + 60.0
    while processes_of(run.run) and time.monotonic() < end:
        time.sleep(0.1)  # a condition polled: the run's processes are gone
    assert not processes_of(run.run), "the run's processes outlived their launcher by a minute"
    assert run.report.is_file(), "no report after kill -9 of the launcher"
    report = json.loads(run.report.read_text())
    assert (report["status"], report["signal"]) == ("interrupted", "SIGTERM"), report["failure"]
    assert report["sim_time_s"] > 2.0 and report["failure"].startswith("interrupted by SIGTERM at t = ")


def test_a_burst_of_signals_ends_the_simhost_once_and_its_report_is_written(launched, short_drones):
    """The first SIGTERM ends the run; the rest, coming while the report is written, are ignored (the kernel sent a
    launcher's children several when it was killed with -9, and one landing in the report's statistics lost it)."""
    run = launched(short_drones, "--speed", "2")
    run.wait_for(lambda p: p.t_s > 2.0)
    sim = _pids_of(run.run, " sim ")[0]
    for _ in range(200):  # 2 ms apart, for 0.4 s: over the end of the run and the writing of its report
        try:
            os.kill(sim, signal.SIGTERM)
        except ProcessLookupError:
            break
        time.sleep(0.002)
    code, report = run.finish(timeout_s=60.0)
    assert code == 143 and (report["status"], report["signal"]) == ("interrupted", "SIGTERM"), (code, report)
    assert report["failure"].startswith("interrupted by SIGTERM at t = "), report["failure"]


def test_a_simhost_frozen_past_the_lease_ends_the_run_naming_its_own_stall(launched, short_drones):
    """SIGSTOP of the simhost for 5 s on the realtime clock, then SIGCONT: every peer's session expired meanwhile
    (the lease is 1 s), so the run cannot go on; it fails naming the simhost's own stall (it blamed the planner,
    'vanished', with 412 deadline misses as the clock raced to catch up) and records the agents' leaves."""
    run = launched(short_drones, "--clock", "realtime")
    run.wait_for(lambda p: p.t_s > 1.0)
    sim = _pids_of(run.run, " sim ")[0]
    os.kill(sim, signal.SIGSTOP)
    try:
        time.sleep(5.0)  # the fault's length (nothing to wait for: the simhost is stopped)
    finally:
        os.kill(sim, signal.SIGCONT)
    code, report = run.finish(timeout_s=60.0)
    assert code == 1 and report["status"] == "failed", (code, report["failure"])
    assert report["failure"].startswith("the simhost itself stalled for ") and "past the 1 s lease" in \
        report["failure"], report["failure"]
    stalled_s = float(report["failure"].split("stalled for ")[1].split(" s")[0])
    assert 4.0 <= stalled_s <= 30.0, report["failure"]
    assert {e["id"] for e in report["events"] if e["kind"] == "leave"} == {"d1", "d2", "d3"}, report["events"]
    assert report["deadline_misses"] <= 10, report["deadline_misses"]


def test_an_agent_that_dies_in_start_up_fails_the_run_at_once_with_its_last_words(launched, short_drones):
    """d2's agent killed before the first tick: the run fails within seconds naming it and its log (it waited out
    the simhost's 120 s start timeout: 'd2 did not come up within 120 s')."""
    start = time.monotonic()
    run = launched(short_drones)
    victims: list[int] = []
    while not victims and time.monotonic() - start < 30.0:
        victims = _pids_of(run.run, "--id d2")
    assert victims, "agent d2 never started"
    os.kill(victims[0], signal.SIGKILL)
    code, report = run.finish(timeout_s=60.0)
    assert code == 1 and report["status"] == "failed", (code, report["failure"])
    assert report["failure"].startswith("not started: agent-d2 exited (code -9)"), report["failure"]
    assert "agent-d2.log" in report["failure"] and time.monotonic() - start < 60.0


def test_a_peer_that_exits_0_in_start_up_is_not_a_start_failure_and_one_that_dies_is(tmp_path):
    """A peer exits 0 when the simhost has ended the run: a short mission on a loaded machine can end before the
    launcher has heard a progress message past tick 0, and was reported 'not started: planner exited (code 0)'."""
    from cooplift.app.launcher import Child, failed_in_startup

    def child(name: str, code: int | None) -> Child:
        script = "import time; time.sleep(60)" if code is None else f"raise SystemExit({code})"
        proc = subprocess.Popen([sys.executable, "-c", script], start_new_session=True)
        if code is not None:
            proc.wait(timeout=30)
        return Child(name, proc, tmp_path / f"{name}.log")

    done, flying, sim = child("planner", 0), child("agent-d1", None), child("sim", 1)
    crashed = child("agent-d2", 3)
    try:
        assert failed_in_startup([sim, done, flying]) is None  # (the simhost's own exit is handled apart)
        assert failed_in_startup([sim, done, flying, crashed]) is crashed
    finally:
        reap(flying.proc)


@pytest.fixture
def full_disk(tmp_path):
    """A 64 KiB tmpfs, filled to its last 12 KiB (room for the logs, not for a report or a trace)."""
    where = tmp_path / "full"
    where.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(where)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here (needs root): {mounted.stderr.strip()}")
    try:
        (where / "filler").write_bytes(b"\0" * (64 - 12) * 1024)
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def test_a_completed_run_on_a_full_disk_keeps_its_report_in_one_fallback_place_and_exits_0(full_disk, tmp_path,
                                                                                           short_drones):
    """--out on a full disk, with --trace: the simhost's report goes to the one fallback place (the temporary
    folder, named by the run), the launcher finds it there and says so, nothing is left half-written, exit 0 (it
    was exit 1 with the launcher's 'lost simhost' report overwriting the real one, and exit 3 on the trace)."""
    spare = tmp_path / "spare"
    spare.mkdir()
    port = free_port()
    run = f"f{os.getpid()}-{port}"
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(short_drones), "--trace", "--quiet",
                           "--out", str(full_disk / "run"), "--listen", f"tcp/127.0.0.1:{port}", "--run", run],
                          capture_output=True, text=True, timeout=180, env={**os.environ, "TMPDIR": str(spare)})
    kept = spare / f"cooplift-report-{run}.json"
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"the report is at {kept}" in done.stderr and "internal error" not in done.stderr, done.stderr
    report = json.loads(kept.read_text())
    assert report["ok"] and report["status"] == "completed" and report["processes"], report["failure"]
    assert [p.name for p in spare.iterdir()] == [kept.name]  # one fallback, no second copy
    assert not list(full_disk.rglob("*.tmp")) and not (full_disk / "run" / "report.json").exists()
    assert not processes_of(run)


def _zombie(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


def test_a_scheduled_joiner_with_a_negative_start_joins_a_distributed_run(launched, tmp_path, short_drones):
    """The launcher hands the joiner `--start -1.5,-1.0,0.0`: argparse (< 3.13) took "-1.5,..." for an option and the
    agent died with "expected one argument", so the joiner never came (the run failed after 60 s)."""
    text = short_drones.read_text()
    text += '\n[[events]]\nat = 3.0\njoin = { id = "d4", start = [-1.5, -1.0, 0.0] }\n'
    path = tmp_path / "negative-joiner.toml"
    path.write_text(text)
    code, report = launched(path).finish()
    assert code == 0, report["failure"]
    assert ("join", "d4") in [(e["kind"], e.get("id")) for e in report["events"]]
    assert report["drones"]["d4"]["joined_at_s"] == 3.0


def test_an_agent_takes_a_start_with_negative_coordinates():
    from cooplift.app.cli import _parser

    assert _parser().parse_args(["agent", "--id", "d5", "--start", "-1,2,0"]).start == (-1.0, 2.0, 0.0)
    assert _parser().parse_args(["goal", "-1,-2,1", "-.5,0,1"]).waypoints == [(-1.0, -2.0, 1.0), (-0.5, 0.0, 1.0)]


def test_a_busy_port_is_refused_before_anything_starts(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = cli("run", str(SCENARIOS / "paper.toml"), "--listen", f"tcp/127.0.0.1:{port}", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "--listen" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("args,needle", [
    (["agent", "--id", "Bad!"], "--id"),
    (["agent", "--id", "d9", "--start", "1,2"], "--start"),
    (["goal", "1,1,nan"], "X,Y,Z"),
    (["sim", "nope.toml"], "nope.toml"),
    (["run", "x.toml", "--run", "BAD RUN"], "--run"),
    (["view"], "nothing to do"),
    (["view", "--stream", "http://h:1/x"], "--stream"),
    (["view", "--rrd", str(ROOT / "pyproject.toml" / "x.rrd")], "--rrd"),
    (["view", "--web-port", "70000", "--viewer", "web"], "--web-port"),
])
def test_role_commands_refuse_bad_arguments_in_one_line(args, needle):
    r = cli(*args)
    assert r.returncode == 2 and needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_a_run_that_loses_the_race_for_its_port_exits_2_like_the_port_check(short_drones, tmp_path, monkeypatch,
                                                                            capsys):
    """The port was free when checked and taken before the simhost listened (another run won the race): the same
    exit 2 and one line as the check gives (it was exit 1, 'the run did not complete'), pointing at the log."""
    from cooplift.app import launcher
    from cooplift.app.cli import main

    port = free_port()
    with open_session(ZenohOptions(run="the-winner", listen=(f"tcp/127.0.0.1:{port}",)), router=True):  # won it
        monkeypatch.setattr(launcher, "endpoint_problem", lambda endpoint: None)  # the check saw it free
        code = main(["run", str(short_drones), "--quiet", "--listen", f"tcp/127.0.0.1:{port}",
                     "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, (code, err)
    assert err.startswith(f"cooplift: error: cannot listen on tcp/127.0.0.1:{port}") and "sim.log" in err, err


def _rss_mb(pid: int) -> float:
    line = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("VmRSS"))
    return int(line.split()[1]) / 1024


def test_ten_10_mb_payloads_leave_the_simhost_as_it_was(tmp_path):
    """From a stranger's session with Zenoh's defaults (shared memory on): ten 10 MB payloads on a key the simhost
    reads are dropped by its transport (over 2 MiB), and its memory stays as it was (they kept +31-48 MB for good);
    the small bad message sent after them is rejected and counted as any."""
    import zenoh

    sim, port, run, report = _lone_simhost(tmp_path, "m", stdout=subprocess.DEVNULL)
    try:
        conf = zenoh.Config()
        for key, value in (("mode", "client"), ("scouting/multicast/enabled", False),
                           ("connect/endpoints", [f"tcp/127.0.0.1:{port}"])):
            conf.insert_json5(key, json.dumps(value))
        lines: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=lambda: [lines.put(ln) for ln in sim.stderr], daemon=True).start()
        before, small = _rss_mb(sim.pid), 0
        with zenoh.open(conf) as stranger:
            for _ in range(10):
                stranger.put(Keys(run).cmd("d1"), os.urandom(10_000_000))
            end = time.monotonic() + 60.0
            while time.monotonic() < end:  # a small bad one, until the simhost says it rejected it (the sender's
                small += 1  # congestion control may drop one queued behind the big ones)
                stranger.put(Keys(run).cmd("d1"), b"\x00" * 1000, congestion_control=zenoh.CongestionControl.BLOCK)
                try:
                    if "rejected message on" in lines.get(timeout=1.0):
                        break
                except queue.Empty:
                    continue
            else:
                raise AssertionError("the simhost never rejected the small bad message")
        grown = _rss_mb(sim.pid) - before
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=60)
    finally:
        reap(sim)
    assert grown < 10.0, f"the simhost kept +{grown:.1f} MB"
    assert 1 <= json.loads(report.read_text())["rejected_messages"] <= small  # the big ones never reached it


def test_a_rigid_payload_flies_distributed_to_the_local_runs_very_numbers(launched, local_report):
    """payloads/box-join.toml as separate processes (the joiner's agent started at its time, its hook named in the
    planner's event and tied by the simhost): every figure of the report, the box's tilt and attitude included,
    equals the --local run's to the last bit."""
    path = ROOT / "scenarios" / "payloads" / "box-join.toml"
    run = launched(path)
    code, report = run.finish()
    assert code == 0, report["failure"]
    assert report["box"]["tilt_max_deg"] > 0 and len(report["box"]["final_attitude"]) == 4
    assert_same_flight(report, local_report(path), exact=True)
