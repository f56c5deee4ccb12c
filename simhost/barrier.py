"""The lockstep barrier, with no Zenoh and no clock in it: which messages tick k waits for, and what an early, late,
foreign or missing message does. SimProcess receives, hands each message over and acts on the verdict;
tests/test_barrier.py scripts the message orders that the process tests meet only by chance.

The local == distributed guarantee rests here: tick k flies exactly the commands made for tick k (or sent ahead for
it), and the plan made from tick k's snapshot, or, if that plan is missing, the last one held with no events."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import msgspec

from cooplift.wire import MAX_LEAD_TICKS, Command, Event, Plan


class Verdict(StrEnum):
    NOW = "now"  # for the tick being waited for
    EARLY = "early"  # a command sent ahead: kept for its tick
    LATE = "late"  # its tick has flown (a late plan's events still count, once)
    STALE = "stale"  # an older plan than one already applied: nothing to do
    REJECT = "reject"  # not to be had at all: the reason says why


@dataclass
class Barrier:
    early: dict[str, dict[int, Command]] = field(default_factory=dict)  # per drone, commands ahead, by tick
    late_events: list[Event] = field(default_factory=list)  # of plans that missed their tick: go with the next
    applied_tick: int = -1  # the last tick whose plan events have been applied
    tick: int | None = None  # the tick being waited for (None: between ticks)
    need: set[str] = field(default_factory=set)  # drones whose command it waits for
    need_acts: set[str] = field(default_factory=set)  # --via-mavlink: vehicles whose actuators it waits for
    cmds: dict[str, Command] = field(default_factory=dict)
    acts: dict[str, Command] = field(default_factory=dict)
    plan: Plan | None = None

    def open(self, k: int, team, joined, need_acts=()) -> None:
        """Start waiting for tick k: the team's commands (those sent ahead for k count at once), the plan, and the
        actuators of need_acts; commands ahead for ticks before k are dropped."""
        self.tick, self.need, self.need_acts = k, set(team), set(need_acts)
        self.cmds, self.acts, self.plan = {}, {}, None
        for drone_id, ahead in self.early.items():
            cmd = ahead.pop(k, None)
            if cmd is not None and drone_id in joined:
                self.cmds[drone_id] = cmd
            for t in [t for t in ahead if t < k]:
                del ahead[t]

    @property
    def complete(self) -> bool:
        return self.plan is not None and self.need <= self.cmds.keys() and self.need_acts <= self.acts.keys()

    def forget(self, gone, ready_vehicles=None) -> None:
        """Drones that left are not waited for; nor vehicles no longer ready."""
        self.need -= set(gone)
        if ready_vehicles is not None:
            self.need_acts &= set(ready_vehicles)

    def command(self, drone_id: str, cmd: Command, now: int, joined) -> tuple[Verdict, str | None]:
        """An agent's command, heard while the world is at tick `now`."""
        if drone_id not in joined:
            return Verdict.REJECT, f"Command: drone {drone_id!r} is not in the team (tick {cmd.tick}, now {now})"
        if cmd.tick > now + MAX_LEAD_TICKS:
            return Verdict.REJECT, f"Command: tick {cmd.tick} is more than {MAX_LEAD_TICKS} ticks ahead of tick {now}"
        if cmd.tick < now:
            return Verdict.LATE, None  # never replayed for its tick (the simhost flies it as the newest word)
        if cmd.tick == self.tick:
            self.cmds[drone_id] = cmd
            return Verdict.NOW, None
        self.early.setdefault(drone_id, {})[cmd.tick] = cmd
        return Verdict.EARLY, None

    def actuators(self, drone_id: str, act: Command, world_ids) -> tuple[Verdict, str | None]:
        """An emulated vehicle's rotor forces: they count only for the tick being waited for."""
        if drone_id not in world_ids or self.tick is None or act.tick != self.tick:
            if self.tick is None or act.tick < self.tick:
                return Verdict.LATE, None
            return Verdict.REJECT, f"Command: actuators of {drone_id!r} for tick {act.tick} not expected now"
        self.acts[drone_id] = act
        return Verdict.NOW, None

    def take_plan(self, plan: Plan, now: int) -> tuple[Verdict, str | None]:
        """The planner's plan, heard while the world is at tick `now`."""
        if self.tick is not None and plan.tick == self.tick:
            self.plan = plan
            return Verdict.NOW, None
        if plan.tick > (self.tick if self.tick is not None else now):
            return Verdict.REJECT, f"Plan: tick {plan.tick} is not expected now"
        if plan.tick > self.applied_tick:  # late: its references are stale, its events (hooks) still count
            self.late_events.extend(plan.events)
            self.applied_tick = plan.tick
            return Verdict.LATE, None
        return Verdict.STALE, None

    def close(self, held: Plan | None, t_s: float) -> tuple[Plan | None, bool]:
        """End the wait: (the plan to fly, whether the planner missed the tick). A missed plan holds the last one,
        with no events; with none to hold yet, (None, True): the tick starts again, unchanged."""
        k, self.tick = self.tick, None
        missed = self.plan is None
        if missed:
            if held is None:
                return None, True
            plan = msgspec.structs.replace(held, tick=k, t_s=t_s, events=())
        else:
            plan, self.applied_tick = self.plan, k
        if self.late_events:  # a late plan's hooks and waypoints are carried out now, not lost
            plan = msgspec.structs.replace(plan, events=tuple(self.late_events) + plan.events)
            self.late_events = []
        return plan, missed
