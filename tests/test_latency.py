"""Late links, in one process: the simhost, the planner and the agents of paper-three.toml, with one agent behind a
simulated link (in order, as TCP delivers): its states reach it and its commands reach the simhost later, by a
seeded delay per message, on the realtime clock's terms (a command flies at its tick if it arrives before that
tick's wait ends). The agent learns its lag from its states and sends its commands ahead; the simhost flies each
command at its tick, and the plan of the last one while none has come."""

from __future__ import annotations

import random
from collections.abc import Callable

import numpy as np
import pytest

from cooplift.agents.node import AgentNode
from cooplift.planner.node import PlannerNode
from cooplift.scenario import load_scenario
from cooplift.simhost.host import SimHost
from cooplift.wire import Command, JoinRequest
from tests.conftest import ROOT

pytestmark = pytest.mark.slow

THREE = ROOT / "scenarios" / "paper-three.toml"
DT_S = 0.1  # paper-three's control period


class Link:
    """One direction of a link: each message (and each keep-alive, every keepalive_s, which can stall the ones
    behind it as a lost TCP segment does) is delayed by delay_s(), and none overtakes another."""

    def __init__(self, delay_s: Callable[[], float], keepalive_s: float | None = None) -> None:
        self.delay_s, self.keepalive_s = delay_s, keepalive_s
        self.last_s, self.next_keepalive_s = 0.0, 0.0

    def send(self, t_s: float) -> float:
        """The arrival time of a message sent at t_s."""
        while self.keepalive_s and self.next_keepalive_s <= t_s:
            self._chunk(self.next_keepalive_s)
            self.next_keepalive_s += self.keepalive_s
        return self._chunk(t_s)

    def _chunk(self, t_s: float) -> float:
        self.last_s = max(t_s + self.delay_s(), self.last_s)
        return self.last_s


def lossy_tcp(rng: random.Random) -> Link:
    """The faults benchmark's lossy link (benchmarks/proxy.py): 50 +- 20 ms, 5 % of chunks 200 ms more."""
    return Link(lambda: 0.05 + rng.uniform(-0.02, 0.02) + (0.2 if rng.random() < 0.05 else 0.0), keepalive_s=0.25)


def ticks_late(rng: random.Random, delays: list[int]) -> Link:
    """Commands that can first fly a random one of `delays` ticks after the state they answer."""
    return Link(lambda: rng.choice(delays) * DT_S + 1e-3)


def fly(down: Link, up: Link, victim: str = "d2") -> tuple[dict, AgentNode, list[int]]:
    """paper-three with `victim`'s states and references coming over `down` and its commands going over `up`.
    Returns the report, the victim's agent and the ticks its commands were for."""
    s = load_scenario(THREE)
    host, planner = SimHost(s), PlannerNode(s)
    host.clock = "realtime"  # (a command flies if it arrives before its tick's wait ends)
    agents = {d.id: AgentNode(host.admit(JoinRequest(id=d.id))) for d in s.drones}
    coming: list[tuple[float, object, object]] = []  # (arrival [s], state, reference) at the agent
    inflight: list[tuple[float, Command]] = []  # (arrival [s], command) at the simhost, in order
    early: dict[int, Command] = {}
    sent: list[int] = []
    while host.outcome is None:
        plan = planner.step(host.snapshot())
        if host.plan(plan):
            break
        k, cmds = host.world.tick, {}
        start, end = k * DT_S, (k + 1) * DT_S  # this tick's wait, on the realtime clock
        for st in host.states():
            if st.id != victim:
                cmds[st.id] = agents[st.id].step(st, plan.ref(st.id))
            else:
                coming.append((max(down.send(start), down.send(start + 1e-4)), st, plan.ref(st.id)))
        now = [c for c in coming if c[0] < end]
        coming = coming[len(now):]
        for i, (arrived, st, ref) in enumerate(now):
            if i + 1 < len(now) and now[i + 1][0] <= arrived + 2e-3:
                continue  # (an agent that fell behind answers the newest state)
            cmd = agents[victim].step(st, ref)
            if cmd is not None:  # (None: the lead shrank, and that tick has its command)
                sent.append(cmd.tick)
                inflight.append((up.send(arrived + 2e-3), cmd))
        while inflight and inflight[0][0] < end:  # what arrives in this tick's wait, as the simhost process takes it
            cmd = inflight.pop(0)[1]
            host.heard(victim, cmd.tick)
            if cmd.tick < k:
                host.hold_late(victim, cmd)
            elif cmd.tick == k:
                cmds[victim] = cmd
            else:
                early[cmd.tick] = cmd
        if k in early:
            cmds[victim] = early.pop(k)
        host.step(cmds)
    return host.report(1.0, mode="local", clock="lockstep").to_builtins(), agents[victim], sent


def fly_late(delays: list[int], victim: str = "d2", seed: int = 0) -> tuple[dict, AgentNode, list[int]]:
    """`victim`'s commands a seeded one of `delays` ticks late (never before an earlier one), its states on time."""
    rng = random.Random(seed)
    return fly(Link(lambda: 0.0), ticks_late(rng, delays), victim)


@pytest.fixture(scope="module")
def clean():
    """The clean run every lagged one is compared with (the same each time: flown once per worker)."""
    report, agent, _ = fly_late([0])
    return report, agent


def _ratio(late: dict, clean: dict) -> float:
    return late["drones"]["d2"]["tracking_rmse_m"] / clean["drones"]["d2"]["tracking_rmse_m"]


@pytest.mark.timeout(120)
@pytest.mark.xdist_group("latency-clean")  # one worker flies the clean run once
def test_an_agent_whose_commands_come_0_to_3_ticks_late_sends_them_ahead_and_flies_nearly_as_well(clean):
    clean, agent = clean
    assert agent.max_lead == 0 and clean["ok"]
    late, agent, sent = fly_late([0, 1, 2, 3])
    assert late["ok"] and late["waypoints_reached"] == clean["waypoints_reached"], late["failure"]
    assert agent.max_lead == 3 and late["deadline_misses"] > 0
    assert len(set(sent)) == len(sent) and sent == sorted(sent)  # one command per tick, in order (a lead that
    # shrinks skips a state rather than send a second command for a tick, of which the agent could not tell which
    # one flew)
    assert _ratio(late, clean) < 1.6  # (measured 1.24x; with the 90th percentile of the lags as lead: 1.86x)
    assert late["box"]["min_height_cruise_m"] > 1.0


@pytest.mark.timeout(120)
@pytest.mark.xdist_group("latency-clean")
def test_a_steady_lag_costs_little_because_the_reference_is_extrapolated_with_its_acceleration(clean):
    clean, _ = clean
    late, agent, _ = fly_late([2])
    assert agent.max_lead == 3 and agent.lead == 2 and late["ok"]  # (the first sign of a late link counts as the
    # longest lag, until 30 s of lags say otherwise)
    assert _ratio(late, clean) < 1.25  # (measured 1.11x; with the velocity alone, which lags a ramping reference by
    # the lead: 1.74x)


def test_a_drone_without_a_command_for_its_tick_flies_the_plan_of_the_last_one():
    s = load_scenario(THREE)
    host = SimHost(s)
    for d in s.drones:
        host.admit(JoinRequest(id=d.id))
    plan = [(0.1, 0.1, 0.1, 0.1), (0.2, 0.2, 0.2, 0.2), (0.3, 0.3, 0.3, 0.3)]
    host.hold_late("d1", Command(tick=0, id="d1", rotor_forces_n=plan[0], plan_u_n=tuple(plan[1:])))
    assert np.allclose(host._flies("d1", 1), plan[1]) and np.allclose(host._flies("d1", 9), plan[2])
    host.plan(PlannerNode(s).step(host.snapshot()))
    host.step({})
    assert host.states()[0].flew_cmd_tick == 0 and host.deadline_misses == len(s.drones)


@pytest.mark.timeout(120)
@pytest.mark.xdist_group("latency-clean")
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_behind_the_benchmarks_lossy_link_a_drone_tracks_within_one_and_a_half_times_its_clean_run(seed, clean):
    clean, _ = clean
    rng = random.Random(seed)
    late, agent, _ = fly(lossy_tcp(rng), lossy_tcp(rng))
    assert late["ok"], late["failure"]
    assert agent.max_lead == 3 and late["deadline_misses"] > 50  # (a link this bad: a stall every second or so)
    assert _ratio(late, clean) <= 1.5  # (the target; measured 1.23-1.26x on these seeds, and 1.23-1.51x
    # over 12 seeds and each of the three drones; with the lead the 90th percentile of 5 s of lags: up to 11x)
