"""When each tick of the simhost's loop is due, with no clock in it: the caller passes the wall time it read.
tests/test_barrier.py drives it with scripted times (a first slow tick, a stall, a lockstep --speed).

Realtime: tick k's messages are due by the wall-clock time of tick k+1, and tick k+1 starts then. The first tick that
has a plan starts the clock (the first solves and routes take what they take, and are not counted as misses), and a
clock found stopped (the loop itself stalled) goes on from where it is rather than race to catch up. Lockstep: a tick
waits deadline_s for its plan, an agent deadline_s from when its state went out (a state that carries its reference
goes out once the plan is in, and the planner's time is not the agent's), and with --speed a tick lasts at least
min_tick_s."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Pacer:
    realtime: bool
    tick_s: float  # realtime: the wall time of one tick (control_dt / speed)
    deadline_s: float  # lockstep, and a realtime run before its clock starts: how long a tick waits for its messages
    min_tick_s: float = 0.0  # lockstep --speed: no tick is shorter than this (0: as fast as the messages come)
    stall_s: float = float("inf")  # realtime: a tick that starts this late means the clock itself was stopped
    t0: float = 0.0  # realtime: the wall time of tick 0
    paced: bool = False  # the tick under way runs on the realtime clock

    def due(self, k: int) -> float:
        """The wall time tick k starts at (realtime)."""
        return self.t0 + k * self.tick_s

    def deadline(self, k: int, now: float, planned: bool) -> float:
        """Tick k starts at `now`: the wall time by which its messages must be in. `planned`: a plan has been flown
        (the realtime clock runs from the first one)."""
        self.paced = self.realtime and planned
        if not self.paced:
            return now + self.deadline_s
        if (behind := now - self.due(k + 1)) > self.stall_s:
            self.t0 += behind  # stopped, not slow: go on from here
        return self.due(k + 1)

    def answers_due(self, due: float, states_out: float | None) -> float:
        """When the tick's commands are due, its messages being due at `due` and its states sent at `states_out`
        (None: not yet). Lockstep gives an agent deadline_s from its state, as before states waited for the plan:
        the planner's time is not the agent's."""
        if self.realtime or states_out is None:
            return due
        return max(due, states_out + self.deadline_s)

    def next_start(self, k: int, tick_start: float, now: float) -> float:
        """Tick k (started at tick_start) has flown at `now`: the wall time the next tick may start."""
        if not self.realtime:
            return tick_start + self.min_tick_s
        if not self.paced:
            self.t0 = now - (k + 1) * self.tick_s  # the clock starts with the first planned tick
        return self.due(k + 1)
