"""Shared benchmark plumbing: machine description, JSON output (CONTRACT.md, "Benchmark output"), a table."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

from rich.console import Console
from rich.table import Table


def machine() -> dict:
    """What the numbers were measured on."""
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.machine()}


def emit(name: str, rows: list[dict], json_path: str | None, notes: dict | None = None) -> dict:
    """Print the rows as a table and, if asked, write the benchmark JSON object."""
    doc = {"benchmark": name, "machine": machine(), "results": rows}
    if notes:
        doc["notes"] = notes
    table = Table(title=f"cooplift bench {name}")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    for k in keys:
        table.add_column(k, justify="right", no_wrap=True)
    for r in rows:
        table.add_row(*(_fmt(r.get(k, "")) for k in keys))
    Console(file=sys.stdout, width=max(120, 14 * len(keys))).print(table)
    if json_path:
        path = Path(json_path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {path}")
    return doc


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def cut_route(source: Path, waypoints, folder: Path, land: bool = True) -> Path:
    """A copy of the scenario file `source` in folder with its route replaced by `waypoints` [m] and, land=False,
    no set-down (the run ends at its last waypoint): a quick run of a shipped scenario (`--quick` benches, tests).
    Its text is edited, not re-encoded, so that every other line stays as shipped."""
    text = source.read_text()
    start = text.index("waypoints = [")
    route = ", ".join(f"[{', '.join(repr(float(c)) for c in w)}]" for w in waypoints)
    text = text[:start] + f"waypoints = [{route}]" + text[text.index("\n", start):]
    if not land:
        if text.count("land = true") != 1:
            raise ValueError(f"{source}: no single 'land = true' to turn off")
        text = text.replace("land = true", "land = false")
    path = folder / f"short-{source.stem}.toml"
    path.write_text(text)
    return path
