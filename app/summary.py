"""summary.png: one figure of a run from its trace (top view, heights, rope tensions, force-estimate error)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cooplift.report import Report


def drone_ids(series: dict) -> list[str]:
    return sorted({k.split("/")[0] for k in series if k.endswith("/state") and not k.startswith("box/")})


def plot_summary(series: dict, report: Report, path: Path, waypoints=None) -> None:
    """Write the run's summary figure. series: the trace arrays by key (Trace.arrays() or a loaded trace.npz);
    waypoints (K, 3) [m] are marked on the top view."""
    import matplotlib

    matplotlib.use("Agg")  # files only: no screen needed
    import matplotlib.pyplot as plt

    ids = drone_ids(series)
    fig, ax = plt.subplots(2, 2, figsize=(12, 8.5))
    top, height, tension, error = ax.ravel()
    for i in ids:
        x = series[f"{i}/state"]
        line, = top.plot(x[:, 0], x[:, 1], lw=1, label=i)
        height.plot(series[f"{i}/t_s"], x[:, 2], lw=1, color=line.get_color(), label=i)
        height.plot(series[f"{i}/t_s"], series[f"{i}/ref_m"][:, 2], lw=0.8, ls=":", color=line.get_color())
        tension.plot(series[f"{i}/t_s"], np.linalg.norm(series[f"{i}/rope_force_n"], axis=1) * 1e3, lw=1,
                     color=line.get_color(), label=i)
        err = np.linalg.norm(series[f"{i}/force_estimate_n"] - series[f"{i}/rope_force_n"], axis=1) * 1e3
        error.plot(series[f"{i}/t_s"], err, lw=0.8, color=line.get_color(), label=i)
    if "box/state" in series:
        b = series["box/state"]
        top.plot(b[:, 0], b[:, 1], "k", lw=2, label="box")
        height.plot(series["box/t_s"], b[:, 2], "k", lw=2, label="box")
    if waypoints is not None and len(waypoints):
        w = np.asarray(waypoints, dtype=float)
        top.plot(w[:, 0], w[:, 1], "rx", ms=9, mew=2, label="waypoints")
    top.set(title="top view (world ENU)", xlabel="x [m]", ylabel="y [m]", aspect="equal")
    height.set(title="height (dotted: reference)", xlabel="t [s]", ylabel="z [m]")
    tension.set(title="rope tension", xlabel="t [s]", ylabel="[mN]")
    error.set(title="|force estimate - rope force|", xlabel="t [s]", ylabel="[mN]")
    for a in ax.ravel():
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="best")
    status = "ok" if report.ok else f"FAILED: {report.failure}"
    errors = ", ".join(f"{e:.3f}" for e in report.box.waypoint_errors_m)
    fig.suptitle(f"{report.scenario} ({report.mode}): {status}  |  {report.sim_time_s:.1f} s  |  "
                 f"waypoints {report.waypoints_reached}/{report.waypoints_total} (errors {errors} m)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
