"""The agent's role step: its drone's DroneState and Reference in, a Command out. It knows its own vehicle (from
the simhost's JoinReply) and nothing of the box or the other drones."""

from __future__ import annotations

from collections.abc import Callable

from agents.controller import Controller, DroneController
from cooplift.state import L_ANG, L_RATE
from cooplift.wire import Command, DroneState, JoinReply, Reference


class AgentNode:
    def __init__(self, reply: JoinReply, controller_factory: Callable[..., DroneController] = Controller) -> None:
        self.id = reply.id
        self.controller = controller_factory(reply.vehicle, reply.gravity, reply.control_dt, reply.controller)
        self.rejected = 0  # messages the process around it has rejected (reported in every Command)

    def step(self, state: DroneState, ref: Reference) -> Command:
        out = self.controller.step(state.state, ref.pos_m, state.t_s, ref_yaw_rad=ref.yaw_rad,
                                   ref_vel_m_s=ref.vel_m_s)
        plan = getattr(out, "predicted_states", None)
        return Command(tick=state.tick, id=self.id, rotor_forces_n=tuple(out.rotor_forces_n.tolist()),
                       force_estimate_n=tuple(out.force_estimate_n.tolist()), solve_ms=out.solve_ms,
                       step_ms=out.step_ms, fallback=bool(out.fallback), soft_violation=float(out.soft_violation),
                       status=str(out.status)[:64],
                       plan_pos_m=() if plan is None else tuple(map(tuple, plan[:, 0:3].tolist())),
                       next_att_rad=None if plan is None else tuple(plan[1, L_ANG].tolist()),
                       next_rate_rad_s=None if plan is None else tuple(plan[1, L_RATE].tolist()),
                       rejected=self.rejected)
