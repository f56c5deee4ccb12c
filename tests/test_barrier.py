"""The lockstep barrier (simhost/barrier.py) without Zenoh and without a clock: scripted message orders, including
those that the process tests meet only by chance (a plan after its tick, a command three ticks ahead, a drone that
leaves mid-wait, a first tick with no plan)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift.simhost.barrier import Barrier, Verdict
from cooplift.wire import Command, Event, EventKind, Phase, Plan

TEAM = ("d1", "d2", "d3")


def cmd(drone_id: str, tick: int, force: float = 0.1) -> Command:
    return Command(tick=tick, id=drone_id, rotor_forces_n=(force,) * 4)


def plan(tick: int, *events: Event) -> Plan:
    return Plan(tick=tick, t_s=tick * 0.1, phase=Phase.CRUISE, waypoint=0, waypoints_total=1, refs=(),
                events=events)


def hooked(drone_id: str, t: float = 0.0) -> Event:
    return Event(t=t, kind=EventKind.HOOKED, id=drone_id)


def test_a_tick_is_complete_with_every_command_and_its_plan_and_flies_exactly_those():
    b = Barrier()
    b.open(5, TEAM, TEAM)
    for i in TEAM:
        assert b.command(i, cmd(i, 5), 5, TEAM) == (Verdict.NOW, None)
        assert not b.complete  # no plan yet
    assert b.take_plan(plan(5), 5) == (Verdict.NOW, None) and b.complete
    flown, missed = b.close(None, 0.5)
    assert flown == plan(5) and not missed and b.applied_tick == 5 and set(b.cmds) == set(TEAM)


def test_a_command_sent_ahead_counts_for_its_tick_and_older_ones_ahead_are_dropped():
    b = Barrier()
    b.open(5, TEAM, TEAM)
    assert b.command("d1", cmd("d1", 8), 5, TEAM) == (Verdict.EARLY, None)  # MAX_LEAD_TICKS = 3 ahead
    assert b.command("d1", cmd("d1", 6), 5, TEAM) == (Verdict.EARLY, None)
    verdict, why = b.command("d1", cmd("d1", 9), 5, TEAM)
    assert verdict == Verdict.REJECT and "more than 3 ticks ahead of tick 5" in why
    b.close(plan(4), 0.5)
    b.open(8, TEAM, TEAM)  # ticks 6 and 7 were missed by the simhost's own restart, say
    assert b.cmds == {"d1": cmd("d1", 8)} and b.early == {"d1": {}}


def test_a_late_command_is_late_and_a_strangers_is_refused():
    b = Barrier()
    b.open(5, TEAM, TEAM)
    assert b.command("d2", cmd("d2", 3), 5, TEAM) == (Verdict.LATE, None) and b.cmds == {}
    verdict, why = b.command("d9", cmd("d9", 5), 5, TEAM)
    assert verdict == Verdict.REJECT and "'d9' is not in the team" in why


def test_a_missing_plan_holds_the_last_one_without_its_events_or_restarts_the_first_tick():
    b = Barrier()
    b.open(0, TEAM, TEAM)
    assert b.close(None, 0.0) == (None, True)  # nothing to hold: tick 0 starts again
    b.open(0, TEAM, TEAM)
    b.take_plan(plan(0, hooked("d1")), 0)
    b.close(None, 0.0)
    held = plan(0, hooked("d1"))
    b.open(1, TEAM, TEAM)
    flown, missed = b.close(held, 0.1)
    assert missed and (flown.tick, flown.t_s, flown.events) == (1, 0.1, ()) and b.applied_tick == 0


def test_a_plan_after_its_tick_is_late_its_events_go_with_the_next_and_a_copy_of_it_is_stale():
    b = Barrier()
    b.open(4, TEAM, TEAM)
    b.close(plan(3), 0.4)  # the planner missed tick 4
    b.open(5, TEAM, TEAM)
    assert b.take_plan(plan(4, hooked("d2")), 5) == (Verdict.LATE, None)
    assert b.take_plan(plan(4, hooked("d2")), 5) == (Verdict.STALE, None)  # applied once, not twice
    verdict, why = b.take_plan(plan(6), 5)
    assert verdict == Verdict.REJECT and "tick 6 is not expected now" in why
    b.take_plan(plan(5, hooked("d3")), 5)
    flown, missed = b.close(None, 0.5)
    assert not missed and [e.id for e in flown.events] == ["d2", "d3"] and b.late_events == []


def test_a_drone_that_leaves_mid_wait_is_not_waited_for():
    b = Barrier()
    b.open(5, TEAM, TEAM)
    b.take_plan(plan(5), 5)
    b.command("d1", cmd("d1", 5), 5, TEAM)
    b.command("d2", cmd("d2", 5), 5, TEAM)
    assert not b.complete
    b.forget(["d3"])
    assert b.complete


def test_actuators_count_only_for_the_tick_waited_for():
    b = Barrier()
    assert b.actuators("d1", cmd("d1", 4), TEAM)[0] == Verdict.LATE  # between ticks
    b.open(5, TEAM, TEAM, need_acts={"d1", "d2"})
    b.take_plan(plan(5), 5)
    for i in TEAM:
        b.command(i, cmd(i, 5), 5, TEAM)
    assert b.actuators("d1", cmd("d1", 5), TEAM) == (Verdict.NOW, None)
    assert b.actuators("d2", cmd("d2", 4), TEAM)[0] == Verdict.LATE
    assert b.actuators("d2", cmd("d2", 6), TEAM)[0] == Verdict.REJECT
    assert not b.complete
    b.forget((), ready_vehicles={"d1"})  # d2's vehicle is no longer armed in offboard
    assert b.complete


@settings(max_examples=200, deadline=None)
@given(st.permutations([("cmd", i, t) for i in TEAM for t in (4, 5, 6)] + [("plan", None, 4), ("plan", None, 5)]))
def test_the_order_messages_arrive_in_changes_nothing_that_flies(order):
    """Tick 5 flies the commands made for tick 5 and the plan of tick 5, whatever came first, and keeps those for
    tick 6; the late plan's events come with it (the local == distributed guarantee, message by message)."""
    b = Barrier(applied_tick=3)
    b.open(5, TEAM, TEAM)
    for kind, drone_id, tick in order:
        if kind == "cmd":
            b.command(drone_id, cmd(drone_id, tick, 0.1 * tick), 5, TEAM)
        else:
            b.take_plan(plan(tick, hooked(f"d{tick}")), 5)
    assert b.complete
    flown, missed = b.close(None, 0.5)
    assert not missed and flown.tick == 5 and [e.id for e in flown.events] == ["d4", "d5"]
    assert b.cmds == {i: cmd(i, 5, 0.5) for i in TEAM}
    assert {i: list(ahead) for i, ahead in b.early.items()} == {i: [6] for i in TEAM}


# --- the agent's side: AgentNode.take, the tick logic its process only hands messages to -----------------------
def _agent():
    from cooplift.agents.node import AgentNode
    from cooplift.scenario import ControllerConfig, Vehicle
    from cooplift.wire import JoinReply

    return AgentNode(JoinReply(ok=True, id="d1", vehicle=Vehicle(), controller=ControllerConfig(), tick=10))


def _state(tick: int):
    from cooplift.state import drone_at_rest
    from cooplift.wire import DroneState

    return DroneState(tick=tick, t_s=tick * 0.1, id="d1", state=tuple(drone_at_rest((0.0, 0.0, 1.0)).tolist()))


def _ref(tick: int):
    from cooplift.wire import Reference

    return Reference(tick=tick, t_s=tick * 0.1, id="d1", pos_m=(0.0, 0.0, 1.2))


def test_an_agent_steps_on_a_state_and_a_reference_of_one_tick_in_either_order():
    from cooplift import wire

    node = _agent()
    assert node.take(_ref(10)).send is None  # half a pair
    first = node.take(_state(10))
    assert first.stepped and wire.decode(Command, first.send)[0].tick == 10
    assert node.take(_state(11)).send is None
    second = node.take(_ref(11))
    assert second.stepped and wire.decode(Command, second.send)[0].tick == 11


def test_an_agent_steps_on_a_state_that_carries_its_reference_as_on_the_pair():
    """In lockstep the simhost sends each state with its reference (JoinReply.ref_in_state): one message a tick
    makes the step, and the very command the pair would have made."""
    import msgspec

    from cooplift import wire

    def timeless(payload: bytes) -> Command:  # (a command's step_ms and solve_ms are measured)
        return msgspec.structs.replace(wire.decode(Command, payload)[0], step_ms=0.0, solve_ms=0.0)

    pair, alone = _agent(), _agent()
    for k in (10, 11, 12):
        pair.take(_ref(k))
        by_pair = pair.take(_state(k))
        by_one = alone.take(msgspec.structs.replace(_state(k), ref=_ref(k)))
        assert by_one.stepped and timeless(by_one.send) == timeless(by_pair.send)


def test_an_agent_answers_a_tick_started_again_with_the_same_bytes_and_refuses_ticks_out_of_order():
    node = _agent()
    node.take(_state(10))
    sent = node.take(_ref(10)).send
    again = node.take(_state(10))  # the simhost started tick 10 again (no plan came)
    assert again.send == sent and not again.stepped
    assert "tick 9 does not follow 10" in node.take(_state(9)).reject
    assert "does not follow 10" in node.take(_ref(10 + 1001)).reject  # beyond wire.TICK_WINDOW: a forged tick


def test_an_agent_behind_its_inbox_answers_the_newest_tick_not_a_backlog():
    from cooplift.agents.node import Answer

    node = _agent()
    node.take(_state(10))
    assert node.take(_ref(10), more_waiting=True) == Answer()  # waits: there is more behind it
    node.take(_state(11), more_waiting=True)
    answer = node.take(_ref(11))
    assert answer.stepped and node.last_tick == 11  # tick 10 was never stepped: the newest won


def test_a_slow_lockstep_agent_leads_by_its_usual_lag_not_its_longest():
    """Answers that can first fly 2 ticks after their state, one in five 3: the agent sends each command 2 ticks
    ahead. Leading by 3 (the 90th percentile) let the clock stop waiting for it and run ahead: its lags then stayed
    2-3, it tracked 4x worse, and the slow-agent fault failed 6 runs of 17 beside a hog."""
    import msgspec

    from cooplift import wire

    node, answered = _agent(), {}  # state tick -> the tick its command was for
    for k in range(10, 70):
        heard = None
        if k - 3 in answered:  # the simhost heard the answer to the state of 3 ticks ago, and when it could fly
            heard = (answered[k - 3], k - 3 + (3 if k % 5 == 0 else 2))
        answer = node.take(msgspec.structs.replace(_state(k), ref=_ref(k), heard_cmd=heard))
        if answer.send is not None:
            answered[k] = wire.decode(Command, answer.send)[0].tick
    assert node.lead == 2 and node.max_lead == 2, (node.lead, node.max_lead)


def test_an_agent_refuses_a_state_its_controller_cannot_take_and_steps_on_the_next():
    import msgspec

    node = _agent()
    node.take(_ref(10))
    assert node.take(_state(10)).stepped
    node.take(_ref(11))
    answer = node.take(msgspec.structs.replace(_state(11), t_s=0.5))  # its clock went backwards
    assert answer.reject is not None and "time went backwards" in answer.reject and answer.send is None
    node.take(_ref(12))
    assert node.take(_state(12)).stepped


def test_the_agents_loop_gates_each_message_hands_it_over_and_stops_when_the_simhost_is_gone():
    """agents/process.py:fly with a scripted inbox and a list for the publisher: garbage is counted, not fatal; a
    backlog is answered at its newest tick; "gone" ends the loop."""
    from cooplift import wire
    from cooplift.agents.process import fly
    from cooplift.wire import Keys

    class Inbox:  # each message says whether more is waiting behind it when it is taken
        def __init__(self, script):
            self.script, self.behind = list(script), False

        def get(self):
            item, self.behind = self.script.pop(0)
            return item

        def empty(self) -> bool:
            return not self.behind

    def msg(kind, m, behind=False):
        return (kind, wire.encode(m)), behind

    inbox = Inbox([msg("state", _state(10)), (("ref", b"\xff not msgpack"), False), msg("ref", _ref(10)),
                   msg("state", _state(11), True), msg("ref", _ref(11), True), msg("state", _state(12), True),
                   msg("ref", _ref(12)), (("gone", None), True), msg("state", _state(13))])
    node, sent = _agent(), []
    fly(node, inbox, sent.append, Keys("r"), "d1")
    assert [wire.decode(Command, b)[0].tick for b in sent] == [10, 12] and node.rejected == 1
    assert len(inbox.script) == 1  # what came after "gone" was left alone


# --- the simhost's pace: simhost/pacer.py, driven with scripted wall times -------------------------------------
def test_realtime_ticks_are_due_a_tick_apart_from_the_first_planned_tick():
    from cooplift.simhost.pacer import Pacer

    p = Pacer(realtime=True, tick_s=0.1, deadline_s=2.0, stall_s=1.0)
    assert p.deadline(0, now=5.0, planned=False) == 7.0  # the first tick: its solves take what they take
    assert p.next_start(0, tick_start=5.0, now=5.9) == 5.9  # ... and start the clock when it has flown
    assert abs(p.deadline(1, now=5.9, planned=True) - 6.0) < 1e-12  # tick 1's messages: due as tick 2 starts
    assert abs(p.next_start(1, tick_start=5.9, now=5.92) - 6.0) < 1e-12
    assert abs(p.deadline(2, now=6.15, planned=True) - 6.1) < 1e-12  # late (0.05 s) but running: its own time


def test_a_stopped_realtime_clock_goes_on_from_where_it_is_and_lockstep_waits_its_deadline_and_min_tick():
    from cooplift.simhost.pacer import Pacer

    p = Pacer(realtime=True, tick_s=0.1, deadline_s=2.0, stall_s=1.0, t0=0.0, paced=True)
    assert abs(p.deadline(10, now=4.0, planned=True) - 4.0) < 1e-12  # 2.9 s behind: the clock had stopped,
    assert abs(p.next_start(10, tick_start=4.0, now=4.05) - 4.0) < 1e-12  # and goes on from here (tick 11 now)
    assert abs(p.deadline(11, now=4.05, planned=True) - 4.1) < 1e-12
    lock = Pacer(realtime=False, tick_s=0.05, deadline_s=2.0, min_tick_s=0.05)
    assert lock.deadline(3, now=1.0, planned=True) == 3.0 and lock.next_start(3, tick_start=1.0, now=1.01) == 1.05
    assert Pacer(realtime=False, tick_s=0.1, deadline_s=2.0).next_start(3, tick_start=1.0, now=1.01) == 1.0


def test_a_lockstep_agent_has_its_deadline_from_its_state_and_the_realtime_clock_none_of_its_own():
    """States held for the plan go out late: the agents' time runs from then, not from the tick's start."""
    from cooplift.simhost.pacer import Pacer

    lock = Pacer(realtime=False, tick_s=0.1, deadline_s=0.04)
    due = lock.deadline(3, now=1.0, planned=True)
    assert lock.answers_due(due, states_out=None) == due  # waiting for the plan: the tick's own deadline
    assert lock.answers_due(due, states_out=1.03) == pytest.approx(1.07)  # 30 ms for the plan: the agents still have 40
    assert lock.answers_due(due, states_out=0.99) == due  # (never before the tick's own)
    clock = Pacer(realtime=True, tick_s=0.1, deadline_s=2.0, t0=0.0, paced=True)
    assert clock.answers_due(0.4, states_out=0.38) == 0.4  # realtime: the wall clock decides
