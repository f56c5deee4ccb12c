"""The edge of a run: run folders, the progress display, the report file and the closing table."""

from __future__ import annotations

import os
import sys
import time
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

import msgspec
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from cooplift.report import Report
from cooplift.scenario import Scenario


def output_problem(path: Path, kind: str) -> str | None:
    """Why a run could not write `path` (a 'dir' or a 'file'); None if it can. Creates nothing."""
    if kind == "dir" and path.is_symlink():
        return f"{path} is a symbolic link (name a real folder)"
    if kind == "dir" and path.exists() and not path.is_dir():
        return f"{path} exists and is not a folder"
    if kind == "file" and path.is_dir():
        return f"{path} is a folder"
    probe = path if kind == "dir" else path.parent
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK):
        return f"cannot write under {probe}"
    return None


def make_folder(path: Path) -> str | None:
    """Create an output folder now (before the run); the reason if that fails."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create {path}: {exc.strerror or exc}"
    return None


def new_run_folder(root: Path = Path("runs")) -> Path:
    """A new runs/<timestamp> folder."""
    root.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    folder = root / stamp
    n = 1
    while folder.exists():
        n += 1
        folder = root / f"{stamp}-{n}"
    folder.mkdir()
    return folder


def point_latest(folder: Path, root: Path = Path("runs")) -> None:
    """runs/latest -> folder, once the run's report is written (a file or folder the user named latest stays)."""
    latest = root / "latest"
    if latest.is_symlink():
        latest.unlink()
    if not latest.exists():
        latest.symlink_to(folder.name)


def save_trace(arrays: dict, report: Report, folder: Path, waypoints) -> None:
    """trace.npz and summary.png of a traced run, into folder."""
    from cooplift.app.summary import plot_summary

    np.savez_compressed(folder / "trace.npz", **arrays)
    plot_summary(arrays, report, folder / "summary.png", waypoints)


@contextmanager
def progress_display(scenario: Scenario, quiet: bool):
    """A progress line; yields update(t_s, phase, waypoint, waypoints_total, drones) and marks the end."""
    console = Console(file=sys.stderr)
    columns = (TextColumn("[bold]{task.fields[status]}"), BarColumn(), TextColumn("t = {task.completed:5.1f} s"),
               TimeElapsedColumn())
    with Progress(*columns, console=console, disable=quiet, transient=False) as progress:
        task = progress.add_task("mission", total=scenario.sim.duration, status="starting")

        def update(t_s: float, phase: str, waypoint: int, n_wp: int, drones: int, note: str = "") -> None:
            status = f"{phase:<8} waypoint {min(waypoint + 1, n_wp)}/{n_wp}  drones {drones}{note}"
            progress.update(task, completed=t_s, status=status)

        yield update
        progress.update(task, status="ended")


def fly_local(scenario: Scenario, realtime: bool = False, speed: float | None = None, quiet: bool = False,
              trace: bool = False, rrd: Path | None = None, stream: str | None = None):
    """Fly the scenario in one process with a progress display; returns the report and the LocalMission (whose
    trace is kept when asked)."""
    from cooplift.app.local import LocalMission

    mission = LocalMission(scenario, trace=trace, rrd=None if rrd is None else str(rrd), stream=stream)
    wall0 = time.perf_counter()
    with progress_display(scenario, quiet) as update:

        pace = speed or (1.0 if realtime else None)  # simulated seconds per wall second, or as fast as it goes

        def on_tick(m, t: float) -> None:
            if pace:  # pace the simulation on the wall clock
                ahead = t / pace - (time.perf_counter() - wall0)
                if ahead > 0:
                    time.sleep(ahead)
            if round(t / scenario.sim.control_dt) % 5 == 0:
                update(t, m.phase, m.waypoint, m.host.rec.waypoints_total, len(m.host.team))

        report = mission.run(on_tick)
    report = msgspec.structs.replace(report, clock="realtime" if realtime else "lockstep")
    return report, mission


def fly_distributed(launch, quiet: bool = False) -> tuple[Report | None, str | None]:
    """Fly the scenario as separate processes over Zenoh (app.launcher) with the same progress display."""
    from cooplift.app.launcher import fly

    with progress_display(launch.scenario, quiet) as update:
        def on_progress(p) -> None:
            note = f"  (waiting for {', '.join(p.awaiting)} to join)" if p.awaiting else ""
            update(p.t_s, p.phase, p.waypoint, p.waypoints_total, p.drones, note)

        return fly(launch, on_progress)


def _num(v, fmt: str = ".3f") -> str:
    return "-" if v is None else format(v, fmt)


def print_summary(report: Report, report_path: Path) -> None:
    """The key figures of a run as a short table."""
    console, r = Console(), report
    head = (f"{'ok' if r.ok else 'FAILED: ' + str(r.failure)}  |  sim {r.sim_time_s:.1f} s in {r.wall_time_s:.1f} s "
            f"wall ({_num(r.realtime_factor, '.0f')}x real time)  |  waypoints {r.waypoints_reached}/"
            f"{r.waypoints_total}  |  min separation {_num(r.min_separation_m, '.2f')} m  |  solve p50/p99 "
            f"{_num(r.solve_ms.p50)}/{_num(r.solve_ms.p99)} ms, fallbacks {r.solver_fallbacks}")
    console.print(head)
    table = Table(title=f"{r.scenario} ({r.mode})")
    for col in ("drone", "track m", "tilt deg", "share", "F err N", "rope N", "joined s", "hooked s"):
        table.add_column(col, justify="right")
    for i, d in r.drones.items():
        table.add_row(i, _num(d.tracking_rmse_m), _num(d.max_tilt_deg, ".1f"), _num(d.load_share),
                      _num(d.disturbance_rmse_n, ".4f"), _num(d.mean_rope_tension_n, ".4f"),
                      _num(d.joined_at_s, ".1f"), _num(d.hooked_at_s, ".1f"))
    console.print(table)
    box = r.box
    if isinstance(box.max_height_m, float):  # (a run whose simhost died has no box figures)
        errors = ", ".join(f"{e:.3f}" for e in box.waypoint_errors_m)
        console.print(f"box: waypoint errors [{errors}] m, max height {box.max_height_m:.2f} m, final "
                      f"({', '.join(f'{c:.2f}' for c in box.final_position_m)}) m, landed {box.landed}")
    console.print(f"report: {report_path}")
