"""A vehicle's trips read into one drive, pooled as `phvehicle fit FOLDER` pools a folder's files."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import DT, DataError, Drive, Trip
from phvehicle.fleet.inputs import Vehicle


@dataclass(frozen=True)
class TripRange:
    """Where one trip's samples sit in the pooled drive."""

    file: str
    start: int
    stop: int
    reference: bool


def load_vehicle(vehicle: Vehicle, columns: str | None, *, drop_invalid: bool = False,
                 resample: bool = False) -> tuple[Drive, list[TripRange]]:
    """Every trip validated by the loader, then concatenated in order: segments numbered on, time
    regenerated as k dt (the loader's folder rule), so a FOLDER vehicle reads exactly as `fit` reads it."""
    colmap = parse_column_map(vehicle.columns or columns)
    drives = [load_drive(t.path, colmap, drop_invalid=drop_invalid, resample=resample) for t in vehicle.trips]
    drives = declare_trip_masses(vehicle, drives)
    first = drives[0]
    for t, d in zip(vehicle.trips[1:], drives[1:]):
        if d.acc_source != first.acc_source:  # a derived acc column would pass the layout check below
            raise DataError(f"{t.path}: acc is {_acc_label(d)}, but in {vehicle.trips[0].path} it is {_acc_label(first)}; "
                            "the trips of one vehicle must share one target (declare acc=none for all, or log it in all)")
        if d.format != first.format or list(d.frame.columns) != list(first.frame.columns):
            raise DataError(f"{t.path}: columns {', '.join(d.frame.columns)} ({d.format}) differ from "
                            f"{vehicle.trips[0].path}: {', '.join(first.frame.columns)} ({first.format}); "
                            "the trips of one vehicle must share one layout")
    frames, ranges, offset, start = [], [], 0, 0
    for t, d in zip(vehicle.trips, drives):
        f = d.frame.drop(columns="time")
        frames.append(f.assign(segment=f["segment"] + offset))
        offset = int(frames[-1]["segment"].iloc[-1]) + 1
        ranges.append(TripRange(str(t.path), start, start + len(f), t.reference))
        start += len(f)
    frame = pd.concat(frames, ignore_index=True)
    frame.insert(0, "time", np.arange(len(frame), dtype=np.float64) * DT)
    source = str(vehicle.folder) if vehicle.folder is not None else (
        str(vehicle.trips[0].path) if len(vehicle.trips) == 1 else f"{vehicle.name} ({len(vehicle.trips)} trips)")
    drive = Drive(frame=frame, source=source, format=first.format, dt=first.dt, absent=first.absent,
                  official_split=None, truth=first.truth, notes=[n for d in drives for n in d.notes],
                  conversions=[c for d in drives for c in d.conversions], gear_source=first.gear_source,
                  acc_source=first.acc_source,
                  trips=[Trip(r.file, r.start, r.stop) for r in ranges])  # per-trip b*, as `fit FOLDER`
    return drive, ranges


def declare_trip_masses(vehicle: Vehicle, drives: list[Drive]) -> list[Drive]:
    """The manifest's `trip_mass_kg` as each trip's constant `mass` column (datasets/tripmass.py); refused when
    it is given for some trips and not others, or beside a `mass` column of the log."""
    from phvehicle.datasets.tripmass import MASS, check_declared_everywhere

    given = [t.mass_kg is not None for t in vehicle.trips]
    if not any(given):
        check_declared_everywhere([str(t.path) for t in vehicle.trips], [d.has(MASS) for d in drives])
        return drives
    if not all(given):
        missing = [t for t in vehicle.trips if t.mass_kg is None]
        raise DataError(f"manifest line {missing[0].line}, column 'trip_mass_kg': empty for {missing[0].path}, but "
                        f"line {next(t.line for t in vehicle.trips if t.mass_kg is not None)} declares one; declare the mass "
                        "of every trip or of none")
    out = []
    for t, d in zip(vehicle.trips, drives):
        if d.has(MASS):
            raise DataError(f"{t.path}: column '{MASS}': the log declares a trip mass and manifest line {t.line} gives "
                            "trip_mass_kg; declare it once")
        frame = d.frame.copy()
        frame.insert(list(frame.columns).index("segment"), MASS, float(t.mass_kg))
        d.frame = frame
        out.append(d)
    return out


def _acc_label(drive: Drive) -> str:
    return "derived from the speed (no accelerometer)" if drive.acc_derived else "a logged accelerometer"
