"""The agent's role step: its drone's DroneState and Reference in, a Command out. It knows its own vehicle (from
the simhost's JoinReply) and nothing of the box or the other drones.

Latency: each state says which of the agent's commands the drone flew and when the newest one arrived. When
commands arrive too late for the tick they answer (a slow link, a slow step), the agent sends each one `lead` ticks
ahead, for the tick it will really fly, and its controller plans from the state predicted for that tick. Every
command carries the rest of its plan, which the simhost flies while no newer one has come (packetized predictive
control). On an on-time link (always so in lockstep) the lead is 0 and nothing changes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cooplift import wire
from cooplift.agents.controller import Controller, DroneController
from cooplift.state import L_ANG, L_POS, L_RATE
from cooplift.wire import MAX_LEAD_TICKS, Command, DroneState, JoinReply, Reference

LAG_WINDOW_S = 30.0  # the lead covers every lag seen over this long, not most of them: a command that misses its
# tick leaves the drone flying an older plan than the ones sent after it assumed, and a torque off by a fraction of a
# millinewton-metre tips a small drone within ticks; a lead one tick longer than needed costs little (the
# controller predicts over it)
LOCKSTEP_LAG_WINDOW_S = 5.0  # in lockstep (a slow agent): see _lead
KEEP_SENT = 16  # commands remembered (more than the largest lead plus a few skipped states)


@dataclass(frozen=True)
class Answer:
    """What the process does with one message: publish `send` (an encoded Command), count `reject`, or nothing."""

    send: bytes | None = None
    reject: str | None = None
    stepped: bool = False  # the controller ran (a fault injection's slow step goes here)


def _median_higher(values) -> int:
    """np.percentile(values, 50, method="higher") of a few hundred ticks, without numpy's per-call overhead."""
    ordered = sorted(values)
    return int(ordered[math.ceil(0.5 * (len(ordered) - 1))])


class AgentNode:
    def __init__(self, reply: JoinReply, controller_factory: Callable[..., DroneController] = Controller) -> None:
        self.id = reply.id
        own_sensors = {} if reply.sensors is None else {"sensors": reply.sensors}  # (a user's factory without
        self.controller = controller_factory(reply.vehicle, reply.gravity, reply.control_dt, reply.controller,
                                             **own_sensors)  # the keyword flies ideal sensors unchanged)
        self.rejected = 0  # messages the process around it has rejected (reported in every Command)
        self.sent: dict[int, tuple[int, np.ndarray]] = {}  # tick a command is for -> (the state tick it answered,
        # its plan's rotor forces (n, 4) [N] from that tick on)
        self.realtime = reply.clock == "realtime"
        window_s = LAG_WINDOW_S if self.realtime else LOCKSTEP_LAG_WINDOW_S
        self.lags: deque[int] = deque(maxlen=max(1, round(window_s / reply.control_dt)))  # state tick -> first tick
        # that could fly the answer
        self.lead = 0  # ticks ahead of its state that a command is sent for
        self.late = False  # a command has been seen late
        self.last_tick: int | None = None  # the state tick of the last step
        self.max_lead, self.led_ticks = 0, 0  # for the log: the largest lead, and how many steps had one
        self._state: DroneState | None = None  # the newest of each, paired by tick in take()
        self._ref: Reference | None = None
        self._answered, self._answer = reply.tick - 1, None  # the last tick answered and its encoded command

    def take(self, msg: DroneState | Reference, more_waiting: bool = False) -> Answer:
        """One decoded state or reference. A state and a reference of the same tick (or a state that carries its
        reference) make a step; a tick seen again (the simhost started it again) gets the same answer again; a tick
        out of order or too far ahead is refused; with more_waiting (messages behind this one) the step waits for the
        newest tick, not a backlog of old ones."""
        last = self._answered
        if msg.tick == last and self._state is not None:
            return Answer(send=self._answer)
        if msg.tick < last or msg.tick > last + wire.TICK_WINDOW:
            return Answer(reject=f"{type(msg).__name__}: tick {msg.tick} does not follow {last}")
        if isinstance(msg, DroneState):
            self._state = msg
            if msg.ref is not None:  # (the simhost's in lockstep: JoinReply.ref_in_state)
                self._ref = msg.ref
        else:
            self._ref = msg
        state, ref = self._state, self._ref
        if state is None or ref is None or state.tick != ref.tick or more_waiting:
            return Answer()
        try:
            cmd = self.step(state, ref)
        except ValueError as exc:  # the controller refused its input: the simhost holds the last command
            return Answer(reject=f"controller: {exc}")
        self._answered, self._answer = state.tick, None if cmd is None else wire.encode(cmd)
        return Answer(send=self._answer, stepped=True)  # (None: the lead shrank, and that tick has its command)

    def step(self, state: DroneState, ref: Reference) -> Command | None:
        """The command answering this state, or None when the lead has just shrunk and the tick it would be for
        already has one on its way (two commands for one tick would leave the agent unsure which one flew)."""
        k = state.tick
        self.lead = self._lead(state)
        self.max_lead = max(self.max_lead, self.lead)
        self.led_ticks += self.lead > 0
        out = self.controller.step(state.state, ref.pos_m, state.t_s, ref_yaw_rad=ref.yaw_rad,
                                   ref_vel_m_s=ref.vel_m_s, **self._latency(state),
                                   **({} if state.measured_t_s is None else {"measured_t_s": state.measured_t_s}))
        u_plan = getattr(out, "planned_u_n", None)  # (a controller of a user's may have no plan to give)
        u_plan = np.asarray(out.rotor_forces_n, dtype=float)[None, :] if u_plan is None else np.asarray(u_plan)
        self.last_tick = k
        if self.sent and k + self.lead <= max(self.sent):
            return None
        self.sent[k + self.lead] = (k, u_plan.copy())
        for old in sorted(self.sent)[:-KEEP_SENT]:
            del self.sent[old]
        if hasattr(out, "plan_outline"):
            positions, nxt = out.plan_outline()
        else:  # (a controller of a user's: its states, if it gives them)
            plan = getattr(out, "predicted_states", None)
            positions, nxt = (None, None) if plan is None else (plan[:, L_POS], plan[1])
        est = getattr(out, "estimate", None)
        return Command(tick=k + self.lead, id=self.id, rotor_forces_n=tuple(out.rotor_forces_n.tolist()),
                       plan_u_n=tuple(map(tuple, u_plan[1:].tolist())),
                       force_estimate_n=tuple(out.force_estimate_n.tolist()), solve_ms=out.solve_ms,
                       step_ms=out.step_ms, fallback=bool(out.fallback), soft_violation=float(out.soft_violation),
                       status=str(out.status)[:64],
                       plan_pos_m=() if positions is None else tuple(map(tuple, positions.tolist())),
                       next_att_rad=None if nxt is None else tuple(nxt[L_ANG].tolist()),
                       next_rate_rad_s=None if nxt is None else tuple(nxt[L_RATE].tolist()),
                       rejected=self.rejected,
                       estimate_pos_m=None if est is None else tuple(est[L_POS].tolist()),
                       estimate_att_rad=None if est is None else tuple(est[L_ANG].tolist()))

    def _lead(self, state: DroneState) -> int:
        """Ticks ahead to send this command: the longest lag seen lately between a state and the first tick that
        could fly its answer, at most MAX_LEAD_TICKS (a link slower than that is not one to fly on). The first sign
        of a late link counts as the longest lag (a link that has been late once will be again, and the first
        stall usually comes before its lags are known). That on the realtime clock; in lockstep, see below."""
        samples = []
        if state.heard_cmd is not None and state.heard_cmd[0] in self.sent:
            cmd_tick, first = state.heard_cmd
            samples.append(max(first - self.sent[cmd_tick][0], 0))
        missed = self.sent.get(state.tick - 1)
        if missed is not None and state.flew_cmd_tick is not None and state.flew_cmd_tick < state.tick - 1:
            samples.append(state.tick - missed[0])  # the last tick's command came too late: it needed one more
            # (a late one hides behind the newer ones that come with it, so heard_cmd alone can miss it)
        unheard = [] if state.heard_cmd is None else [s for t, (s, _) in self.sent.items() if t > state.heard_cmd[0]]
        waiting = state.tick - min(unheard) if unheard else 0  # not arrived when this state was taken: their lag is
        # at least this (a stall, before it ends; no heard_cmd: nothing to tell, as from a MAVLink bridge)
        if not self.realtime:  # the smallest lead that works: a longer one lets the clock stop waiting, run ahead
            self.lags.extend(samples)  # of the agent and lengthen its lag, for good (so the median of 5 s: with the
            # 90th percentile, an agent whose lags were 2 and now and then 3 led by 3, the clock ran ahead of it and its
            # lags stayed 2-3; it tracked 4x worse and 6 of 17 runs beside a hog did not finish; a lag above the median
            # costs that tick's command, and the clock, waiting for the next, keeps in step with the agent)
            return min(_median_higher(self.lags) if self.lags else 0, MAX_LEAD_TICKS)
        if not self.late and max([*samples, waiting]) > 0:
            self.late = True
            self.lags.append(MAX_LEAD_TICKS)
        self.lags.extend(samples)
        return min(max(max(self.lags, default=0), waiting), MAX_LEAD_TICKS)

    def _flies(self, tick: int) -> np.ndarray | None:
        """The rotor forces the drone flies over `tick` as far as its agent knows: the plan of its newest command
        for it or before, at that tick (what the simhost flies until a newer one is due)."""
        due = [t for t in self.sent if t <= tick]
        if not due:
            return None
        plan = self.sent[max(due)][1]
        return plan[min(tick - max(due), len(plan) - 1)]

    def _latency(self, state: DroneState) -> dict:
        """The controller's latency keywords, given only when the link is not on time (so that a controller of a
        user's without them flies an on-time link unchanged)."""
        k, prev = state.tick, self.last_tick
        if prev is None or k <= prev:
            return {}
        if k == prev + 1 and not self.lead and state.flew_cmd_tick in (None, prev) and \
                self.sent.get(prev, (None,))[0] == prev:
            return {}  # an on-time link (below, on_time and no pending), known without the bookkeeping
        flown = [self._flies(t) for t in range(prev, k)]
        flew = state.flew_cmd_tick  # the command whose plan the simhost says the drone flew over the last tick
        if flew is not None and flew in self.sent and flew <= k - 1:
            plan = self.sent[flew][1]
            flown[-1] = plan[min(k - 1 - flew, len(plan) - 1)]
        pending = [self._flies(t) for t in range(k, k + self.lead)]
        on_time = len(flown) == 1 and state.flew_cmd_tick in (None, prev) and self.sent.get(prev, (None,))[0] == prev
        if on_time and not pending or any(u is None for u in flown + pending):
            return {}
        return {"flown_u_n": np.array(flown), "pending_u_n": np.array(pending).reshape(-1, 4)}
