"""Fleet inputs: a manifest CSV (one row per trip) or a folder of sub-folders (one vehicle each)."""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from phvehicle.datasets.compressed import log_files
from phvehicle.datasets.schema import DataError

REQUIRED = ("vehicle", "path")
OPTIONAL = ("mass_kg", "columns", "model", "notes", "reference", "trip_mass_kg")
SIMULATED = "fleet.json"  # the layout `phvehicle simulate --vehicles --trips` writes
VEHICLE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")
TRUE_WORDS, FALSE_WORDS = {"1", "true", "yes", "y"}, {"", "0", "false", "no", "n"}


@dataclass(frozen=True)
class Trip:
    path: Path
    reference: bool = False  # driven at the nominal mass: the payload reference (docs/fleet.md)
    notes: str = ""
    mass_kg: float | None = None  # the trip's declared total mass (`trip_mass_kg`, datasets/tripmass.py)
    line: int = 0  # its manifest line


@dataclass(frozen=True)
class Vehicle:
    """One vehicle: its trips in order, and what the manifest or the command line says about it."""

    name: str
    trips: tuple[Trip, ...]
    mass_kg: float | None = None
    columns: str | None = None
    model: Path | None = None
    folder: Path | None = None  # the vehicle's own folder (FOLDER input): `fit FOLDER/<vehicle>` reads the same
    notes: tuple[str, ...] = field(default_factory=tuple)


def read_inputs(source: Path) -> list[Vehicle]:
    """Vehicles from a manifest CSV file, a simulated fleet's fleet.json, or a folder of per-vehicle
    sub-folders (one holding a fleet.json reads as that file)."""
    source = Path(source)
    if source.is_dir():
        return _from_simulation(source / SIMULATED) if (source / SIMULATED).is_file() else _from_folder(source)
    if source.is_file():
        return _from_simulation(source) if source.suffix.lower() == ".json" else _from_manifest(source)
    raise DataError(f"{source}: no such manifest file or folder")


def _from_simulation(path: Path) -> list[Vehicle]:
    """The vehicles of `phvehicle simulate --vehicles K --trips N`: vehicle-KK/trip-NNN/drive.csv, fitted at the
    car's nominal mass (each trip's payload is what the fleet estimates; its truth is beside it)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        vehicles = []
        for veh in data["vehicles"]:
            name = f"vehicle-{int(veh['vehicle']):02d}"
            trips = tuple(Trip(path.parent / t["file"]) for t in veh["trips"])
            mass = veh.get("car", {}).get("nominal_mass_kg", data.get("nominal_mass_kg"))
            vehicles.append(Vehicle(name, trips, float(mass) if mass is not None else None, folder=path.parent / name))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"{path}: not a readable fleet.json ({exc})") from None
    except (KeyError, TypeError) as exc:
        raise DataError(f"{path}: not a fleet.json of `phvehicle simulate --vehicles --trips` (missing {exc})") from None
    missing = [t.path for v in vehicles for t in v.trips if not t.path.is_file()]
    if missing:
        raise DataError(f"{path}: {len(missing)} trip file(s) it lists are missing, first {missing[0]}")
    if not vehicles:
        raise DataError(f"{path}: lists no vehicle")
    return vehicles


def _from_folder(root: Path) -> list[Vehicle]:
    vehicles = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        # a vehicle's trips as CSV files, or one trip per sub-folder (vehicle/trip-NNN/drive.csv)
        files = log_files(sub) or [f for d in sorted(p for p in sub.iterdir() if p.is_dir()) for f in log_files(d)]
        if not files:
            continue
        _check_name(sub.name, f"{sub}: folder name")
        vehicles.append(Vehicle(sub.name, tuple(Trip(f) for f in files), folder=sub))
    if not vehicles:
        raise DataError(f"{root}: no sub-folder holds a *.csv trip; a fleet folder has one sub-folder per vehicle "
                        "with one CSV file (or one trip folder) per trip, or a fleet.json (or give a manifest CSV)")
    return vehicles


def _check_name(name: str, where: str) -> None:
    if not VEHICLE_NAME.match(name):
        raise DataError(f"{where}: vehicle name {name!r} must be 1-100 characters of letters, digits, '.', '_' "
                        "or '-', starting with a letter or digit (it names the vehicle's run folder)")


def _from_manifest(path: Path) -> list[Vehicle]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: manifest is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise DataError(f"{path}: manifest is empty; expected a header with columns vehicle,path")
    header = [c.strip().lower() for c in rows[0]]
    unknown = [c for c in header if c not in REQUIRED + OPTIONAL]
    missing = [c for c in REQUIRED if c not in header]
    if missing or unknown or len(set(header)) != len(header):
        what = (f"missing column(s) {', '.join(missing)}" if missing else
                f"unknown column(s) {', '.join(unknown)}" if unknown else "a column appears twice")
        raise DataError(f"{path}: manifest line 1: {what}; columns are {', '.join(REQUIRED)} and optionally "
                        f"{', '.join(OPTIONAL)}")
    order: list[str] = []
    per: dict[str, dict] = {}
    for line, row in _numbered(text, rows[1:]):
        if len(row) > len(header):
            raise DataError(f"{path}: manifest line {line}: {len(row)} fields for {len(header)} columns "
                            "(quote a value that holds a comma, e.g. a --columns map)")
        rec = {k: (row[i].strip() if i < len(row) else "") for i, k in enumerate(header)}
        name = rec["vehicle"]
        _check_name(name, f"{path}: manifest line {line}, column 'vehicle'")
        if not rec["path"]:
            raise DataError(f"{path}: manifest line {line}, column 'path': empty")
        trip_path = Path(rec["path"]).expanduser()
        trip_path = trip_path if trip_path.is_absolute() else path.parent / trip_path
        ref = rec.get("reference", "").lower()
        if ref not in TRUE_WORDS | FALSE_WORDS:
            raise DataError(f"{path}: manifest line {line}, column 'reference': {rec['reference']!r} is not 1/0 or true/false")
        v = per.setdefault(name, {"trips": [], "line": line})
        if name not in order:
            order.append(name)
        v["trips"].append(Trip(trip_path, ref in TRUE_WORDS, rec.get("notes", ""), _trip_mass(path, line, rec), line))
        for key in ("mass_kg", "columns", "model"):
            value = rec.get(key, "")
            if not value:
                continue
            if key in v and v[key][0] != value:
                raise DataError(f"{path}: manifest line {line}, column '{key}': {value!r} differs from {v[key][0]!r} "
                                f"on line {v[key][1]} for vehicle {name!r}; one vehicle has one {key}")
            v.setdefault(key, (value, line))
    if not order:
        raise DataError(f"{path}: manifest has a header but no trip rows")
    out = []
    for name in order:
        v = per[name]
        mass = _mass(path, v["mass_kg"][1], "mass_kg", v["mass_kg"][0]) if "mass_kg" in v else None
        model = None
        if "model" in v:
            model = Path(v["model"][0]).expanduser()
            model = model if model.is_absolute() else path.parent / model
        notes = tuple(t.notes for t in v["trips"] if t.notes)
        out.append(Vehicle(name, tuple(v["trips"]), mass, v["columns"][0] if "columns" in v else None, model,
                           notes=notes))
    return out


def _trip_mass(path: Path, line: int, rec: dict[str, str]) -> float | None:
    """The row's `trip_mass_kg`: a mass in (0, 1e6] kg, or None when empty."""
    value = rec.get("trip_mass_kg", "")
    return _mass(path, line, "trip_mass_kg", value) if value else None


def _mass(path: Path, line: int, column: str, value: str) -> float:
    """A manifest mass in (0, 1e6] kg, else DataError naming the line and column."""
    try:
        mass = float(value)
    except ValueError:
        mass = float("nan")
    if not 0 < mass <= 1e6:
        raise DataError(f"{path}: manifest line {line}, column '{column}': {value!r} is not a mass in (0, 1e6] kg")
    return mass


def _numbered(text: str, rows: list[list[str]]) -> list[tuple[int, list[str]]]:
    """Data rows with their 1-based manifest line numbers (blank lines skipped)."""
    lines = [i + 1 for i, line in enumerate(text.splitlines()) if line.strip()]
    return list(zip(lines[1:], rows))
