"""MAVSDK (the mavsdk package, 4.x: the native MAVSDK library in-process) as the judge: a third-party MAVLink
implementation flies our emulated vehicle as a ground station would, and plays the autopilot our bridge talks to.
Real MAVLink 2 over UDP on loopback, a free port each."""

from __future__ import annotations

import asyncio
import json
import math
import queue
import threading
import time

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

from cooplift.bridge import frames
from cooplift.scenario import Vehicle, load_scenario
from tests.conftest import ROOT
from tests.helpers import free_port
from tests.test_mavlink import hover_command, pump, start_vehicle, stop

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(120)]
G = 9.81


async def first(stream, timeout_s: float = 10.0, where=lambda x: True):
    """The first item of a MAVSDK subscription that satisfies where (then unsubscribe)."""
    async def take():
        async for item in stream:
            if where(item):
                return item
    try:
        return await asyncio.wait_for(take(), timeout_s)
    finally:
        await stream.aclose()


def test_mavsdk_as_ground_station_discovers_arms_and_flies_the_emulated_vehicle_offboard():
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import Attitude, OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    port = free_port("udp")
    proc = start_vehicle(port=port)

    async def fly() -> dict:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as m:
            await m.add_any_connection(f"udpout://127.0.0.1:{port}")
            drone = await m.first_autopilot(30.0)
            assert drone is not None, "MAVSDK did not discover the vehicle"
            tel, action, offboard = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)
            out = {"pv": await first(tel.subscribe_position_velocity_ned()),
                   "q": await first(tel.subscribe_attitude_quaternion()),
                   "armed0": await first(tel.subscribe_armed()),
                   "mode0": (await first(tel.subscribe_flight_mode())).name}
            await action.arm()
            out["armed1"] = await first(tel.subscribe_armed(), where=bool)
            await offboard.set_attitude(Attitude(0.0, 0.0, 90.0, 0.6))  # nose east as it stands; above hover
            await offboard.start()
            out["mode1"] = (await first(tel.subscribe_flight_mode(), where=lambda f: f.name == "OFFBOARD")).name
            await asyncio.sleep(1.5)  # it flies under MAVSDK's own 20 Hz setpoint stream
            out["pv1"] = await first(tel.subscribe_position_velocity_ned())
            await offboard.set_attitude(Attitude(10.0, 0.0, 90.0, 0.5))
            await asyncio.sleep(1.0)
            out["euler"] = await first(tel.subscribe_attitude_euler())
            await offboard.stop()  # MAVSDK asks for hold
            out["mode2"] = (await first(tel.subscribe_flight_mode(), where=lambda f: f.name != "OFFBOARD")).name
            for plugin in (offboard, action, tel):
                plugin.destroy()
            return out

    try:
        out = asyncio.run(fly())
    finally:
        log = stop(proc)
    start_enu = next(d.start for d in load_scenario(ROOT / "scenarios" / "drones-only.toml").drones if d.id == "d1")
    assert (out["pv"].position.north_m, out["pv"].position.east_m) == pytest.approx(start_enu[1::-1], abs=1e-4)
    assert out["q"].w == pytest.approx(math.sqrt(0.5), abs=1e-3) and out["q"].z == pytest.approx(math.sqrt(0.5),
                                                                                                abs=1e-3)
    assert out["armed0"] is False and out["mode0"] == "HOLD"
    assert out["armed1"] is True and out["mode1"] == "OFFBOARD"
    assert out["pv1"].position.down_m < -0.2 and out["pv1"].velocity.down_m_s < 0, "it climbs under thrust > hover"
    assert abs(out["euler"].roll_deg - 10.0) < 1.5 and abs(out["euler"].yaw_deg - 90.0) < 2.0, out["euler"]
    assert out["mode2"] == "HOLD", log


def test_mavsdk_as_the_autopilot_receives_the_bridges_arm_mode_switch_and_exact_setpoints():
    from mavsdk.asyncio.plugins.action_server import ActionServerAsync, AllowableFlightModes, FlightMode
    from mavsdk.asyncio.plugins.mavlink_direct_server import MavlinkDirectServerAsync

    from cooplift.bridge.link import Reader, open_link
    from cooplift.bridge.process import Bridge

    port = free_port("udp")
    v = Vehicle()
    f = v.mass * G / 4
    cmd = hover_command(rotor_forces_n=(1.1 * f, 1.2 * f, 1.0 * f, 1.1 * f), next_att_rad=(0.05, -0.03, 0.4),
                        next_rate_rad_s=(0.1, -0.2, 0.05))
    expected = frames.attitude_setpoint(np.array(cmd.rotor_forces_n), np.array(cmd.next_att_rad),
                                        np.array(cmd.next_rate_rad_s), v.mass, G, v.hover_thrust)
    done = threading.Event()
    log: list[str] = []

    def bridge_side() -> None:
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        conn = open_link(f"udpout:127.0.0.1:{port}", 1, 191)
        reader = Reader(conn, 1, inbox.put, peer_sysid=1).start()
        bridge = Bridge(conn, "d1", target=1, arm=True, log=log.append)
        bridge.fly(v, G, 0.1, publish=None)
        try:
            pump(bridge, inbox, None, 30.0, command=lambda: cmd, until=done.is_set)
        finally:
            reader.stop()
            conn.close()

    async def autopilot() -> dict:
        async with Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT)) as m:
            await m.add_any_connection(f"udpin://127.0.0.1:{port}")
            sc = await m.server_component()
            action, direct = ActionServerAsync(sc), MavlinkDirectServerAsync(sc)
            await action.set_flight_mode(FlightMode.POSCTL)
            await action.set_armable(True, True)
            await action.set_allowable_flight_modes(AllowableFlightModes(*[True] * 7))
            got: dict = {"arm": [], "mode": [], "att": []}

            async def arms():
                async for result, arm in action.subscribe_arm_disarm():
                    got["arm"].append((result.name, arm.arm))

            async def modes():
                async for result, mode in action.subscribe_flight_mode_change():
                    got["mode"].append((result.name, mode.name))

            async def setpoints():
                async for msg in direct.subscribe_message("SET_ATTITUDE_TARGET"):
                    got["att"].append((time.monotonic(), msg.system_id, msg.component_id,
                                       json.loads(msg.fields_json)))

            tasks = [asyncio.create_task(c()) for c in (arms, modes, setpoints)]
            thread = threading.Thread(target=bridge_side, daemon=True)
            thread.start()
            end = time.monotonic() + 20.0
            while time.monotonic() < end and not got["arm"]:
                await asyncio.sleep(0.05)  # polling MAVSDK's callbacks; the bridge's arm ends the wait
            done.set()
            thread.join(5.0)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            action.destroy()
            direct.destroy()
            return got

    got = asyncio.run(autopilot())
    assert ("SUCCESS", "OFFBOARD") in got["mode"], (got["mode"], log)
    assert got["arm"] and got["arm"][0] == ("SUCCESS", True), (got["arm"], log)
    first_sp = got["att"][0][0]
    assert all(sysid == 1 and compid == 191 for _, sysid, compid, _ in got["att"])
    fields = got["att"][-1][3]
    assert fields["target_system"] == 1 and fields["target_component"] == 1 and fields["type_mask"] == 0
    assert np.allclose(fields["q"], expected.q_ned_frd, atol=1e-6)
    assert fields["thrust"] == pytest.approx(expected.thrust, abs=1e-6)
    rates = (fields["body_roll_rate"], fields["body_pitch_rate"], fields["body_yaw_rate"])
    assert np.allclose(rates, expected.body_rates_frd_rad_s, atol=1e-6)
    assert not any("refused" in m for m in log)
    assert first_sp < time.monotonic()
