"""The one free-port helper (the launcher, the benchmarks and the tests all need one)."""

from __future__ import annotations

import socket
from typing import Literal


def free_port(kind: Literal["tcp", "udp"] = "tcp") -> int:
    """A port on 127.0.0.1 that nothing holds now (the kernel's choice). Another process may take it before it is
    used: a run that loses that race exits 2 and says so."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
