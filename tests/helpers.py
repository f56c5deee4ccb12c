"""Closed-loop helpers shared by the controller tests: one drone, its controller, the nonlinear world."""

from __future__ import annotations

import numpy as np

from cooplift.agents.controller import Controller
from cooplift.benchmarks.netns import reap  # noqa: F401  (the tests take these from here)
from cooplift.ports import free_port  # noqa: F401
from cooplift.scenario import ControllerConfig, Vehicle
from cooplift.state import quat_to_euler
from cooplift.world import World

G = 9.81
V = Vehicle()
DT = 0.1


def fly(target, seconds, start=(0.0, 0.0, 0.0), force_n=None, onset_s=0.0, cfg=None, record_w=False):
    """Fly one drone with its controller; returns per-tick arrays: t, pos, tilt_deg, estimate, outputs, (ws).
    target is a fixed position or a function t -> (position, velocity) for a moving reference."""
    world = World(DT, 0.001, G)
    world.add_drone("a", V, start)
    ctl = Controller(V, G, DT, cfg or ControllerConfig())
    ext = np.zeros(3) if force_n is None else np.asarray(force_n, dtype=float)
    t, pos, tilt, est, outs, ws = [], [], [], [], [], []
    for k in range(round(seconds / DT)):
        now = k * DT
        ref, ref_vel = target(now) if callable(target) else (target, None)
        out = ctl.step(world.state("a"), ref, now, ref_vel_m_s=ref_vel)
        if record_w:
            ws.append(ctl.last_w.copy())
        world.step(out.rotor_forces_n[None, :], (ext if now >= onset_s else np.zeros(3))[None, :])
        x = world.state("a")
        t.append(now + DT)
        pos.append(x[:3])
        tilt.append(np.rad2deg(np.abs(quat_to_euler(x[6:10])[:2]).max()))
        est.append(out.force_estimate_n)
        outs.append(out)
    result = dict(t=np.array(t), pos=np.array(pos), tilt_deg=np.array(tilt), est=np.array(est), outs=outs,
                  ctl=ctl)
    if record_w:
        result["ws"] = ws
    return result


def run_story(done, logs) -> str:
    """Why a `cooplift run` subprocess failed: its summary and every process log's tail (for assertion messages:
    a failure on a CI machine must be readable from the CI log alone)."""
    from pathlib import Path

    parts = [f"exit {done.returncode}", done.stdout[:600], done.stderr[-1500:]]
    for log in sorted(Path(logs).glob("*.log")):
        parts.append(f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace").splitlines()[-12:]))
    return "\n".join(parts)
