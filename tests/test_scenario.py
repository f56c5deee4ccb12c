"""Scenario loading and every validation rule: a bad file in, exit 2 and the field named out."""

from __future__ import annotations

import subprocess
import sys

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift.app.cli import main
from cooplift.scenario import ScenarioError, load_scenario, parse_scenario
from tests.conftest import PAPER

BASE = """
name = "t"
[sim]
control_dt = 0.1
physics_dt = 0.001
duration = 30.0
[vehicle]
mass = 0.032
[payload]
mass = 0.01
[[drones]]
id = "d1"
start = [0.0, 0.6, 0.0]
[[drones]]
id = "d2"
start = [-0.35, 0.0, 0.0]
[plan]
waypoints = [[0.0, 0.0, 1.5]]
"""


def test_paper_scenario_has_the_original_parameters(paper):
    assert paper.name == "paper-lift"
    assert [d.id for d in paper.drones] == ["d1", "d2", "d3"]
    assert paper.vehicle.mass == 0.032 and paper.vehicle.inertia == (16e-6, 16e-6, 29e-6)
    assert paper.vehicle.arm == 0.033 and paper.vehicle.kappa == 0.01 and paper.vehicle.max_rotor_force == 0.15
    p = paper.payload
    assert (p.mass, p.start, p.rope_length, p.rope_stiffness, p.rope_damping) == (0.01, (0, 0.13, 0), 1, 0.11, 0.0222)
    assert paper.plan.waypoints == ((0, 0, 1.5), (1.06, 0.44, 1.5), (1.5, 1.5, 1.5), (1.94, 0.44, 1.5), (0, 3, 1.5))
    assert paper.plan.land and paper.events[0].join.id == "d4"
    assert paper.sim.substeps == 100


def test_per_drone_override_keeps_other_defaults():
    s = parse_scenario(BASE.replace('id = "d2"', 'id = "d2"\nmass = 0.04'))
    v = s.vehicles()
    assert v["d2"].mass == 0.04 and v["d1"].mass == 0.032 and v["d2"].arm == v["d1"].arm


def test_scenario_is_frozen():
    s = parse_scenario(BASE)
    with pytest.raises(AttributeError):
        s.vehicle.mass = 1.0  # type: ignore[misc]


def test_payload_is_optional():
    s = parse_scenario(BASE.replace("[payload]\nmass = 0.01\n", ""))
    assert s.payload is None


BAD = [
    # (description, edit of BASE, field named in the error)
    ("unknown top-level key", lambda t: "colour = 'red'\n" + t, "colour"),
    ("unknown key in a table", lambda t: t.replace("mass = 0.032", "mass = 0.032\nwings = 2"), "vehicle.wings"),
    ("unknown key in a drone", lambda t: t.replace('id = "d1"', 'id = "d1"\nhat = 1'), "drones[0].hat"),
    ("wrong type", lambda t: t.replace("mass = 0.032", 'mass = "heavy"'), "vehicle.mass"),
    ("bool for a number", lambda t: t.replace("duration = 30.0", "duration = true"), "sim.duration"),
    ("infinite number", lambda t: t.replace("mass = 0.032", "mass = inf"), "vehicle.mass"),
    ("nan", lambda t: t.replace("mass = 0.01", "mass = nan"), "payload.mass"),
    ("nan in a waypoint", lambda t: t.replace("[[0.0, 0.0, 1.5]]", "[[nan, 0.0, 1.5]]"), "plan.waypoints"),
    ("inf in a start", lambda t: t.replace("start = [0.0, 0.6, 0.0]", "start = [inf, 0.6, 0.0]"),
     "drones[0].start"),
    ("zero mass", lambda t: t.replace("mass = 0.032", "mass = 0.0"), "vehicle.mass"),
    ("negative rope length", lambda t: t.replace("mass = 0.01", "mass = 0.01\nrope_length = -1.0"),
     "payload.rope_length"),
    ("zero time step", lambda t: t.replace("physics_dt = 0.001", "physics_dt = 0.0"), "sim.physics_dt"),
    ("control_dt not a multiple", lambda t: t.replace("physics_dt = 0.001", "physics_dt = 0.003"), "sim.control_dt"),
    ("malformed id", lambda t: t.replace('id = "d1"', 'id = "D 1!"'), "drones[0].id"),
    ("reserved id", lambda t: t.replace('id = "d1"', 'id = "box"'), "drones[0].id"),
    ("duplicate id", lambda t: t.replace('id = "d2"', 'id = "d1"'), "drones[1].id"),
    ("drone out of rope's reach", lambda t: t.replace("start = [0.0, 0.6, 0.0]", "start = [3.0, 0.6, 0.0]"),
     "drones[0].start"),
    ("short vector", lambda t: t.replace("start = [0.0, 0.6, 0.0]", "start = [0.0, 0.6]"), "drones[0].start"),
    ("underground start", lambda t: t.replace("start = [0.0, 0.6, 0.0]", "start = [0.0, 0.6, -1.0]"),
     "drones[0].start"),
    ("drones cannot lift themselves", lambda t: t.replace("mass = 0.032", "mass = 0.032\nmax_rotor_force = 0.06"),
     "vehicle.max_rotor_force"),
    ("team cannot lift the box", lambda t: t.replace("mass = 0.01", "mass = 0.04"), "drones: the team's total"),
    ("no plan", lambda t: t.replace("[plan]\nwaypoints = [[0.0, 0.0, 1.5]]", ""), "plan"),
    ("empty waypoints", lambda t: t.replace("waypoints = [[0.0, 0.0, 1.5]]", "waypoints = []"), "plan.waypoints"),
    ("join id taken", lambda t: t + '[[events]]\nat = 5.0\njoin = { id = "d2", start = [1.0, 1.0, 0.0] }\n',
     "events[0].join.id"),
    ("event after the end", lambda t: t + '[[events]]\nat = 50.0\njoin = { id = "d9", start = [1.0, 1.0, 0.0] }\n',
     "events[0].at"),
    ("bad controller backend", lambda t: t + '[controller]\nbackend = "magic"\n', "controller.backend"),
    ("invalid TOML", lambda t: t + "\n[sim\n", "invalid TOML"),
    # physical validation: each of these was once accepted and then stalled, crashed or blamed the wrong thing
    ("control_dt the MPC cannot serve", lambda t: t.replace("control_dt = 0.1", "control_dt = 0.5\nphysics_dt = 0.01")
     .replace("physics_dt = 0.001\n", ""), "sim.control_dt"),
    ("huge horizon", lambda t: t + "[controller]\nhorizon = 200\n", "controller.horizon"),
    ("tiny inertia", lambda t: t.replace("mass = 0.032", "mass = 0.032\ninertia = [1e-12, 1e-12, 1e-12]"),
     "vehicle.inertia"),
    ("huge kappa", lambda t: t.replace("mass = 0.032", "mass = 0.032\nkappa = 1e6"), "vehicle.kappa"),
    ("endless duration", lambda t: t.replace("duration = 30.0", "duration = 1e308"), "sim.duration"),
    ("endless rope", lambda t: t.replace("mass = 0.01", "mass = 0.01\nrope_length = 1e308"), "payload.rope_length"),
    ("no gravity", lambda t: t.replace("physics_dt = 0.001", "physics_dt = 0.001\ngravity = 1e-308"), "sim.gravity"),
    ("vanishing steps", lambda t: t.replace("control_dt = 0.1", "control_dt = 1e-300")
     .replace("physics_dt = 0.001", "physics_dt = 1e-300"), "sim.physics_dt"),
    ("rope too stiff for RK4", lambda t: t.replace("mass = 0.01", "mass = 0.01\nrope_stiffness = 1e5"),
     "sim.physics_dt: 0.001 s is too coarse for these ropes: rope_stiffness"),
    ("rope too damped for RK4", lambda t: t.replace("mass = 0.01", "mass = 0.01\nrope_damping = 100.0"),
     "sim.physics_dt: 0.001 s is too coarse for these ropes: rope_damping"),
    ("two drones on one spot", lambda t: t.replace("start = [-0.35, 0.0, 0.0]", "start = [0.0, 0.6, 0.0]"),
     "drones[1].start"),
    ("a join on a drone", lambda t: t + '[[events]]\nat = 5.0\njoin = { id = "d9", start = [0.0, 0.6, 0.0] }\n',
     "events[0].join.start"),
    ("a drone that cannot lift itself", lambda t: t.replace('id = "d2"', 'id = "d2"\nmax_rotor_force = 0.08')
     .replace("[vehicle]\nmass = 0.032", "[vehicle]\nmass = 0.032\nmax_rotor_force = 0.5"),
     "drones[1].max_rotor_force"),
    ("an unphysical override", lambda t: t.replace('id = "d2"', 'id = "d2"\nmass = 100.0'), "drones[1].inertia"),
    ("tilt past the lost-control limit", lambda t: t + "[controller]\nmax_tilt_deg = 1000.0\n",
     "controller.max_tilt_deg"),
    ("shorter than a tick", lambda t: t.replace("duration = 30.0", "duration = 0.05"), "sim.duration"),
    ("nested too deeply", lambda t: "x = " + "[" * 100000, "nested too deeply"),
    ("a sensor preset that does not exist", lambda t: t + '[sensors]\npreset = "lidar"\n',
     "sensors.preset: unknown sensor preset 'lidar'"),
    ("an estimator that does not exist", lambda t: t + '[controller]\nestimator = "ukf"\n',
     "controller.estimator: unknown estimator 'ukf'"),
    ("a drone's sensor preset that does not exist", lambda t: t.replace('id = "d2"', 'id = "d2"\nsensors = '
     '{ preset = "sonar" }'), "drones[1].sensors.preset: unknown sensor preset 'sonar'"),
    ("negative noise", lambda t: t + '[sensors]\npreset = "mocap"\natt_std_deg = -1.0\n', "sensors.att_std_deg"),
    ("a model error past half", lambda t: t + '[uncertainty]\nmass = 0.9\n', "uncertainty.mass"),
]


@pytest.mark.parametrize("what,edit,field", BAD, ids=[b[0] for b in BAD])
def test_bad_scenario_exits_2_naming_the_field(what, edit, field, write_toml, capsys):
    path = write_toml(edit(BASE))
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: ")
    assert f": {field}" in message, message
    assert main(["check", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.strip().splitlines()) == 1 and field in captured.err


def test_missing_file_is_one_line(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read file" in capsys.readouterr().err


def test_check_prints_summary(capsys):
    assert main(["check", str(PAPER)]) == 0
    out = capsys.readouterr().out
    assert "3 drones" in out and "thrust margin: 1.73x" in out and "d4 joins" in out


def test_console_script_bad_file_no_traceback(write_toml):
    path = write_toml(BASE.replace("mass = 0.032", "mass = -1.0"))
    proc = subprocess.run([sys.executable, "-m", "cooplift", "check", str(path)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "vehicle.mass" in proc.stderr


def test_bad_arguments_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run"])
    assert exc.value.code == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_team_the_ropes_cannot_space_out_is_refused_up_front(write_toml, capsys, tmp_path, monkeypatch):
    text = BASE.replace("mass = 0.01", "mass = 0.01\nrope_length = 0.2\nrope_stiffness = 100.0")
    text = text.replace("[0.0, 0.6, 0.0]", "[0.17, 0.0, 0.0]").replace("[-0.35, 0.0, 0.0]", "[-0.17, 0.0, 0.0]")
    path = write_toml(text)
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "payload.rope_length" in err and "no formation" in err and len(err.strip().splitlines()) == 1
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(path), "--local", "--quiet"]) == 2
    assert not (tmp_path / "runs").exists()


_KEYS = {
    "sim": ["control_dt", "physics_dt", "duration", "seed", "gravity"],
    "vehicle": ["mass", "inertia", "arm", "kappa", "max_rotor_force"],
    "payload": ["mass", "start", "rope_length", "rope_stiffness", "rope_damping"],
    "controller": ["horizon", "backend", "discretization", "max_tilt_deg", "q_pos", "r_force", "observer_poles"],
    "plan": ["waypoints", "tolerance", "land", "speed", "settle_s"],
}
_VALUES = st.one_of(
    st.integers(-3, 300), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=5), st.lists(st.floats(-3, 3), max_size=4),
    st.lists(st.lists(st.floats(-3, 3), min_size=3, max_size=3), max_size=3),
)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {"nan": "nan", "inf": "inf", "-inf": "-inf"}.get(repr(v), repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\\\", "").replace('"', "").replace("\\n", "") + '"'
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(sorted(_KEYS)), st.data(), _VALUES)
def test_any_single_bad_value_gives_one_clean_error_or_a_valid_scenario(table, data, value):
    """Fuzzing one field at a time: the loader either accepts the file or raises ScenarioError with one line
    naming the file; it never lets another exception through."""
    key = data.draw(st.sampled_from(_KEYS[table]))
    text = BASE + ("\n[controller]\n" if table == "controller" else "")
    header = f"[{table}]\n"
    line = f"{key} = {_toml_value(value)}\n"
    lines = [ln for ln in text.split("\n") if not (ln.startswith(f"{key} =") and _in_table(text, ln, table))]
    text = "\n".join(lines).replace(header, header + line, 1)
    try:
        parse_scenario(text, "fuzz.toml")
    except ScenarioError as exc:
        message = str(exc)
        assert "\n" not in message and message.startswith("fuzz.toml: ")


def _in_table(text: str, line: str, table: str) -> bool:
    """Whether this key line sits in [table] (the base has one line per key per table)."""
    current = None
    for ln in text.split("\n"):
        if ln.startswith("["):
            current = ln.strip("[]")
        if ln == line:
            return current == table
    return False


def test_ropes_that_stretch_too_far_blame_the_stiffness(write_toml, capsys):
    path = write_toml(PAPER.read_text().replace("rope_stiffness = 0.11 ", "rope_stiffness = 0.02 "))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "payload.rope_stiffness" in err and "stretch" in err and len(err.strip().splitlines()) == 1


def test_a_big_team_without_a_box_is_not_refused_for_its_ropes(write_toml):
    """Without a box there is no rope to be too short: the virtual formation widens for the team."""
    import math

    from cooplift.geometry import check_formations

    drones = "".join(f'[[drones]]\nid = "d{k}"\nstart = [{1.2 * math.cos(k * math.pi / 6):.4f}, '
                     f'{1.2 * math.sin(k * math.pi / 6):.4f}, 0.0]\n' for k in range(12))
    s = load_scenario(write_toml(f'name = "twelve"\n{drones}[plan]\nwaypoints = [[0.0, 0.0, 1.0]]\n'))
    check_formations(s, "twelve.toml")  # no ScenarioError
