"""Write the fleet's outputs: tables, outliers, figures and fleet.md into the fleet folder."""

from __future__ import annotations

from typing import Any

from phvehicle.fleet.figures import payload_figure, road_load_figure
from phvehicle.fleet.markdown import render_fleet
from phvehicle.fleet.outliers import outlier_reasons
from phvehicle.fleet.tables import write_tables
from phvehicle.report.run import write_text


def write_fleet_report(summary: Any, info: dict[str, Any]) -> None:
    out = summary.out
    outliers = outlier_reasons(summary.rows)
    for r in summary.rows:
        r["outlier"] = "; ".join(outliers.get(r["vehicle"], []))
    write_tables(out, summary.rows, summary.trips)
    figures = {}
    fig_dir = out / "figures"
    if road_load_figure(summary.rows, outliers, fig_dir / "road_load.png"):
        figures["road_load"] = "figures/road_load.png"
    if payload_figure(summary.trips, fig_dir / "payload.png"):
        figures["payload"] = "figures/payload.png"
    write_text(out / "fleet.md", render_fleet(summary.rows, summary.trips, outliers, figures, info))
