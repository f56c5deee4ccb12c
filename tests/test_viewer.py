"""The rerun recording: a run's .rrd verifies with rerun's own tool and holds every entity, one frame per tick."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from app.cli import main
from tests.conftest import ROOT

RERUN = Path(sys.executable).parent / "rerun"
CHUNK = re.compile(r"^Chunk\(\S+\) with (\d+) rows .* - (/\S+) - data columns")


def rows_per_entity(rrd: Path) -> Counter:
    """Rows logged per entity path, read back by `rerun rrd print`."""
    out = subprocess.run([str(RERUN), "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    rows: Counter = Counter()
    for line in out.splitlines():
        m = CHUNK.match(line)
        if m:
            rows[m.group(2)] += int(m.group(1))
    return rows


def verify(rrd: Path) -> None:
    r = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]


@pytest.fixture(scope="module")
def paper_rrd(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rrd")
    rrd = folder / "paper.rrd"
    assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--local", "--quiet", "--rrd", str(rrd),
                 "--report", str(folder / "report.json")]) == 0
    return rrd, folder


def test_a_local_run_records_every_entity_once_a_tick(paper_rrd):
    import json

    rrd, folder = paper_rrd
    verify(rrd)
    rows = rows_per_entity(rrd)
    report = json.loads((folder / "report.json").read_text())
    ticks = round(report["sim_time_s"] / 0.1) + 1  # every tick's start, and where it ended
    for i in ("d1", "d2", "d3", "d4"):
        for entity in (f"/world/drones/{i}", f"/plots/{i}/force/x/estimate", f"/plots/{i}/force/x/rope",
                       f"/plots/{i}/rotors/1", f"/plots/{i}/solve_ms", f"/plots/{i}/tension_n",
                       f"/world/trails/{i}", f"/world/drones/{i}/rotors"):
            assert rows[entity] > 0, entity
    assert rows["/world/drones/d1"] == ticks
    assert rows["/world/drones/d4"] == ticks - round(25.0 / 0.1)  # the joiner from its join on
    for entity in ("/world/box", "/plots/box/height_m", "/world/ropes", "/world/refs", "/world/plans"):
        assert rows[entity] >= ticks - 1, entity
    assert rows["/world/waypoints"] == 1 and rows["/events"] >= 10  # phases, waypoints, join, hook, ...


def test_a_bad_rrd_path_is_refused_before_the_flight(tmp_path, capsys):
    (tmp_path / "adir").mkdir()
    assert main(["run", str(ROOT / "scenarios" / "paper.toml"), "--local", "--quiet", "--rrd",
                 str(tmp_path / "adir"), "--out", str(tmp_path / "o")]) == 2
    assert "--rrd" in capsys.readouterr().err and not (tmp_path / "o").exists()
