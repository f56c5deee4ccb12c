"""One log format for every role process: `[role id run] message` on its stderr (its log file under a launcher),
at the level of its --log-level. The roles log through `logging.getLogger("cooplift.<role>")`."""

from __future__ import annotations

import logging
import sys

LEVELS = ("debug", "info", "warning", "error")


class _Tag(logging.Filter):
    """Puts the role (and, once known, the run) into every record."""

    def __init__(self) -> None:
        super().__init__()
        self.role, self.run = "cooplift", ""

    def filter(self, record: logging.LogRecord) -> bool:
        record.tag = f"{self.role} {self.run}" if self.run else self.role
        return True


_TAG = _Tag()


def configure(role: str, level: str = "info") -> None:
    """This process is `role` ("sim", "agent d1", ...): its cooplift loggers write `[role run] message` to stderr."""
    _TAG.role = role
    handler = logging.StreamHandler(sys.stderr)  # (the role's stderr: a full disk drops a line, not the drone)
    handler.addFilter(_TAG)
    handler.setFormatter(logging.Formatter("[%(tag)s] %(message)s"))
    root = logging.getLogger("cooplift")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


def set_run(run: str) -> None:
    """The run this process found (a role learns it when it finds the simhost)."""
    _TAG.run = run
