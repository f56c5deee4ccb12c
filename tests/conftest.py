"""Shared fixtures: the paper scenario, one local run of a scenario per session, and a writer for variants."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest

from cooplift.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="session")
def paper():
    return load_scenario(PAPER)


@pytest.fixture(scope="session")
def local_report():
    """local_report("paper-three.toml"): the report of one `--local` run of scenarios/NAME (or of a scenario file
    given by its Path), flown once per session (per xdist worker) and shared by every test that reads it; each caller
    gets its own copy."""
    from app.local import run_local

    flown: dict[str, dict] = {}

    def report(name: str | Path) -> dict:
        path = name if isinstance(name, Path) else ROOT / "scenarios" / name
        if str(path) not in flown:
            flown[str(path)] = run_local(load_scenario(path))
        return copy.deepcopy(flown[str(path)])

    return report


SHORT_PLAN = "waypoints = [[0.0, 0.0, 1.0]]"  # one waypoint: lift-off, settle and land in ~40 s of simulated time


@pytest.fixture(scope="session")
def short_drones(tmp_path_factory) -> Path:
    """drones-only.toml with a single waypoint: for the process tests where the whole route adds nothing."""
    text = (ROOT / "scenarios" / "drones-only.toml").read_text()
    start = text.index("waypoints = [")
    path = tmp_path_factory.mktemp("short") / "short-drones.toml"
    path.write_text(text[:start] + SHORT_PLAN + text[text.index("\n", start):])
    return path


@pytest.fixture(scope="session")
def short_paper(tmp_path_factory) -> Path:
    """paper.toml with its first two waypoints: lift-off, d4's join at 25 s and its hook, a waypoint, the setdown."""
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    start = text.index("waypoints = [")
    path = tmp_path_factory.mktemp("short") / "short-paper.toml"
    path.write_text(text[:start] + "waypoints = [[0.0, 0.0, 1.5], [1.06, 0.44, 1.5]]" + text[text.index("\n", start):])
    return path


@pytest.fixture
def write_toml(tmp_path):
    """Write TOML text to a file in tmp_path and return its path."""

    def write(text: str, name: str = "s.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
