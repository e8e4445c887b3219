"""The fleet's figures: road load against the typical coast-down ranges, payload per trip."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.style
import numpy as np

from phvehicle.report.figures import _RC, _figure, _save
from phvehicle.report.roadload_figure import RoadLoadPoint, point_from_metrics, write_road_load


def road_load_figure(rows: list[dict[str, Any]], metrics: dict[str, dict[str, Any]], path: Path) -> Path | None:
    """Every identified vehicle's A and C over the typical coast-down box (report/roadload_figure.py),
    with its 95 % interval where the run has one."""
    points = []
    for r in rows:
        if r.get("status") != "ok" or r.get("A_N") is None or r.get("C_N_per_mps2") is None:
            continue
        p = point_from_metrics(r["vehicle"], metrics.get(r["vehicle"], {}))
        points.append(p or RoadLoadPoint(r["vehicle"], r["A_N"], r["A_N"], r["A_N"], r["C_N_per_mps2"],
                                         r["C_N_per_mps2"], r["C_N_per_mps2"]))
    return write_road_load(points, path) if points else None


def payload_figure(trips: list[dict[str, Any]], path: Path) -> Path | None:
    """Delta m per trip with its 95 % interval, one colour per vehicle."""
    pts = [t for t in trips if t.get("payload_kg") is not None and np.isfinite(t["payload_kg"])]
    if not pts:
        return None
    with matplotlib.style.context("default"), matplotlib.rc_context(_RC):
        return _save(_payload(pts), path)


def _payload(pts: list[dict[str, Any]]) -> Any:
    fig = _figure(max(5.2, 0.3 * len(pts) + 1.5), 3.6, left=0.8, bottom=1.1)
    ax = fig.add_subplot(1, 1, 1)
    vehicles = list(dict.fromkeys(t["vehicle"] for t in pts))
    colours = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    x = np.arange(len(pts))
    for i, t in enumerate(pts):
        c = colours[vehicles.index(t["vehicle"]) % len(colours)]
        lo, hi = t.get("payload_lo_kg"), t.get("payload_hi_kg")
        err = ([[max(0.0, t["payload_kg"] - lo)], [max(0.0, hi - t["payload_kg"])]]
               if lo is not None and hi is not None else None)
        ax.errorbar(i, t["payload_kg"], yerr=err, fmt="s" if t.get("reference") else "o",
                    color=c, capsize=3)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xticks(x, [f"{t['vehicle']}\n{Path(t['file']).stem}" for t in pts], rotation=60, fontsize=7, ha="right")
    ax.set_ylabel("payload $\\Delta m$ [kg] (95 % interval)")
    ax.set_title("Payload per trip from the drive gain (squares: reference trips)")
    ax.grid(alpha=0.3, axis="y")
    return fig
