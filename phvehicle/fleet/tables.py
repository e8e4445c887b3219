"""fleet.csv, fleet.parquet (one row per vehicle) and trips.csv (one row per trip), written atomically."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from phvehicle.atomic import atomic_open


def frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """Rows with different keys (gears per vehicle) as one table; columns in first-seen order."""
    cols: list[str] = []
    for r in rows:
        cols.extend(k for k in r if k not in cols)
    return pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)


def write_tables(out: Path, vehicles: list[dict[str, Any]], trips: list[dict[str, Any]]) -> dict[str, Path]:
    fleet, trip_table = frame(vehicles), frame(trips)
    paths = {"fleet_csv": out / "fleet.csv", "fleet_parquet": out / "fleet.parquet", "trips_csv": out / "trips.csv"}
    with atomic_open(paths["fleet_csv"]) as fh:
        fleet.to_csv(fh, index=False, float_format="%.10g")
    with atomic_open(paths["fleet_parquet"], "wb") as fh:
        fleet.convert_dtypes().to_parquet(fh, index=False, engine="pyarrow")
    with atomic_open(paths["trips_csv"]) as fh:
        trip_table.to_csv(fh, index=False, float_format="%.10g")
    return paths
