"""Shared fixtures: the paper scenario, one local run of a scenario per session, and a writer for variants."""

from __future__ import annotations

import copy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cooplift.benchmarks.common import cut_route
from cooplift.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


def pytest_configure(config):
    """Compile the physics kernel once, in the process that starts the workers, before any test runs: on a fresh
    clone the four workers and the simhosts they start would otherwise each compile it at the same time (38 s
    alone; four at once beside `stress-ng --cpu 2` outlasted a fixture's 120 s and an agent's 150 s wait to join)."""
    if hasattr(config, "workerinput"):
        return  # (an xdist worker: the process that started it has compiled the kernel)
    from cooplift.benchmarks.sim import hanging_world

    for shape in ("point", "box"):  # (numba's cache on disk: later processes load it)
        world, forces = hanging_world(3, 0.001, shape=shape)
        world.step(forces)


@pytest.fixture(scope="session")
def paper():
    return load_scenario(PAPER)


@pytest.fixture(scope="session")
def local_report():
    """local_report("paper-three.toml"): the report of one `--local` run of scenarios/NAME (or of a scenario file
    given by its Path), flown once per session (per xdist worker) and shared by every test that reads it; each caller
    gets its own copy."""
    from cooplift.app.local import run_local

    flown: dict[str, dict] = {}

    def report(name: str | Path) -> dict:
        path = name if isinstance(name, Path) else ROOT / "scenarios" / name
        if str(path) not in flown:
            flown[str(path)] = run_local(load_scenario(path)).to_builtins()
        return copy.deepcopy(flown[str(path)])

    return report


@pytest.fixture(scope="session")
def installed_site(tmp_path_factory) -> Path:
    """A plain (non-editable) `pip install --target` of this checkout, as a user gets it: a folder to put on
    PYTHONPATH. Built from a copy of the sources, so that no stale build/ folder of the checkout leaks into it."""
    base = tmp_path_factory.mktemp("install")
    src = shutil.copytree(ROOT, base / "src", symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "runs", "*.egg-info", "__pycache__", ".*_cache", ".hypothesis"))
    pip = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(base / "site"), str(src)]
    subprocess.run(pip, check=True, capture_output=True)
    return base / "site"


@pytest.fixture(scope="session")
def short_drones(tmp_path_factory) -> Path:
    """drones-only.toml with a single waypoint (lift-off, settle and land in ~40 s of simulated time): for the
    process tests where the whole route adds nothing."""
    return cut_route(ROOT / "scenarios" / "drones-only.toml", [(0.0, 0.0, 1.0)], tmp_path_factory.mktemp("short"))


CRUISE = [(0.0, 0.0, 1.5), (1.06, 0.44, 1.5)]  # the paper's first two waypoints: lift-off and one leg of cruise


@pytest.fixture(scope="session")
def short_paper(tmp_path_factory) -> Path:
    """paper.toml to the end of its first leg of cruise (~56 s of simulated time): the lift, d4's join at 25 s, its
    hook and the four-drone team's first waypoint; no set-down (the run ends there)."""
    return cut_route(PAPER, CRUISE, tmp_path_factory.mktemp("short"), land=False)


@pytest.fixture(scope="session")
def short_four(tmp_path_factory) -> Path:
    """paper.toml with d4 in the team from the start (beside the box), through its first three waypoints, no
    set-down: four drones and a 15 s cruise, for the faults (a drone lost leaves three to hold the box, as in the
    paper's run once d4 has joined; a realtime joiner, late on a loaded machine, made the fault's moment a gamble)."""
    folder = tmp_path_factory.mktemp("short")
    text = PAPER.read_text()
    four = folder / "paper-four.toml"
    four.write_text(text[:text.index("[[events]]")] + '[[drones]]\nid = "d4"\nstart = [0.0, -0.45, 0.0]\n')
    return cut_route(four, [*CRUISE, (1.5, 1.5, 1.5)], folder, land=False)


@pytest.fixture(scope="session")
def short_cruise(tmp_path_factory) -> Path:
    """paper-three.toml through its first three waypoints, no set-down: three drones and a cruise of ~17 s."""
    return cut_route(ROOT / "scenarios" / "paper-three.toml", [*CRUISE, (1.5, 1.5, 1.5)],
                     tmp_path_factory.mktemp("short"), land=False)


@pytest.fixture(scope="session")
def short_three(tmp_path_factory) -> Path:
    """paper-three.toml the same way: three drones, a lift and one leg of cruise, no set-down."""
    return cut_route(ROOT / "scenarios" / "paper-three.toml", CRUISE, tmp_path_factory.mktemp("short"), land=False)


@pytest.fixture
def write_toml(tmp_path):
    """Write TOML text to a file in tmp_path and return its path."""

    def write(text: str, name: str = "s.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
