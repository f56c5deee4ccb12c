"""The rerun recording: a run's .rrd verifies with rerun's own tool and holds every entity, one frame per tick."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from cooplift.app.cli import main
from tests.conftest import ROOT

RERUN = Path(sys.executable).parent / "rerun"
CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows .* - (/\S+) - data columns")


def rows_per_entity(rrd: Path) -> Counter:
    """Rows logged per entity path, read back by `rerun rrd print`."""
    out = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    rows: Counter = Counter()
    for line in out.splitlines():
        m = CHUNK.match(line)
        if m:
            rows[m.group(2)] += int(m.group(1))
    return rows


def verify(rrd: Path) -> None:
    r = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.fixture(scope="module")
def paper_rrd(tmp_path_factory):
    """The paper's first 45 s (lift-off, the first waypoint, d4's join and hook), recorded: the run ends there on
    its duration (exit 1), and the recording must still be whole."""
    folder = tmp_path_factory.mktemp("rrd")
    rrd = folder / "paper.rrd"
    scenario = folder / "paper-45s.toml"
    scenario.write_text((ROOT / "scenarios" / "paper.toml").read_text().replace("duration = 150.0", "duration = 45.0"))
    assert main(["run", str(scenario), "--local", "--quiet", "--rrd", str(rrd),
                 "--report", str(folder / "report.json")]) == 1
    return rrd, folder


@pytest.mark.slow
def test_a_local_run_records_every_entity_once_a_tick(paper_rrd):
    import json

    rrd, folder = paper_rrd
    verify(rrd)
    rows = rows_per_entity(rrd)
    report = json.loads((folder / "report.json").read_text())
    ticks = round(report["sim_time_s"] / 0.1) + 1  # every tick's start, and where it ended
    for i in ("d1", "d2", "d3", "d4"):
        for entity in (f"/world/drones/{i}", f"/plots/force/{i}/x/estimate", f"/plots/force/{i}/x/rope",
                       f"/plots/rotors/{i}/1", f"/plots/solve_ms/{i}", f"/plots/tension_n/{i}",
                       f"/world/trails/{i}", f"/world/drones/{i}/rotors"):
            assert rows[entity] > 0, entity
    assert rows["/world/drones/d1"] == ticks
    assert rows["/world/drones/d4"] == ticks - round(25.0 / 0.1)  # the joiner from its join on
    for entity in ("/world/box", "/plots/box/height_m", "/world/ropes", "/world/refs", "/world/plans"):
        assert rows[entity] >= ticks - 1, entity
    assert rows["/world/waypoints"] == 1 and rows["/events"] >= 6  # phases, lift-off, a waypoint, join, hook


def test_a_bad_rrd_path_is_refused_before_the_flight(tmp_path, capsys):
    (tmp_path / "adir").mkdir()
    assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--local", "--quiet", "--rrd",
                 str(tmp_path / "adir"), "--out", str(tmp_path / "o")]) == 2
    assert "--rrd" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_viewer_spawn_without_a_display_is_refused_before_anything_starts(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--local", "--quiet", "--viewer", "spawn",
                 "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--viewer spawn: no display here" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_taken_viewer_port_is_refused_before_anything_starts(tmp_path, capsys):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--local", "--quiet", "--viewer", "web",
                     "--web-port", str(port), "--out", str(tmp_path / "o")]) == 2
    assert f"--web-port {port}: cannot listen" in capsys.readouterr().err and not (tmp_path / "o").exists()


def _other_addresses() -> list[str]:
    """Addresses of this machine that are not 127.0.0.1: another loopback one (a socket bound to 127.0.0.1 does not
    answer there, one bound to all interfaces does) and every interface's IPv4 address."""
    ip = shutil.which("ip")
    out = subprocess.run([ip, "-4", "-o", "addr"], capture_output=True, text=True).stdout if ip else ""
    found = re.findall(r"inet (\d+\.\d+\.\d+\.\d+)/", out)
    return ["127.0.0.2"] + [a for a in found if not a.startswith("127.")]


def _answers(host: str, port: int) -> bool:
    import socket

    with socket.socket() as s:
        s.settimeout(1.0)
        return s.connect_ex((host, port)) == 0


BLOCKED_FETCH = re.compile(r"net::ERR_NAME_NOT_RESOLVED https?://(?!127\.0\.0\.1)|TypeError: Failed to fetch")


@pytest.mark.browser
@pytest.mark.network
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_the_web_viewer_serves_the_live_run_on_loopback_only_to_chromium(tmp_path):
    """`cooplift run --viewer web` (distributed): the page and the gRPC proxy listen on 127.0.0.1 and nowhere else;
    headless chromium loads the viewer with the run's data and no console error but the blocked internet fetches;
    the screenshot is not a blank page; after the mission the viewer stays up until Ctrl-C, and then the run exits
    with the mission's code, leaving no viewer behind."""
    import json
    import os
    import queue
    import signal
    import threading

    from tests.browser import CHROMIUM, Chromium, pixel_spread
    from tests.helpers import free_port, reap

    if CHROMIUM is None:
        pytest.skip("Debian's chromium is not installed here (apt-get install chromium; .ci/run installs it)")
    web, grpc, zport = free_port(), free_port(), free_port()
    report = tmp_path / "report.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cooplift", "run", str(ROOT / "scenarios" / "paper-three.toml"), "--quiet",
         "--viewer", "web", "--web-port", str(web), "--grpc-port", str(grpc), "--listen", f"tcp/127.0.0.1:{zport}",
         "--run", f"web{os.getpid()}", "--report", str(report)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: queue.SimpleQueue = queue.SimpleQueue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()

    def line_with(text: str, timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while True:
            line = lines.get(timeout=max(end - time.monotonic(), 0.01))
            if text in line:
                return line

    browser = None
    try:
        url = re.search(r"(http://127\.0\.0\.1:\d+/\S+)", line_with("viewer: http", 60)).group(1)
        for port in (web, grpc):
            assert _answers("127.0.0.1", port)
            for other in _other_addresses():
                assert not _answers(other, port), f"the viewer answers on {other}:{port}"
        browser = Chromium()
        page = browser.open_viewer(url + "&renderer=webgl&persist=0")
        (tmp_path / "viewer.png").write_bytes(page.screenshot_png)
        assert page.ready, f"the viewer never held data ({page.seconds:.0f} s); errors: {page.errors[:3]}"
        unexpected = [e for e in page.errors if not BLOCKED_FETCH.search(e)]
        assert unexpected == [], unexpected
        assert pixel_spread(page.screenshot_png) > 10.0, f"a blank page: {tmp_path / 'viewer.png'}"
        line_with("keeps serving the run", 180)  # the mission is over; the viewer lingers
        assert _answers("127.0.0.1", web)
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(30) == 0
        assert json.loads(report.read_text())["ok"]
        assert not _answers("127.0.0.1", web) and not _answers("127.0.0.1", grpc)
    finally:
        if browser is not None:
            browser.close()
        reap(proc)
    leftover = subprocess.run(["pgrep", "-f", f"--web-viewer-port {web}"], capture_output=True, text=True).stdout
    assert leftover.strip() == "", "a viewer server outlived its run"


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_viewer_spawn_starts_the_native_viewer_on_loopback_and_a_viewer_that_exits_is_reported_in_one_line(tmp_path):
    """Under a virtual X display (Xvfb), `--viewer spawn` starts rerun's native viewer listening on 127.0.0.1 at
    --grpc-port, names the URL the run streams to, and the run completes. Debian's Xvfb has only Mesa's llvmpipe GL,
    on which the viewer cannot draw (it exits: "Adapter does not support drawing to texture format R32Float"), here
    and in CI: then the run says so in one line, with the viewer's own reason and viewer.log. Where it can draw, its
    window stays open after the run (it is the user's), on loopback only."""
    import os
    import signal

    from tests.helpers import free_port

    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        pytest.skip("Xvfb is not installed here, so there is no display to open a window on (apt-get install xvfb)")
    display = f":{free_port() % 50000 + 1000}"
    server = subprocess.Popen([xvfb, display, "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    grpc = free_port()
    viewer_pids: list[int] = []
    try:
        socket_file = Path(f"/tmp/.X11-unix/X{display[1:]}")
        end = time.monotonic() + 30
        while not socket_file.exists():  # the display is up when its socket is
            assert server.poll() is None and time.monotonic() < end, "Xvfb did not start"
            time.sleep(0.05)
        env = {**os.environ, "DISPLAY": display}
        env.pop("WAYLAND_DISPLAY", None)
        r = subprocess.run([sys.executable, "-m", "cooplift", "run", str(ROOT / "scenarios" / "paper-three.toml"),
                            "--local", "--quiet", "--viewer", "spawn", "--grpc-port", str(grpc),
                            "--report", str(tmp_path / "report.json")], capture_output=True, text=True, env=env,
                           timeout=150)
        viewer_pids = [int(p) for p in subprocess.run(["pgrep", "-f", f"--port {grpc} --expect-data-soon"],
                                                      capture_output=True, text=True).stdout.split()]
        assert r.returncode == 0, r.stderr[-2000:]
        assert f"viewer: the native rerun viewer on rerun+http://127.0.0.1:{grpc}/proxy" in r.stdout
        log = re.sub(r"\x1b\[[0-9;]*m", "", (tmp_path / "report-logs" / "viewer.log").read_text())
        assert f"Listening for gRPC connections on 127.0.0.1:{grpc}" in log, log[-2000:]  # started, on loopback
        warning = [ln for ln in r.stderr.splitlines() if "native viewer exited" in ln]
        if viewer_pids:  # it can draw here: the window stays open, reachable on loopback only
            assert not warning, warning
            assert _answers("127.0.0.1", grpc) and not any(_answers(a, grpc) for a in _other_addresses())
        else:  # it exited: said once, with the error it logged, pointing at its log
            reason = [ln for ln in log.splitlines() if ln.startswith("Error")]
            assert len(warning) == 1 and "viewer.log" in warning[0], r.stderr[-2000:]
            assert reason and reason[-1] in warning[0], (reason, warning)
    finally:
        for pid in viewer_pids:
            os.kill(pid, signal.SIGKILL)
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(10)


def test_a_rigid_payload_is_recorded_oriented_with_its_ropes_at_the_hooks_and_its_tilt(tmp_path):
    """payloads/bar-two.toml's first 40 s to an .rrd: world/box carries a pose per tick (an oriented box of the
    bar's size), plots/box/tilt_deg its tilt, and the ropes end at the bar's ends, not its centre; trace.npz has
    box/attitude."""
    import numpy as np

    rrd = tmp_path / "bar.rrd"
    scenario = tmp_path / "bar-40s.toml"
    scenario.write_text((ROOT / "scenarios" / "payloads" / "bar-two.toml").read_text()
                        .replace("duration = 200.0", "duration = 40.0"))
    main(["run", str(scenario), "--local", "--quiet", "--rrd", str(rrd), "--trace", "--out", str(tmp_path / "o"),
          "--report", str(tmp_path / "report.json")])
    verify(rrd)
    rows = rows_per_entity(rrd)
    assert rows["/world/box"] > 300 and rows["/plots/box/tilt_deg"] > 300, rows
    printed = subprocess.run([str(RERUN), "rrd", "print", "--verbose", str(rrd)], capture_output=True, text=True,
                             check=True).stdout
    assert "Quaternion" in printed or "quaternion" in printed
    arrays = np.load(tmp_path / "o" / "trace.npz")
    att = arrays["box/attitude"]
    assert att.shape[1] == 7 and np.allclose(np.linalg.norm(att[:, :4], axis=1), 1.0)
    box, d1 = arrays["box/state"][-1, :3], arrays["d1/state"][-1, :3]
    assert abs(d1[0] - box[0]) > 1.3  # d1 flies above the bar's end, a metre out, plus its rope's lean (1.7 m here;
    # the slots of a point box: 0.9 m)


def test_the_recorder_stops_once_it_holds_the_last_snapshot_the_end_names(tmp_path):
    """viewer/process.py's Recorder with scripted messages and a real .rrd: the end (the last progress message) may
    come before the last snapshots (zenoh-python hands each subscription's messages over on a thread of its own),
    and the recorder waits for them; after a simhost that vanished without an end it waits a grace, not for ever."""
    import msgspec

    from cooplift import wire
    from cooplift.scenario import load_scenario
    from cooplift.simhost.host import SimHost
    from cooplift.viewer.log import RunLog
    from cooplift.viewer.process import END_WAIT_S, GONE_GRACE_S, Recorder
    from cooplift.wire import Keys, Phase, Progress

    scenario = load_scenario(ROOT / "scenarios" / "paper-three.toml")
    first = SimHost(scenario).snapshot()
    world = [wire.encode(msgspec.structs.replace(first, tick=k, t_s=0.1 * k)) for k in range(6)]
    end = wire.encode(Progress(tick=5, t_s=0.5, phase=Phase.DONE, waypoint=3, waypoints_total=3, drones=3,
                               ended=True))
    rrd = tmp_path / "r.rrd"
    rec = Recorder(RunLog.open(scenario, rrd=rrd), Keys("r"), wire.Gate(lambda _: None))
    assert rec.wait_s(0.0) is None  # the run is on: the next message may take as long as it takes
    for payload in world[:3]:
        rec.take("world", None, payload, now=1.0)
    rec.take("progress", None, end, now=1.0)
    assert not rec.done and rec.wait_s(1.0) == END_WAIT_S  # ticks 3-5 are still on their way
    for payload in world[3:]:
        assert not rec.done
        rec.take("world", None, payload, now=1.1)
    assert rec.done and rec.close() is None
    assert rows_per_entity(rrd)["/world/drones/d1"] == 6

    gone = Recorder(RunLog.open(scenario, rrd=tmp_path / "g.rrd"), Keys("r"), wire.Gate(lambda _: None))
    gone.take("world", None, world[0], now=2.0)
    gone.take("gone", None, None, now=2.0)
    assert not gone.done and gone.wait_s(2.0) == GONE_GRACE_S
    gone.close()
