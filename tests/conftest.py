"""Shared fixtures: the paper scenario and a writer for scenario variants."""

from __future__ import annotations

from pathlib import Path

import pytest

from cooplift.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


@pytest.fixture(scope="session")
def paper():
    return load_scenario(PAPER)


@pytest.fixture
def write_toml(tmp_path):
    """Write TOML text to a file in tmp_path and return its path."""

    def write(text: str, name: str = "s.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
