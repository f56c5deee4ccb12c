"""The rerun viewer as a child process: the web viewer served on 127.0.0.1 only, or the native viewer on this
machine's display. Both run the viewer binary that rerun-sdk installs, because rerun's Python API binds every
interface and takes no bind address; a run's RunLog streams to the viewer's gRPC proxy.

The web server is the run's child: in its own process group, dying with us (PR_SET_PDEATHSIG), stopped by its
group. The native viewer is the user's window: started detached, it outlives the run."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

HOST = "127.0.0.1"
WEB_PORT = 9090  # rerun's own defaults
GRPC_PORT = 9876
READY_TIMEOUT_S = 30.0


class ViewerError(Exception):
    """The viewer cannot start here: one line saying why."""


def grpc_url(port: int, host: str = HOST) -> str:
    """Where a logger streams to (rerun's message proxy)."""
    return f"rerun+http://{host}:{port}/proxy"


def display_problem() -> str | None:
    """Why a native window cannot open here, or None."""
    if sys.platform == "darwin" or os.name == "nt":
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "no display here ($DISPLAY and $WAYLAND_DISPLAY are unset): use --viewer web, or open the recording " \
           "later with `rerun FILE.rrd`"


def port_problem(port: int, flag: str) -> str | None:
    """Why the viewer cannot listen on 127.0.0.1:port, or None (checked before anything starts)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((HOST, port))
        except OSError as exc:
            return f"{flag} {port}: cannot listen on {HOST}:{port} ({exc.strerror or exc}); pick another port"
    return None


# Runs the viewer binary in place of a short Python that first asks the kernel to end it with its parent (Linux
# PR_SET_PDEATHSIG), and exits at once if the parent is already gone: no viewer server outlives its run.
_DIE_WITH_PARENT = ("import ctypes, os, signal, sys\n"
                    "if sys.platform.startswith('linux'):\n"
                    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)\n"
                    "    if os.getppid() != int(sys.argv[1]): os._exit(1)\n"
                    "os.execv(sys.argv[2], sys.argv[2:])\n")


def rerun_binary() -> str:
    """The viewer binary that rerun-sdk installs (rerun_cli's wrapper would put a Python in between)."""
    import importlib.util

    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    spec = importlib.util.find_spec("rerun_cli")
    name = "rerun.exe" if os.name == "nt" else "rerun"
    binary = Path(spec.origin).parent / name if spec and spec.origin else None
    if binary is None or not binary.is_file():
        raise ViewerError("the rerun viewer binary is missing: reinstall rerun-sdk (pip install 'rerun-sdk>=0.41')")
    return str(binary)


def _rerun(*args: str, tied: bool) -> list[str]:
    """The command line of the viewer; tied: it dies with this process."""
    if not tied:
        return [rerun_binary(), *args]
    return [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), rerun_binary(), *args]


def _spawn(argv: list[str], log: Path | None) -> subprocess.Popen:
    """The viewer in its own process group, its output to log (or nowhere)."""
    out = open(log, "wb") if log else subprocess.DEVNULL
    try:
        return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    finally:
        if log:
            out.close()


def _accepts(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((HOST, port)) == 0


def _wait_listening(proc: subprocess.Popen, ports: tuple[int, ...], log: Path | None, what: str) -> None:
    """Until every port accepts a connection; the viewer dying or taking too long is a ViewerError."""
    end = time.monotonic() + READY_TIMEOUT_S
    while not all(_accepts(p) for p in ports):
        if proc.poll() is not None:
            tail = log.read_text(errors="replace").strip().splitlines()[-1:] if log and log.is_file() else []
            raise ViewerError(f"{what} exited with {proc.returncode}" + (f": {tail[0]}" if tail else ""))
        if time.monotonic() > end:
            raise ViewerError(f"{what} did not listen on {HOST}:{ports} within {READY_TIMEOUT_S:.0f} s")
        time.sleep(0.05)  # polling the socket: the condition waited on is the port answering


@dataclass
class _Viewer:
    """A rerun viewer process listening for the run's stream on 127.0.0.1:grpc_port, its output going to log."""

    grpc_port: int = GRPC_PORT
    log: Path | None = None
    proc: subprocess.Popen | None = None

    @property
    def stream_url(self) -> str:
        return grpc_url(self.grpc_port)


@dataclass
class WebViewer(_Viewer):
    """`rerun --serve-web` on 127.0.0.1: the page on web_port, the gRPC proxy (which loggers stream to and which
    keeps the data for viewers that come later) on grpc_port."""

    web_port: int = WEB_PORT

    @property
    def page_url(self) -> str:
        from urllib.parse import quote

        return f"http://{HOST}:{self.web_port}/?url={quote(self.stream_url, safe='')}"

    def where(self) -> str:
        return self.page_url

    def start(self) -> WebViewer:
        self.proc = _spawn(_rerun("--serve-web", "--bind", HOST, "--web-viewer-port", str(self.web_port),
                                  "--port", str(self.grpc_port), tied=True), self.log)
        try:
            _wait_listening(self.proc, (self.web_port, self.grpc_port), self.log, "the rerun web viewer")
        except BaseException:
            self.close()
            raise
        return self

    def after_run(self) -> None:
        """Keep serving until Ctrl-C (or SIGTERM), so the run can still be looked at."""
        if self.proc.poll() is not None:
            print(f"cooplift: warning: the web viewer exited with {self.proc.returncode} during the run (see "
                  f"{self.log})", file=sys.stderr)
            return
        print(f"the web viewer keeps serving the run at {self.page_url}  (Ctrl-C stops it)", flush=True)
        try:
            self.proc.wait()
        except KeyboardInterrupt:
            pass

    def close(self) -> None:
        """Stop its whole process group: SIGTERM, then SIGKILL."""
        if self.proc is None:
            return
        for sig, grace in ((signal.SIGTERM, 3.0), (signal.SIGKILL, None)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(grace)
                break
            except subprocess.TimeoutExpired:
                continue
        self.proc.wait()


@dataclass
class NativeViewer(_Viewer):
    """rerun's native viewer. The window is the user's: it stays open after the run. Its log says why when it
    cannot draw (no usable GPU driver, say)."""

    def where(self) -> str:
        return f"the native rerun viewer on {self.stream_url}"

    def start(self) -> NativeViewer:
        problem = display_problem()
        if problem:
            raise ViewerError(f"--viewer spawn: {problem}")
        self.proc = _spawn(_rerun("--bind", HOST, "--port", str(self.grpc_port), "--expect-data-soon", tied=False),
                           self.log)
        _wait_listening(self.proc, (self.grpc_port,), self.log, "the rerun viewer")
        return self

    def exited(self) -> str | None:
        """Why the viewer is gone (its exit and last error line), or None while it runs or after a clean exit."""
        if self.proc is None or self.proc.poll() in (None, 0):
            return None
        lines = self.log.read_text(errors="replace").splitlines() if self.log and self.log.is_file() else []
        errors = [ln for ln in lines if "ERROR" in ln or ln.startswith("Error")]
        why = _plain(errors[-1] if errors else (lines[-1] if lines else ""))
        return f"the native viewer exited with {self.proc.returncode}" + (f": {why}" if why else "")

    def after_run(self) -> None:
        """Only say if the window could not stay open."""
        why = self.exited()
        if why:
            print(f"cooplift: warning: {why} (see {self.log}); the recording options still work", file=sys.stderr)

    def close(self) -> None:
        """Nothing: the window is the user's."""


def _plain(line: str) -> str:
    """A log line without its terminal colours."""
    import re

    return re.sub(r"\x1b\[[0-9;]*m", "", line).strip()


def viewer_problem(kind: str, web_port: int, grpc_port: int) -> str | None:
    """Why `--viewer kind` cannot run here, or None: checked before anything starts."""
    if kind == "spawn":
        problem = display_problem()
        return f"--viewer spawn: {problem}" if problem else port_problem(grpc_port, "--grpc-port")
    if kind == "web":
        if web_port == grpc_port:
            return f"--web-port and --grpc-port are both {web_port}: they must differ"
        return port_problem(web_port, "--web-port") or port_problem(grpc_port, "--grpc-port")
    return None


@contextmanager
def viewing(kind: str, web_port: int, grpc_port: int, log: Path | None):
    """`--viewer none|spawn|web` around a run: yields the viewer to stream to (None for none), then its after_run;
    a web server is stopped however the run ends. A viewer that cannot start raises ViewerError before the run."""
    if kind == "none":
        yield None
        return
    if kind == "spawn":
        shown: WebViewer | NativeViewer = NativeViewer(grpc_port, log).start()
    else:
        shown = WebViewer(grpc_port, log, web_port=web_port).start()
    try:
        print(f"viewer: {shown.where()} (live)", flush=True)
        yield shown
        shown.after_run()
    finally:
        shown.close()
