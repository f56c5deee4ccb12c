"""The `cooplift` command line (CONTRACT.md). Parsing and exit codes live here; the work lives elsewhere."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from cooplift.scenario import Scenario, ScenarioError, load_scenario, summary

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
ROLES = ("sim", "planner", "agent", "bridge", "view")


class _Parser(argparse.ArgumentParser):
    """argparse that reports bad arguments as one line and exit 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cooplift", description="Cooperative aerial lifting with decentralised MPC.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    demo = sub.add_parser("demo", help="the paper's lift with a fourth drone joining mid-flight")
    demo.add_argument("--out", help="run folder (default runs/<timestamp>)")
    demo.add_argument("--viewer", choices=["none", "spawn", "web"], default="none")

    check = sub.add_parser("check", help="validate a scenario and print its summary")
    check.add_argument("scenario")

    run = sub.add_parser("run", help="run a scenario")
    run.add_argument("scenario")
    run.add_argument("--local", action="store_true", help="one process, same math")
    run.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    run.add_argument("--report", help="report path (default OUT/report.json)")
    run.add_argument("--rrd", help="rerun recording path")
    run.add_argument("--out", help="run folder (default runs/<timestamp>)")
    run.add_argument("--quiet", action="store_true", help="no progress display")
    run.add_argument("--trace", action="store_true",
                     help="also save per-tick time series to OUT/trace.npz and a plot to OUT/summary.png")

    for role in ROLES:
        sub.add_parser(role, help=f"the {role} role alone (distributed runtime: not built yet)")

    bench = sub.add_parser("bench", help="benchmarks, JSON output")
    bench.add_argument("name", choices=["sim", "mpc", "swarm"])
    bench.add_argument("--json", dest="json_path", help="write the results here")
    bench.add_argument("--quick", action="store_true", help="shorter runs (smoke test of the benchmark itself)")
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


def _fly(scenario, out: str | None, report_path: str | None, realtime: bool, quiet: bool,
         trace: bool = False) -> int:
    from app.display import (
        fly_local,
        make_folder,
        new_run_folder,
        output_problem,
        point_latest,
        print_summary,
        save_trace,
    )
    from cooplift.report import write_report

    for flag, path, kind in (("--out", out, "dir"), ("--report", report_path, "file")):
        problem = path and output_problem(Path(path), kind)
        if problem:
            return _bad(f"{flag}: {problem}")
    needs_folder = trace or not report_path  # a lone --report needs no run folder
    folders = [Path(report_path).parent] if report_path else []
    if out and needs_folder:
        folders.append(Path(out))
    for f in folders:
        problem = make_folder(f)
        if problem:
            return _bad(problem)
    folder = (Path(out) if out else new_run_folder()) if needs_folder else None
    path = Path(report_path) if report_path else folder / "report.json"
    report, mission = fly_local(scenario, realtime=realtime, quiet=quiet, trace=trace)
    write_report(report, path)  # first: whatever follows, the measured report is kept
    if folder is not None and not out:
        point_latest(folder)
    print_summary(report, path)
    if trace:
        try:
            save_trace(mission, report, folder)
            print(f"trace: {folder / 'trace.npz'} (numpy.load)   plot: {folder / 'summary.png'}")
        except (OSError, ValueError, KeyboardInterrupt) as exc:
            print(f"cooplift: warning: trace and plot not saved: {type(exc).__name__}: {exc}", file=sys.stderr)
    if str(report["failure"]).startswith("interrupted"):
        return EXIT_INTERRUPTED
    return EXIT_OK if report["ok"] else EXIT_FAILED


def _demo(args: argparse.Namespace) -> int:
    scenario = _load(DEFAULT_SCENARIO)
    if args.viewer != "none":
        return _bad("--viewer: the rerun viewer is not built yet; use --viewer none")
    print(summary(scenario))
    print("Flying in one process (the distributed runtime over Zenoh is not built yet).")
    return _fly(scenario, args.out, None, realtime=False, quiet=False, trace=True)


def _run(args: argparse.Namespace) -> int:
    scenario = _load(args.scenario)  # validate before anything starts
    if not args.local:
        return _bad("run: the distributed runtime is not built yet; use --local")
    if args.rrd:
        return _bad("--rrd: rerun recordings are not built yet")
    return _fly(scenario, args.out, args.report, realtime=args.clock == "realtime", quiet=args.quiet,
                trace=args.trace)


def _role(args: argparse.Namespace) -> int:
    return _bad(f"{args.command}: the distributed runtime is not built yet; use cooplift run --local")


def _bad(message: str) -> int:
    print(f"cooplift: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _bench(args: argparse.Namespace) -> int:
    from app.display import make_folder, output_problem

    if args.name == "swarm":
        return _bad("benchmark 'swarm' is not built yet (it needs the distributed runtime)")
    problem = args.json_path and (output_problem(Path(args.json_path), "file")
                                  or make_folder(Path(args.json_path).parent))
    if problem:
        return _bad(f"--json: {problem}")
    if args.name == "sim":
        from benchmarks.sim import run

        run(args.json_path, sim_seconds=2.0 if args.quick else 20.0)
        return EXIT_OK
    from benchmarks.mpc import run

    run(args.json_path, ticks=30 if args.quick else 300)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra and args.command not in ROLES:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    handler = {"demo": _demo, "check": _check, "run": _run, "bench": _bench}.get(args.command, _role)
    try:
        return handler(args)
    except ScenarioError as exc:
        print(f"cooplift: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("cooplift: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug must still reach the user as one line (the traceback on request)
        if os.environ.get("COOPLIFT_TRACEBACK"):
            raise
        print(f"cooplift: internal error: {type(exc).__name__}: {exc} (COOPLIFT_TRACEBACK=1 shows where)",
              file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
