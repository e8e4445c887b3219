"""A one-vehicle manifest CSV as `fit`'s (and `evaluate`'s, `predict`'s) DATA: the vehicle's trips pooled as a
folder's files, with each trip's declared `trip_mass_kg` (docs/data.md, "Declared mass per trip")."""

from __future__ import annotations

import csv
from pathlib import Path

from phvehicle.datasets.schema import DataError, Drive
from phvehicle.fleet.inputs import REQUIRED, read_inputs
from phvehicle.fleet.loading import load_vehicle


def is_manifest(path: Path | str | None) -> bool:
    """True for a CSV file whose header holds the manifest's required columns (vehicle, path)."""
    if path is None or not Path(path).is_file():
        return False
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            header = next((row for row in csv.reader(f) if any(c.strip() for c in row)), [])
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    return all(c in {h.strip().lower() for h in header} for c in REQUIRED)


def load_manifest_drive(path: Path | str, columns: str | None, *, drop_invalid: bool = False,
                        resample: bool = False) -> Drive:
    """The manifest's one vehicle as one drive (`fleet.loading.load_vehicle`); several vehicles are refused."""
    vehicles = read_inputs(Path(path))
    if len(vehicles) != 1:
        raise DataError(f"{path}: manifest lists {len(vehicles)} vehicles ({', '.join(v.name for v in vehicles[:5])}); "
                        "as DATA it takes one vehicle's trips (fit many vehicles with `phvehicle fleet`)")
    return load_vehicle(vehicles[0], columns, drop_invalid=drop_invalid, resample=resample)[0]
