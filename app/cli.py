"""The `cooplift` command line (CONTRACT.md). Parsing and exit codes live here; the work lives elsewhere."""

from __future__ import annotations

import argparse
import math
import os
import re
import signal
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NoReturn, get_args

from cooplift.bridge.options import Autopilot, OnStale, Stamp
from cooplift.report import EXIT_CODES, Report, Status, encode_report, exit_code
from cooplift.scenario import DEFAULT_SCENARIO, Scenario, ScenarioError, load_scenario, summary
from cooplift.wire import Clock

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL = (EXIT_CODES[s] for s in (  # interrupted: 128 + N
    Status.COMPLETED, Status.FAILED, Status.BAD_INPUT, Status.INTERNAL))  # one table: cooplift.report


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad arguments as one line and exit 2, and reads -1,2,0 as a value, not an option."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        # Python < 3.13 takes only "-1" or "-1.5" for a negative number, so `--start -1.5,-1,0` was "expected one
        # argument"; no option of ours starts with a digit: anything like -1 or -.5 is a value (as 3.13 does).
        self._negative_number_matcher = re.compile(r"^-\.?\d")

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _vec3(text: str) -> tuple[float, float, float]:
    """X,Y,Z in metres -> three finite floats (argparse turns the ValueError into a one-line error)."""
    parts = text.split(",")
    try:
        v = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y,Z (three numbers in metres)") from None
    if len(v) != 3 or not all(math.isfinite(c) for c in v):
        raise argparse.ArgumentTypeError(f"{text!r} is not X,Y,Z (three finite numbers in metres)")
    return v  # type: ignore[return-value]


def _finite(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def _nonnegative(text: str) -> float:
    if (v := _finite(text)) < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number >= 0")
    return v


def _positive(text: str) -> float:
    if (v := _finite(text)) <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive number")
    return v


def _run_id(text: str) -> str:
    from cooplift.wire import check_run

    problem = None if text == "*" else check_run(text)
    if problem:
        raise argparse.ArgumentTypeError(problem)
    return text


def _zenoh_flags(p: argparse.ArgumentParser, run_default: str) -> None:
    """The flags of every role process: its log level and its Zenoh session."""
    from cooplift.logs import LEVELS

    p.add_argument("--log-level", choices=LEVELS, default="info", help="what its log shows (default info)")
    z = p.add_argument_group("zenoh")
    z.add_argument("--run", type=_run_id, default=run_default,
                   help=f"run id: keys live under cooplift/<run>/ (default {run_default!r}"
                        + (", any run found" if run_default == "*" else "") + ")")
    z.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.5:7447 (default tcp/127.0.0.1:7447)")
    z.add_argument("--zenoh-config", metavar="FILE", help="Zenoh's own JSON5 config, the base for the flags")
    z.add_argument("--multicast", action="store_true", help="turn Zenoh's multicast scouting on (off by default)")
    z.add_argument("--secure", metavar="DIR", help="Zenoh over TLS with mutual authentication and access rules, "
                                                  "with the certificates `cooplift certs DIR` made")


def _port(text: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port (1-65535)")
    return int(text)


def _viewer_flags(p: argparse.ArgumentParser) -> None:
    from cooplift.viewer.serve import GRPC_PORT, WEB_PORT

    g = p.add_argument_group("viewer")
    g.add_argument("--viewer", choices=["none", "spawn", "web"], default="none",
                   help="spawn: the native rerun viewer (needs a display); web: the web viewer on 127.0.0.1, "
                        "kept up after the run until Ctrl-C")
    g.add_argument("--web-port", type=_port, default=WEB_PORT, help=f"--viewer web: the page's port ({WEB_PORT})")
    g.add_argument("--grpc-port", type=_port, default=GRPC_PORT,
                   help=f"the viewer's port the run streams to ({GRPC_PORT})")


def _sysid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a MAVLink system id (1-255)") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"{v} is not a MAVLink system id (1-255)")
    return v


def _mavlink_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("MAVLink")
    g.add_argument("--mavlink", required=True, metavar="URL",
                   help="as pymavlink takes it: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT, /dev/ttyACM0,57600")
    g.add_argument("--sysid", type=_sysid, default=1, help="the vehicle's MAVLink system id (1)")
    g.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing: 32 bytes, raw or as 64 hex digits; "
                                                          "unsigned and wrongly signed frames are then refused")


def _run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=get_args(Clock), default="lockstep")
    p.add_argument("--speed", type=_positive, default=None,
                   help="simulated seconds per wall second: realtime paces at it (default 1); lockstep goes no faster "
                        "(default: as fast as every command comes), still waiting for each")
    p.add_argument("--deadline-ms", type=_positive, default=2000.0,
                   help="lockstep: how long a tick waits for the plan and every command before stepping anyway")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cooplift", description="Cooperative aerial lifting with decentralised MPC.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    demo = sub.add_parser("demo", help="the paper's lift with a fourth drone joining mid-flight, one process each")
    demo.add_argument("--out", help="run folder (default runs/<timestamp>)")
    _viewer_flags(demo)
    demo.add_argument("--local", action="store_true", help="one process, same math")
    demo.add_argument("--listen", metavar="ENDPOINT", help="the simhost's endpoint (default tcp/127.0.0.1:7447)")

    check = sub.add_parser("check", help="validate a scenario and print its summary")
    check.add_argument("scenario")

    run = sub.add_parser("run", help="run a scenario (one process per drone over Zenoh unless --local)")
    run.add_argument("scenario")
    run.add_argument("--local", action="store_true", help="one process, same math")
    run.add_argument("--external", action="append", default=[], metavar="ID",
                     help="fly this drone as a vehicle the simhost does not own: an emulated PX4 with physics of its "
                          "own behind a bridge, as a real aircraft would be (realtime clock, no payload); repeatable")
    run.add_argument("--via-mavlink", action="store_true",
                     help="a MAVLink bridge and an emulated PX4-style vehicle between every agent and its drone")
    _run_flags(run)
    run.add_argument("--report", help="report path (default OUT/report.json)")
    run.add_argument("--rrd", help="rerun recording path")
    _viewer_flags(run)
    run.add_argument("--out", help="run folder (default runs/<timestamp>)")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    run.add_argument("--trace", action="store_true",
                     help="also save per-tick time series to OUT/trace.npz and a plot to OUT/summary.png")
    run.add_argument("--listen", metavar="ENDPOINT", help="the simhost's endpoint (default tcp/127.0.0.1:7447)")
    run.add_argument("--run", type=_run_id, help="run id (default run-<time>-<pid>)")
    run.add_argument("--secure", metavar="DIR", help="every role over TLS with mutual authentication and access "
                                                    "rules, with the certificates `cooplift certs DIR` made")

    sim = sub.add_parser("sim", help="the simulation host alone: world, clock, join desk (a Zenoh router)")
    sim.add_argument("scenario")
    _run_flags(sim)
    sim.add_argument("--report", help="write the report here when the run ends")
    sim.add_argument("--trace", metavar="PATH", help="write the per-tick time series here (.npz)")
    sim.add_argument("--start-timeout", type=_positive, default=120.0,
                     help="seconds to wait for the planner and the initial team")
    sim.add_argument("--join-timeout", type=_positive, default=60.0,
                     help="lockstep: seconds the clock waits at a scheduled join for that joiner to ask")
    sim.add_argument("--quiet", action="store_true", help="no closing table")
    sim.add_argument("--external", action="append", default=[], metavar="ID",
                     help="a drone the simhost does not fly (a real aircraft: its bridge publishes its state; "
                          "realtime clock, no payload); repeatable")
    sim.add_argument("--via-mavlink", action="store_true",
                     help="every drone is flown by an emulated vehicle over MAVLink: truth to drone/<id>/truth, rotor "
                          "forces from drone/<id>/actuators")
    _zenoh_flags(sim, "default")

    planner = sub.add_parser("planner", help="the motion planner alone")
    planner.add_argument("--scenario", help="scenario file (default: the one the simhost is flying)")
    _zenoh_flags(planner, "*")

    agent = sub.add_parser("agent", help="one drone's controller; joins the running mission")
    agent.add_argument("--id", required=True, help="drone id, [a-z0-9_-]{1,32}")
    agent.add_argument("--start", type=_vec3, help="X,Y,Z [m] where the drone stands (a drone not in the scenario)")
    agent.add_argument("--slow-ms", type=_nonnegative, default=0.0,
                       help="fault injection: make every step this much slower [ms] (default 0)")
    _zenoh_flags(agent, "*")

    view = sub.add_parser("view", help="watch or record a running mission with the rerun viewer")
    view.add_argument("--rrd", help="write the recording here (.rrd; open it with `rerun FILE`)")
    view.add_argument("--stream", metavar="URL",
                      help="stream to a rerun viewer already listening there, e.g. rerun+http://127.0.0.1:9876/proxy")
    _viewer_flags(view)
    _zenoh_flags(view, "*")

    goal = sub.add_parser("goal", help="new box waypoints for the running mission")
    goal.add_argument("waypoints", nargs="+", type=_vec3, metavar="X,Y,Z")
    _zenoh_flags(goal, "*")

    bridge = sub.add_parser("bridge", help="one drone's MAVLink bridge: its agent's commands -> an autopilot's "
                                           "setpoints, its telemetry -> the drone's state")
    bridge.add_argument("--id", required=True, help="drone id, [a-z0-9_-]{1,32}")
    _mavlink_flags(bridge)
    bridge.add_argument("--autopilot", choices=get_args(Autopilot), default="px4",
                        help="PX4 (OFFBOARD) or ArduPilot (GUIDED_NOGPS; set GUID_OPTIONS bit 3 so thrust is thrust)")
    bridge.add_argument("--arm", action="store_true", help="arm the vehicle once it is in OFFBOARD / GUIDED_NOGPS")
    bridge.add_argument("--on-stale", choices=get_args(OnStale), default="none",
                        help="what to command when the agent's commands stop for 0.5 s (the stream stops anyway)")
    bridge.add_argument("--stamp", choices=get_args(Stamp), default="ref",
                        help="tick of each state: from the drone's references, the mission clock (ref, for a real "
                             "autopilot), or from the vehicle's time_boot_ms (vehicle: the emulated vehicle's clock "
                             "is the simulation's)")
    bridge.add_argument("--connect-timeout", type=_positive, default=10.0,
                        help="seconds to wait for the vehicle's heartbeat (10)")
    _zenoh_flags(bridge, "*")

    vehicle = sub.add_parser("vehicle", help="an emulated PX4-style vehicle on MAVLink, flying the simhost's drone "
                                             "(or, with --standalone, a world of its own)")
    vehicle.add_argument("--id", required=True, help="drone id, [a-z0-9_-]{1,32}")
    _mavlink_flags(vehicle)
    vehicle.add_argument("--standalone", metavar="SCENARIO",
                         help="fly this scenario's drone --id alone, paced by the wall clock, without a simhost")
    vehicle.add_argument("--setpoint-wait-ms", type=_positive, default=500.0,
                         help="how long a tick waits for the setpoint that answers its telemetry (500)")
    _zenoh_flags(vehicle, "*")

    certs = sub.add_parser("certs", help="a CA and one certificate per role for --secure (TLS + access rules)")
    certs.add_argument("folder")
    certs.add_argument("--scenario", help="a certificate for each of its drones and joiners (default: d1..d8)")
    certs.add_argument("--drone", action="append", default=[], metavar="ID",
                       help="and for this drone (repeatable); into a folder made before, adds it with the kept CA key")
    certs.add_argument("--force", action="store_true",
                       help="into a folder that holds certificates: remove them and make all new")
    certs.add_argument("--host", action="append", default=[], metavar="NAME",
                       help="an address or name the simhost is reached at, besides 127.0.0.1 (repeatable)")

    bench = sub.add_parser("bench", help="benchmarks, JSON output")
    bench.add_argument("name", metavar="NAME", choices=_BenchNames(), help="one of: %(choices)s")
    bench.add_argument("--json", dest="json_path", help="write the results here")
    bench.add_argument("--quick", action="store_true", help="shorter runs (smoke test of the benchmark itself)")
    bench.add_argument("--trials", type=int, help="faults: trials per fault (20; --quick: 1)")
    bench.add_argument("--fault", action="append", metavar="KIND",
                       help="faults: only this fault (repeatable), --trials trials of it")
    bench.add_argument("--minutes", type=_positive, help="soak: how long to fly (30; --quick: 1)")
    bench.add_argument("--hosts", type=int, metavar="K", help="swarm: 16 K agents in K network namespaces, joined "
                       "through the simhost's router (root, iproute2)")
    return p


def _load(path) -> Scenario:
    """Read and validate a scenario: the file, its fields and the formation every team size needs."""
    from cooplift.geometry import check_formations

    scenario = load_scenario(path)
    check_formations(scenario, str(path))
    return scenario


def _check(args: argparse.Namespace) -> int:
    scenario = _load(args.scenario)
    print(summary(scenario))
    print("ok")
    return EXIT_OK


def _identity(args: argparse.Namespace) -> str:
    """Whose certificate a role shows with --secure."""
    role = {"sim": "sim", "planner": "planner", "view": "view", "agent": "agent", "bridge": "bridge",
            "vehicle": "vehicle"}.get(args.command, "user")
    return f"{role}-{args.id}" if role in ("agent", "bridge", "vehicle") else role


def _zenoh(args: argparse.Namespace, run: str | None = None):
    from cooplift.security import SecurityError, material
    from cooplift.zconfig import ZenohOptions

    if args.zenoh_config and not Path(args.zenoh_config).is_file():
        raise _BadInput(f"--zenoh-config: {args.zenoh_config} is not a file")
    secure = getattr(args, "secure", None)
    if secure:
        try:
            material(secure, _identity(args))
        except SecurityError as exc:
            raise _BadInput(str(exc)) from None
    return ZenohOptions(run=run or args.run, listen=tuple(args.listen), connect=tuple(args.connect),
                        multicast=args.multicast, config_file=args.zenoh_config, secure=secure,
                        identity=_identity(args))


class _BadInput(Exception):
    """A bad argument found after parsing; str() is the message."""


def _outputs(out: str | None, report_path: str | None, trace: bool) -> tuple[Path | None, Path]:
    """Check and create the run's outputs before anything starts: (run folder or None, report path)."""
    from cooplift.app.display import make_folder, new_run_folder, output_problem

    for flag, path, kind in (("--out", out, "dir"), ("--report", report_path, "file")):
        if path == "":
            raise _BadInput(f"{flag}: an empty path")
        problem = path and output_problem(Path(path), kind)
        if problem:
            raise _BadInput(f"{flag}: {problem}")
    needs_folder = trace or not report_path  # a lone --report needs no run folder
    folders = [Path(report_path).parent] if report_path else []
    if out and needs_folder:
        folders.append(Path(out))
    for f in folders:
        problem = make_folder(f)
        if problem:
            raise _BadInput(problem)
    folder = (Path(out) if out else new_run_folder()) if needs_folder else None
    return folder, Path(report_path) if report_path else folder / "report.json"


@dataclass(frozen=True)
class ViewerChoice:
    """--viewer none|spawn|web and its ports."""

    kind: str = "none"
    web_port: int = 9090
    grpc_port: int = 9876

    @classmethod
    def of(cls, args: argparse.Namespace) -> ViewerChoice:
        return cls(args.viewer, args.web_port, args.grpc_port)


@dataclass(frozen=True)
class RunOptions:
    """How to fly a scenario (`cooplift run`'s and `demo`'s flags): one value from the command line to the flight."""

    local: bool = False  # one process (the same math), not one per role over Zenoh
    clock: Clock = "lockstep"
    speed: float | None = None  # simulated seconds per wall second (realtime: default 1; lockstep: at most)
    quiet: bool = False
    trace: bool = False  # trace.npz and summary.png in the run folder
    listen: str | None = None  # distributed: the simhost's endpoint (None: zconfig.DEFAULT_ENDPOINT)
    run: str | None = None  # the run's id (None: a new one)
    deadline_ms: float = 2000.0
    out: str | None = None  # the run folder (None: runs/<timestamp>)
    report: str | None = None  # the report's path (None: report.json in the run folder)
    rrd: str | None = None  # record the run here,
    rrd_in_folder: bool = False  # or as recording.rrd in the run folder
    viewer: ViewerChoice = ViewerChoice()
    via_mavlink: bool = False
    external: tuple[str, ...] = ()
    secure: str | None = None  # the certificates folder of --secure

    @property
    def endpoint(self) -> str | None:
        """Where the simhost listens (None: a local run)."""
        from cooplift.zconfig import DEFAULT_ENDPOINT

        return None if self.local else self.listen or DEFAULT_ENDPOINT


def _fly(scenario: Scenario, scenario_path: Path, opts: RunOptions) -> int:
    """Check every output and flag, then fly and write the outputs; the viewer watches it live."""
    from cooplift.app.display import output_problem
    from cooplift.viewer.serve import ViewerError, viewer_problem, viewing

    rrd, viewer, secure = opts.rrd, opts.viewer, opts.secure
    if opts.endpoint is not None:
        from cooplift.app.launcher import endpoint_problem

        problem = endpoint_problem(opts.endpoint)
        if problem:
            raise _BadInput(f"--listen: {problem}")
    if rrd is not None:
        problem = "an empty path" if rrd == "" else output_problem(Path(rrd), "file")
        if problem:
            raise _BadInput(f"--rrd: {problem}")
    problem = viewer_problem(viewer.kind, viewer.web_port, viewer.grpc_port)
    if problem:
        raise _BadInput(problem)
    if secure:
        from cooplift.security import SecurityError, identities, material, verify

        try:
            for who in ("sim", "planner", "user", *(f"agent-{i}" for i in scenario.vehicles())):
                material(secure, who)
            verify(secure)  # every certificate a role or a joiner of this run may use
        except SecurityError as exc:
            raise _BadInput(str(exc)) from None
        if opts.local:
            raise _BadInput("--secure secures the network between processes; drop --local")
        if viewer.kind != "none" or rrd is not None or opts.rrd_in_folder:
            if "view" not in identities(secure):
                raise _BadInput(f"--secure {secure}: no certificate for the viewer (view.pem)")
    folder, path = _outputs(opts.out, opts.report, opts.trace or opts.rrd_in_folder)
    rrd_path = folder / "recording.rrd" if opts.rrd_in_folder else (Path(rrd) if rrd else None)
    logs = _logs(folder, path)
    if viewer.kind != "none":
        logs.mkdir(parents=True, exist_ok=True)
    try:
        with viewing(viewer.kind, viewer.web_port, viewer.grpc_port, logs / "viewer.log") as shown:
            return _fly_with_outputs(scenario, scenario_path, opts, folder, path, rrd_path,
                                     shown.stream_url if shown else None)
    except ViewerError as exc:
        raise _BadInput(str(exc)) from None


def _fly_with_outputs(scenario: Scenario, scenario_path: Path, opts: RunOptions, folder: Path | None, path: Path,
                      rrd_path: Path | None, stream: str | None) -> int:
    """The flight, then its report, summary, recording and trace."""
    from cooplift.app.display import point_latest, print_summary, save_trace
    from cooplift.app.launcher import new_run_id

    opts = replace(opts, run=opts.run or new_run_id())  # (the run's id also names the report's one fallback place)
    try:
        report, arrays, found, stopped_by = _flight(scenario, scenario_path, opts, folder, path, rrd_path, stream)
    except KeyboardInterrupt:  # stopped before anything flew: leave no empty run folder behind
        if folder is not None and not opts.out and folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()
        raise
    if report is None:
        return EXIT_FAILED
    # first: whatever follows, the measured report is kept (the simhost's, if it went to the fallback place, is
    # completed there, not copied beside it)
    path = _keep_report(report, path, opts.run, replace_fallback=found is not None and found != path)
    if folder is not None and not opts.out:
        point_latest(folder)
    print_summary(report, path)
    if rrd_path is not None and rrd_path.is_file():
        print(f"recording: {rrd_path}   open it with: rerun {rrd_path}")
    if arrays is not None:
        try:
            save_trace(arrays, report, folder, scenario.plan.waypoints)
            print(f"trace: {folder / 'trace.npz'} (numpy.load)   plot: {folder / 'summary.png'}")
        except (OSError, ValueError, KeyboardInterrupt) as exc:
            print(f"cooplift: warning: trace and plot not saved: {type(exc).__name__}: {exc}", file=sys.stderr)
            if isinstance(exc, KeyboardInterrupt):
                stopped_by = getattr(exc, "signal_name", "SIGINT")
    if stopped_by is not None:  # a signal in teardown: the mission's report stands, the command was stopped
        print(f"cooplift: interrupted{'' if stopped_by == 'SIGINT' else ' by ' + stopped_by} after the mission "
              f"ended (its report is complete)", file=sys.stderr)
        return exit_code(Status.INTERRUPTED, stopped_by)
    return report.exit_code


def _flight(scenario: Scenario, scenario_path: Path, opts: RunOptions, folder: Path | None, path: Path,
            rrd: Path | None, stream: str | None) -> tuple:
    """Fly in one process or distributed: (the report, or None if the run did not complete; the trace arrays when
    asked; where the report was found; the signal that stopped the launcher in teardown)."""
    from cooplift.app.display import fly_distributed, fly_local

    if opts.local:
        report, mission = fly_local(scenario, realtime=opts.clock == "realtime", speed=opts.speed, quiet=opts.quiet,
                                    trace=opts.trace, rrd=rrd, stream=stream)
        return report, mission.host.trace.arrays() if opts.trace else None, None, None
    from cooplift.app.launcher import Launch

    trace_path = folder / "trace.npz" if opts.trace else None
    launch = Launch(scenario, scenario_path, path, _logs(folder, path), clock=opts.clock, speed=opts.speed,
                    endpoint=opts.endpoint, run=opts.run, deadline_ms=opts.deadline_ms, trace_path=trace_path,
                    rrd_path=rrd, stream_url=stream, via_mavlink=opts.via_mavlink, external=opts.external,
                    secure=opts.secure)
    report, why = fly_distributed(launch, quiet=opts.quiet)
    if report is None and launch.refused:  # what the checks before the start would have refused (a port race)
        raise _BadInput(launch.refused.removeprefix("cooplift: error: ") + f" (log: {launch.logs / 'sim.log'})")
    if report is None:
        print(f"cooplift: error: the run did not complete: {why}", file=sys.stderr)
        return None, None, None, None
    arrays = None
    if trace_path is not None and trace_path.is_file():
        import zipfile
        import zlib

        import numpy as np

        try:
            with np.load(trace_path) as npz:
                arrays = {k: npz[k] for k in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as exc:  # truncated (a full disk)
            print(f"cooplift: warning: the trace {trace_path} is unreadable ({type(exc).__name__}: {exc}): no "
                  f"trace or plot", file=sys.stderr)
    return report, arrays, launch.report_found_at, launch.stopped_by


def _save_trace(path: Path, arrays: dict) -> None:
    """--trace of the simhost: the time series, or a warning and no partial file (a full disk)."""
    import numpy as np

    part = path.with_name(path.name + ".part")  # renamed once whole: a reader never finds half a trace
    try:
        with open(part, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(part, path)
    except OSError as exc:
        print(f"cooplift: warning: the trace could not be written to {path}: {exc.strerror or exc}",
              file=sys.stderr)
    finally:
        part.unlink(missing_ok=True)


def _logs(folder: Path | None, report_path: Path) -> Path:
    """Where the processes of a run write their logs."""
    return (folder / "logs") if folder is not None else report_path.with_name(report_path.stem + "-logs")


def _keep_report(report: Report, path: Path, run: str, replace_fallback: bool = False) -> Path:
    """Write the report where asked or else at the run's one fallback place (cooplift.report.fallback_path), saying
    where: a measured run is never lost. Returns where it went; neither writable: the report goes to stdout."""
    from cooplift.report import keep_report

    try:
        where, problem = keep_report(report, path, run, replace_fallback)
    except OSError as exc:
        print(f"cooplift: error: the report could not be written ({exc}); here it is:", file=sys.stderr)
        print(encode_report(report).decode())
        return Path("(not written)")
    if problem:
        print(f"cooplift: warning: {problem}; the report is at {where}", file=sys.stderr)
    return where


def _demo(args: argparse.Namespace) -> int:
    scenario = _load(DEFAULT_SCENARIO)
    print(summary(scenario))
    print("Flying in one process." if args.local else
          "Flying: a simhost, a planner and one agent process per drone over Zenoh on loopback.")
    return _fly(scenario, DEFAULT_SCENARIO, RunOptions(local=args.local, trace=True, listen=args.listen,
                                                       out=args.out, rrd_in_folder=True, viewer=ViewerChoice.of(args)))


def _run(args: argparse.Namespace) -> int:
    scenario = _load(args.scenario)  # validate before anything starts
    if (args.via_mavlink or args.external) and args.local:
        return _bad("--via-mavlink and --external need the distributed run (one process per role); drop --local")
    _check_external(scenario, args.external, args.clock, args.via_mavlink, args.speed)
    return _fly(scenario, Path(args.scenario), RunOptions(
        local=args.local, clock=args.clock, speed=args.speed, quiet=args.quiet, trace=args.trace, listen=args.listen,
        run=args.run, deadline_ms=args.deadline_ms, out=args.out, report=args.report, rrd=args.rrd,
        viewer=ViewerChoice.of(args), via_mavlink=args.via_mavlink, external=tuple(args.external),
        secure=args.secure))


def _sim(args: argparse.Namespace) -> int:
    from cooplift import logs
    from cooplift.agents.controller import Controller
    from cooplift.app.display import print_summary
    from cooplift.simhost.process import SimOptions, SimProcess

    scenario = _load(args.scenario)
    _check_external(scenario, args.external, args.clock, args.via_mavlink, args.speed)
    logs.set_run(args.run)
    report_path = Path(args.report) if args.report else None
    if report_path is not None:
        from cooplift.app.display import make_folder, output_problem

        problem = output_problem(report_path, "file") or make_folder(report_path.parent)
        if problem:
            return _bad(f"--report: {problem}")
    opts = SimOptions(zenoh=_zenoh(args), clock=args.clock, speed=args.speed, deadline_s=args.deadline_ms / 1e3,
                      start_timeout_s=args.start_timeout, join_timeout_s=args.join_timeout, trace=bool(args.trace),
                      via_mavlink=args.via_mavlink, external=tuple(args.external))
    proc = SimProcess(scenario, opts, failsafe_factory=Controller,
                      signalled=lambda: _signalled[0] if _signalled else None)
    report = proc.run()
    if not _signalled:  # from now on a signal is noted, not obeyed: it would cut the report or the trace short
        _signalled.append("the run has ended")
    if report_path is not None:
        report_path = _keep_report(report, report_path, opts.zenoh.run)
    if args.trace and proc.host.trace is not None:
        _save_trace(Path(args.trace), proc.host.trace.arrays())
    if not args.quiet:
        print_summary(report, report_path or Path("(not written: no --report)"))
    return report.exit_code


def _planner(args: argparse.Namespace) -> int:
    from cooplift.planner.process import serve

    scenario = _load(args.scenario) if args.scenario else None
    return serve(_zenoh(args), scenario)


def _agent(args: argparse.Namespace) -> int:
    import re

    from cooplift.agents.process import JoinRefused, serve

    if not re.match(r"^[a-z0-9_-]{1,32}$", args.id):  # the wire's DroneId
        return _bad(f"--id: {args.id!r} must match [a-z0-9_-]{{1,32}}")
    try:
        return serve(_zenoh(args), args.id, args.start, slow_ms=args.slow_ms)
    except JoinRefused as exc:
        return _bad(f"join refused: {exc}")


def _view(args: argparse.Namespace) -> int:
    import re

    from cooplift.app.display import make_folder, output_problem
    from cooplift.viewer.process import serve
    from cooplift.viewer.serve import ViewerError, viewer_problem, viewing

    rrd = Path(args.rrd) if args.rrd else None
    if rrd is None and args.viewer == "none" and not args.stream:
        return _bad("view: nothing to do: give --rrd PATH, --viewer spawn|web or --stream URL")
    if args.stream and args.viewer != "none":
        return _bad("--stream and --viewer: choose one (--stream sends to a viewer already running)")
    if args.stream and not re.fullmatch(r"rerun(\+https?)?://[^/\s]+:\d{1,5}/proxy", args.stream):
        return _bad(f"--stream: {args.stream!r} is not a rerun viewer's URL (rerun+http://HOST:PORT/proxy)")
    problem = rrd is not None and (output_problem(rrd, "file") or make_folder(rrd.parent))
    if problem:
        return _bad(f"--rrd: {problem}")
    problem = viewer_problem(args.viewer, args.web_port, args.grpc_port)
    if problem:
        return _bad(problem)
    opts = _zenoh(args)
    try:
        with viewing(args.viewer, args.web_port, args.grpc_port, None) as shown:
            return serve(opts, rrd, shown.stream_url if shown else args.stream)
    except ViewerError as exc:
        return _bad(str(exc))


def _goal(args: argparse.Namespace) -> int:
    from cooplift.wire import Goal, GoalReply, Keys
    from cooplift.zconfig import ask, find_sim, open_session

    with open_session(_zenoh(args)) as z:
        keys = Keys(find_sim(z, args.run, 10.0))
        reply = ask(z, keys.goal, Goal(waypoints=tuple(args.waypoints)), GoalReply, 10.0, "planner")
    if not reply.ok:
        return _bad(f"goal refused: {reply.reason}")
    print(f"goal accepted: {len(args.waypoints)} waypoints for run {keys.run!r}")
    return EXIT_OK


def _link_args(args: argparse.Namespace) -> bytes | None:
    """Check the drone id, the URL and the key before anything starts; the signing key."""
    import re

    from cooplift.bridge.link import LinkError, load_key, url_problem

    if not re.match(r"^[a-z0-9_-]{1,32}$", args.id):
        raise _BadInput(f"--id: {args.id!r} must match [a-z0-9_-]{{1,32}}")
    problem = url_problem(args.mavlink)
    if problem:
        raise _BadInput(problem)
    try:
        return load_key(args.signing_key) if args.signing_key else None
    except LinkError as exc:
        raise _BadInput(str(exc)) from None


def _certs(args: argparse.Namespace) -> int:
    import re

    from cooplift.security import SecurityError, add_drones, held_files, make_certs

    drones = list(args.drone)
    if args.scenario:
        s = _load(args.scenario)
        drones += [d.id for d in s.drones] + [e.join.id for e in s.events]
    drones = sorted(set(drones)) or [f"d{k}" for k in range(1, 9)]
    bad = [d for d in drones if not re.match(r"^[a-z0-9_-]{1,32}$", d)]
    if bad:
        return _bad(f"--drone: {bad[0]!r} must match [a-z0-9_-]{{1,32}}")
    folder = Path(args.folder)
    if folder.exists() and not folder.is_dir():
        return _bad(f"{folder} is not a folder")
    try:
        if held_files(folder) and not args.force and (args.drone or args.scenario):
            if args.host:
                return _bad("--host: the simhost's certificate is made with the folder's CA; to change it, --force")
            written, kept = add_drones(folder, drones)
            print(f"{len(written)} files added to {folder}: agent-, bridge-, vehicle- for "
                  f"{', '.join(i for i in drones if i not in kept) or 'none'}, signed by its ca.key"
                  + (f"; {', '.join(kept)} had theirs, left as they were" if kept else ""))
            return EXIT_OK
        written = make_certs(folder, drones, args.host, force=args.force)
    except SecurityError as exc:
        return _bad(str(exc))
    print(f"{len(written)} files in {folder}: ca.pem, ca.key and a certificate and key per role (sim, planner, "
          f"view, user, and agent-, bridge-, vehicle- for {', '.join(drones)}); keep the .key files private, and "
          f"ca.key (which signs new ones, `--drone ID`) off the drones")
    return EXIT_OK


def _check_external(scenario: Scenario, external: list[str], clock: Clock, via_mavlink: bool,
                    speed: float | None) -> None:
    if not external:
        return
    unknown = sorted(set(external) - {d.id for d in scenario.drones})
    if unknown:
        raise _BadInput(f"--external: {', '.join(unknown)} is not a drone of the scenario")
    if scenario.payload is not None:
        raise _BadInput("--external needs a scenario without a payload: a simulated rope cannot pull a real aircraft")
    if clock != "realtime":
        raise _BadInput("--external needs --clock realtime: a real aircraft does not wait for the simulation")
    if speed not in (None, 1.0):
        raise _BadInput("--external needs --speed 1: a real aircraft flies in real time")
    if via_mavlink:
        raise _BadInput("--external and --via-mavlink do not combine (one drone owned by the simhost, or not)")


def _bridge(args: argparse.Namespace) -> int:
    from cooplift.bridge.process import BridgeError, LinkError, serve

    key = _link_args(args)
    try:
        return serve(_zenoh(args), args.id, args.mavlink, args.sysid, autopilot=args.autopilot, key=key,
                     arm=args.arm, on_stale=args.on_stale, stamp=args.stamp, connect_timeout_s=args.connect_timeout)
    except LinkError as exc:
        return _bad(str(exc))
    except BridgeError as exc:
        print(f"cooplift: bridge {args.id}: {exc}", file=sys.stderr)
        return EXIT_FAILED


def _vehicle(args: argparse.Namespace) -> int:
    from cooplift.bridge.link import LinkError
    from cooplift.bridge.vehicle_process import serve_simhost, serve_standalone

    key = _link_args(args)
    try:
        if args.standalone:
            scenario = _load(args.standalone)
            if args.id not in {d.id for d in scenario.drones}:
                return _bad(f"--id {args.id!r} is not a drone of {args.standalone}")
            return serve_standalone(scenario, args.id, args.mavlink, args.sysid, key)
        return serve_simhost(_zenoh(args), args.id, args.mavlink, args.sysid, key, args.setpoint_wait_ms / 1e3)
    except LinkError as exc:
        return _bad(str(exc))


def _bad(message: str) -> int:
    print(f"cooplift: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _bench(args: argparse.Namespace) -> int:
    from cooplift.app.display import make_folder, output_problem

    problem = args.json_path and (output_problem(Path(args.json_path), "file")
                                  or make_folder(Path(args.json_path).parent))
    if problem:
        return _bad(f"--json: {problem}")
    problem = benchmarks()[args.name].load()(args)
    return _bad(problem) if problem else EXIT_OK


def benchmarks() -> dict:
    """The benchmarks, by name: the `cooplift.bench` entry points (pyproject.toml), so that the CLI imports none of
    them until one is run, and another package can add its own."""
    from importlib.metadata import entry_points  # (50 ms of imports: not in every role process's start)

    return {ep.name: ep for ep in sorted(entry_points(group="cooplift.bench"), key=lambda ep: ep.name)}


class _BenchNames:
    """`bench`'s choices, looked up only when a bench command or its help needs them."""

    def __contains__(self, name: object) -> bool:
        return name in benchmarks()

    def __iter__(self):
        return iter(benchmarks())


ROLES = {"sim": _sim, "planner": _planner, "agent": _agent, "goal": _goal, "view": _view, "bridge": _bridge,
         "vehicle": _vehicle}


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGHUP: the run ends like Ctrl-C (a report is written), and says which signal it was."""

    def __init__(self, signum: int) -> None:
        self.signal_name = signal.Signals(signum).name
        super().__init__(self.signal_name)


_signalled: list[str] = []  # the signal being handled (the first): the run is ending and writing its report


def _interrupt(signum, frame) -> None:
    """The first SIGINT, SIGTERM or SIGHUP ends the run (like Ctrl-C); the rest are noted and ignored, so that one
    coming while the report is written cannot lose it (a launcher killed with -9: each child got several SIGTERMs)."""
    name = signal.Signals(signum).name
    if _signalled:
        print(f"cooplift: {name} ignored: already ending ({_signalled[0]})", file=sys.stderr, flush=True)
        return
    _signalled.append(name)
    raise Interrupted(signum)


class _LogStream:
    """A role's stdout or stderr (its log file, under a launcher) that a full disk cannot break: a line that cannot
    be written is dropped, and the drone flies on (an agent died of ENOSPC on its 'joined' line)."""

    def __init__(self, stream) -> None:
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except OSError:
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except OSError:
            pass

    def __getattr__(self, name: str):
        return getattr(self._stream, name)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command in ROLES:
        from cooplift.app.launcher import die_with_parent

        die_with_parent()
        if not isinstance(sys.stderr, _LogStream):
            sys.stdout, sys.stderr = _LogStream(sys.stdout), _LogStream(sys.stderr)
        from cooplift import logs

        logs.configure(f"{args.command} {args.id}" if getattr(args, "id", None) else args.command, args.log_level)
    # SIGTERM and SIGHUP end a run like Ctrl-C (it still writes its report); Ctrl-C explicitly too: a process started
    # in the background by a script inherits SIGINT ignored, and `kill -INT` (the launcher stopping its children, a
    # test) then did nothing and the run flew on
    _signalled.clear()
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, _interrupt)
    handler = {"demo": _demo, "check": _check, "run": _run, "bench": _bench, "certs": _certs,
               **ROLES}[args.command]
    try:
        return handler(args)
    except ScenarioError as exc:
        print(f"cooplift: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except _BadInput as exc:
        return _bad(str(exc))
    except KeyboardInterrupt as exc:  # before a flight began (a flight ends in a report and its status)
        name = getattr(exc, "signal_name", "SIGINT")
        print("cooplift: interrupted" + ("" if name == "SIGINT" else f" by {name}"), file=sys.stderr)
        return exit_code(Status.INTERRUPTED, name)
    except Exception as exc:  # a bug must still reach the user as one line (the traceback on request)
        from cooplift.zconfig import ZenohSetupError

        if isinstance(exc, ZenohSetupError):
            return _bad(str(exc))
        if os.environ.get("COOPLIFT_TRACEBACK"):
            raise
        print(f"cooplift: internal error: {type(exc).__name__}: {exc} (COOPLIFT_TRACEBACK=1 shows where)",
              file=sys.stderr)
        return EXIT_INTERNAL


# Roles that leave nothing to the interpreter's shutdown (their files are closed and their Zenoh session too) end at
# once: the shutdown of numba, scipy and zenoh took 0.2-0.4 s, and a run waits for its simhost's exit. Not the
# viewer (rerun writes the end of its recording as the interpreter shuts down) nor the launcher.
FAST_EXIT = ("sim", "planner", "agent", "bridge", "vehicle")



def entry() -> NoReturn:
    """The `cooplift` command (the console script and `python -m cooplift`, which the launcher's children run)."""
    code = main()
    if len(sys.argv) > 1 and sys.argv[1] in FAST_EXIT:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code if isinstance(code, int) else 1)
    sys.exit(code)


if __name__ == "__main__":
    entry()
