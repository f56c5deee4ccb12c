"""Stored goldens, compared on physical figures with tolerances that hold on any machine.

A golden is the report of a `--local` run saved on one machine (tests/golden). On another CPU the same code flies
slightly different numbers (its BLAS kernels round differently), so a golden is compared with tolerances, by the
unit its name gives:

    positions and lengths (`*_m`, `final_state`)   ABS_M = 1e-4 m (final_state's velocities, quaternions and rates
                                                   too: at the end every body rests on the ground)
    every other number (shares, RMS, N, deg,       REL = 1e-3 relative, with an absolute floor of ABS_FLOOR
    speeds `*_m_s`, rates `*_rad_s`)
    times (`*_s`, an event's `t`)                  TICK_S = 1e-6 s: they fall on the 0.1 s tick grid, so a time
                                                   is either right or a whole tick off
    counts, phases, ids, flags, texts, events      exactly

How the tolerances were derived (2026-12-18, this 2-core EPYC, AVX2): two measurements of the spread a machine
makes, each against the stored goldens.
  - `python -m tests.goldens kernels`: another CPU, emulated: the golden scenarios flown with OpenBLAS forced to
    other kernels (OPENBLAS_CORETYPE=Prescott, Sandybridge: other instructions, another summation order).
  - `python -m tests.goldens spread`: every golden scenario flown with each drone's start moved by +-1e-12 m and
    with gravity scaled by 1 +- 1e-12 (a perturbation in every tick).
Largest deviation in both: positions 1.5e-8 m, relative figures 4.1e-5 (d4's disturbance RMSE in paper.toml, whose
hook transient amplifies most), times, counts and events never. The tolerances sit 6,000x and 24x above that, and
far below a regression that matters (a millimetre of tracking, a percent of load share or force error). Before the
observer gain was built in closed form (agents/observer.py), the kernels alone moved the paper's figures by 2.4 %
and its waypoints by 5.8 mm: no tolerance could have told that from a regression.

Exact equality (EXACT) is kept for two runs made in the same test session on this machine: distributed against a
local run made beside it, and a local run against itself (determinism). Regenerate a golden only when the physics,
the controller or the planner change on purpose, and say so in the commit:
    cooplift run scenarios/NAME.toml --local --report tests/golden/NAME.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import msgspec

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = ROOT / "tests" / "golden"
ABS_M, REL, ABS_FLOOR, TICK_S = 1e-4, 1e-3, 1e-9, 1e-6
EXACT = 1e-12  # relative: only between runs made in the same session
# measured, not flown: timings, pids and where the run happened
UNCOMPARED = ("wall_time_s", "realtime_factor", "solve_ms", "step_ms", "pid", "mode", "processes", "timing")


def golden(name: str) -> dict:
    return json.loads((GOLDEN / f"{name}.json").read_text())


def _tolerance(path: str, exact: bool) -> tuple[float, float]:
    """(absolute, relative) tolerance of the number at this report path."""
    if exact:
        return 0.0, EXACT
    leaf = path.rsplit(".", 1)[-1].split("[", 1)[0]
    if ".final_state" in path:  # (its keys are body ids)
        return ABS_M, 0.0
    if ".shares." in path or leaf.endswith(("_m_s", "_rad_s", "_deg_s")):  # shares (keyed by id), speeds, rates
        return ABS_FLOOR, REL
    if leaf.endswith("_s") or leaf == "t":
        return TICK_S, 0.0
    if leaf.endswith("_m"):
        return ABS_M, 0.0
    return ABS_FLOOR, REL


def differences(got, want, exact: bool = False, path: str = "") -> list[str]:
    """Where `got` differs from `want` beyond the tolerance of each figure (empty: the same flight)."""
    if isinstance(want, dict):
        if not isinstance(got, dict):
            return [f"{path}: {got!r} is not a mapping"]
        keys = [k for k in want if k not in UNCOMPARED]
        missing = [k for k in keys if k not in got]
        out = [f"{path}: missing {missing}"] if missing else []
        for k in keys:
            if k in got:
                out += differences(got[k], want[k], exact, f"{path}.{k}")
        return out
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{path}: {got!r} != {want!r}"]
        return [d for k, (g, w) in enumerate(zip(got, want, strict=True))
                for d in differences(g, w, exact, f"{path}[{k}]")]
    if isinstance(want, float) and isinstance(got, int | float) and not isinstance(got, bool):
        abs_tol, rel = _tolerance(path, exact)
        tol = max(abs_tol, rel * (max(1.0, abs(want)) if exact else abs(want)))
        if not abs(got - want) <= tol:
            return [f"{path}: {got!r} != {want!r} (off by {abs(got - want):.3g}, tolerance {tol:.3g})"]
        return []
    return [] if got == want else [f"{path}: {got!r} != {want!r}"]


def assert_same_flight(got: dict, want: dict, exact: bool = False) -> None:
    """Every flown figure as in `want`: within physical tolerances, or to EXACT for two runs of this session."""
    got, want = json.loads(json.dumps(got)), json.loads(json.dumps(want))  # tuples -> lists, as stored
    diffs = differences(got, want, exact)
    assert not diffs, f"{len(diffs)} figures differ:\n" + "\n".join(diffs[:20])


# --- measuring the spread ------------------------------------------------------------------------------------------
def perturbed(scenario, kind: str, eps: float):
    """The scenario nudged by eps: every drone's start along x [m] ("start"), or gravity by a factor 1 + eps
    ("gravity": a perturbation in every tick, as a machine's rounding is)."""
    if kind == "start":
        drones = [msgspec.structs.replace(d, start=(d.start[0] + eps, *d.start[1:])) for d in scenario.drones]
        return msgspec.structs.replace(scenario, drones=drones)
    sim = msgspec.structs.replace(scenario.sim, gravity=scenario.sim.gravity * (1.0 + eps))
    return msgspec.structs.replace(scenario, sim=sim)


def _classes(got, want, path: str = "", out: dict | None = None) -> dict:
    """The largest deviation per tolerance class (m, relative, s: (size, where)) and the exact fields that differ."""
    out = out if out is not None else {"m": (0.0, ""), "rel": (0.0, ""), "s": (0.0, ""), "exact": (0, "")}
    if isinstance(want, dict):
        for k in want:
            if k not in UNCOMPARED and isinstance(got, dict) and k in got:
                _classes(got[k], want[k], f"{path}.{k}", out)
    elif isinstance(want, list) and isinstance(got, list) and len(got) == len(want):
        for k, (g, w) in enumerate(zip(got, want, strict=True)):
            _classes(g, w, f"{path}[{k}]", out)
    elif isinstance(want, float) and isinstance(got, float):
        abs_tol, rel = _tolerance(path, exact=False)
        d = abs(got - want)
        cls = "rel" if rel else ("s" if abs_tol == TICK_S else "m")
        size = d / abs(want) if cls == "rel" and d > 0 else d
        if size > out[cls][0]:
            out[cls] = (size, path)
    elif got != want:
        out["exact"] = (out["exact"][0] + 1, path)
    return out


GOLDEN_SCENARIOS = {"paper": "paper.toml", "paper-three": "paper-three.toml", "paper-wind": "paper-wind.toml",
                    "drones-only": "drones-only.toml",
                    **{f"classes/{c}": f"classes/{c}.toml" for c in ("crazyflie", "racer250", "f450", "heavy")}}
NUDGES = (("start", 1e-12), ("start", -1e-12), ("gravity", 1e-12), ("gravity", -1e-12))


def spread() -> dict[str, dict]:
    """Fly every golden scenario plain and nudged (NUDGES); the largest deviation of each class, and where."""
    from cooplift.app.local import run_local
    from cooplift.scenario import load_scenario

    rows = {}
    for name, file in GOLDEN_SCENARIOS.items():
        base = load_scenario(ROOT / "scenarios" / file)
        ref = json.loads(json.dumps(run_local(base).to_builtins()))
        worst = {"m": (0.0, ""), "rel": (0.0, ""), "s": (0.0, ""), "exact": (0, "")}
        for kind, eps in NUDGES:
            one = _classes(json.loads(json.dumps(run_local(perturbed(base, kind, eps)).to_builtins())), ref)
            worst = {k: max(worst[k], one[k]) for k in worst}
        rows[name] = worst
        print(f"{name:20s} " + "  ".join(f"{k} {v:.2e} ({where})" for k, (v, where) in worst.items()), flush=True)
    return rows


def against_goldens() -> dict[str, dict]:
    """Fly every golden scenario as this process's BLAS does: its largest deviation from the stored golden."""
    from cooplift.app.local import run_local
    from cooplift.scenario import load_scenario

    rows = {}
    for name, file in GOLDEN_SCENARIOS.items():
        flown = run_local(load_scenario(ROOT / "scenarios" / file))
        rows[name] = _classes(json.loads(json.dumps(flown.to_builtins())),
                              golden(name))
        print(f"{name:20s} " + "  ".join(f"{k} {v:.2e} ({where})" for k, (v, where) in rows[name].items()),
              flush=True)
    return rows


KERNELS = ("Prescott", "Sandybridge")  # OpenBLAS's generic x86-64 and AVX-without-FMA kernels


def kernels() -> None:
    import os
    import subprocess

    for kernel in KERNELS:
        print(f"OPENBLAS_CORETYPE={kernel}", flush=True)
        subprocess.run([sys.executable, "-m", "tests.goldens", "against"], cwd=ROOT, check=True,
                       env={**os.environ, "OPENBLAS_CORETYPE": kernel})


if __name__ == "__main__":
    modes = {"spread": spread, "against": against_goldens, "kernels": kernels}
    if sys.argv[1:2] not in ([m] for m in modes):
        sys.exit("usage: python -m tests.goldens spread|kernels|against")
    modes[sys.argv[1]]()
