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
    """local_report("paper-three.toml"): the report of one `--local` run of scenarios/NAME, flown once per session
    (per xdist worker) and shared by every test that reads it; each caller gets its own copy."""
    from app.local import run_local

    flown: dict[str, dict] = {}

    def report(name: str) -> dict:
        if name not in flown:
            flown[name] = run_local(load_scenario(ROOT / "scenarios" / name))
        return copy.deepcopy(flown[name])

    return report


@pytest.fixture
def write_toml(tmp_path):
    """Write TOML text to a file in tmp_path and return its path."""

    def write(text: str, name: str = "s.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
