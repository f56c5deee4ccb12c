"""Fuzzing, bounded in count and time: every decoder, the scenario loader and the argument parser with random,
mutated and hostile input (hypothesis), then 10,000 such messages on every key the processes of a running mission
read. Nothing may raise, nothing unfit may pass, no process may die, and the mission must fly its very numbers."""

from __future__ import annotations

import json
import math
import random

import msgspec
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from app.cli import _parser
from cooplift import wire
from cooplift.scenario import ScenarioError, parse_scenario
from cooplift.wire import (
    Command,
    DroneState,
    Event,
    EventKind,
    Goal,
    JoinRequest,
    Phase,
    Plan,
    Progress,
    Reference,
    Snapshot,
)
from tests.conftest import ROOT
from tests.test_distributed import launched  # noqa: F401 (the fixture)

STATE = (0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
REF = Reference(tick=7, t_s=0.7, id="d1", pos_m=(0.0, 0.0, 1.0))
VALID = {
    DroneState: DroneState(tick=7, t_s=0.7, id="d1", state=STATE),
    Reference: REF,
    Command: Command(tick=7, id="d1", rotor_forces_n=(0.08, 0.08, 0.08, 0.08), plan_pos_m=((0.0, 0.0, 1.0),) * 3,
                     next_att_rad=(0.0, 0.0, 0.0), next_rate_rad_s=(0.0, 0.0, 0.0)),
    Snapshot: Snapshot(tick=7, t_s=0.7, ids=("d1", "d2"), states=(STATE, STATE), hooked=(True, True),
                       failsafe=(False, False), rope_force_n=((0.0, 0.0, 0.1),) * 2, box=(0.0,) * 6,
                       events=(Event(t=0.7, kind=EventKind.JOIN, id="d2"),)),
    Plan: Plan(tick=7, t_s=0.7, phase=Phase.CRUISE, waypoint=1, waypoints_total=3, refs=(REF,)),
    JoinRequest: JoinRequest(id="d5", start=(1.0, 2.0, 0.0), token="abc"),
    Goal: Goal(waypoints=((0.0, 0.0, 1.0), (1.0, 0.0, 1.0))),
    Progress: Progress(tick=7, t_s=0.7, phase=Phase.CRUISE, waypoint=1, waypoints_total=3, drones=3),
}
HOSTILE = [math.nan, math.inf, -math.inf, 1e308, -1e308, 2**64 - 1, -(2**63), "x", None, True, [], {}, [1.0] * 5000,
           "d" * 100_000]


def leaves(obj, path=()):
    """Every (path, value) leaf of a message as builtins."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from leaves(v, path + (i,))
    else:
        yield path, obj


def replaced(obj, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: replaced(obj[head], rest, value)}
    return [replaced(v, rest, value) if i == head else v for i, v in enumerate(obj)]


def hostile(rng: random.Random, msg) -> bytes:
    """A well-formed MessagePack message of this shape with one leaf made hostile (or one array made huge)."""
    doc = msgspec.to_builtins(msg)
    spots = list(leaves(doc))
    path, _ = rng.choice(spots)
    return msgspec.msgpack.encode(replaced(doc, path, rng.choice(HOSTILE)))


def mutated(rng: random.Random, payload: bytes) -> bytes:
    """Bit flips, a cut, an insertion or junk appended."""
    b = bytearray(payload)
    op = rng.randrange(4)
    if op == 0 and b:
        for _ in range(rng.randint(1, 4)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif op == 1:
        b = b[:rng.randrange(len(b) + 1)]
    elif op == 2:
        at = rng.randrange(len(b) + 1)
        b[at:at] = rng.randbytes(rng.randint(1, 16))
    else:
        b += rng.randbytes(rng.randint(1, 64))
    return bytes(b)


def fuzzed(rng: random.Random, msg) -> bytes:
    good = wire.encode(msg)
    pick = rng.random()
    if pick < 0.3:
        return rng.randbytes(rng.randint(0, 300))
    if pick < 0.65:
        return mutated(rng, good)
    return hostile(rng, msg)


def unfit(msg) -> str | None:
    """Why an accepted message would be unfit for the math (None if it is fit)."""
    for path, v in leaves(msgspec.to_builtins(msg)):
        if isinstance(v, float) and not (math.isfinite(v) and abs(v) <= wire.MAX_ABS):
            return f"{path}: {v}"
    return None


@seed(20261215)
@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(kind=st.sampled_from(sorted(VALID, key=lambda k: k.__name__)), salt=st.integers(0, 2**32))
def test_every_decoder_takes_10000_random_mutated_and_hostile_payloads_without_raising(kind, salt):
    payload = fuzzed(random.Random(salt), VALID[kind])
    msg, reason = wire.decode(kind, payload)
    assert (msg is None) != (reason is None)
    if msg is not None:
        assert unfit(msg) is None, unfit(msg)
        assert Snapshot is not kind or len(msg.states) == len(msg.ids)


PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
BAD_VALUES = ["nan", "inf", "-1e308", "1e308", '"x"', "[]", "-1", "0", "{}", "[1, 2]", "1e-300"]


@seed(20261215)
@settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(salt=st.integers(0, 2**32))
def test_the_scenario_loader_refuses_mutated_files_by_name_and_never_raises_anything_else(salt):
    rng = random.Random(salt)
    lines = PAPER.splitlines()
    k = rng.randrange(len(lines))
    op = rng.randrange(4)
    if op == 0:
        del lines[k]
    elif op == 1 and "=" in lines[k]:
        key = lines[k].split("=")[0]
        lines[k] = key + "= " + rng.choice(BAD_VALUES)
    elif op == 2:
        lines.insert(k, lines[k])  # a duplicated key or table
    else:
        lines[k] = mutated(rng, lines[k].encode()).decode(errors="replace")
    try:
        parse_scenario("\n".join(lines), "fuzz.toml")
    except ScenarioError as exc:
        assert str(exc) and "\n" not in str(exc).strip()


TOKENS = ["run", "demo", "check", "sim", "agent", "bridge", "vehicle", "bench", "goal", "view", "--id", "d1", "D!",
          "--mavlink", "udpin:127.0.0.1:5", "bogus", "--sysid", "0", "300", "--clock", "lockstep", "--speed", "-1",
          "nan", "--report", "", "--viewer", "web", "--web-port", "70000", "1,2,3", "1,2", "--local", "--trials",
          "--json", "\x00", "-", "--", "inf"]


@seed(20261215)
@settings(max_examples=1000, deadline=None, database=None)
@given(argv=st.lists(st.sampled_from(TOKENS), max_size=8))
def test_the_argument_parser_takes_any_argv_or_refuses_it_with_exit_2(argv):
    try:
        _parser().parse_args(argv)
    except SystemExit as exc:
        assert exc.code in (0, 2)  # --help: 0, anything else refused: 2


@pytest.mark.timeout(240)
def test_10000_fuzzed_messages_on_every_key_leave_the_mission_flying_its_own_numbers(launched):  # noqa: F811
    run = launched(ROOT / "scenarios" / "paper-three.toml")
    run.wait_for(lambda p: p.phase == "cruise")
    keys, rng = run.keys, random.Random(11)
    targets = [(keys.state(i), DroneState) for i in ("d1", "d2", "d3")] + \
              [(keys.ref(i), Reference) for i in ("d1", "d2", "d3")] + \
              [(keys.cmd(i), Command) for i in ("d1", "d2", "d3")] + [(keys.world, Snapshot), (keys.plan, Plan)]
    for n in range(10_000):
        key, kind = targets[n % len(targets)]
        msg = msgspec.structs.replace(VALID[kind], id=key.split("/")[-2]) if "id" in kind.__struct_fields__ and \
            key.split("/")[-2].startswith("d") else VALID[kind]
        run.session.put(key, fuzzed(rng, msg))
    for n in range(200):  # the queryables, with what is never a valid request (a valid goal would be obeyed)
        run.session.get(keys.join if n % 2 else keys.goal, payload=mutated(rng, b"\x81\xa2id\xa2d9"), timeout=0.5)
    code, report = run.finish()
    assert code == 0, report["failure"]
    assert report["rejected_messages"] > 1000, report["rejected_messages"]
    assert not [e for e in report["events"] if e["kind"] == "leave"], "a process died"
    # Nearly its golden numbers: a bit-flipped message can come out well formed, for a tick still to come (a
    # reference, say), and then it is obeyed. On an open network nothing tells it from the real one; --secure's
    # access rules are what keep strangers off these keys.
    want = json.loads((ROOT / "tests" / "golden" / "paper-three.json").read_text())
    assert report["waypoints_reached"] == want["waypoints_reached"]
    got_err, want_err = report["box"]["waypoint_errors_m"], want["box"]["waypoint_errors_m"]
    assert max(abs(g - w) for g, w in zip(got_err, want_err, strict=True)) < 0.005, (got_err, want_err)
