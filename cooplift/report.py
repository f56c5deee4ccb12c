"""The report's outcome and writing it: strict JSON, whole or not at all (kernel: every runner uses it)."""

from __future__ import annotations

import os
import signal
from enum import StrEnum
from pathlib import Path
from typing import NamedTuple

import msgspec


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


def report_exit_code(report: dict) -> int:
    return exit_code(report["status"], report.get("signal"))


def _plain(value):
    """A numpy scalar in the report as the Python number it holds (msgspec encodes only the builtin types)."""
    if hasattr(value, "item") and not hasattr(value, "__len__"):
        return value.item()
    raise TypeError(f"a report holds {type(value).__name__}, which JSON cannot")  # (as json.dumps did)


def write_report(report: dict, path: Path) -> None:
    """Write the report whole or not at all (a temporary file renamed into place; none is left behind when the
    write fails, as on a full disk)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        # strict JSON: msgspec writes a non-finite float as null, so a NaN cannot hide in the report
        tmp.write_bytes(msgspec.json.format(msgspec.json.encode(report, enc_hook=_plain), indent=2) + b"\n")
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


def keep_report(report: dict, path: Path, run: str, replace_fallback: bool = False) -> tuple[Path, str | None]:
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
