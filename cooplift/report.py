"""The report's outcome and writing it: strict JSON, whole or not at all (kernel: every runner uses it)."""

from __future__ import annotations

import os
import signal
from enum import StrEnum
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
from msgspec import UNSET, Struct, UnsetType

from cooplift.wire import Clock, Mode


class Status(StrEnum):
    """How a run ended (the report's `status`, CONTRACT.md): the exit code and the words follow from it."""

    COMPLETED = "completed"
    FAILED = "failed"
    BAD_INPUT = "bad_input"
    INTERNAL = "internal"
    INTERRUPTED = "interrupted"


EXIT_CODES = {Status.COMPLETED: 0, Status.FAILED: 1, Status.BAD_INPUT: 2, Status.INTERNAL: 3}


class Outcome(NamedTuple):
    """A run's end: its status, the failure in words (None when completed), the signal that interrupted it."""

    status: Status
    failure: str | None = None
    signal: str | None = None  # "SIGINT", "SIGTERM", "SIGHUP" when interrupted

    @property
    def ok(self) -> bool:
        return self.status is Status.COMPLETED

    @classmethod
    def failed(cls, failure: str) -> Outcome:
        return cls(Status.FAILED, failure)

    @classmethod
    def internal(cls, what: str, t_s: float) -> Outcome:
        return cls(Status.INTERNAL, f"internal error ({what}) at t = {t_s:.1f} s")

    @classmethod
    def interrupted(cls, signal_name: str, t_s: float) -> Outcome:
        """Ctrl-C reads "interrupted at t = ...", any other signal "interrupted by SIGTERM at t = ..."."""
        by = "" if signal_name == "SIGINT" else f" by {signal_name}"
        return cls(Status.INTERRUPTED, f"interrupted{by} at t = {t_s:.1f} s", signal_name)


def exit_code(status: Status | str, signal_name: str | None = None) -> int:
    """0 completed, 1 failed, 2 bad input, 3 internal error, 128 + N interrupted by signal N (130: Ctrl-C)."""
    if Status(status) is Status.INTERRUPTED:
        return 128 + signal.Signals[signal_name or "SIGINT"].value
    return EXIT_CODES[Status(status)]


# --- the report (CONTRACT.md): typed, built by the recorder, completed by the simhost and the launcher -------------
# A field that is UNSET is left out of the JSON (figures only some runs have: wind, a drone that left, a pid).
class Percentiles(Struct):
    p50: float | None = None
    p99: float | None = None
    max: float | None = None


class DroneReport(Struct):
    tracking_rmse_m: float | None
    max_tilt_deg: float | None
    load_share: float | None
    disturbance_rmse_n: float | None
    mean_rope_tension_n: float | None
    joined_at_s: float | None
    hooked_at_s: float | None
    disturbance_rmse_vs_rope_and_wind_n: float | None | UnsetType = UNSET  # with wind: the observer sees both
    mean_wind_force_n: float | None | UnsetType = UNSET
    wind_share_of_estimate: float | None | UnsetType = UNSET
    left_at_s: float | UnsetType = UNSET
    pid: int | UnsetType = UNSET  # its agent process (distributed runs)
    # with [uncertainty]: the force estimate against what its model misses (the rope, and the wind, seen through the
    # model's mass, plus the thrust its wrong rotor gain adds): with a wrong model that is the estimator's job
    disturbance_rmse_vs_model_n: float | None | UnsetType = UNSET
    # its controller's state estimate against the truth, over its airborne ticks (0 on ideal sensors)
    estimate_rmse_pos_m: float | None | UnsetType = UNSET
    estimate_rmse_att_deg: float | None | UnsetType = UNSET
    sensors: str | UnsetType = UNSET  # the preset its [sensors] start from
    estimator: str | UnsetType = UNSET  # "observer" or "kalman"


class BoxReport(Struct):
    waypoint_errors_m: list[float]
    virtual: bool | UnsetType = UNSET  # no payload: the team's centre stands in for the box
    max_height_m: float | None | UnsetType = UNSET
    min_height_cruise_m: float | None | UnsetType = UNSET
    final_position_m: list[float] | None | UnsetType = UNSET
    landed: bool | None | UnsetType = UNSET
    # a rigid payload: its tilt from level over the cruise [deg] (RMS and max), its heading's largest error [deg]
    # against the one held, and its final attitude (quaternion w, x, y, z)
    tilt_rms_deg: float | None | UnsetType = UNSET
    tilt_max_deg: float | None | UnsetType = UNSET
    heading_error_max_deg: float | None | UnsetType = UNSET
    final_attitude: list[float] | UnsetType = UNSET


class ShareSegment(Struct):
    team: list[str]
    from_s: float
    to_s: float
    shares: dict[str, float]
    predicted: dict[str, float] | UnsetType = UNSET  # a rigid payload: the statics' shares for this team's hooks


class Report(Struct, kw_only=True):
    scenario: str
    mode: Mode
    clock: Clock
    ok: bool
    failure: str | None
    status: Status
    signal: str | None
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float | None
    waypoints_reached: int
    waypoints_total: int
    box: BoxReport
    drones: dict[str, DroneReport]
    min_separation_m: float | None
    max_reference_speed_m_s: float | None | UnsetType = UNSET
    solve_ms: Percentiles
    step_ms: Percentiles | UnsetType = UNSET
    solver_fallbacks: int | None
    soft_limit_ticks: int | UnsetType = UNSET
    deadline_misses: int | None
    rejected_messages: int | None
    load_share_segments: list[ShareSegment] | UnsetType = UNSET
    events: list[dict[str, Any]]
    final_state: dict[str, list[float]] | None
    late_commands: int | UnsetType = UNSET  # the simhost's: commands that came after their tick flew
    external: list[str] | UnsetType = UNSET  # drones flown by their own autopilots, mirrored by the simhost
    timing: dict[str, float | None] | UnsetType = UNSET  # the simhost's tick, p50 [ms]
    processes: dict[str, dict[str, Any]] | UnsetType = UNSET  # the launcher's children: pid, peak_rss_mb
    reported_by: str | UnsetType = UNSET  # "launcher": its simhost died before writing its own

    def ended(self, outcome: Outcome) -> Report:
        """This report with another ending (status, failure, signal and ok follow from the outcome)."""
        return msgspec.structs.replace(self, ok=outcome.ok, status=outcome.status, failure=outcome.failure,
                                       signal=outcome.signal)

    @property
    def exit_code(self) -> int:
        return exit_code(self.status, self.signal)

    def to_builtins(self) -> dict:
        """As a dict of lists and numbers, as report.json reads (but a NaN stays a NaN: the JSON writes null)."""
        return msgspec.to_builtins(self, enc_hook=_plain)


def encode_report(report: Report) -> bytes:
    # strict JSON: msgspec writes a non-finite float as null, so a NaN cannot hide in the report
    return msgspec.json.format(msgspec.json.encode(report, enc_hook=_plain), indent=2) + b"\n"


def read_report(path: Path) -> Report:
    """A report file as its Struct; msgspec.ValidationError (a ValueError) names a wrong field."""
    return msgspec.json.decode(path.read_bytes(), type=Report)


def _plain(value):
    """A numpy scalar in the report as the Python number it holds (msgspec encodes only the builtin types)."""
    if hasattr(value, "item") and not hasattr(value, "__len__"):
        return value.item()
    raise TypeError(f"a report holds {type(value).__name__}, which JSON cannot")  # (as json.dumps did)


def write_report(report: Report, path: Path) -> None:
    """Write the report whole or not at all (a temporary file renamed into place; none is left behind when the
    write fails, as on a full disk)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_bytes(encode_report(report))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def fallback_path(run: str, n: int = 1) -> Path:
    """The one place a run's report goes when it cannot be written where asked (a full disk, a folder gone): the
    temporary folder, named by the run, so that the launcher finds its simhost's report there (n > 1: the n-th
    report of that run, when earlier ones are there)."""
    import tempfile

    return Path(tempfile.gettempdir()) / f"cooplift-report-{run}{'' if n == 1 else f'-{n}'}.json"


def keep_report(report: Report, path: Path, run: str, replace_fallback: bool = False) -> tuple[Path, str | None]:
    """Write the report where asked or else at fallback_path(run): (where it is, why not where asked). A report
    already at the fallback place is kept (the new one takes the next free name) unless replace_fallback (the
    launcher completing its simhost's report). OSError if neither can be written."""
    try:
        write_report(report, path)
        return path, None
    except OSError as exc:
        problem = f"cannot write {path}: {exc.strerror or exc}"
    n = 1
    while fallback_path(run, n).exists() and not replace_fallback:
        n += 1
    fallback = fallback_path(run, n)
    try:
        write_report(report, fallback)
    except OSError as exc:
        raise OSError(f"{problem}; nor {fallback}: {exc.strerror or exc}") from None
    return fallback, problem
