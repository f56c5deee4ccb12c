"""The floor of `cooplift bench swarm`: what the lockstep runtime's messages alone cost on this machine.

The same processes (a simhost that is the Zenoh router, a planner and N agents, each its own process, one session
each, on loopback), the same keys and the same messages byte for byte (real wire messages of N drones, encoded
once), in the same pattern per tick: the simhost puts the world, the planner answers it with the plan and each
drone's reference, the simhost then puts each drone's state with its reference in it, each agent answers its state
with its command, and the next tick starts once every command is in. No physics, no control, no decoding: the
runtime's overhead is its real-time factor over this one's, measured in the same run. With --work (the `floor_work`
rows) the simhost also steps the physics of its N drones and box and each agent a real controller once a tick: what
the runtime cannot do without, so that the rest of its cost (decoding, the planner, the recorder, the bookkeeping,
the hops) is the gap between the two.

Run by `bench swarm` as `python -m cooplift.benchmarks.floor ROLE ...`; each role is a callback that puts on a
publisher, and the simhost's loop waits on two events per tick (the plan, then every command).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

import msgspec

from cooplift.wire import Command, DroneState, Keys, Plan, Reference, Snapshot, encode
from cooplift.zconfig import ZenohOptions, open_session

HORIZON = 25  # the controller's default: a command carries its plan (rotor forces and positions) that long


def ids_of(n: int) -> list[str]:
    return [f"d{k}" for k in range(n)]


def messages(n: int) -> dict[str, bytes]:
    """One of each message of a tick of n drones (encoded as the runtime sends them)."""
    rest = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    ids = ids_of(n)
    world = Snapshot(tick=1, t_s=0.1, ids=tuple(ids), states=(rest,) * n, hooked=(True,) * n,
                     failsafe=(False,) * n, rope_force_n=((0.1, 0.1, -0.1),) * n, box=(0.0,) * 6)
    refs = tuple(Reference(tick=1, t_s=0.1, id=i, pos_m=(1.0, 1.0, 1.0), vel_m_s=(0.1, 0.1, 0.0)) for i in ids)
    state = DroneState(tick=1, t_s=0.1, id=ids[-1], state=rest, flew_cmd_tick=0, heard_cmd=(1, 1), ref=refs[-1])
    plan = Plan(tick=1, t_s=0.1, phase="cruise", waypoint=0, waypoints_total=1, refs=refs)
    cmd = Command(tick=1, id=ids[-1], rotor_forces_n=(0.07,) * 4, plan_u_n=((0.07,) * 4,) * (HORIZON - 1),
                  force_estimate_n=(0.01, 0.01, -0.1), solve_ms=0.05, step_ms=0.3, status="daqp:1",
                  plan_pos_m=((1.0, 1.0, 1.0),) * (HORIZON + 1), next_att_rad=(0.0, 0.0, 0.0),
                  next_rate_rad_s=(0.0, 0.0, 0.0), estimate_pos_m=(1.0, 1.0, 1.0), estimate_att_rad=(0.0, 0.0, 0.0))
    return {"world": encode(world), "state": encode(state), "plan": encode(plan), "ref": encode(refs[-1]),
            "cmd": encode(cmd)}


WARM_TICKS = 5  # unmeasured first ticks, each sent again each second until answered: a peer's liveliness token can
# reach the simhost before its publishers have heard of that peer's subscription (the put then goes nowhere; once
# in one run of the suite here, with the planner's references). The runtime's deadline covers the same race.
EXPRESS = False  # the default (batched) publishers, as the runtime declares them: on loopback they beat express
# ones (3 / 16 / 64 drones: 164 / 49 / 13x against 153 / 40 / 10x, 2026-12-21), the N state puts of a tick going
# out together; --express measures them


def _publisher(z, key: str):
    import zenoh

    pub = z.declare_publisher(key, express=EXPRESS, congestion_control=zenoh.CongestionControl.BLOCK)
    return _ShmPublisher(pub) if SHM else pub


SHM = False  # --shm: Zenoh's shared memory on, and every put from a buffer of it (the runtime's is off)


class _ShmPublisher:
    """A publisher whose puts go out as shared-memory buffers (the bytes copied into one, as a runtime that encodes
    each message anew would), so that a peer on this host reads them in place."""

    _provider = None

    def __init__(self, pub) -> None:
        import zenoh

        if _ShmPublisher._provider is None:
            _ShmPublisher._provider = zenoh.shm.ShmProvider.default_backend(4 << 20)
        self.pub, self.policy = pub, zenoh.shm.BlockOn(zenoh.shm.GarbageCollect())

    def put(self, payload: bytes) -> None:
        buf = self._provider.alloc(len(payload), policy=self.policy)
        buf[:] = payload
        self.pub.put(buf)


WORK = False  # --work: each tick the simhost also steps the physics of its N drones and box, and each agent a real
# controller: the messages and the work the runtime cannot do without, and nothing else of it


def _physics(n: int):
    """A tick of the physics of n drones holding a box (bench sim's world), or nothing without --work."""
    if not WORK:
        return lambda: None
    from cooplift.benchmarks.sim import hanging_world

    world, forces = hanging_world(n, 0.001)
    world.step(forces)  # (compiled, or loaded from the cache, before the clock starts)
    return lambda: world.step(forces)


def _control():
    """A real controller step each tick (the paper drone hovering under a reference that circles, so that its QP
    is not a trivial one), or nothing without --work."""
    if not WORK:
        return lambda: None
    import math

    from cooplift.agents.controller import Controller
    from cooplift.scenario import Vehicle
    from cooplift.state import drone_at_rest

    ctl, state, tick = Controller(Vehicle(), 9.81, 0.1), drone_at_rest((0.0, 0.0, 1.0)), [0]

    def step() -> None:
        k = tick[0] = tick[0] + 1
        ctl.step(state, (0.3 * math.cos(0.1 * k), 0.3 * math.sin(0.1 * k), 1.0), 0.1 * k)
    step()
    return step


def sim(opts: ZenohOptions, n: int, ticks: int, dt_s: float) -> None:
    """Tick `ticks` times once the planner and every agent are up; print the real-time factor of the ticking."""
    keys, msg, ids = Keys(opts.run), messages(n), ids_of(n)
    lock, tick_done, plan_in = threading.Lock(), threading.Event(), threading.Event()
    got = {"answered": set(), "alive": set(), "in_shm": 0}
    need = n + 1  # the plan and every command

    def heard(sample) -> None:
        in_shm = SHM and sample.payload.as_shm() is not None  # (it came as a buffer of shared memory)
        if str(sample.key_expr) == keys.plan:
            plan_in.set()
        with lock:
            got["answered"].add(str(sample.key_expr))
            got["in_shm"] += in_shm
            if len(got["answered"]) == need:
                tick_done.set()

    def alive(sample) -> None:
        key = str(sample.key_expr)
        with lock:
            if key != keys.alive_sim:  # (its own token: not a peer)
                got["alive"].add(key)

    with open_session(opts, router=True) as z:
        physics = _physics(n)  # (with the router up: its peers connect meanwhile, and time out otherwise)
        keep = [z.declare_subscriber(keys.plan, heard), z.declare_subscriber(keys.all_cmds, heard),  # noqa: F841
                z.liveliness().declare_subscriber(keys.alive_all, alive, history=True),
                z.liveliness().declare_token(keys.alive_sim)]
        pub_world = _publisher(z, keys.world)
        pub_state = [_publisher(z, keys.state(i)) for i in ids]
        end = time.monotonic() + 180.0  # (64 agents with --work take a minute to start on 2 cores)
        while len(got["alive"]) < need and time.monotonic() < end:
            time.sleep(0.01)  # (start-up only: waits for the liveliness tokens of the planner and the agents)
        if len(got["alive"]) < need:
            raise SystemExit(f"floor: only {len(got['alive'])} of {need} peers came up within 180 s")
        t0 = None
        for k in range(ticks + WARM_TICKS):
            if k == WARM_TICKS:
                t0 = time.perf_counter()
            with lock:
                got["answered"] = set()
                tick_done.clear()
            for _ in range(10 if k < WARM_TICKS else 1):  # (a warm-up tick is sent again: see WARM_TICKS)
                wait_s = 1.0 if k < WARM_TICKS else 10.0
                plan_in.clear()
                pub_world.put(msg["world"])
                if not plan_in.wait(wait_s):
                    continue
                for pub in pub_state:  # each state with its reference, once the plan is in
                    pub.put(msg["state"])
                if tick_done.wait(wait_s):
                    break
            else:
                raise SystemExit(f"floor: tick {k} incomplete after 10 s ({len(got['answered'])} of {need} "
                                 f"answers)")
            physics()
        wall = time.perf_counter() - t0
        print(msgspec.json.encode({"ticks": ticks, "wall_s": wall, "realtime_factor": ticks * dt_s / wall,
                                   "received_in_shm": got["in_shm"]}).decode(), flush=True)


def planner(opts: ZenohOptions, n: int) -> None:
    keys, msg, ids = Keys(opts.run), messages(n), ids_of(n)
    gone = threading.Event()
    with open_session(opts) as z:
        pub_plan = _publisher(z, keys.plan)
        pub_ref = [_publisher(z, keys.ref(i)) for i in ids]

        def world(_sample) -> None:
            pub_plan.put(msg["plan"])
            for pub in pub_ref:  # (the runtime's, for the realtime clock and bridges: no agent here listens)
                pub.put(msg["ref"])

        keep = [z.declare_subscriber(keys.world, world),  # noqa: F841
                z.liveliness().declare_subscriber(keys.alive_sim, lambda s: gone.set() if
                                                  str(s.kind).endswith("DELETE") else None),
                z.liveliness().declare_token(keys.alive_planner)]
        gone.wait(600.0)


AGENT_HOPS = ("callback", "queue", "pull")  # --agent: where an agent answers its state. callback: in Zenoh's own
# callback (the floor's: fastest); queue: the callback queues the bytes for the main thread (the runtime's); pull:
# the main thread takes each sample from a Zenoh FIFO channel (no Python runs on Zenoh's threads)
AGENT_HOP = "callback"


def agent(opts: ZenohOptions, n: int, drone_id: str) -> None:
    """Answer each tick's state (which carries its reference) with the command."""
    keys, msg = Keys(opts.run), messages(n)
    gone = threading.Event()
    control = _control()
    with open_session(opts) as z:
        pub = _publisher(z, keys.cmd(drone_id))

        def take(_sample) -> None:
            control()
            pub.put(msg["cmd"])

        keep = [_state_subscriber(z, keys.state(drone_id), take),  # noqa: F841
                z.liveliness().declare_subscriber(keys.alive_sim, lambda s: gone.set() if
                                                  str(s.kind).endswith("DELETE") else None),
                z.liveliness().declare_token(keys.alive_agent(drone_id, "floor"))]
        gone.wait(600.0)


def _state_subscriber(z, key: str, take):
    """The agent's subscription, answered as AGENT_HOP says (the main thread's loops end with the process)."""
    import queue

    import zenoh

    if AGENT_HOP == "callback":
        return z.declare_subscriber(key, take)
    if AGENT_HOP == "queue":
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        sub, next_bytes = z.declare_subscriber(key, lambda s: inbox.put(s.payload.to_bytes())), inbox.get
    else:
        sub = z.declare_subscriber(key, zenoh.handlers.FifoChannel(64))
        next_bytes = lambda: sub.recv().payload.to_bytes()  # noqa: E731

    def main_thread() -> None:
        while True:
            try:
                payload = next_bytes()
            except Exception:  # noqa: BLE001 (the channel closes with the session)
                return
            take(payload)

    threading.Thread(target=main_thread, daemon=True).start()
    return sub


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cooplift.benchmarks.floor")
    p.add_argument("role", choices=("sim", "planner", "agent"))
    p.add_argument("--run", required=True)
    p.add_argument("--endpoint", required=True)
    p.add_argument("--drones", type=int, required=True)
    p.add_argument("--ticks", type=int, default=300)
    p.add_argument("--dt", type=float, default=0.1)
    p.add_argument("--id")
    p.add_argument("--express", action="store_true", help="express publishers instead of the default (batched) ones")
    p.add_argument("--work", action="store_true", help="and the physics and a controller step each tick")
    p.add_argument("--shm", action="store_true", help="Zenoh's shared memory, every put from a buffer of it")
    p.add_argument("--agent", choices=AGENT_HOPS, default="callback", help="where an agent answers its state")
    a = p.parse_args(argv)
    global EXPRESS, WORK, SHM, AGENT_HOP
    EXPRESS, WORK, SHM, AGENT_HOP = a.express, a.work, a.shm, a.agent
    if a.role == "sim":
        sim(ZenohOptions(run=a.run, listen=(a.endpoint,), shared_memory=SHM), a.drones, a.ticks, a.dt)
    elif a.role == "planner":
        planner(ZenohOptions(run=a.run, connect=(a.endpoint,), shared_memory=SHM), a.drones)
    else:
        agent(ZenohOptions(run=a.run, connect=(a.endpoint,), shared_memory=SHM), a.drones, a.id)
    return 0


if __name__ == "__main__":
    sys.exit(main())
