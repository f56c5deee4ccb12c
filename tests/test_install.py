"""A plain (non-editable) install finds the demo's scenario: the scenarios ship as package data."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.conftest import ROOT
from tests.helpers import free_port

pytestmark = [pytest.mark.network, pytest.mark.slow]


@pytest.mark.timeout(600)
def test_a_plain_install_runs_the_demo_from_another_folder(tmp_path):
    site = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site), str(ROOT)],
                   check=True, capture_output=True)
    assert (site / "app" / "scenarios" / "paper.toml").is_file()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run([sys.executable, "-c", "import app; print(app.__file__)"], cwd=elsewhere, env=env,
                           capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(site))  # the installed copy, not the checkout
    r = subprocess.run([sys.executable, "-m", "app.cli", "demo", "--listen", f"tcp/127.0.0.1:{free_port()}", "--out",
                        "run"],
                       cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((elsewhere / "run" / "report.json").read_text())["ok"]
