"""The MAVLink bridge and the emulated vehicle, with real MAVLink 2 bytes over UDP on loopback.

Each test has its own ports; the tests wait on frames with timeouts (no sleeps as synchronisation) and stop every
process they start."""

from __future__ import annotations

import json
import math
import os
import queue
import re
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from cooplift.bridge import frames
from cooplift.bridge.link import NO_TICK_MS, Reader, mavlink, open_link, px4_custom_mode, px4_mode_name, refused_frames
from cooplift.bridge.process import STREAM_HZ, WATCHDOG_S, Bridge, BridgeError
from cooplift.scenario import Vehicle
from cooplift.state import quat_to_rotation
from cooplift.wire import Command
from tests.conftest import ROOT
from tests.helpers import free_port, run_story
from tests.test_distributed import processes_of

SCENARIOS = ROOT / "scenarios"
pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(240)]
G = 9.81


class Peer:
    """The other end of a link, written with plain pymavlink: frames land in a queue, with their arrival time."""

    def __init__(self, url: str, sysid: int, compid: int, key: bytes | None = None) -> None:
        self.conn = open_link(url, sysid, compid, key)
        self.frames: queue.SimpleQueue = queue.SimpleQueue()
        self.seen: set[str] = set()  # the kinds of frame wait() has taken (for a failure's message)
        self.reader = Reader(self.conn, None, lambda item: self.frames.put((time.monotonic(), item[1]))).start()

    def wait(self, kind: str, timeout_s: float, where=lambda m: True, during=None):
        """The first frame of this kind (and condition) within timeout_s; during() is called meanwhile."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if during is not None:
                during()
            try:
                _, frame = self.frames.get(timeout=0.02)
            except queue.Empty:
                continue
            self.seen.add(frame.kind)
            if frame.kind == kind and where(frame.msg):
                return frame.msg
        return None

    def drain(self) -> list:
        out = []
        while True:
            try:
                out.append(self.frames.get_nowait())
            except queue.Empty:
                return out

    def hello(self, timeout_s: float = 20.0):
        """Heartbeat (as a companion computer) every 0.2 s until the vehicle's own HEARTBEAT comes back: a udpin
        vehicle learns where we are from our first frame, and its process may still be starting."""
        last = [0.0]

        def beat() -> None:
            if time.monotonic() - last[0] > 0.2:
                last[0] = time.monotonic()
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0,
                                             0, 4)
        return self.wait("HEARTBEAT", timeout_s, during=beat)

    def close(self) -> None:
        self.reader.stop()
        self.reader.thread.join(1.0)
        self.conn.close()


def start_vehicle(*extra: str, port: int, sysid: int = 1, timeout_s: float = 120.0) -> subprocess.Popen:
    """A standalone emulated vehicle, returned once it says its link is open (its physics compiled first: on a
    fresh or loaded machine that takes seconds). Its output is kept in proc.output for stop()."""
    import threading

    proc = subprocess.Popen([sys.executable, "-m", "cooplift", "vehicle", "--id", "d1", "--mavlink",
                             f"udpin:127.0.0.1:{port}", "--sysid", str(sysid), "--standalone",
                             str(SCENARIOS / "drones-only.toml"), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    proc.output, ready = [], threading.Event()

    def read() -> None:
        for line in proc.stdout:
            proc.output.append(line)
            if "MAVLink system" in line:
                proc.link_open = True
                ready.set()
        ready.set()  # its output ended: it died before (or after) opening its link

    proc.reader, proc.link_open = threading.Thread(target=read, daemon=True), False
    proc.reader.start()
    if not ready.wait(timeout_s) or not proc.link_open:
        died = proc.poll() is not None
        out = stop(proc)
        why = f"it exited with code {proc.returncode}" if died else f"not within {timeout_s:g} s"
        raise AssertionError(f"the vehicle did not open its link ({why}): {out[-1000:]}")
    return proc


def stop(proc: subprocess.Popen) -> str:
    """Its output, once it has ended (SIGTERM, then SIGKILL after 10 s)."""
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    proc.reader.join(10)
    proc.stdout.close()
    return "".join(proc.output)


def level_setpoint(peer: Peer, thrust: float, roll_deg: float = 0.0, yaw_ned_rad: float = math.pi / 2) -> None:
    """SET_ATTITUDE_TARGET: roll about the nose, heading yaw_ned (pi/2: east, the drone's start)."""
    q = frames.quat_enu_flu_to_ned_frd(frames_euler_enu(roll_deg, yaw_ned_rad))
    peer.conn.mav.set_attitude_target_send(NO_TICK_MS, 1, 1, 7, list(q), 0, 0, 0, thrust)


def frames_euler_enu(roll_deg: float, yaw_ned_rad: float) -> np.ndarray:
    from cooplift.state import euler_to_quat

    rpy_ned = np.array([math.radians(roll_deg), 0.0, yaw_ned_rad])
    return euler_to_quat(frames.euler_ned_to_enu(rpy_ned))


def command(peer: Peer, cmd: int, *params: float, stream=None, tries: int = 20):
    """COMMAND_LONG to system 1 and its COMMAND_ACK (None if none came). Sent again every 0.5 s with the
    confirmation count, as ground stations do, but up to 20 times (MAVSDK: 4): beside stress-ng the vehicle's answer
    once took longer than 2 s. A check that no answer comes passes tries=4."""
    p = list(params) + [0.0] * (7 - len(params))
    for k in range(tries):
        peer.conn.mav.command_long_send(1, 1, cmd, k, *p)
        ack = peer.wait("COMMAND_ACK", 0.5, lambda m: m.command == cmd, during=stream)
        if ack is not None:
            return ack
    return None


def stream_for(peer: Peer, seconds: float, thrust: float, roll_deg: float = 0.0) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        level_setpoint(peer, thrust, roll_deg)
        time.sleep(0.02)  # the stream's pace (50 Hz), not a synchronisation


def test_the_emulated_vehicle_obeys_offboard_and_fails_safe_when_the_setpoints_stop():
    port = free_port("udp")
    proc = start_vehicle(port=port)
    peer = Peer(f"udpout:127.0.0.1:{port}", 1, 191)
    try:
        hb = peer.hello()
        assert hb is not None and hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and px4_mode_name(hb.custom_mode) == \
            "loiter" and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        # proof of life first: offboard (and arming in it) is refused without a setpoint stream
        ack = command(peer, mavlink.MAV_CMD_DO_SET_MODE, 1, 6)
        assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED
        assert command(peer, 42424).result == mavlink.MAV_RESULT_UNSUPPORTED  # every command gets its ack
        stream_for(peer, 1.2, 0.0)
        assert command(peer, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, stream=lambda: level_setpoint(peer, 0.0)).result \
            == mavlink.MAV_RESULT_ACCEPTED
        assert command(peer, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, stream=lambda: level_setpoint(peer, 0.0)) \
            .result == mavlink.MAV_RESULT_ACCEPTED
        peer.drain()
        stream_for(peer, 1.5, 0.6)  # hover thrust is 0.5: it climbs
        got = peer.drain()
        pos = [f.msg for _, f in got if f.kind == "LOCAL_POSITION_NED"]
        assert pos[-1].z < -0.1 and pos[-1].vz < 0, "it climbs (NED z is down)"
        span = got[-1][0] - got[0][0]
        assert len(pos) / span >= 50, f"telemetry at {len(pos) / span:.0f} Hz"
        # the roll is reached within 1 s of flight; up to 5 s of wall time for it to show (in one full run the last
        # ATTITUDE after 1 s still read 0.0 deg: the vehicle's telemetry came late on the loaded machine)
        end, rolled = time.monotonic() + 5.0, []
        while time.monotonic() < end and not (rolled and abs(math.degrees(rolled[-1].roll) - 10.0) < 1.0):
            stream_for(peer, 0.1, 0.5, roll_deg=10.0)
            rolled += [f.msg for _, f in peer.drain() if f.kind == "ATTITUDE"]
        assert rolled and abs(math.degrees(rolled[-1].roll) - 10.0) < 1.0, \
            f"rolled to {math.degrees(rolled[-1].roll) if rolled else float('nan'):.1f} deg"
        armed_hb = peer.wait("HEARTBEAT", 5.0, during=lambda: level_setpoint(peer, 0.5, 10.0))  # 1 Hz
        assert armed_hb is not None, "no heartbeat within 5 s"
        assert px4_mode_name(armed_hb.custom_mode) == "offboard" and armed_hb.base_mode & 128
        level_setpoint(peer, 0.5)
        last = time.monotonic()  # the setpoints stop here
        hold = peer.wait("HEARTBEAT", 3.0, lambda m: px4_mode_name(m.custom_mode) != "offboard")
        t_hold = time.monotonic() - last
        assert hold is not None and px4_mode_name(hold.custom_mode) == "loiter"
        assert 0.9 <= t_hold <= 1.4, f"the loss-of-offboard failsafe after {t_hold:.2f} s"
        land = peer.wait("HEARTBEAT", 3.0, lambda m: px4_mode_name(m.custom_mode) == "land")
        assert land is not None, "the failsafe holds, then lands"
    finally:
        peer.close()
        out = stop(proc)
    assert "loss-of-offboard failsafe" in out


class FakePx4:
    """A vehicle end for the bridge written in plain pymavlink: PX4 heartbeats, acks, and a record of setpoints."""

    def __init__(self, port: int, key: bytes | None = None, deny: tuple[int, ...] = ()) -> None:
        self.peer = Peer(f"udpin:127.0.0.1:{port}", 1, 1, key)
        self.deny = deny  # commands it refuses
        self.armed, self.mode = False, px4_custom_mode("posctl")
        self.setpoints: list[tuple[float, object]] = []
        self.commands: list[tuple[float, object]] = []
        self.heard = False

    def serve(self, seconds: float = 0.0) -> None:
        end = time.monotonic() + seconds
        while True:
            for t, f in self.peer.drain():
                if f.kind == "HEARTBEAT" and not self.heard:
                    self.heard = True
                    self.beat()
                elif f.kind == "SET_ATTITUDE_TARGET":
                    self.setpoints.append((t, f.msg))
                elif f.kind == "COMMAND_LONG":
                    self.commands.append((t, f.msg))
                    if f.msg.command in self.deny:
                        self.peer.conn.mav.command_ack_send(f.msg.command, mavlink.MAV_RESULT_DENIED, 0, 0, f.sysid,
                                                            f.compid)
                        continue
                    if f.msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                        self.mode = px4_custom_mode("offboard")
                    elif f.msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                        self.armed = f.msg.param1 > 0.5
                    self.peer.conn.mav.command_ack_send(f.msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, f.sysid,
                                                        f.compid)
                    self.beat()
            if time.monotonic() >= end:
                return
            time.sleep(0.002)

    def beat(self) -> None:
        self.peer.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4,
                                          1 | (128 if self.armed else 0), self.mode, 3)


def make_bridge(port: int, published: list, key: bytes | None = None) -> tuple[Bridge, queue.SimpleQueue]:
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    conn = open_link(f"udpout:127.0.0.1:{port}", 1, 191, key)
    Reader(conn, 1, inbox.put, peer_sysid=1).start()
    bridge = Bridge(conn, "d1", target=1, arm=True, log=lambda m: published.append(("log", m)))
    bridge.fly(Vehicle(), G, 0.1, publish=lambda m: published.append(("state", m)))
    return bridge, inbox


def pump(bridge: Bridge, inbox: queue.SimpleQueue, px4: FakePx4 | None, seconds: float, command=None,
         until=None) -> None:
    """Run bridge (and the fake vehicle, if any) for this long or until until() holds; command() gives the agent's
    command every 50 ms (None: none)."""
    end, next_cmd = time.monotonic() + seconds, 0.0
    while time.monotonic() < end and not (until and until()):
        now = time.monotonic()
        if command is not None and now >= next_cmd:
            bridge.on_command(command(), now)
            next_cmd = now + 0.05
        bridge.tick(now)
        while True:
            try:
                _, frame = inbox.get_nowait()
            except queue.Empty:
                break
            bridge.on_frame(frame, time.monotonic())
        if px4 is not None:
            px4.serve()
        time.sleep(1.0 / STREAM_HZ / 4)


def hover_command(tick: int = 0, **over) -> Command:
    v = Vehicle()
    f = v.mass * G / 4
    fields = dict(tick=tick, id="d1", rotor_forces_n=(f, f, f, f), next_att_rad=(0.0, 0.0, 0.0),
                  next_rate_rad_s=(0.0, 0.0, 0.0))
    fields.update(over)
    return Command(**fields)


def test_the_bridge_streams_only_fresh_finite_setpoints_and_switches_mode_after_a_second_of_them():
    port = free_port("udp")
    px4 = FakePx4(port)
    log: list = []
    bridge, inbox = make_bridge(port, log)
    bridge.on_stale = "land"
    try:
        pump(bridge, inbox, px4, 3.0, command=hover_command)
        first_sp = px4.setpoints[0][0]
        mode = next(t for t, c in px4.commands if c.command == mavlink.MAV_CMD_DO_SET_MODE)
        assert mode - first_sp > 1.0 - 0.02, "OFFBOARD only after more than a second of setpoints (arrival times " \
                                             "jitter by milliseconds)"
        arm = next(c for _, c in px4.commands if c.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert arm.param1 == 1 and arm.target_system == 1 and arm.target_component == 1
        times = np.array([t for t, _ in px4.setpoints])
        assert len(times) / (times[-1] - times[0]) >= 20, "the stream runs at >= 20 Hz"
        sp = px4.setpoints[-1][1]
        assert sp.thrust == pytest.approx(Vehicle().hover_thrust, abs=1e-6), "hover force -> hover thrust"
        assert np.allclose(sp.q, frames.quat_enu_flu_to_ned_frd(np.array([1.0, 0, 0, 0])), atol=1e-6)
        # non-finite or absurd commands never leave the bridge; too much thrust is clamped
        n = len(px4.setpoints)
        bridge.on_command(hover_command(rotor_forces_n=(math.nan, 0.1, 0.1, 0.1)), time.monotonic())
        bridge.on_command(hover_command(next_att_rad=(math.inf, 0.0, 0.0)), time.monotonic())
        bridge.on_command(hover_command(next_att_rad=None), time.monotonic())
        assert bridge.refused_commands == 3
        bridge.on_command(hover_command(rotor_forces_n=(10.0, 10.0, 10.0, 10.0)), time.monotonic())
        px4.serve(0.2)
        assert all(math.isfinite(m.thrust) and all(map(math.isfinite, m.q)) for _, m in px4.setpoints[n:])
        assert px4.setpoints[-1][1].thrust == 1.0
        # the watchdog: the commands stop -> no setpoint after WATCHDOG_S, never a replay
        last = time.monotonic()
        pump(bridge, inbox, px4, 1.5)
        after = [t - last for t, _ in px4.setpoints if t > last]
        assert after and max(after) < WATCHDOG_S + 0.1, f"a setpoint {max(after):.2f} s after the last command"
        assert any("watchdog" in m for k, m in log if k == "log")
        assert any(c.command == mavlink.MAV_CMD_NAV_LAND and t > last for t, c in px4.commands), "--on-stale land"
    finally:
        px4.peer.close()


def test_telemetry_becomes_the_drones_state_and_bad_or_foreign_telemetry_is_ignored():
    port = free_port("udp")
    px4 = FakePx4(port)
    out: list = []
    bridge, inbox = make_bridge(port, out)
    bridge.stamp = "vehicle"
    stranger = None
    try:
        pump(bridge, inbox, px4, 0.3)
        assert bridge.seen_vehicle
        bridge_port = bridge.conn.port.getsockname()[1]  # another system writes to the bridge itself
        stranger = Peer(f"udpout:127.0.0.1:{bridge_port}", 99, 1)
        q_enu = np.array([math.cos(0.2), 0.0, 0.0, math.sin(0.2)])  # yawed 0.4 rad
        q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
        mav = px4.peer.conn.mav
        mav.local_position_ned_send(300, math.nan, 0, 0, 0, 0, 0)  # NaN: ignored
        mav.attitude_quaternion_send(300, 0.9, 0.1, 0.1, 0.1, 0, 0, 0)  # not a unit quaternion: ignored
        mav.local_position_ned_send(300, 2.0, 1.0, -3.0, 0.5, 0.0, -0.1)  # north 2, east 1, up 3
        stranger.conn.mav.local_position_ned_send(300, 5, 5, -5, 0, 0, 0)  # another system: ignored (else it
        pump(bridge, inbox, px4, 0.1)  # would be the position the next attitude completes)
        mav.attitude_quaternion_send(300, *q_ned, 0.1, 0.2, 0.3)
        pump(bridge, inbox, px4, 0.3)
        states = [m for k, m in out if k == "state"]
        assert len(states) == 1
        s = states[0]
        assert s.tick == 3 and s.t_s == pytest.approx(0.3)
        assert np.allclose(s.state[0:3], (1.0, 2.0, 3.0)) and np.allclose(s.state[3:6], (0.0, 0.5, 0.1))
        assert np.allclose(s.state[6:10], q_enu, atol=1e-6)
        assert np.allclose(s.state[10:13], (0.1, -0.2, -0.3), atol=1e-6)
        assert bridge.tel.ignored == 2
        # ODOMETRY (PX4's pose in LOCAL_NED, velocity in BODY_FRD): the same state from one message
        v_frd = frames.flu_to_frd(quat_to_rotation(q_enu).T @ np.array([0.0, 0.5, 0.1]))
        mav.odometry_send(400_000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 2.0, 1.0, -3.0,
                          list(q_ned), *v_frd, 0.1, 0.2, 0.3, [math.nan] * 21, [math.nan] * 21)
        pump(bridge, inbox, px4, 0.3)
        odo = [m for k, m in out if k == "state"][-1]
        assert odo.tick == 4 and np.allclose(odo.state, s.state, atol=1e-6)
    finally:
        if stranger is not None:
            stranger.close()
        px4.peer.close()


def test_a_signed_vehicle_refuses_unsigned_wrongly_signed_and_replayed_frames(tmp_path):
    key = os.urandom(32)
    (tmp_path / "key").write_text(key.hex())
    port = free_port("udp")
    proc = start_vehicle("--signing-key", str(tmp_path / "key"), port=port)
    try:
        for name, peer_key in (("unsigned", None), ("wrongly signed", os.urandom(32))):
            peer = Peer(f"udpout:127.0.0.1:{port}", 1, 191, peer_key)
            peer.hello(timeout_s=2.0 if peer_key is None else 1.0)  # its frames are refused: no answer expected
            stream_for(peer, 1.2, 0.0)
            ack = command(peer, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, tries=4)
            assert ack is None, f"an {name} command was answered"
            peer.close()
        good = Peer(f"udpout:127.0.0.1:{port}", 1, 191, key)
        hb = good.hello()
        assert hb is not None and not hb.base_mode & 128
        stream_for(good, 1.2, 0.0)
        assert command(good, mavlink.MAV_CMD_DO_SET_MODE, 1, 6, stream=lambda: level_setpoint(good, 0.0)).result \
            == mavlink.MAV_RESULT_ACCEPTED
        for confirmation in range(20):  # each try newly signed (the same bytes again would be a replay), streaming
            arm = good.conn.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, confirmation, 1, 0,
                                                    0, 0, 0, 0, 0)
            good.conn.mav.send(arm)
            ack = good.wait("COMMAND_ACK", 0.5, lambda m: m.command == 400, during=lambda: level_setpoint(good, 0.0))
            if ack is not None:
                break
        assert ack is not None, "the signed vehicle did not answer a signed arm within 10 s"
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        signed_arm = bytes(arm.get_msgbuf())
        # armed in offboard on the ground: an unsigned stream of climb setpoints beside the signed idle one
        intruder = Peer(f"udpout:127.0.0.1:{port}", 1, 191)
        good.drain()
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            level_setpoint(good, 0.0)
            level_setpoint(intruder, 0.9)
            time.sleep(0.02)  # the streams' pace
        intruder.close()
        good.drain()
        level_setpoint(good, 0.0)  # (a udpin vehicle answers whoever wrote last: us again)
        good.seen.clear()
        after = good.wait("LOCAL_POSITION_NED", 20.0, during=lambda: level_setpoint(good, 0.0))
        assert after is not None, ("no telemetry: the signed vehicle sent no LOCAL_POSITION_NED within 20 s (frames "
                                   f"heard meanwhile: {sorted(good.seen) or 'none'})")
        assert after.z > -0.005, f"an unsigned setpoint moved a signed vehicle (it climbed to z = {after.z:.3f} m NED)"
        assert command(good, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, stream=lambda: level_setpoint(good, 0.0)) \
            .result == mavlink.MAV_RESULT_ACCEPTED  # disarmed on the ground
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:  # the captured arm frame, replayed
            raw.sendto(signed_arm, ("127.0.0.1", port))
        assert good.wait("COMMAND_ACK", 1.0, lambda m: m.command == 400) is None, "a replayed frame was obeyed"
        hb = good.wait("HEARTBEAT", 10.0)
        assert hb is not None, "the signed vehicle's heartbeat stopped after the replay"
        assert not hb.base_mode & 128, "a replayed arm frame armed the vehicle"
        good.close()
    except AssertionError as exc:  # what the vehicle said is half the story
        raise AssertionError(f"{exc}\n--- the vehicle's log:\n{stop(proc)[-2000:]}") from None
    finally:
        if proc.poll() is None:
            stop(proc)


def test_an_unreachable_vehicle_is_a_clear_error_within_the_connect_timeout():
    port = free_port("udp")
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "cooplift", "bridge", "--id", "d1", "--mavlink",
                           f"udpout:127.0.0.1:{port}", "--connect-timeout", "1.5"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1 and time.monotonic() - t0 < 60  # 1.5 s, and a Python start on a loaded machine
    assert "no HEARTBEAT from vehicle system 1 within 1.5 s" in done.stderr.strip().splitlines()[-1]


@pytest.mark.timeout(300)
def test_the_mission_flies_through_mavlink_hot_join_included(tmp_path, local_report, short_paper):
    port = free_port()
    run = f"m{os.getpid()}-{port}"
    report = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(short_paper), "--via-mavlink",
                           "--quiet", "--listen", f"tcp/127.0.0.1:{port}", "--run", run, "--report", str(report),
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stderr[-2000:]
    doc = json.loads(report.read_text())
    direct = local_report(short_paper)
    assert doc["ok"] and doc["waypoints_reached"] == doc["waypoints_total"] == direct["waypoints_total"]

    def errors(d):
        return [e["error_m"] for e in d["events"] if e["kind"] == "waypoint"]

    assert all(m <= 2 * max(d, 0.005) for m, d in zip(errors(doc), errors(direct), strict=True))
    assert any(e["kind"] == "join" and e["id"] == "d4" for e in doc["events"])
    assert {"vehicle-d4", "bridge-d4", "agent-d4"} <= set(doc["processes"])
    rejections = [ln for log in tmp_path.rglob("*.log") for ln in log.read_text().splitlines() if "reject" in ln]
    assert doc["deadline_misses"] == 0 and doc["rejected_messages"] == 0, (doc["deadline_misses"], rejections[:5])
    log = next(tmp_path.rglob("bridge-d4.log")).read_text()
    assert "vehicle armed, mode offboard" in log
    first = next(tmp_path.rglob("bridge-d1.log")).read_text()  # d1 flies from t = 0
    samples, t_s = re.search(r"took (\d+) position samples up to t = ([\d.]+) s", first).groups()
    assert int(samples) / float(t_s) >= 50 * 0.95, "telemetry at >= 50 Hz of simulated time"
    assert not processes_of(run)


EXTERNAL = """name = "external"
[sim]
control_dt = 0.1
duration = 40.0
[[drones]]
id = "d1"
start = [0.0, 0.6, 0.0]
[[drones]]
id = "d2"
start = [-0.52, -0.3, 0.0]
[[drones]]
id = "d3"
start = [0.52, -0.3, 0.0]
[plan]
waypoints = [[0.0, 0.0, 0.8], [0.4, 0.0, 0.8]]
land = false
"""


@pytest.mark.timeout(120)
def test_an_agent_flies_a_vehicle_the_simhost_does_not_own(tmp_path):
    """--external d1: d1 is an emulated PX4 with physics of its own (the stand-in for a real aircraft) behind a
    bridge whose states carry the mission's ticks; the simhost only mirrors it. It flies in formation."""
    scenario = tmp_path / "external.toml"
    scenario.write_text(EXTERNAL)
    port = free_port()
    run = f"x{os.getpid()}-{port}"
    report = tmp_path / "report.json"
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(scenario), "--clock", "realtime",
                           "--external", "d1", "--quiet", "--listen", f"tcp/127.0.0.1:{port}", "--run", run,
                           "--report", str(report)], capture_output=True, text=True, timeout=110)
    assert done.returncode == 0, run_story(done, tmp_path / "report-logs")
    doc = json.loads(report.read_text())
    assert doc["ok"] and doc["external"] == ["d1"] and {"vehicle-d1", "bridge-d1"} <= set(doc["processes"])
    track = {i: d["tracking_rmse_m"] for i, d in doc["drones"].items()}
    # ok: the team, d1 included, settled at each waypoint. d1's own physics runs on the wall clock, so its tracking
    # grows with the machine's load (its commands come later): 2.2 cm alone, 5.8 cm in a full run (d2, d3: 1.3 cm
    # either way). A sign or frame error puts it metres off; 10 cm is a bar for "in formation", not for the load.
    assert track["d1"] < 0.10 and max(track["d2"], track["d3"]) < 0.02, track
    assert not processes_of(run)


def test_the_bridge_ends_with_the_reason_when_the_vehicle_refuses_offboard():
    port = free_port("udp")
    px4 = FakePx4(port, deny=(mavlink.MAV_CMD_DO_SET_MODE,))
    bridge, inbox = make_bridge(port, [])
    try:
        with pytest.raises(BridgeError, match="refused OFFBOARD: MAV_RESULT_DENIED"):
            pump(bridge, inbox, px4, 5.0, command=hover_command)
    finally:
        px4.peer.close()


def test_a_signed_bridge_talks_only_to_a_signed_vehicle():
    key = os.urandom(32)
    for vehicle_key, talks in ((key, True), (None, False), (os.urandom(32), False)):
        port = free_port("udp")
        px4 = FakePx4(port, key=vehicle_key)
        bridge, inbox = make_bridge(port, [], key=key)
        try:
            pump(bridge, inbox, px4, 0.5, command=hover_command)  # the bridge's heartbeats: the vehicle learns
            px4.beat()  # where it is, and shows itself (even if it could not check their signature)
            pump(bridge, inbox, px4, 1.0, command=hover_command)
            assert bridge.seen_vehicle is talks and bool(px4.setpoints) is talks
            if not talks:
                assert refused_frames(bridge.conn) > 0, "its heartbeats were refused, and counted"
        finally:
            px4.peer.close()


def test_a_joiners_vehicle_counts_its_loss_of_offboard_timer_from_the_tick_its_drone_enters_the_world():
    """A joiner's vehicle is armed in offboard (the bridge's neutral stream) long before the simhost's clock reaches
    it; its first tick at t = 25 s without a setpoint is not a second of silence (it failed safe at once, beside a CPU
    hog, when the joiner's first answer was slow: 'its autopilot left offboard ... at t = 25.1 s')."""
    from cooplift.bridge.vehicle import OFFBOARD_LOSS_S, Autopilot, Setpoint
    from cooplift.state import drone_at_rest

    ap = Autopilot(Vehicle(), 9.81, 0.1)
    level = Setpoint(np.array([1.0, 0.0, 0.0, 0.0]), 0.0, np.zeros(3), NO_TICK_MS)
    ap.take_setpoint(level, wall_s=100.0)
    assert ap.command(mavlink.MAV_CMD_DO_SET_MODE, (1, 6, 0), 100.0) == mavlink.MAV_RESULT_ACCEPTED
    assert ap.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), 100.0) == mavlink.MAV_RESULT_ACCEPTED
    at_rest = drone_at_rest((2.0, -1.0, 0.0))
    ap.actuate(at_rest, 25.0, None)  # its first tick; the answer is late
    assert ap.mode == "offboard" and not ap.failsafe
    ap.actuate(at_rest, 25.0 + OFFBOARD_LOSS_S, None)  # a second with none: now it is lost
    assert ap.mode == "loiter" and ap.failsafe


def test_a_udp_flood_leaves_the_reader_bounded_and_the_link_alive():
    """Garbage and valid frames from 20 sockets for 3 s, nobody draining: pymavlink's buffer of unparsed bytes and
    the frames waiting for the main loop stay bounded (the buffer grew to 48 MB in 10 s, and the standalone vehicle
    kept +43-120 MB after such floods), and a heartbeat sent after the flood still comes through."""
    from pymavlink.dialects.v20 import common

    from cooplift.bridge.link import MAX_BACKLOG, MAX_UNPARSED_BYTES

    port = free_port("udp")
    conn = open_link(f"udpin:127.0.0.1:{port}", 1, 1)
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    reader = Reader(conn, 1, inbox.put, backlog=inbox.qsize).start()
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(20)]
    mav = common.MAVLink(None, srcSystem=255)
    beat = mav.heartbeat_encode(6, 8, 0, 0, 0).pack(mav)
    rng, most = np.random.default_rng(1), 0
    try:
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            for s in socks:
                s.sendto(beat if rng.random() < 0.3 else rng.bytes(int(rng.integers(1, 1400))), ("127.0.0.1", port))
            most = max(most, conn.mav.buf_len())
        assert most <= MAX_UNPARSED_BYTES + 1400 and inbox.qsize() <= MAX_BACKLOG, (most, inbox.qsize())
        assert reader.bad > 0 and reader.dropped > 0, (reader.bad, reader.dropped)
        while not inbox.empty():
            inbox.get()
        end = time.monotonic() + 10.0
        while time.monotonic() < end:  # the link still takes frames: a heartbeat comes through
            socks[0].sendto(beat, ("127.0.0.1", port))
            try:
                if inbox.get(timeout=0.1)[1].kind == "HEARTBEAT":
                    break
            except queue.Empty:
                continue
        else:
            raise AssertionError("no heartbeat came through after the flood")
    finally:
        reader.stop()
        reader.thread.join(timeout=5)
        conn.close()
        for s in socks:
            s.close()
