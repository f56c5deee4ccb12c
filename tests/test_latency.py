"""Late commands, in one process: the simhost, the planner and the agents of paper-three.toml, with one agent's
commands delivered a seeded 0-3 ticks late, in order (as TCP delivers). The agent learns its lag from its states and
sends its commands ahead; the simhost flies each command at its tick, and the plan of the last one while none has
come."""

from __future__ import annotations

import random

import numpy as np
import pytest

from agents.node import AgentNode
from cooplift.scenario import load_scenario
from cooplift.wire import Command, JoinRequest
from planner.node import PlannerNode
from simhost.host import SimHost
from tests.conftest import ROOT

THREE = ROOT / "scenarios" / "paper-three.toml"


def fly_late(delays: list[int], victim: str = "d2", seed: int = 0) -> tuple[dict, AgentNode]:
    """paper-three with `victim`'s commands arriving a random one of `delays` ticks after the state they answer
    (never before an earlier one). Returns the report and the victim's agent."""
    s = load_scenario(THREE)
    host, planner, rng = SimHost(s), PlannerNode(s), random.Random(seed)
    agents = {d.id: AgentNode(host.admit(JoinRequest(id=d.id))) for d in s.drones}
    inflight: list[tuple[int, Command]] = []  # (the tick it arrives in, the command), in order
    early: dict[int, Command] = {}
    while host.outcome is None:
        plan = planner.step(host.snapshot())
        if host.plan(plan):
            break
        k, cmds = host.world.tick, {}
        for st in host.states():
            cmd = agents[st.id].step(st, plan.ref(st.id))
            if st.id != victim:
                cmds[st.id] = cmd
                continue
            inflight.append((max(k + rng.choice(delays), inflight[-1][0] if inflight else 0), cmd))
        if k in early:
            cmds[victim] = early.pop(k)
        while inflight and inflight[0][0] <= k:  # what arrives in this tick, as the simhost process takes it
            cmd = inflight.pop(0)[1]
            host.heard(victim, cmd.tick)
            if cmd.tick < k:
                host.hold_late(victim, cmd)
            elif cmd.tick == k:
                cmds[victim] = cmd
            else:
                early[cmd.tick] = cmd
        host.step(cmds)
    return host.report(1.0, mode="local", clock="lockstep"), agents[victim]


@pytest.mark.timeout(120)
def test_an_agent_whose_commands_come_0_to_3_ticks_late_sends_them_ahead_and_flies_nearly_as_well():
    clean, agent = fly_late([0])
    assert agent.max_lead == 0 and clean["ok"]
    late, agent = fly_late([0, 1, 2, 3])
    assert late["ok"] and late["waypoints_reached"] == clean["waypoints_reached"], late["failure"]
    assert agent.max_lead == 3 and late["deadline_misses"] > 0
    ratio = late["drones"]["d2"]["tracking_rmse_m"] / clean["drones"]["d2"]["tracking_rmse_m"]
    assert ratio < 3.0, ratio  # (3 ticks of lead cost ~2.2x when every command is 3 late; without a lead: lost)
    assert late["box"]["min_height_cruise_m"] > 1.0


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
