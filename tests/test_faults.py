"""Faults on the distributed runtime with real processes (benchmarks/faults.py's harness, one seeded trial each):
the realtime clock, so that detection is measured in wall seconds."""

from __future__ import annotations

import pytest

from cooplift.benchmarks.faults import slow, trial

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(180)]
WINDOW_S = (2.0, 10.0)  # the fault comes this long into the cruise (short_four's lasts 15 s)
# The realtime trials at 2x (a 50 ms tick), not the bench's 4x: beside a CPU hog and the suite's other workers, the
# on-time agents of a 25 ms tick came late often enough that two of them collided while the team re-formed (the
# frozen agent), or in the gather before any fault came (the killed planner, d1-d4 at t = 13.9 s, 1 run in 5).
TRIAL_SPEED = 2.0


def test_a_frozen_agent_is_seen_within_the_lease_and_the_team_carries_on(short_four):
    """SIGSTOP: nothing closes its link, only Zenoh's lease (1 s, keep-alive every 250 ms) can tell; the target is
    1.25 s. Its rope is released, its drone's failsafe lands it and the rest keep the box up."""
    # at 1x (a 100 ms tick): on 2026-12-21's machine, 1.7x slower than the one the 2x was tuned on, beside a CPU
    # hog, the on-time agents of the 2x trial came late while the three re-formed, and d3-d4 collided (1 hog run
    # in 4); the lease is wall time, so the detection it measures is the same at any speed
    got = trial("agent_freeze", seed=3, scenario_path=short_four, window_s=WINDOW_S, speed=1.0)
    assert got["completed"], (got["failure"], got)
    # the bench's target is 1.25 s; a loaded machine wakes Zenoh's lease timer late, so the test only asks that it
    # was the lease (not before it) and soon after it
    assert got["detected_s"] is not None and 0.5 <= got["detected_s"] <= 5.0, got
    assert got["drones_lost"] == 1 and got["min_box_height_m"] > 0.5, got
    assert got["orphans"] == 0, got


def test_a_killed_simhost_ends_the_run_with_a_clear_failure_and_the_launchers_report(short_four):
    got = trial("sim_kill", seed=1, scenario_path=short_four, window_s=WINDOW_S, speed=TRIAL_SPEED)
    assert got["report"] and not got["completed"], got
    assert got["failure"].startswith("the simhost (pid ") and "killed by SIGKILL at t = " in got["failure"], got
    assert got["orphans"] == 0 and got["detected_s"] < 10.0, got


def test_a_killed_planner_ends_the_run_with_a_clear_failure(short_four):
    got = trial("planner_kill", seed=2, scenario_path=short_four, window_s=WINDOW_S, speed=TRIAL_SPEED)
    assert got["report"] and not got["completed"], got
    assert got["failure"].startswith("the planner vanished at t = "), got
    assert got["detected_s"] is not None and got["detected_s"] <= 5.0, got  # bench target 0.5 s; load-tolerant here
    assert got["orphans"] == 0, got


@pytest.mark.parametrize("seed", [0, 1], ids=["lockstep", "realtime"])
def test_a_slow_agent_misses_its_deadlines_and_the_team_still_carries_the_box(seed, short_cruise):
    """Every step of one agent slower than the tick's deadline: its commands come late (misses, counted); it sends
    them ahead of their tick, and meanwhile its drone flies the plan of the last one; the box stays up."""
    # three drones: with four, on the realtime clock beside a CPU hog, two of the on-time ones collided in the
    # gather. Lockstep: a 100 ms deadline (the scenario's tick) and steps 1.25 times it. A loaded machine's jitter is
    # milliseconds whatever the deadline, and the slow agent keeps in step with the clock only while its step
    # exceeds the deadline by more than that: with the bench's 20 ms and 1.5 times, beside a hog, its step grew to
    # twice the tick and the team never settled (1 run in 5); with 40 ms and 1.25 times (10 ms to spare) the suite's
    # own load once had d2 collide with d1 (CI, 2026-12-24). 100 ms: 3 of 3 beside stress-ng --cpu 3, 0.023 m.
    got = slow(seed, short_cruise, deadline_ms=100.0, over=1.25)
    assert got["completed"], (got["failure"], got)
    assert got["deadline_misses"] > 50 and got["drones_lost"] == 0, got
    assert got["min_box_height_m"] > 0.5 and got["orphans"] == 0, got
