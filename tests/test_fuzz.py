"""Fuzzing, bounded in count and time: every decoder, the scenario loader and the argument parser with random,
mutated and hostile input (hypothesis), then 10,000 such messages on every key the processes of a running mission
read. Nothing may raise, nothing unfit may pass, no process may die, and the mission must fly its very numbers."""

from __future__ import annotations

import functools
import random

import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from cooplift import wire
from cooplift.app.cli import _parser
from cooplift.benchmarks.fuzzing import VALID, fuzz_mission, fuzzed, mutated, unfit
from cooplift.scenario import ScenarioError, parse_scenario
from cooplift.state import BOX_DIM, DRONE_DIM, N_INPUTS
from tests.conftest import ROOT
from tests.test_distributed import launched  # noqa: F401 (the fixture)

# The row widths the math builds its arrays with, stated here apart from wire.py's annotations so that a bound
# dropped there is caught: a field name -> its width; MATRICES hold rows of that width, PER_DRONE one per snapshot id.
WIDTH = {"state": DRONE_DIM, "states": DRONE_DIM, "box": BOX_DIM, "rotor_forces_n": N_INPUTS, "plan_u_n": N_INPUTS,
         "heard_cmd": 2, **dict.fromkeys(("pos_m", "vel_m_s", "force_estimate_n", "next_att_rad", "next_rate_rad_s",
                                          "plan_pos_m", "rope_force_n", "wind_m_s", "wind_force_n", "start",
                                          "waypoints"), 3)}
MATRICES = {"states", "plan_u_n", "plan_pos_m", "rope_force_n", "wind_force_n", "waypoints"}
PER_DRONE = {"states", "hooked", "failsafe", "rope_force_n"}


def misshapen(msg) -> str | None:
    """Why an accepted message's vectors would not make the arrays the math expects (None if they would)."""
    for name in msg.__struct_fields__:
        v = getattr(msg, name)
        if name in WIDTH and v is not None:
            bad = [len(row) for row in (v if name in MATRICES else (v,)) if len(row) != WIDTH[name]]
            if bad:
                return f"{name}: rows of {bad}, not {WIDTH[name]}"
        if name in PER_DRONE or (name == "wind_force_n" and v):
            if len(v) != len(msg.ids):
                return f"{name}: {len(v)} rows for {len(msg.ids)} drones"
    return next(filter(None, map(misshapen, getattr(msg, "refs", ()))), None)


@seed(20261215)
@settings(max_examples=10_000, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(kind=st.sampled_from(sorted(VALID, key=lambda k: k.__name__)), salt=st.integers(0, 2**32))
@pytest.mark.slow
def test_every_decoder_takes_10000_random_mutated_and_hostile_payloads_without_raising(kind, salt):
    """Each payload is refused with a reason or decodes into a message of finite, bounded numbers and right shapes."""
    payload = fuzzed(random.Random(salt), VALID[kind])
    msg, reason = wire.decode(kind, payload)
    assert (msg is None) != (reason is None)
    if msg is not None:
        assert unfit(msg) is None, unfit(msg)
        assert misshapen(msg) is None, misshapen(msg)


PAPER = (ROOT / "scenarios" / "paper.toml").read_text()
BAD_VALUES = ["nan", "inf", "-1e308", "1e308", '"x"', "[]", "-1", "0", "{}", "[1, 2]", "1e-300"]


@seed(20261215)
@settings(max_examples=500, deadline=None, suppress_health_check=list(HealthCheck), database=None)
@given(salt=st.integers(0, 2**32))
def test_the_scenario_loader_refuses_mutated_files_by_name_and_never_raises_anything_else(salt):
    rng = random.Random(salt)
    lines = PAPER.splitlines()
    k = rng.randrange(len(lines))
    op = rng.randrange(4)
    if op == 0:
        del lines[k]
    elif op == 1 and "=" in lines[k]:
        key = lines[k].split("=")[0]
        lines[k] = key + "= " + rng.choice(BAD_VALUES)
    elif op == 2:
        lines.insert(k, lines[k])  # a duplicated key or table
    else:
        lines[k] = mutated(rng, lines[k].encode()).decode(errors="replace")
    try:
        parse_scenario("\n".join(lines), "fuzz.toml")
    except ScenarioError as exc:
        assert str(exc) and "\n" not in str(exc).strip()


TOKENS = ["run", "demo", "check", "sim", "agent", "bridge", "vehicle", "bench", "goal", "view", "--id", "d1", "D!",
          "--mavlink", "udpin:127.0.0.1:5", "bogus", "--sysid", "0", "300", "--clock", "lockstep", "--speed", "-1",
          "nan", "--report", "", "--viewer", "web", "--web-port", "70000", "1,2,3", "1,2", "--local", "--trials",
          "--json", "\x00", "-", "--", "inf"]


@functools.cache
def _built_parser():
    return _parser()  # once: building it took most of the 15 s of 1000 examples (parsing keeps no state)


@seed(20261215)
@settings(max_examples=1000, deadline=None, database=None)
@given(argv=st.lists(st.sampled_from(TOKENS), max_size=8))
@pytest.mark.slow
def test_the_argument_parser_takes_any_argv_or_refuses_it_with_exit_2(argv):
    try:
        _built_parser().parse_args(argv)
    except SystemExit as exc:
        assert exc.code in (0, 2)  # --help: 0, anything else refused: 2


@pytest.mark.timeout(240)
@pytest.mark.network
@pytest.mark.slow
def test_10000_fuzzed_messages_on_every_key_leave_the_mission_flying_its_own_numbers(launched,  # noqa: F811
                                                                                     local_report):
    run = launched(ROOT / "scenarios" / "paper-three.toml")
    run.wait_for(lambda p: p.phase == "cruise")
    fuzz_mission(run.session, run.keys, ("d1", "d2", "d3"), random.Random(11))
    code, report = run.finish()
    assert code == 0, report["failure"]
    assert report["rejected_messages"] > 1000, report["rejected_messages"]
    assert not [e for e in report["events"] if e["kind"] == "leave"], "a process died"
    # Nearly its own numbers: a bit-flipped message can come out well formed, for a tick still to come (a
    # reference, say), and then it is obeyed. On an open network nothing tells it from the real one; --secure's
    # access rules are what keep strangers off these keys.
    want = local_report("paper-three.toml")
    assert report["waypoints_reached"] == want["waypoints_reached"]
    got_err, want_err = report["box"]["waypoint_errors_m"], want["box"]["waypoint_errors_m"]
    # which of them are obeyed depends on when the real ones come: beside a CPU hog 7.0 mm was seen (unloaded < 5)
    assert max(abs(g - w) for g, w in zip(got_err, want_err, strict=True)) < 0.01, (got_err, want_err)
