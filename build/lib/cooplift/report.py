"""Writing the report: strict JSON, whole or not at all (kernel: every runner uses it)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path


def finite_json(value):
    """Replace non-finite floats by None so the report is strict JSON (and a NaN cannot hide in it)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value


def write_report(report: dict, path: Path) -> None:
    """Write the report whole or not at all (a temporary file renamed into place)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(finite_json(report), indent=2, allow_nan=False) + "\n")
    os.replace(tmp, path)
