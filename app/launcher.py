"""The launcher of a distributed run: a simhost, a planner and one agent process per drone (a scenario's joiners
each started as its own agent at its time), the progress display, the report, and no orphans, ever.

Every child runs in its own process group and dies with the launcher (PR_SET_PDEATHSIG, set by the child itself);
the launcher waits on liveliness and messages, never on sleeps, and on any exit stops the simhost first (so it
writes its report), then every other group: SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from msgspec.structs import replace

from cooplift import wire
from cooplift.ports import free_port
from cooplift.report import EXIT_CODES, BoxReport, Outcome, Percentiles, Report, Status, fallback_path, read_report
from cooplift.scenario import Scenario
from cooplift.wire import Clock, Keys, Progress
from cooplift.zconfig import DEFAULT_ENDPOINT, ZenohOptions, ZenohSetupError, open_session

PARENT_ENV = "COOPLIFT_PARENT_PID"  # set for children: they arrange to die with the launcher
STOP_GRACE_S = 3.0

# A bridge the launcher starts beside its emulated vehicle waits for the vehicle's heartbeat as long as the simhost
# waits for its team: the vehicle is a Python start, a numba load and a physics warm-up, which beside a CPU hog took
# longer than the bridge's own 10 s (the bridge gave up and the run failed to start)
VEHICLE_START_S = 120.0


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    log: Path
    peak_rss_mb: float | None = None  # VmHWM, sampled while it runs

    def sample_rss(self) -> None:
        try:
            status = Path(f"/proc/{self.proc.pid}/status").read_text()
        except OSError:
            return
        for line in status.splitlines():
            if line.startswith("VmHWM:"):
                self.peak_rss_mb = max(self.peak_rss_mb or 0.0, int(line.split()[1]) / 1024)


@dataclass
class Launch:
    """One distributed run: its settings and its children."""

    scenario: Scenario
    scenario_path: Path
    report_path: Path  # the simhost writes the report here
    logs: Path  # one log file per child
    clock: Clock = "lockstep"
    speed: float | None = None  # simulated seconds per wall second (realtime: default 1; lockstep: at most)
    endpoint: str = DEFAULT_ENDPOINT
    run: str = field(default_factory=lambda: new_run_id())
    deadline_ms: float = 2000.0
    trace_path: Path | None = None
    rrd_path: Path | None = None  # a `cooplift view` process records the run here,
    stream_url: str | None = None  # and/or streams it to the rerun viewer listening here
    via_mavlink: bool = False  # each agent flies its drone through a bridge and an emulated vehicle on MAVLink
    external: tuple[str, ...] = ()  # drones the simhost does not fly: each an emulated vehicle with its own physics
    # (the stand-in for a real aircraft), reached through a bridge that stamps its states with the mission's ticks
    secure: str | None = None  # TLS with mutual authentication and access rules, with these certificates
    agent_endpoints: dict[str, str] = field(default_factory=dict)  # an agent that connects elsewhere (a bad link)
    agent_args: dict[str, tuple[str, ...]] = field(default_factory=dict)  # more flags for an agent (a fault)
    children: list[Child] = field(default_factory=list)
    report_found_at: Path | None = None  # where the simhost's report was (report_path, or its fallback place)
    refused: str | None = None  # the simhost refused its input at start (exit 2: a port taken since the check)
    stopped_by: str | None = None  # the signal that stopped the launcher in teardown (after the mission ended)

    def _spawn(self, name: str, *args: str) -> Child:
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        env = {**os.environ, PARENT_ENV: str(os.getpid())}
        with open(log, "wb") as out:
            proc = subprocess.Popen([sys.executable, "-m", "cooplift", *args], stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=subprocess.STDOUT, env=env, start_new_session=True)
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def _zenoh_args(self) -> list[str]:
        return ["--run", self.run, "--connect", self.endpoint, *self._secure_args()]

    def _secure_args(self) -> list[str]:
        return ["--secure", self.secure] if self.secure else []

    def start_sim(self) -> Child:
        args = ["sim", str(self.scenario_path), "--run", self.run, "--listen", self.endpoint, *self._secure_args(),
                "--clock", self.clock,
                "--deadline-ms", repr(self.deadline_ms), "--report", str(self.report_path), "--quiet"]
        if self.speed is not None:
            args += ["--speed", repr(self.speed)]
        if self.trace_path is not None:
            args += ["--trace", str(self.trace_path)]
        if self.via_mavlink:
            args += ["--via-mavlink"]
        for drone_id in self.external:
            args += ["--external", drone_id]
        return self._spawn("sim", *args)

    def start_planner(self) -> Child:
        return self._spawn("planner", "planner", "--scenario", str(self.scenario_path), *self._zenoh_args())

    def start_view(self) -> Child:
        args = (["--rrd", str(self.rrd_path)] if self.rrd_path else []) + \
               (["--stream", self.stream_url] if self.stream_url else [])
        return self._spawn("view", "view", *args, *self._zenoh_args())

    def start_drone(self, drone_id: str, start=None) -> None:
        """A drone's agent and, --via-mavlink, its emulated vehicle and its bridge on a UDP port of their own."""
        if drone_id in self.external:
            port = free_port("udp")
            self._spawn(f"vehicle-{drone_id}", "vehicle", "--id", drone_id, "--mavlink", f"udpin:127.0.0.1:{port}",
                        "--standalone", str(self.scenario_path))
            self._spawn(f"bridge-{drone_id}", "bridge", "--id", drone_id, "--mavlink", f"udpout:127.0.0.1:{port}",
                        "--arm", "--stamp", "ref", "--connect-timeout", repr(VEHICLE_START_S), *self._zenoh_args())
        elif self.via_mavlink:
            port, sysid = free_port("udp"), len([c for c in self.children if c.name.startswith("vehicle-")]) + 1
            wait_ms = 500.0 if self.clock == "lockstep" else \
                500.0 * self.scenario.sim.control_dt / (self.speed or 1.0)
            self._spawn(f"vehicle-{drone_id}", "vehicle", "--id", drone_id, "--mavlink", f"udpin:127.0.0.1:{port}",
                        "--sysid", str(sysid), "--setpoint-wait-ms", repr(wait_ms), *self._zenoh_args())
            self._spawn(f"bridge-{drone_id}", "bridge", "--id", drone_id, "--mavlink", f"udpout:127.0.0.1:{port}",
                        "--sysid", str(sysid), "--arm", "--stamp", "vehicle", "--connect-timeout",
                        repr(VEHICLE_START_S), *self._zenoh_args())
        self.start_agent(drone_id, start)

    def start_agent(self, drone_id: str, start=None) -> Child:
        args = ["agent", "--id", drone_id, "--run", self.run, "--connect",
                self.agent_endpoints.get(drone_id, self.endpoint), *self._secure_args()]
        if start is not None:
            args += ["--start", ",".join(repr(float(c)) for c in start)]
        return self._spawn(f"agent-{drone_id}", *args, *self.agent_args.get(drone_id, ()))

    def stop(self) -> None:
        """Stop every child: the simhost first (SIGINT: it ends the run and writes its report), then the rest."""
        sim = next((c for c in self.children if c.name == "sim"), None)
        if sim is not None and sim.proc.poll() is None:
            _signal_group(sim.proc, signal.SIGINT)
            _wait(sim.proc, STOP_GRACE_S)
        for c in self.children:
            if c.proc.poll() is None:
                _signal_group(c.proc, signal.SIGTERM)
        end = time.monotonic() + STOP_GRACE_S
        for c in self.children:
            _wait(c.proc, max(end - time.monotonic(), 0.05))
        for c in self.children:  # whatever is left, and any grandchild in the group
            _signal_group(c.proc, signal.SIGKILL)
            c.proc.wait()

    def processes(self) -> dict[str, dict]:
        """Each child's pid and peak resident memory [MB] (for the report)."""
        return {c.name: {"pid": c.proc.pid, "peak_rss_mb": c.peak_rss_mb} for c in self.children}


def new_run_id() -> str:
    """A run id of this moment and this process (the key prefix cooplift/<run>/, and the report's fallback name)."""
    return datetime.now().strftime("run-%Y%m%d-%H%M%S-") + str(os.getpid())


def processes_of(run: str) -> list[int]:
    """Live processes started for this run (their command line names it): none may outlive it."""
    out = subprocess.run(["pgrep", "-f", "--", f"--run {run}"], capture_output=True, text=True).stdout
    return [int(p) for p in out.split() if int(p) != os.getpid()]


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _wait(proc: subprocess.Popen, timeout_s: float) -> None:
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        pass


def endpoint_problem(endpoint: str) -> str | None:
    """Why the simhost could not listen on a tcp/HOST:PORT endpoint (None if it can, or if it is not tcp)."""
    if not endpoint.startswith("tcp/"):
        return None
    host, _, port = endpoint[4:].rpartition(":")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host.strip("[]") else socket.AF_INET) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the router will: TIME_WAIT is no obstacle
            s.bind((host.strip("[]"), int(port)))
            s.listen()
    except (OSError, ValueError) as exc:
        return f"cannot listen on {endpoint}: {getattr(exc, 'strerror', None) or exc} (is another run using it?)"
    return None


def fly(launch: Launch, on_progress=None) -> tuple[Report | None, str | None]:
    """Run the mission; returns (the simhost's report or None, why there is none). on_progress(Progress) is
    called for each progress message. Every child is gone when this returns."""
    progress: queue.SimpleQueue = queue.SimpleQueue()
    joiners = {e.join.id: e.join.start for e in launch.scenario.events}
    interrupted: KeyboardInterrupt | None = None  # what stopped the launcher (Ctrl-C, SIGTERM, SIGHUP)
    report_paths = (launch.report_path, fallback_path(launch.run))  # where asked, or else its one fallback place
    for path in report_paths:
        path.unlink(missing_ok=True)  # only this run's simhost may write what we return
    last = None  # (the newest Progress, the wall time of the first)
    flying = False  # the first tick has been flown: a child that dies now is the simhost's to handle (a leave)
    not_started = None  # why the run could not start: a child of the team died in start-up
    recorded = launch.rrd_path is not None or launch.stream_url  # a recorder is up before the team and the clock
    try:
        sim = launch.start_sim()  # the team only once it is up: started beside it, eight agents' imports slowed
        # its start past the clients' 10 s connect timeout (bench swarm, the external-vehicle test)
        threading.Thread(target=lambda: (sim.proc.wait(), progress.put(("exit", None))), daemon=True).start()  # (the
        # loop below then sees the simhost's exit at once, not at its next 0.25 s poll)
        with open_session(ZenohOptions(run=launch.run, connect=(launch.endpoint,), secure=launch.secure)) as z:
            keys = Keys(launch.run)
            keep = [  # noqa: F841 (kept for the session's life)
                z.declare_subscriber(keys.progress, lambda s: progress.put(("progress", s.payload.to_bytes()))),
                z.liveliness().declare_subscriber(keys.alive_sim, lambda s: progress.put(("sim", None)),
                                                  history=True),
                z.liveliness().declare_subscriber(keys.alive_views,
                                                  lambda s: progress.put(("view", None)), history=True),
            ]
            if not _wait_for(progress, "sim", sim.proc, 60.0):
                _refused(launch, sim)
                return None, _died("the simhost", sim)
            view = None
            if recorded:  # from tick 0: up before the team and the clock
                view = launch.start_view()
                if not _wait_for(progress, "view", view.proc, 60.0):
                    return None, _died("the recorder (cooplift view)", view)
            _start_team(launch)
            while sim.proc.poll() is None:
                dead = None if flying else failed_in_startup(launch.children)
                if dead is not None:  # the simhost would wait its whole start timeout for it
                    not_started = f"not started: {_died(dead.name, dead)}"
                    break
                try:
                    kind, payload = progress.get(timeout=0.25)
                except queue.Empty:
                    continue
                if kind != "progress":
                    continue
                for c in launch.children:  # peak memory only grows: a sample now and then finds it
                    c.sample_rss()
                msg, _ = wire.decode(Progress, payload)
                if msg is None:
                    continue
                last = (msg, last[1] if last else time.perf_counter())
                flying |= msg.tick > 0
                for drone_id in msg.awaiting:  # a scheduled joiner's time has come: its own agent process
                    if drone_id in joiners:
                        launch.start_drone(drone_id, joiners.pop(drone_id))
                if on_progress is not None:
                    on_progress(msg)
            if view is not None:  # it writes the end of the recording once the simhost is gone
                _wait(view.proc, 30.0)
    except KeyboardInterrupt as exc:
        interrupted = exc
    except ZenohSetupError as exc:  # our own session: the simhost may have refused its input meanwhile
        _stop_all(launch)
        _refused(launch, sim)
        return None, str(exc)
    finally:
        late = _stop_all(launch)  # (a signal that came meanwhile: obeyed once every child is stopped)
    if interrupted is None and late is not None and not_started is not None:  # the run had already failed: its
        launch.stopped_by = getattr(late, "signal_name", "SIGINT")  # report stands
    interrupted = interrupted or late
    signal_name = getattr(interrupted, "signal_name", "SIGINT")
    launch.report_found_at = next((p for p in report_paths if p.is_file()), None)
    if not_started is not None and (interrupted is None or launch.stopped_by):  # the simhost, stopped by us,
        return _not_started(launch, sim, last, not_started), None  # reported an interruption: say why it was
    if launch.report_found_at is None:
        if last is None:
            if interrupted is not None:  # stopped before the flight began: nothing was measured
                raise interrupted
            return None, _died("the simhost", sim)
        report = lost_sim_report(launch, sim, *last)
        if interrupted is not None:  # we stopped it, and the simhost wrote nothing: say both
            stopped = Outcome.interrupted(signal_name, last[0].t_s)
            report = report.ended(stopped._replace(failure=f"{stopped.failure}; {report.failure}"))
        return report, None
    report = replace(read_report(launch.report_found_at), processes=launch.processes())
    if interrupted is not None and report.status == Status.INTERRUPTED:  # our stop (SIGINT) ended it: say why
        report = report.ended(Outcome.interrupted(signal_name, report.sim_time_s))
    elif interrupted is not None:  # in teardown: the mission had ended, its report stands; the command was stopped
        launch.stopped_by = signal_name
    return report, None


def _stop_all(launch: Launch) -> KeyboardInterrupt | None:
    """Stop every child, to the end even when a signal comes meanwhile (a stop cut short by one left the team
    running and the report unwritten); returns that signal, to be obeyed after."""
    try:
        launch.stop()
    except KeyboardInterrupt as exc:
        launch.stop()  # (the handler ignores any further signal: this one runs to its end)
        return exc
    return None


def _start_team(launch: Launch) -> None:
    """The planner and the initial team (their agents and, --via-mavlink, their vehicles and bridges)."""
    launch.start_planner()
    for d in launch.scenario.drones:
        launch.start_drone(d.id)


def failed_in_startup(children: list[Child]) -> Child | None:
    """A child of the team that has died, before the flight began as far as the launcher has heard. Exit 0 is not
    one: a peer exits 0 when the simhost has ended the run, and a short mission on a loaded machine ends before the
    launcher has read a progress message past tick 0 (reported 'not started: planner exited (code 0)', 2 and 3 runs in
    12 of a 2 s, 16-drone mission beside stress-ng); the simhost's own exit then says how the run ended."""
    return next((c for c in children if c.name not in ("sim", "view") and c.proc.poll() not in (None, 0)), None)


def _not_started(launch: Launch, sim: Child, last, failure: str) -> Report:
    """The report of a run whose team did not come up: the simhost's (or, without one, the launcher's account),
    failed with the reason."""
    if launch.report_found_at is not None:
        report = read_report(launch.report_found_at)
    else:
        report = lost_sim_report(launch, sim, *(last or (Progress(tick=0, t_s=0.0, phase="gather", waypoint=0,
                                                                 waypoints_total=0, drones=0), 0.0)))
    return replace(report.ended(Outcome.failed(failure)), processes=launch.processes())


def lost_sim_report(launch: Launch, sim: Child, progress: Progress, wall0: float) -> Report:
    """The report of a run whose simhost died before writing its own: what the launcher saw of it (the last
    progress), the failure, and null for every figure only the simhost measured (nothing is made up)."""
    code = sim.proc.poll()
    how = f"killed by {signal.Signals(-code).name}" if code is not None and code < 0 else f"exited (code {code})"
    n = progress.waypoints_total
    failure = (f"the simhost (pid {sim.proc.pid}) {how} at t = {progress.t_s:.1f} s, in {progress.phase}, before "
               f"waypoint {min(progress.waypoint + 1, n)} of {n}: the run ended there; every agent left with it and "
               f"no figure was measured after it (log: {sim.log})")
    box = BoxReport(waypoint_errors_m=[], virtual=True) if launch.scenario.payload is None else \
        BoxReport(waypoint_errors_m=[], max_height_m=None, final_position_m=None, landed=None)
    return Report(
        scenario=launch.scenario.name, mode="distributed", clock=launch.clock, ok=False, failure=failure,
        status=Status.FAILED, signal=None, sim_time_s=progress.t_s, wall_time_s=time.perf_counter() - wall0,
        realtime_factor=None, waypoints_reached=progress.waypoint, waypoints_total=n, box=box, drones={},
        min_separation_m=None, solve_ms=Percentiles(), solver_fallbacks=None, deadline_misses=None,
        rejected_messages=None, events=[], final_state=None, processes=launch.processes(), reported_by="launcher")


def _wait_for(q: queue.SimpleQueue, kind: str, proc: subprocess.Popen, timeout_s: float) -> bool:
    """Wait for a message of this kind while the process lives."""
    end = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < end:
        try:
            if q.get(timeout=0.2)[0] == kind:
                return True
        except queue.Empty:
            pass
    return False


def _refused(launch: Launch, sim: Child) -> None:
    """The simhost exited 2 in start-up (a bad input, as a check before would say: a port taken since): keep why."""
    if sim.proc.poll() == EXIT_CODES[Status.BAD_INPUT]:
        launch.refused = _last_line(sim.log)


def _died(what: str, child: Child) -> str:
    last = _last_line(child.log)
    return f"{what} exited (code {child.proc.poll()}){f': {last}' if last else ''} (log: {child.log})"


def _last_line(log: Path) -> str:
    lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()] if log.is_file() else []
    return lines[-1] if lines else ""


def die_with_parent() -> None:
    """In a child of the launcher: die when it dies (Linux PR_SET_PDEATHSIG), and at once if it already has."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    if os.getppid() != int(parent):
        os._exit(1)
