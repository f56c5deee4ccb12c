"""Several machines on one: network namespaces joined to a 'sim' namespace by one veth pair each, on private test
addresses, so that the simhost's Zenoh router is the only path between them (tests/test_netns.py, `cooplift bench
swarm --hosts K`). Needs root and iproute2's `ip`."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path


def reap(proc: subprocess.Popen) -> None:
    """A child process gone, with its process group, and its pipes closed (no ResourceWarning)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
    for pipe in (proc.stdin, proc.stdout, proc.stderr):
        if pipe is not None:
            pipe.close()


def ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True)


def cannot_make_namespaces() -> str | None:
    """Why network namespaces cannot be made here (None if they can)."""
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    if os.geteuid() != 0:
        return "making network namespaces needs root"
    probe = f"clprobe{os.getpid()}"
    made = ip("netns", "add", probe)
    ip("netns", "del", probe)
    return None if made.returncode == 0 else f"ip netns add failed: {made.stderr.strip()}"


class Hosts:
    """A 'sim' namespace wired to each other namespace by its own veth pair: 10.77.<k>.1 (sim side) <->
    10.77.<k>.2; no other route exists between them. close() stops every process started and removes them all."""

    def __init__(self, names: list[str], cwd: Path | None = None) -> None:
        self.tag = f"{os.getpid() % 100000}"
        self.ns = {n: f"cl{self.tag}{n}" for n in ["sim", *names]}
        self.addr: dict[str, tuple[str, str]] = {}
        self.procs: list[subprocess.Popen] = []
        self.logs: list = []  # the files the processes write their output to
        self.cwd = cwd
        try:
            for ns in self.ns.values():
                self._check(ip("netns", "add", ns))
                self._check(ip("-n", ns, "link", "set", "lo", "up"))
            for k, name in enumerate(names, start=1):
                a, b = f"v{self.tag}s{k}", f"v{self.tag}h{k}"
                self._check(ip("link", "add", a, "netns", self.ns["sim"], "type", "veth", "peer", "name", b,
                               "netns", self.ns[name]))
                sim_ip, host_ip = f"10.77.{k}.1", f"10.77.{k}.2"
                for ns, dev, addr in ((self.ns["sim"], a, sim_ip), (self.ns[name], b, host_ip)):
                    self._check(ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev))
                    self._check(ip("-n", ns, "link", "set", dev, "up"))
                self.addr[name] = (sim_ip, host_ip)
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _check(done: subprocess.CompletedProcess) -> None:
        if done.returncode != 0:
            raise RuntimeError(f"ip {' '.join(done.args[1:])}: {done.stderr.strip()}")

    def start(self, host: str, *args: str, log: Path, stdout=None) -> subprocess.Popen:
        """`python ARGS` in that namespace, its output to log (or stdout, if given, to that)."""
        out = open(log, "wb")  # noqa: SIM115 (closed in close(), once the process is gone)
        self.logs.append(out)
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], sys.executable, *args],
                                stdout=out if stdout is None else stdout, stderr=subprocess.STDOUT if stdout is None
                                else out, start_new_session=True, cwd=self.cwd, text=stdout is not None)
        self.procs.append(proc)
        return proc

    def left(self) -> list[str]:
        """This object's namespaces that still exist."""
        return [n for n in ip("netns", "list").stdout.split() if n.startswith(f"cl{self.tag}")]

    def close(self) -> None:
        for p in self.procs:
            reap(p)
        for out in self.logs:
            out.close()
        for ns in self.ns.values():
            ip("netns", "del", ns)
