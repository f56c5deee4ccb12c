"""Random, mutated and hostile MessagePack payloads for the wire's message types (tests/test_fuzz.py and
`cooplift bench faults`'s fuzz trial): random bytes, bit-flipped or cut valid messages, and well-formed messages with
one hostile field, vector row or element (NaN, 1e308, huge arrays, wrong types) or one vector of the wrong length."""

from __future__ import annotations

import math
import random

import msgspec

from cooplift import wire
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

STATE = (0.1, 0.2, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
REF = Reference(tick=7, t_s=0.7, id="d1", pos_m=(0.0, 0.0, 1.0))
VALID = {
    DroneState: DroneState(tick=7, t_s=0.7, id="d1", state=STATE, flew_cmd_tick=6, heard_cmd=(7, 7)),
    Reference: REF,
    Command: Command(tick=7, id="d1", rotor_forces_n=(0.08, 0.08, 0.08, 0.08), plan_u_n=((0.08,) * 4,) * 2,
                     plan_pos_m=((0.0, 0.0, 1.0),) * 3,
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


def nodes(obj, path=()):
    """Every (path, value) of a message as builtins, containers included. msgspec.to_builtins keeps tuples, and the
    vectors (states, rotor forces, positions) are tuples: walking only lists would never reach inside one."""
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from nodes(v, path + (k,))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from nodes(v, path + (i,))


def leaves(obj):
    """Every (path, value) leaf of a message as builtins (inside vectors too)."""
    return ((p, v) for p, v in nodes(obj) if not isinstance(v, (dict, list, tuple)))


def replaced(obj, path, value):
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, dict):
        return {**obj, head: replaced(obj[head], rest, value)}
    return [replaced(v, rest, value) if i == head else v for i, v in enumerate(obj)]


def resized(rng: random.Random, vec) -> list:
    """The vector a few rows too short or too long (the extra rows copies of its last, so only the length is wrong)."""
    if vec and rng.random() < 0.5:
        return list(vec[:rng.randrange(len(vec))])
    return list(vec) + [vec[-1] if vec else 0.0] * rng.randint(1, 3)


def hostile(rng: random.Random, msg) -> bytes:
    """A well-formed MessagePack message of this shape with one field, vector, row or element made hostile, or one
    vector or row cut short or made longer."""
    doc = msgspec.to_builtins(msg)
    path, v = rng.choice([(p, v) for p, v in nodes(doc) if p])
    if isinstance(v, (list, tuple)) and rng.random() < 0.5:
        return msgspec.msgpack.encode(replaced(doc, path, resized(rng, v)))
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


def fuzz_mission(session, keys: wire.Keys, ids, rng: random.Random, n: int = 10_000, queries: int = 200) -> int:
    """Put n fuzzed messages, round robin, on every key a running mission's processes read (each drone's state,
    reference and command, the world snapshot, the plan), then ask the join and goal queryables `queries` times
    with what is never a valid request (a valid goal would be obeyed). Returns how many were sent."""
    targets = [(keys.state(i), DroneState) for i in ids] + [(keys.ref(i), Reference) for i in ids] + \
              [(keys.cmd(i), Command) for i in ids] + [(keys.world, Snapshot), (keys.plan, Plan)]
    for k in range(n):
        key, kind = targets[k % len(targets)]
        msg = VALID[kind]
        if "id" in kind.__struct_fields__ and key.split("/")[-2] in ids:  # on a drone's key, as that drone
            msg = msgspec.structs.replace(msg, id=key.split("/")[-2])
        session.put(key, fuzzed(rng, msg))
    for k in range(queries):
        session.get(keys.join if k % 2 else keys.goal, payload=mutated(rng, b"\x81\xa2id\xa2d9"), timeout=0.5)
    return n + queries
