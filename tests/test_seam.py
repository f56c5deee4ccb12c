"""The message seam: wire messages round-trip and are checked, the role steps and the Recorder work on messages
alone, and the kernel imports no role."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift import wire
from cooplift.recorder import Recorder
from cooplift.report import Outcome, Status, write_report
from cooplift.scenario import load_scenario, parse_scenario
from cooplift.state import drone_at_rest
from cooplift.wire import Command, DroneState, Phase, Plan, Reference, Snapshot
from tests.conftest import ROOT

ROLES = ("app", "agents", "simhost", "planner", "bridge", "viewer", "benchmarks")
KERNEL = ["cooplift", "cooplift.state", "cooplift.scenario", "cooplift.wire", "cooplift.report", "cooplift.recorder",
          "cooplift.geometry", "cooplift.zconfig"]


def test_the_kernel_imports_no_role_and_no_transport_when_imported():
    """At import time (zconfig opens Zenoh only when asked): a role process pays for what it uses."""
    code = ("import sys\n" + "".join(f"import {m}\n" for m in KERNEL) +
            f"bad = [m for m in sys.modules if m.split('.')[0] in ('zenoh', 'rerun', 'matplotlib', 'numba') "
            f"or m.split('.')[:2] in [['cooplift', r] for r in {ROLES}]]\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == ""


@pytest.mark.slow
@pytest.mark.xdist_group("installed")
def test_the_layer_contracts_hold_on_the_installed_package(installed_site, tmp_path):
    """import-linter's contracts (pyproject.toml) on the package as installed, where the role folders are
    subpackages of cooplift: the layers, no role importing another, the kernel importing none. The kernel contract
    names every kernel module, so a new one cannot slip past it."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    kernel = {f"cooplift.{p.stem}" for p in (ROOT / "cooplift").glob("*.py") if p.stem not in ("__init__", "__main__")}
    forbidden = next(c for c in config["contracts"] if c["type"] == "forbidden")
    assert set(forbidden["source_modules"]) == kernel
    assert set(forbidden["forbidden_modules"]) == {f"cooplift.{r}" for r in ROLES}
    lint = [str(Path(sys.executable).with_name("lint-imports")), "--config", str(ROOT / "pyproject.toml"), "--no-cache"]
    done = subprocess.run(lint, cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(installed_site)},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "0 broken" in done.stdout, done.stdout[-3000:]


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(finite, min_size=4, max_size=4), st.lists(st.tuples(finite, finite, finite), max_size=30))
def test_a_command_round_trips_exactly(forces, plan):
    cmd = Command(tick=3, id="d1", rotor_forces_n=tuple(forces), plan_pos_m=tuple(plan))
    back, reason = wire.decode(Command, wire.encode(cmd))
    assert reason is None and back == cmd


STATE = tuple(drone_at_rest([0.0, 0.0, 1.0]).tolist())


@pytest.mark.parametrize("payload,needle", [
    (b"\x00garbage", "Command"),
    (msgspec.msgpack.encode({"version": 1, "tick": 0, "id": "d1", "rotor_forces_n": [0.1, 0.1, 0.1]}), "length"),
    (msgspec.msgpack.encode({"version": 2, "tick": 0, "id": "d1", "rotor_forces_n": [0.1] * 4}), "version"),
    (msgspec.msgpack.encode({"version": 1, "tick": 0, "id": "d1", "rotor_forces_n": [0.1, float("nan"), 0, 0]}),
     "finite"),
    (msgspec.msgpack.encode({"version": 1, "tick": 0, "id": "d1", "rotor_forces_n": [1e308] * 4}), "finite"),
    (msgspec.msgpack.encode({"version": 1, "tick": -1, "id": "d1", "rotor_forces_n": [0.1] * 4}), "tick"),
    (msgspec.msgpack.encode({"version": 1, "tick": 0, "id": "D 1", "rotor_forces_n": [0.1] * 4}), "id"),
    (msgspec.msgpack.encode({"version": 1, "tick": 0, "id": "d1", "rotor_forces_n": [0.1] * 4, "x": 1}), "x"),
])
def test_bad_commands_are_refused_with_a_reason(payload, needle):
    msg, reason = wire.decode(Command, payload)
    assert msg is None and needle in reason


def test_the_gate_checks_tick_and_id_and_counts():
    gate = wire.Gate()
    good = wire.encode(Command(tick=5, id="d1", rotor_forces_n=(0.1,) * 4))
    assert gate.accept(Command, "k", good, tick=5, drone_id="d1") is not None
    assert gate.accept(Command, "k", good, tick=6, drone_id="d1") is None
    assert gate.accept(Command, "k", good, tick=5, drone_id="d2") is None
    assert gate.accept(Command, "k", b"", tick=5) is None
    assert gate.rejected == 3


def test_a_state_must_have_a_unit_quaternion():
    bad = list(STATE)
    bad[6] = 2.0
    msg, reason = wire.decode(DroneState, msgspec.msgpack.encode(
        {"version": 1, "tick": 0, "t_s": 0.0, "id": "d1", "state": bad}))
    assert msg is None and "quaternion" in reason


def test_a_state_carries_only_its_own_reference_of_its_own_tick():
    """In lockstep the simhost sends each drone's reference inside its state (JoinReply.ref_in_state): it round-trips
    exactly, and one of another drone or another tick is refused, naming both."""
    ref = Reference(tick=4, t_s=0.4, id="d1", pos_m=(1.0, 2.0, 1.5), vel_m_s=(0.1, 0.0, 0.0), yaw_rad=0.3)
    state = DroneState(tick=4, t_s=0.4, id="d1", state=STATE, ref=ref)
    assert wire.decode(DroneState, wire.encode(state)) == (state, None)
    for other in (msgspec.structs.replace(ref, id="d2"), msgspec.structs.replace(ref, tick=3)):
        msg, reason = wire.decode(DroneState, wire.encode(msgspec.structs.replace(state, ref=other)))
        assert msg is None and reason.startswith("DroneState: ref: the reference of") and "'d1' at tick 4" in reason


def test_a_snapshot_with_mismatched_rows_is_refused():
    snap = Snapshot(tick=0, t_s=0.0, ids=("a", "b"), states=(STATE,), hooked=(True, True), failsafe=(False, False),
                    rope_force_n=((0.0, 0.0, 0.0),) * 2)
    msg, reason = wire.decode(Snapshot, wire.encode(snap))
    assert msg is None and "states" in reason


# --- the Recorder judges what CONTRACT.md says it judges ----------------------------------------------------------
def _snap(tick, t, z, rope_n):
    return Snapshot(tick=tick, t_s=t, ids=("d1",), states=(tuple(drone_at_rest([0.0, 0.0, z]).tolist()),),
                    hooked=(True,), failsafe=(False,), rope_force_n=(rope_n,), box=(0.0, 0.0, 0.5, 0.0, 0.0, 0.0))


def test_the_force_estimate_is_judged_from_two_seconds_after_hooking():
    """The estimate is 1 N wrong for the first 2 s after hooking (t = 0) and exact afterwards: the RMSE is 0."""
    s = parse_scenario((ROOT / "scenarios" / "paper-three.toml").read_text())
    rec = Recorder(s)
    rope = (0.0, 0.01, -0.02)
    before = _snap(0, 0.0, 1.0, rope)
    for k in range(40):
        t = round(k * 0.1, 10)
        after = _snap(k + 1, t + 0.1, 1.0, rope)
        plan = Plan(tick=k, t_s=t, phase=Phase.CRUISE, waypoint=1, waypoints_total=5,
                    refs=(Reference(tick=k, t_s=t, id="d1", pos_m=(0.0, 0.0, 1.0)),))
        est = (1.0, 0.0, 0.0) if t < 2.0 else rope
        rec.tick(before, plan, {"d1": Command(tick=k, id="d1", rotor_forces_n=(0.08,) * 4,
                                              force_estimate_n=est)}, after)
        before = after
    report = rec.report(before, Outcome(Status.COMPLETED), 1.0, mode="local", clock="lockstep")
    assert report.drones["d1"].disturbance_rmse_n == pytest.approx(0.0, abs=1e-15)
    assert rec.drones["d1"].n_dist == 20


def test_the_scenario_a_role_fetches_decodes_through_wire():
    """fetch_scenario (cooplift.zconfig) decodes the simhost's scenario with wire.decode: a bad one is a reason,
    never an exception (a DecodeError escaped the planner's own decoder before)."""
    from cooplift.scenario import Scenario

    s = load_scenario(ROOT / "scenarios" / "paper.toml")
    assert wire.decode(Scenario, wire.encode(s)) == (s, None)
    for bad in (b"\xc1", wire.encode(msgspec.structs.replace(s, name="")), b"", msgspec.msgpack.encode({"x": 1})):
        msg, reason = wire.decode(Scenario, bad)
        assert msg is None and reason.startswith("Scenario: "), reason


def test_a_reply_is_checked_like_every_other_message():
    """A refusal must say why; an accepted join must carry what the agent builds its controller from."""
    from cooplift.scenario import ControllerConfig, Vehicle
    from cooplift.wire import GoalReply, JoinReply

    good = JoinReply(ok=True, id="d1", vehicle=Vehicle(), controller=ControllerConfig())
    assert wire.decode(JoinReply, wire.encode(good)) == (good, None)
    for bad, why in ((JoinReply(ok=False), "reason"), (JoinReply(ok=True, id="d1"), "vehicle"),
                     (msgspec.structs.replace(good, control_dt=0.0), "control_dt"),
                     (msgspec.structs.replace(good, gravity=math.nan), "gravity"),
                     (msgspec.structs.replace(good, t_s=math.inf), "t_s"), (GoalReply(ok=False), "reason")):
        msg, reason = wire.decode(type(bad), wire.encode(bad))
        assert msg is None and why in reason, (bad, reason)
    assert wire.decode(GoalReply, wire.encode(GoalReply(ok=False, reason="no route"))) == \
        (GoalReply(ok=False, reason="no route"), None)


def test_the_report_turns_non_finite_numbers_into_null(tmp_path):
    path = tmp_path / "report.json"
    write_report({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf")}, "e": np.float64("nan"),
                  "f": (np.float64(0.5), np.int64(2))}, path)
    assert json.loads(path.read_text()) == {"a": None, "b": [1.0, None], "c": {"d": None}, "e": None, "f": [0.5, 2]}
    assert "NaN" not in path.read_text() and "Infinity" not in path.read_text()


def test_a_drone_that_tumbles_fails_the_mission(write_toml):
    """Rotors on one side only: the drone rolls past 60 deg within a tick and the run ends as lost control."""
    from cooplift.planner.node import PlannerNode
    from cooplift.simhost.host import SimHost

    s = load_scenario(write_toml('name = "tumble"\n[[drones]]\nid = "a"\nstart = [0.0, 0.0, 1.0]\n'
                                 '[plan]\nwaypoints = [[0.0, 0.0, 1.0]]\n'))
    host = SimHost(s)
    for d in s.drones:
        assert host.admit(wire.JoinRequest(id=d.id)).ok
    planner = PlannerNode(s)
    for _ in range(30):
        host.plan(planner.step(host.snapshot()))
        host.step({st.id: Command(tick=st.tick, id=st.id, rotor_forces_n=(0.15, 0.0, 0.0, 0.15))
                   for st in host.states()})
        if host.outcome is not None:
            break
    ok, failure = host.outcome.ok, host.outcome.failure
    assert not ok and "lost control" in failure and math.isfinite(host.t_s)


def test_a_plan_with_a_non_finite_reference_is_refused():
    ref = Reference(tick=3, t_s=0.3, id="d1", pos_m=(0.0, float("nan"), 1.0))
    plan = Plan(tick=3, t_s=0.3, phase=Phase.CRUISE, waypoint=1, waypoints_total=2, refs=(ref,))
    msg, reason = wire.decode(Plan, wire.encode(plan))
    assert msg is None and "pos_m" in reason
    ok = msgspec.structs.replace(plan, refs=(msgspec.structs.replace(ref, pos_m=(0.0, 0.0, 1.0)),))
    assert wire.decode(Plan, wire.encode(ok))[0] == ok


def _hovering_host(write_toml, starts):
    from cooplift.planner.node import PlannerNode
    from cooplift.simhost.host import SimHost

    drones = "".join(f'[[drones]]\nid = "{i}"\nstart = [{x}, {y}, {z}]\n' for i, (x, y, z) in starts.items())
    s = load_scenario(write_toml(f'name = "h"\n{drones}[plan]\nwaypoints = [[0.0, 0.0, 1.0]]\n'))
    host = SimHost(s)
    for d in s.drones:
        assert host.admit(wire.JoinRequest(id=d.id)).ok
    return host, PlannerNode(s)


@pytest.mark.parametrize(("roll_deg", "pitch_deg", "lost"), [(61, 0, True), (0, -61, True), (59, 0, False),
                                                             (45, 45, False), (-50, 55, False), (170, 0, True)])
def test_a_drone_tilted_past_60_deg_has_lost_control_and_one_within_has_not(write_toml, roll_deg, pitch_deg, lost):
    """The simhost's checks (SimHost._check) at the boundary: a tilt past LOST_TILT_DEG in roll or pitch fails the
    run with that tilt; within it (even where the body's z axis leans further, 45 and 45 deg) nothing fails."""
    from cooplift.state import euler_to_quat

    host, _ = _hovering_host(write_toml, {"a": (0.0, 0.0, 5.0)})
    host.world.states[0, 6:10] = euler_to_quat(np.deg2rad([roll_deg, pitch_deg, 0.0]))
    failure = host._check()
    assert (failure is not None) == lost, failure
    if lost:
        assert failure == f"drone a lost control at t = 0.0 s (tilt {max(abs(roll_deg), abs(pitch_deg))} deg)"


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan])
def test_a_non_finite_attitude_is_a_diverged_state(write_toml, value):
    host, _ = _hovering_host(write_toml, {"a": (0.0, 0.0, 1.0)})
    host.world.states[0, 7] = value
    assert "the simulation diverged" in (host._check() or "")


def test_drones_that_touch_have_collided(write_toml):
    host, planner = _hovering_host(write_toml, {"a": (0.0, 0.0, 1.0), "b": (0.5, 0.0, 1.0)})
    host.world.states[1, 0] = 0.05  # b blown into a (the physics has no drone-drone contact)
    host.plan(planner.step(host.snapshot()))
    host.step({s.id: Command(tick=s.tick, id=s.id, rotor_forces_n=(0.0785,) * 4) for s in host.states()})
    ok, failure = host.outcome.ok, host.outcome.failure
    assert not ok and failure.startswith("collision a-b at t = 0.1 s")


def test_a_controller_whose_solver_keeps_failing_ends_the_run_and_says_so(write_toml):
    from cooplift.simhost.host import MAX_FALLBACKS

    host, planner = _hovering_host(write_toml, {"a": (0.0, 0.0, 0.0)})
    for k in range(MAX_FALLBACKS):
        assert host.outcome is None
        host.plan(planner.step(host.snapshot()))
        host.step({"a": Command(tick=k, id="a", rotor_forces_n=(0.0,) * 4, fallback=True, status="iteration cap")})
    ok, failure = host.outcome.ok, host.outcome.failure
    assert not ok and failure == (f"controller of a failed: {MAX_FALLBACKS} consecutive solver failures at "
                                  f"t = 2.0 s (last status: iteration cap)")


def test_a_diverging_state_blames_the_integrator_not_the_drone(write_toml):
    host, planner = _hovering_host(write_toml, {"a": (0.0, 0.0, 1.0)})
    host.world.states[0, 5] = 5e3  # climbing at 5 km/s: nothing physical does
    host.plan(planner.step(host.snapshot()))
    host.step({"a": Command(tick=0, id="a", rotor_forces_n=(0.0785,) * 4)})
    ok, failure = host.outcome.ok, host.outcome.failure
    assert not ok and "diverged" in failure and "physics_dt" in failure and "lost control" not in failure


def test_a_join_on_top_of_a_drone_is_refused_and_changes_nothing(write_toml):
    host, planner = _hovering_host(write_toml, {"a": (0.0, 0.0, 0.0), "b": (1.0, 0.0, 0.0)})
    before = host.snapshot()
    reply = host.admit(wire.JoinRequest(id="c", start=(0.01, 0.0, 0.0), token="t"))
    assert not reply.ok and "0.01 m from a" in reply.reason
    assert host.snapshot() == before and host.admit(wire.JoinRequest(id="c", start=(3.0, 0.0, 0.0))).ok


def test_hostile_but_well_formed_fields_are_refused():
    """What a stranger could put in a message that decodes: counts past any real one, times past any run, hooks of
    drones that do not exist, a waypoint with no error."""
    pack = msgspec.msgpack.encode
    cmd = {"version": 1, "tick": 0, "id": "d1", "rotor_forces_n": [0.1] * 4, "rejected": 2**63}
    assert wire.decode(Command, pack(cmd))[0] is None
    state = {"version": 1, "tick": 0, "t_s": float("inf"), "id": "d1", "state": list(STATE)}
    assert wire.decode(DroneState, pack(state))[0] is None
    ref = Reference(tick=1, t_s=0.1, id="d1", pos_m=(0.0, 0.0, 1.0))
    hook = Plan(tick=1, t_s=0.1, phase=Phase.CRUISE, waypoint=0, waypoints_total=1, refs=(ref,),
                events=(wire.Event(t=0.1, kind=wire.EventKind.HOOKED, id="zz"),))
    assert wire.Gate().accept(Plan, "k", wire.encode(hook), ids={"d1"}) is None
    waypoint = msgspec.structs.replace(hook, events=(wire.Event(t=0.1, kind=wire.EventKind.WAYPOINT, index=0),))
    assert wire.decode(Plan, wire.encode(waypoint))[0] is None


def test_liveliness_keys_name_their_role_drone_and_token():
    keys = wire.Keys("r1")
    assert keys.liveliness_of(keys.alive_agent("d1", "ab12")) == ("agent", "d1", "ab12")
    assert keys.liveliness_of(keys.alive_planner) == ("planner", None, None)
    assert keys.liveliness_of("cooplift/other/alive/planner")[0] == ""  # another run's token is not ours
    assert wire.Keys.drone_of(keys.cmd("d7")) == "d7"


def test_a_payload_over_the_bound_is_refused_unread():
    """What no cooplift message can be (a snapshot of MAX_DRONES is ~150 kB) is refused before it is decoded."""
    from cooplift import wire

    big = wire.encode(wire.Command(tick=1, id="d1", rotor_forces_n=(0.1,) * 4)) + b"\0" * wire.MAX_PAYLOAD_BYTES
    msg, reason = wire.decode(wire.Command, big)
    assert msg is None and reason == (f"Command: {len(big)} bytes, over the {wire.MAX_PAYLOAD_BYTES} bytes a message "
                                      f"may have")


def test_every_role_logs_one_format_at_its_log_level(capsys):
    """`[role id run] message` on stderr; --log-level warning keeps the info lines out."""
    import logging

    from cooplift import logs
    from cooplift.app.cli import ROLES, _parser

    for role in ROLES:
        extra = {"sim": ["s.toml"], "agent": ["--id", "d1"], "bridge": ["--id", "d1", "--mavlink", "udp:h:1"],
                 "vehicle": ["--id", "d1", "--mavlink", "udp:h:1"], "goal": ["0,0,1"]}.get(role, [])
        assert _parser().parse_args([role, *extra, "--log-level", "warning"]).log_level == "warning", role
    root = logging.getLogger("cooplift")
    try:
        logs.configure("agent d1", "warning")
        logs.set_run("r1")
        logging.getLogger("cooplift.agent").info("not shown")
        logging.getLogger("cooplift.agent").warning("Command: a bad one")
        assert capsys.readouterr().err == "[agent d1 r1] Command: a bad one\n"
    finally:
        root.handlers.clear()
        root.setLevel(logging.NOTSET)
        root.propagate, logs._TAG.role, logs._TAG.run = True, "cooplift", ""


@pytest.mark.slow
def test_the_report_is_typed_and_reads_back_as_the_struct_it_was_written_from(local_report, tmp_path):
    """report.json decodes into cooplift.report.Report (the launcher reads its simhost's this way): every field
    round-trips, fields a run does not have stay out of the JSON, and a wrong type is named."""
    from cooplift.report import Report, read_report

    flown = local_report("paper-three.toml")
    report = msgspec.convert(flown, Report)
    path = tmp_path / "report.json"
    write_report(report, path)
    assert read_report(path) == report and json.loads(path.read_text()) == flown
    assert "left_at_s" not in json.loads(path.read_text())["drones"]["d1"] and report.exit_code == 0
    assert report.box.landed is True and report.status == "completed"
    path.write_text(path.read_text().replace('"waypoints_reached": 5', '"waypoints_reached": "five"'))
    with pytest.raises(msgspec.ValidationError, match=r"\$\.waypoints_reached"):
        read_report(path)
