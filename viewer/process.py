"""`cooplift view`: a rerun recording of a running mission, from any machine on its Zenoh network. It subscribes to
the snapshots, the plans and the commands, logs tick k once snapshot k+1 shows the tick is over, and leaves without
disturbing anyone (the simhost's clock never waits for it). It stops once it has the run's last snapshot, whose tick
the last progress message names, and the simhost's end waits for that. Stopping when the simhost's token vanished,
as it did, lost the last snapshots of the demo's recording on a loaded machine (1262 and 1255 rows of 1263); so
would stopping at that progress message: zenoh-python runs each subscription's callbacks on a thread of its own, so
the order of messages of different keys is not kept (the end came with 3 snapshots still to come, with a recorder
SIGSTOPped 0.6 s in every 0.8). Transport only: the logging is viewer.log's."""

from __future__ import annotations

import logging
import math
import queue
import secrets
import time
from pathlib import Path

from cooplift import wire
from cooplift.viewer.log import RunLog
from cooplift.wire import Command, Keys, Plan, Progress, Snapshot
from cooplift.zconfig import ZenohOptions, fetch_scenario, find_sim, open_session, watch_sim

_LOG = logging.getLogger("cooplift.view")
END_WAIT_S = 10.0  # the run over: its last snapshot is on its way; at most this long
GONE_GRACE_S = 2.0  # the simhost gone first (killed): what it had sent may still come for this long


def serve(opts: ZenohOptions, rrd: Path | None, stream: str | None = None, start_timeout_s: float = 30.0) -> int:
    """Record to rrd and/or stream to the viewer at stream until the simhost goes away or Ctrl-C. Returns the exit
    code."""
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(opts) as z:
        run = find_sim(z, opts.run, start_timeout_s)
        keys = Keys(run)
        scenario = fetch_scenario(z, keys)
        log = RunLog.open(scenario, rrd=rrd, stream=stream, recording_id=run)
        gate = wire.Gate(_LOG.warning)
        keep = [  # noqa: F841 (kept for the session's life)
            watch_sim(z, run, lambda: inbox.put(("gone", None, None))),
            z.declare_subscriber(keys.world, lambda s: inbox.put(("world", None, s.payload.to_bytes()))),
            z.declare_subscriber(keys.plan, lambda s: inbox.put(("plan", None, s.payload.to_bytes()))),
            z.declare_subscriber(keys.all_cmds,
                                 lambda s: inbox.put(("cmd", str(s.key_expr), s.payload.to_bytes()))),
            z.declare_subscriber(keys.progress, lambda s: inbox.put(("progress", None, s.payload.to_bytes()))),
            z.liveliness().declare_token(keys.alive_view(secrets.token_hex(4))),
        ]
        _LOG.info(f"recording run {run!r} to {' and '.join(str(w) for w in (rrd, stream) if w)}")
        rec = Recorder(log, keys, gate)
        try:
            while not rec.done:
                try:  # Ctrl-C here: the recording so far is closed and kept
                    item = inbox.get(timeout=rec.wait_s(time.monotonic()))
                except queue.Empty:
                    break
                rec.take(*item, now=time.monotonic())
        finally:
            problem = rec.close()
            if problem:
                _LOG.info(f"warning: {problem}")
            _LOG.info(f"wrote {rrd}" if rrd else "stream closed")
    return 0


class Recorder:
    """The viewer's tick logic, without Zenoh (tests/test_viewer.py feeds it scripted messages): each message of the
    run in, tick k logged once snapshot k+1 shows it is over, done once it holds the run's last snapshot."""

    def __init__(self, log: RunLog, keys: Keys, gate: wire.Gate) -> None:
        self.log, self.keys, self.gate = log, keys, gate
        self.current: Snapshot | None = None
        self.plans: dict[int, Plan] = {}
        self.commands: dict[int, dict[str, Command]] = {}
        self.last_tick, self.until = math.inf, None  # the run's last tick once known; how long to wait for it

    @property
    def done(self) -> bool:
        return self.current is not None and self.current.tick >= self.last_tick

    def wait_s(self, now: float) -> float | None:
        """How long the next message may take (None: for ever, while the run is on)."""
        return None if self.until is None else max(self.until - now, 0.0)

    def take(self, kind: str, key: str | None, payload: bytes | None, now: float) -> None:
        if kind == "gone":  # killed, or its wait for us over: what is on its way, for a while
            self.until = now + GONE_GRACE_S if self.until is None else self.until
        elif kind == "progress":
            progress = self.gate.accept(Progress, self.keys.progress, payload)
            if progress is not None and progress.ended:
                self.last_tick, self.until = progress.tick, now + END_WAIT_S
        elif kind == "plan":
            plan = self.gate.accept(Plan, self.keys.plan, payload)
            if plan is not None and self._near(plan.tick):
                self.plans[plan.tick] = plan
        elif kind == "cmd":
            cmd = self.gate.accept(Command, key, payload, drone_id=Keys.drone_of(key))
            if cmd is not None and self._near(cmd.tick):
                self.commands.setdefault(cmd.tick, {})[cmd.id] = cmd
        else:
            self._snapshot(self.gate.accept(Snapshot, self.keys.world, payload))

    def close(self) -> str | None:
        """Log the last tick and close the log: what went wrong, or None."""
        if self.current is not None:
            self.log.tick(self.current, self.plans.get(self.current.tick), self.commands.get(self.current.tick, {}))
        return self.log.close()

    def _near(self, tick: int) -> bool:
        return self.current is None or tick <= self.current.tick + wire.TICK_WINDOW

    def _snapshot(self, snap: Snapshot | None) -> None:
        current = self.current
        if snap is None or (current is not None and not current.tick < snap.tick <= current.tick + wire.TICK_WINDOW):
            return  # a repeated tick (the first one stands), or one from nowhere
        if current is not None:  # tick current.tick is over: everything for it has come
            self.log.tick(current, self.plans.pop(current.tick, None), self.commands.pop(current.tick, {}))
            self.plans = {t: p for t, p in self.plans.items() if t > current.tick}
            self.commands = {t: c for t, c in self.commands.items() if t > current.tick}
        self.current = snap
