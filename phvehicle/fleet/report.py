"""Write the fleet's outputs: tables, outliers, figures and fleet.md into the fleet folder."""

from __future__ import annotations

from typing import Any

from phvehicle.fleet.figures import payload_figure, road_load_figure
from phvehicle.fleet.markdown import render_fleet
from phvehicle.fleet.outliers import outlier_reasons
from phvehicle.fleet.tables import write_tables
from phvehicle.fleet.task import run_folder
from phvehicle.report.run import RunPaths, read_json, write_text


def write_fleet_report(summary: Any, info: dict[str, Any]) -> None:
    out = summary.out
    outliers = outlier_reasons(summary.rows)
    for r in summary.rows:
        r["outlier"] = "; ".join(outliers.get(r["vehicle"], []))
    write_tables(out, summary.rows, summary.trips)
    figures = {}
    fig_dir = out / "figures"
    metrics = {r["vehicle"]: _metrics(run_folder(out, r["vehicle"])) for r in summary.rows if r["status"] == "ok"}
    if road_load_figure(summary.rows, metrics, fig_dir / "road_load.png"):
        figures["road_load"] = "figures/road_load.png"
    if payload_figure(summary.trips, fig_dir / "payload.png"):
        figures["payload"] = "figures/payload.png"
    write_text(out / "fleet.md", render_fleet(summary.rows, summary.trips, outliers, figures, info))


def _metrics(run: Any) -> dict[str, Any]:
    try:
        return read_json(RunPaths(run).metrics)
    except ValueError:  # a run folder removed by hand since: the row still stands, its point has no interval
        return {}
