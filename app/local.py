"""The mission in one process (`cooplift run --local`): the same role steps as the distributed run, wired by an
in-process bus. Every message a role would publish is handed straight to the role that subscribes to it."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

from cooplift.agents.controller import Controller, DroneController
from cooplift.agents.node import AgentNode
from cooplift.geometry import check_formations
from cooplift.planner.node import PlannerNode
from cooplift.report import Report
from cooplift.scenario import Scenario
from cooplift.simhost.host import SimHost
from cooplift.wire import JoinRequest


class LocalMission:
    """simhost + planner + one agent per drone in one process; `run` flies the scenario and returns the report."""

    def __init__(self, scenario: Scenario, source: str = "<scenario>",
                 controller_factory: Callable[..., DroneController] = Controller, trace: bool = False,
                 rrd: str | None = None, stream: str | None = None) -> None:
        """controller_factory(vehicle, gravity, control_dt, controller_config) builds each drone's controller;
        trace keeps per-tick time series in self.host.trace (see cooplift.recorder.Trace); rrd records the run
        for the rerun viewer (viewer.log) and stream sends it live to a viewer (rerun+http://HOST:PORT/proxy)."""
        check_formations(scenario, source)
        self.s = scenario
        self.make_controller = controller_factory
        self.host = SimHost(scenario, failsafe_factory=controller_factory, trace=trace)
        self.planner = PlannerNode(scenario)
        self.agents: dict[str, AgentNode] = {}
        self.log = None
        if rrd is not None or stream:
            from cooplift.viewer.log import RunLog

            self.log = RunLog.open(scenario, rrd=rrd, stream=stream)
        for d in scenario.drones:
            self._join(JoinRequest(id=d.id))

    def _join(self, req: JoinRequest) -> None:
        reply = self.host.admit(req)
        if not reply.ok:
            raise ValueError(f"join of {req.id!r} refused: {reply.reason}")
        self.agents[req.id] = AgentNode(reply, self.make_controller)

    def run(self, on_tick: Callable[[LocalMission, float], None] | None = None) -> Report:
        """Fly until done, failed, timed out or interrupted; returns the report."""
        host = self.host
        wall0 = time.perf_counter()
        try:
            while host.outcome is None:
                for drone_id in host.due_joins():  # the scenario's joiners, as their agents would ask
                    self._join(JoinRequest(id=drone_id))
                plan = self.planner.step(host.snapshot())
                if host.plan(plan):
                    break
                commands = {s.id: self.agents[s.id].step(s, plan.ref(s.id)) for s in host.states()}
                if self.log is not None:
                    self.log.tick(host.snapshot(), plan, commands)
                host.step(commands)
                if on_tick and host.outcome is None:
                    on_tick(self, host.t_s)
        except KeyboardInterrupt as exc:  # Ctrl-C (or SIGTERM, SIGHUP): stop, and still report what was measured
            host.interrupt(getattr(exc, "signal_name", "SIGINT"))
        except Exception as exc:  # a bug, in our code or a user's controller: the report of what flew is kept
            host.internal_error(f"{type(exc).__name__}: {exc}")
        report = host.report(time.perf_counter() - wall0, mode="local", clock="lockstep")
        if self.log is not None:  # the last snapshot too: where everything ended
            self.log.tick(host.snapshot(), None, {})
            problem = self.log.close()
            if problem:
                print(f"cooplift: warning: {problem}", file=sys.stderr)
        return report

    @property
    def phase(self) -> str:
        return self.host.phase

    @property
    def waypoint(self) -> int:
        """Index of the waypoint being approached."""
        return self.host.waypoint


def run_local(scenario: Scenario, on_tick=None,
              controller_factory: Callable[..., DroneController] = Controller) -> Report:
    return LocalMission(scenario, controller_factory=controller_factory).run(on_tick)
