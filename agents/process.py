"""The agent process: one drone's controller. It subscribes only to its own state and reference, publishes its
command, and knows nothing of the box or the other drones. Transport only: the work is AgentNode's."""

from __future__ import annotations

import logging
import os
import queue
import secrets
import socket
import time

from cooplift import wire
from cooplift.agents.node import AgentNode
from cooplift.wire import DroneState, JoinReply, JoinRequest, Keys, Reference
from cooplift.zconfig import ZenohOptions, ask, find_sim, open_session, watch_sim


class JoinRefused(RuntimeError):
    """The simhost refused this drone; str() is its reason."""


_LOG = logging.getLogger("cooplift.agent")
# how long a join request waits for the simhost's answer: it answers between its ticks, and at its start only once it
# has compiled its physics (a cold numba cache: 11 s on this machine alone, past the 30 s this once was beside a
# loaded test suite; the agents of a run then died unanswered). The simhost's own start timeout bounds the start.
JOIN_REPLY_TIMEOUT_S = 150.0


def join(z, keys: Keys, req: JoinRequest, timeout_s: float) -> JoinReply:
    reply = ask(z, keys.join, req, JoinReply, timeout_s, "simhost")
    if not reply.ok:
        raise JoinRefused(reply.reason)
    return reply


def serve(opts: ZenohOptions, drone_id: str, start_m=None, start_timeout_s: float = 30.0,
          slow_ms: float = 0.0) -> int:
    """Join the running mission and fly until the simhost goes away. Returns the exit code.

    slow_ms: fault injection (tests, `cooplift bench faults`): every step takes this much longer."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(opts) as z:
        run = find_sim(z, opts.run, start_timeout_s)
        keys = Keys(run)
        token = secrets.token_hex(4)
        refs = z.declare_subscriber(keys.ref(drone_id), lambda s: inbox.put(("ref", s.payload.to_bytes())))
        keep = [
            watch_sim(z, run, lambda: inbox.put(("gone", None))),
            z.declare_subscriber(keys.state(drone_id), lambda s: inbox.put(("state", s.payload.to_bytes()))),
            z.liveliness().declare_token(keys.alive_agent(drone_id, token)),
        ]
        req = JoinRequest(id=drone_id, start=None if start_m is None else tuple(start_m), pid=os.getpid(),
                          host=socket.gethostname()[:255], token=token)
        reply = join(z, keys, req, max(start_timeout_s, JOIN_REPLY_TIMEOUT_S))
        _LOG.info(f"joined run {run!r} at t = {reply.t_s:.1f} s")
        if reply.ref_in_state:  # (its states carry its references: one message a tick to wake for)
            refs.undeclare()
        else:
            keep.append(refs)
        pub = z.declare_publisher(keys.cmd(drone_id))
        fly(AgentNode(reply), inbox, pub.put, keys, drone_id, slow_ms)
        del keep
    return 0


def fly(node: AgentNode, inbox: queue.SimpleQueue, send, keys: Keys, drone_id: str, slow_ms: float = 0.0) -> None:
    """Hand each message of the inbox to the node and send what it answers, until the simhost is gone."""
    gate = wire.Gate(_LOG.warning)
    while (item := inbox.get())[0] != "gone":
        kind, payload = item
        key = keys.state(drone_id) if kind == "state" else keys.ref(drone_id)
        msg = gate.accept(DroneState if kind == "state" else Reference, key, payload, drone_id=drone_id)
        if msg is None:
            continue
        node.rejected = gate.rejected
        answer = node.take(msg, more_waiting=not inbox.empty())
        if answer.reject is not None:
            gate.reject(kind, answer.reject)
        if answer.stepped and slow_ms > 0:
            time.sleep(slow_ms / 1e3)  # the injected fault: a step this much slower
        if answer.send is not None:
            send(answer.send)
    _LOG.info("the simhost is gone (its liveliness token vanished): stopping")
    if node.led_ticks:
        _LOG.info(f"late link: {node.led_ticks} commands were sent ahead of their state's tick "
                  f"(at most {node.max_lead} ticks)")
