"""The planner process: snapshots in, references (one key per drone), the plan and its events out; `planner/goal`
takes new box waypoints at run time. Transport only: the work is PlannerNode's."""

from __future__ import annotations

import logging
import queue

from cooplift import wire
from cooplift.planner.node import PlannerNode
from cooplift.scenario import Scenario
from cooplift.wire import Goal, GoalReply, Keys, Snapshot
from cooplift.zconfig import ZenohOptions, fetch_scenario, find_sim, open_session, watch_sim

_LOG = logging.getLogger("cooplift.planner")


def serve(opts: ZenohOptions, scenario: Scenario | None = None, start_timeout_s: float = 30.0) -> int:
    """Plan until the simhost goes away. Returns the exit code."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(opts) as z:
        run = find_sim(z, opts.run, start_timeout_s)
        keys = Keys(run)
        scenario = scenario or fetch_scenario(z, keys)
        node = PlannerNode(scenario)
        gate = wire.Gate(_LOG.warning)
        pub_plan = z.declare_publisher(keys.plan)
        pub_ref: dict[str, object] = {}
        keep = [
            watch_sim(z, run, lambda: inbox.put(("gone", None))),
            z.declare_subscriber(keys.world, lambda s: inbox.put(("world", s.payload.to_bytes()))),
            z.declare_queryable(keys.goal, lambda q: inbox.put(("goal", q))),
            z.liveliness().declare_token(keys.alive_planner),
        ]
        last_tick, last_out = -1, []
        while True:
            kind, item = inbox.get()
            if kind == "gone":
                break
            if kind == "goal":
                _goal(item, node, gate, keys)
                continue
            snap = gate.accept(Snapshot, keys.world, item)
            if snap is None:
                continue
            if snap.tick < last_tick or (last_tick >= 0 and snap.tick > last_tick + wire.TICK_WINDOW):
                gate.reject(keys.world, f"Snapshot: tick {snap.tick} does not follow tick {last_tick}")
                continue
            missing = node.missing(snap)
            if missing:
                gate.reject(keys.world, f"Snapshot: team drones {missing} are missing and did not leave")
                continue
            if snap.tick > last_tick:  # a repeated tick (the simhost started it again) gets the same answer
                node.rejected = gate.rejected
                try:
                    plan = node.step(snap)
                except Exception as exc:  # noqa: BLE001 (a message the checks let through must not end the planner)
                    gate.reject(keys.world, f"Snapshot: planner failed on it: {type(exc).__name__}: {exc}")
                    continue
                last_tick = snap.tick
                last_out = [(keys.plan, wire.encode(plan))] + [(keys.ref(r.id), wire.encode(r)) for r in plan.refs]
            for key, payload in last_out:  # the plan first: in lockstep the simhost sends each state with its
                # reference from it (the references alone go to the agents of the realtime clock and to bridges)
                pub = pub_plan if key == keys.plan else pub_ref.get(key)
                if pub is None:
                    pub = pub_ref[key] = z.declare_publisher(key)
                pub.put(payload)
        del keep
    return 0


def _goal(query, node: PlannerNode, gate: wire.Gate, keys: Keys) -> None:
    payload = query.payload.to_bytes() if query.payload is not None else b""
    goal, why = wire.decode(Goal, payload)
    if goal is None:  # counted and logged as any bad message, and its asker told why
        gate.reject(keys.goal, why)
    reply = GoalReply(ok=False, reason=f"malformed goal: {why}") if goal is None else node.goal(goal)
    if reply.ok:
        _LOG.info(f"new goal: {len(goal.waypoints)} waypoints")
    try:
        query.reply(keys.goal, wire.encode(reply))
    finally:
        query.drop()
