"""Golden closed-loop tests of the mission in one process (`cooplift run --local`), on the nonlinear simulator."""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
import pytest

from cooplift.app.cli import main
from cooplift.app.local import LocalMission, run_local
from cooplift.scenario import load_scenario
from tests.conftest import ROOT
from tests.goldens import assert_same_flight, golden

SCENARIOS = ROOT / "scenarios"


def _no_nan(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, dict):
        return all(_no_nan(v) for v in value.values())
    if isinstance(value, list):
        return all(_no_nan(v) for v in value)
    return True


@pytest.fixture
def paper_report(local_report):
    return local_report("paper.toml")


def _segment(report, team):
    return next(s for s in report["load_share_segments"] if s["team"] == team)


@pytest.mark.slow
def test_paper_lift_with_hot_join(paper_report):
    r = paper_report
    assert r["ok"] and r["failure"] is None, r["failure"]
    assert r["waypoints_reached"] == r["waypoints_total"] == 5
    assert max(r["box"]["waypoint_errors_m"]) <= 0.15
    final = np.array(r["box"]["final_position_m"])
    assert r["box"]["landed"] and np.linalg.norm(final - [0.0, 3.0, 0.0]) <= 0.2
    assert r["min_separation_m"] >= 0.25
    assert all(d["max_tilt_deg"] <= 16.0 for d in r["drones"].values())
    three = _segment(r, ["d1", "d2", "d3"])["shares"]
    four = _segment(r, ["d1", "d2", "d3", "d4"])["shares"]
    assert all(abs(v - 1 / 3) <= 0.05 for v in three.values())
    assert all(abs(v - 0.25) <= 0.05 for v in four.values())
    for d in r["drones"].values():  # the bar of issue 8 (the paper's poles gave 6-8 %)
        assert d["disturbance_rmse_n"] <= 0.04 * d["mean_rope_tension_n"]
    kinds = [(e["kind"], e.get("id")) for e in r["events"]]
    assert ("join", "d4") in kinds and ("hooked", "d4") in kinds
    assert r["drones"]["d4"]["joined_at_s"] == 25.0 and r["drones"]["d4"]["hooked_at_s"] > 25.0
    assert r["solver_fallbacks"] == 0
    assert _no_nan(r)
    json.dumps(r, allow_nan=False)


@pytest.mark.slow
def test_references_move_at_bounded_speed(paper_report):
    assert paper_report["max_reference_speed_m_s"] <= 0.3 + 1e-9  # plan.speed: no step jumps for the MPC


@pytest.fixture
def three_report(local_report):
    return local_report("paper-three.toml")


@pytest.mark.slow
def test_three_drones_throughout(three_report):
    r = three_report
    assert r["ok"], r["failure"]
    assert r["waypoints_reached"] == 5 and max(r["box"]["waypoint_errors_m"]) <= 0.15
    assert all(abs(d["load_share"] - 1 / 3) <= 0.05 for d in r["drones"].values())
    assert _no_nan(r)


@pytest.mark.slow
def test_drones_only_flies_the_same_path(three_report, local_report):
    r = local_report("drones-only.toml")
    assert r["ok"], r["failure"]
    assert r["waypoints_reached"] == 5 and r["box"]["virtual"]
    assert _no_nan(r)
    # the paper's claim, that the box does not significantly affect tracking, as a bar: at most 1.1x worse with it
    with_box = np.mean([d["tracking_rmse_m"] for d in three_report["drones"].values()])
    without = np.mean([d["tracking_rmse_m"] for d in r["drones"].values()])
    assert with_box <= 1.1 * without, (with_box, without)


@pytest.mark.slow
def test_waypoint_out_of_reach_in_time_fails_and_says_so(tmp_path, capsys):
    text = (SCENARIOS / "paper-three.toml").read_text().replace("duration = 150.0", "duration = 30.0")
    path = tmp_path / "short.toml"
    path.write_text(text)
    assert main(["run", str(path), "--local", "--quiet", "--out", str(tmp_path / "out")]) == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["ok"] is False and "not reached" in report["failure"] and "duration" in report["failure"]
    assert report["waypoints_reached"] < 5


@pytest.mark.slow
def test_the_same_scenario_flies_the_same_numbers_twice(paper_report):
    """Determinism: a second run in this session equals the first to EXACT (timings aside)."""
    again = run_local(load_scenario(SCENARIOS / "paper.toml"))
    assert_same_flight(again.to_builtins(), paper_report, exact=True)


@pytest.mark.slow
def test_run_writes_the_report_where_asked(tmp_path):
    report = tmp_path / "r" / "report.json"
    code = main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet", "--out", str(tmp_path / "o"),
                 "--report", str(report)])
    assert code == 0
    doc = json.loads(report.read_text())
    assert doc["mode"] == "local" and doc["clock"] == "lockstep" and doc["ok"] is True
    for key in ("scenario", "sim_time_s", "wall_time_s", "realtime_factor", "waypoints_reached", "waypoints_total",
                "box", "drones", "min_separation_m", "solve_ms", "solver_fallbacks", "deadline_misses",
                "rejected_messages", "events", "final_state"):
        assert key in doc
    assert set(doc["final_state"]) == {"d1", "d2", "d3"} and all(len(v) == 13 for v in doc["final_state"].values())


@pytest.mark.parametrize("argv,needle", [
    (["bridge", "--id", "d1"], "--mavlink"),
    (["bridge", "--id", "d1", "--mavlink", "bogus"], "not a MAVLink URL"),
    (["bridge", "--id", "d1", "--mavlink", "udpout:127.0.0.1:0"], "port"),
    (["bridge", "--id", "d1", "--mavlink", "/dev/nonexistent-tty,57600"], "no such serial device"),
    (["bridge", "--id", "d1", "--mavlink", "udpout:127.0.0.1:5", "--sysid", "300"], "system id"),
    (["bridge", "--id", "d1", "--mavlink", "udpout:127.0.0.1:5", "--signing-key", "/nonexistent"], "--signing-key"),
    (["vehicle", "--id", "D!", "--mavlink", "udpin:127.0.0.1:5"], "--id"),
    (["vehicle", "--id", "d9", "--mavlink", "udpin:127.0.0.1:5", "--standalone", "SC"], "d9"),
    (["run", "SC", "--via-mavlink", "--local"], "--local"),
])
def test_bad_bridge_and_vehicle_arguments_are_refused_before_anything_starts(argv, needle, tmp_path, capsys,
                                                                             monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = [str(SCENARIOS / "paper.toml") if a == "SC" else a for a in argv]
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]
    assert not (tmp_path / "runs").exists()


def test_bad_scenario_starts_nothing(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text((SCENARIOS / "paper.toml").read_text().replace("mass = 0.01 ", "mass = -0.01 "))
    assert main(["run", str(bad), "--local"]) == 2
    assert "payload.mass" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_report_is_a_plain_json_struct(paper_report):
    """The report round-trips through a strict JSON codec unchanged."""
    assert msgspec.json.decode(msgspec.json.encode(paper_report)) == json.loads(json.dumps(paper_report))


@pytest.mark.slow
def test_the_documented_example_scenario_flies(tmp_path):
    import re

    block = re.search(r"```toml\n(.*?)```", (ROOT / "docs" / "scenarios.md").read_text(), re.S).group(1)
    path = tmp_path / "readme.toml"
    path.write_text(block)
    report = run_local(load_scenario(path)).to_builtins()
    assert report["ok"], report["failure"]
    assert report["waypoints_reached"] == 2 and ("hooked", "c") in [(e["kind"], e.get("id")) for e in report["events"]]


@pytest.mark.slow
def test_a_controller_of_your_own_flies_the_mission():
    """Any DroneController plugs in through controller_factory; here a wrapper that counts its steps."""
    from cooplift.agents.controller import Controller

    steps = {}

    class Counting:
        def __init__(self, vehicle, gravity, dt, cfg):
            self.inner, self.n = Controller(vehicle, gravity, dt, cfg), 0
            steps[id(self)] = self

        def step(self, state, ref_pos_m, t_s, ref_yaw_rad=0.0, ref_vel_m_s=None):
            self.n += 1
            return self.inner.step(state, ref_pos_m, t_s, ref_yaw_rad, ref_vel_m_s)

    report = run_local(load_scenario(SCENARIOS / "drones-only.toml"), controller_factory=Counting)
    report = report.to_builtins()
    assert report["ok"] and len(steps) == 3
    assert all(c.n == round(report["sim_time_s"] / 0.1) for c in steps.values())


@pytest.mark.slow
def test_ctrl_c_stops_the_run_and_still_reports():
    def interrupt(mission, t):
        if t >= 5.0:
            raise KeyboardInterrupt

    report = run_local(load_scenario(SCENARIOS / "paper-three.toml"), on_tick=interrupt).to_builtins()
    assert report["ok"] is False and report["failure"] == "interrupted at t = 5.0 s"
    assert (report["status"], report["signal"]) == ("interrupted", "SIGINT")
    assert report["sim_time_s"] == pytest.approx(5.0) and _no_nan(report)


@pytest.mark.parametrize("flag,target", [("--out", "afile"), ("--report", "adir"), ("--out", ""), ("--report", "")])
def test_unwritable_outputs_are_refused_before_the_flight(flag, target, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    path = str(tmp_path / target) if target else ""
    assert main(["run", str(SCENARIOS / "paper.toml"), "--local", "--quiet", flag, path]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and flag in err[0]
    assert not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_run_flies_the_mission_once(tmp_path, monkeypatch):
    from cooplift.app import local as mission

    calls = []
    real = mission.LocalMission.run
    monkeypatch.setattr(mission.LocalMission, "run", lambda self, cb=None: calls.append(1) or real(self, cb))
    assert main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet", "--out", str(tmp_path)]) == 0
    assert calls == [1]


@pytest.mark.slow
def test_trace_holds_the_time_series_the_report_summarises(tmp_path):
    assert main(["run", str(SCENARIOS / "paper.toml"), "--local", "--quiet", "--trace", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    trace = np.load(tmp_path / "trace.npz")
    assert trace["d1/state"].shape == (round(report["sim_time_s"] / 0.1), 13)
    assert trace["d4/t_s"][0] == pytest.approx(25.1)  # the joiner's series starts when it joined
    for body in ("box", "d1", "d4"):
        np.testing.assert_array_equal(trace[f"{body}/state"][-1], report["final_state"][body])
    tension = np.linalg.norm(trace["d1/rope_force_n"], axis=1)
    assert tension.max() > 0.02 and np.all(np.isfinite(trace["d1/force_estimate_n"]))


@pytest.mark.slow
def test_a_lone_report_path_makes_no_run_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet", "--report", "r/report.json"]) == 0
    assert (tmp_path / "r" / "report.json").is_file() and not (tmp_path / "runs").exists()


@pytest.mark.slow
def test_out_must_not_be_a_symlink(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "real").mkdir()
    (tmp_path / "link").symlink_to("real")
    assert main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet", "--out", "link"]) == 2
    assert "symbolic link" in capsys.readouterr().err and not any((tmp_path / "real").iterdir())


# --- the refactor's guard and the checks that used to be missing -------------------------------------------------
@pytest.mark.slow
def test_local_reports_equal_the_golden_ones(paper_report, three_report, local_report):
    """tests/golden holds --local reports saved on purpose (tests/goldens.py: how, and the tolerances)."""
    for name, report in (("paper", paper_report), ("paper-three", three_report),
                         ("drones-only", local_report("drones-only.toml"))):
        assert_same_flight(report, golden(name))


@pytest.mark.slow
def test_a_drone_whose_agent_is_lost_lands_clear_and_the_rest_carry_on():
    """What the simhost does on a vanished liveliness token, in one process: at t = 40 s d2's rope is released,
    its failsafe holds, moves out and lands; d1 and d3 re-form, take up the load and finish the mission."""
    mission = LocalMission(load_scenario(SCENARIOS / "paper-three.toml"))
    box_at_leave = []

    def lose_d2(m, t):
        if abs(t - 40.0) < 1e-6:
            box_at_leave.append(m.host.world.box[:3].copy())
            m.host.leave("d2", "agent lost")
            del m.agents["d2"]

    r = mission.run(lose_d2).to_builtins()
    assert r["ok"], r["failure"]
    assert r["drones"]["d2"]["left_at_s"] == 40.0 and ("leave", "d2") in [(e["kind"], e.get("id")) for e in r["events"]]
    final = np.array(r["final_state"]["d2"])
    assert final[2] < 0.02 and np.linalg.norm(final[:2] - box_at_leave[0][:2]) >= 1.0  # down, clear of the box
    assert any(s["team"] == ["d1", "d3"] and all(abs(v - 0.5) <= 0.02 for v in s["shares"].values())
               for s in r["load_share_segments"])
    assert r["min_separation_m"] >= 0.5


@pytest.mark.slow
def test_sigterm_in_a_local_run_is_reported_with_its_name():
    from cooplift.app.cli import Interrupted

    def terminate(mission, t):
        if t >= 5.0:
            raise Interrupted(15)

    report = run_local(load_scenario(SCENARIOS / "drones-only.toml"), on_tick=terminate)
    assert report.failure == "interrupted by SIGTERM at t = 5.0 s"
    assert (report.status, report.signal, report.exit_code) == ("interrupted", "SIGTERM", 143)


@pytest.mark.slow
def test_an_internal_error_keeps_the_report_of_what_flew_and_exits_3():
    """A controller that breaks at t = 3 s: the run ends with that reason, a full report and its own exit code."""
    from cooplift.agents.controller import Controller

    class Breaks(Controller):
        def step(self, state, ref_pos_m, t_s, ref_yaw_rad=0.0, ref_vel_m_s=None):
            if t_s >= 3.0:
                raise ZeroDivisionError("a bug")
            return super().step(state, ref_pos_m, t_s, ref_yaw_rad, ref_vel_m_s)

    flown = run_local(load_scenario(SCENARIOS / "drones-only.toml"), controller_factory=Breaks)
    report = flown.to_builtins()
    assert report["failure"] == "internal error (ZeroDivisionError: a bug) at t = 3.0 s"
    assert report["sim_time_s"] == pytest.approx(3.0) and report["status"] == "internal"
    assert flown.exit_code == 3 and _no_nan(report)


@pytest.mark.slow
def test_a_report_that_cannot_be_written_where_asked_is_kept_and_found(tmp_path, monkeypatch, capsys):
    """The path passed every check before the flight, and then the disk was full: the report goes elsewhere."""
    import errno

    from cooplift import report as report_module

    real = report_module.write_report
    asked = tmp_path / "r" / "report.json"

    def disk_full_there(report, path):
        if path == asked:
            raise OSError(errno.ENOSPC, "No space left on device")
        real(report, path)

    import tempfile

    monkeypatch.setattr(report_module, "write_report", disk_full_there)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # the one fallback place: the temporary folder
    assert main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet", "--report", str(asked)]) == 0
    kept = list(tmp_path.glob("cooplift-report-*.json"))
    assert len(kept) == 1 and json.loads(kept[0].read_text())["ok"] and not asked.exists()
    err = capsys.readouterr().err
    assert f"cannot write {asked}: No space left on device" in err and str(kept[0]) in err


def test_a_run_stopped_before_it_flies_leaves_no_empty_folder(tmp_path, monkeypatch):
    from cooplift.app import display

    def stopped(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(display, "fly_local", stopped)
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(SCENARIOS / "drones-only.toml"), "--local", "--quiet"]) == 130
    assert not any(p.is_dir() for p in (tmp_path / "runs").glob("*"))


@pytest.mark.slow
def test_a_run_needs_no_home_folder(tmp_path, short_drones):
    """Nothing of ours is cached under HOME (the observer gain is built in closed form): with HOME missing, a run
    still flies, plots and writes its outputs where asked."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("XDG_CACHE_HOME", "MPLCONFIGDIR")}
    env["HOME"] = str(tmp_path / "no-such-home")
    done = subprocess.run([sys.executable, "-m", "cooplift", "run", str(short_drones), "--local", "--quiet", "--trace",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, env=env, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    assert json.loads((tmp_path / "out" / "report.json").read_text())["status"] == "completed"
    assert (tmp_path / "out" / "summary.png").is_file()
    assert not list((tmp_path / "no-such-home").rglob("*cooplift*")), "something of ours was cached under HOME"


@pytest.mark.parametrize("duration_s", [25.0, 150.0])  # the mission takes 31 s
def test_a_far_joiner_does_not_hold_the_team_and_a_timeout_names_it(short_three, duration_s):
    """A scheduled join 30 m away (it passes `cooplift check`): the team carries on as without it, to the very
    numbers of the run made beside it, while the joiner flies in alone (it held the box at 0/5 waypoints until the
    timeout, which did not name it). A run that times out while it is on its way says so, naming it."""
    from cooplift.scenario import parse_scenario

    text = short_three.read_text().replace("duration = 150.0", f"duration = {duration_s}")
    alone = run_local(parse_scenario(text, str(short_three))).to_builtins()
    far = run_local(parse_scenario(text + '\n[[events]]\nat = 10.0\njoin = { id = "d9", start = [30.0, 0.0, 0.0] '
                                   '}\n', str(short_three))).to_builtins()
    assert (far["ok"], far["waypoints_reached"]) == (alone["ok"], alone["waypoints_reached"]), far["failure"]
    assert far["box"]["waypoint_errors_m"] == alone["box"]["waypoint_errors_m"]
    for i in ("d1", "d2", "d3"):
        assert far["drones"][i]["tracking_rmse_m"] == alone["drones"][i]["tracking_rmse_m"]
    assert far["drones"]["d9"]["joined_at_s"] == 10.0 and far["drones"]["d9"]["hooked_at_s"] is None
    if not alone["ok"]:
        assert far["failure"].startswith(alone["failure"] + "; d9 joined at t = 10.0 s and is not hooked yet, ")


@pytest.mark.slow
def test_the_team_carries_the_box_on_rotors_that_lag_their_commands(local_report):
    """[vehicle] motor_time_constant_s = 40 ms (a hobby motor): the mission completes within tolerance with the MPC
    modelling the lag (the default: motor_states), with the one-tick lead instead, and with neither; the lag is really
    flown (blind to it, the drones tilt further than on ideal rotors and misjudge the rope), the lead tracks better
    than nothing, and the modelled lag tilts no more than on ideal rotors and judges the rope better than blind."""
    import msgspec

    s = load_scenario(SCENARIOS / "paper-three.toml")
    lagged = msgspec.structs.replace(s.vehicle, motor_time_constant_s=0.04)

    def flown(**controller) -> dict:
        c = msgspec.structs.replace(s.controller, **controller)
        return run_local(msgspec.structs.replace(s, vehicle=lagged, controller=c)).to_builtins()

    runs = {"states": flown(), "lead": flown(motor_states=False),
            "raw": flown(motor_states=False, motor_compensation=False), "ideal": local_report("paper-three.toml")}
    for r in runs.values():
        assert r["ok"], r["failure"]
        assert max(r["box"]["waypoint_errors_m"]) < s.plan.tolerance
    tilt, track, force = ({k: max(d[f] for d in r["drones"].values()) for k, r in runs.items()}
                          for f in ("max_tilt_deg", "tracking_rmse_m", "disturbance_rmse_n"))
    assert tilt["raw"] > tilt["ideal"] + 0.2 and tilt["states"] < tilt["ideal"] + 0.1, tilt
    assert track["lead"] < track["raw"], track
    assert force["states"] < 0.8 * force["raw"], force
