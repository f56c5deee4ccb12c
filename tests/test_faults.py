"""Faults on the distributed runtime with real processes (benchmarks/faults.py's harness, one seeded trial each):
the realtime clock, so that detection is measured in wall seconds."""

from __future__ import annotations

import pytest

from benchmarks.faults import trial
from tests.conftest import ROOT

pytestmark = pytest.mark.timeout(180)


def test_a_frozen_agent_is_seen_within_the_lease_and_the_team_carries_on():
    """SIGSTOP: nothing closes its link, only Zenoh's lease (1 s, keep-alive every 250 ms) can tell; the target is
    1.25 s. Its rope is released, its drone's failsafe lands it and the rest keep the box up."""
    got = trial("sigstop", seed=3, scenario_path=ROOT / "scenarios" / "paper.toml")
    assert got["completed"], got
    assert got["detected_s"] is not None and 0.5 <= got["detected_s"] <= 1.25, got
    assert got["drones_lost"] == 1 and got["min_box_height_m"] > 0.5, got
