"""Read drive logs (generic CSV, the Da Lio et al. benchmark format, folders) into a validated `Drive`.

The loader only reads: it never writes a file. Every problem in the input raises `DataError` with one
line naming the file, the column and the first offending CSV lines. The contract is documented in
`docs/data.md`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import derived_acc, units
from .checks import Rows, check_units, check_values, drop_repeated, drop_reverse, handle_invalid
from .clock import check_time, regrid, spread_coarse_stamps
from .columns import NONE, check_column_map, parse_column_map, select_columns
from .compressed import DECOMPRESSION_ERRORS, compression, log_files
from .csvfile import ENCODINGS, apply_units_row, read_table, sniff, stamp_conversions, strip_trailing_blank, to_numeric
from .fills import drop_fills
from .tripmass import MASS, check_declared_everywhere, check_mass_column
from .multirate import fill_multirate
from .schema import ABSENT_MEANING, ALT_WINDOW_COLUMNS, DT, GENERIC_COLUMNS, TRUTH_PREFIX, DataError, Drive, Trip

__all__ = ["load_drive", "parse_column_map"]

BENCHMARK_TRAIN = Path("trainingset") / "TrainingData.csv"
BENCHMARK_VALIDATION = Path("validationset") / "ValidationData.csv"
TRUTH_FILE = "truth.json"


def load_drive(
    path: str | Path,
    columns: dict[str, str] | None = None,
    *,
    drop_invalid: bool = False,
    resample: bool = False,
    min_samples: int = 25,
) -> Drive:
    """Load a CSV file or a folder of CSV files into a validated `Drive` on the 20 Hz grid.

    `columns` maps canonical names to file columns, optionally with a unit (`{'vel': 'Speed:kmh',
    'brk': 'none'}`, see `parse_column_map`). `drop_invalid` drops rows holding NaN/inf (each dropped
    block starts a new segment); `min_samples` is the shortest accepted file (the model's history
    window). Logs at 5-200 Hz are resampled onto the 20 Hz grid with an anti-aliasing filter; `resample`
    is accepted for compatibility and changes nothing. Without a gear column, an `rpm` column gives
    derived gears (`gears.derive_gears`). Without an acceleration column (or with `acc=none`), `acc` is
    dv/dt of the speed within each segment (`derived_acc.derive_acc`) and `Drive.acc_source` is "speed".
    """
    from .gears import derive_gears

    colmap = check_column_map(columns or {})
    root = Path(path)
    files, official = _source_files(root)
    opts = _Options(colmap, drop_invalid, min_samples)
    pieces = [_load_file(f, opts) for f in files]
    check_declared_everywhere([p.source for p in pieces], [MASS in p.frame.columns for p in pieces])
    _check_same_layout(pieces)
    frame, trips = _concat(pieces)
    declared = {k for k, v in colmap.items() if v == NONE and k != "time"}
    missing = {c for c, (_, required, _) in GENERIC_COLUMNS.items()
               if c not in ("time", "rpm", MASS) and not required and c not in frame.columns}
    acc_source = "speed" if "acc" in missing else "logged"
    if acc_source == "speed":  # the target of eq. (28) from the speed; before the gears, which read it
        at = 1 + max(frame.columns.get_loc(c) for c in ("vel", "trq", "brk", "gear") if c in frame.columns)
        frame.insert(at, "acc", derived_acc.derive_acc(frame["vel"].to_numpy(), frame["segment"].to_numpy(), DT))
        missing.discard("acc")
    if pieces[0].format == "benchmark":
        missing.discard("alt")
    notes = [note for p in pieces for note in p.notes]
    if official:  # the benchmark's training and validation files are one recording: one trip, one b*
        trips = [Trip(str(root), 0, len(frame))]
    drive = Drive(
        frame=frame,
        source=str(root),
        format=pieces[0].format,
        dt=DT,
        absent=frozenset(declared | missing) - {"acc"},  # a derived acc is in the frame (acc_source)
        official_split=len(pieces[0].frame) if official else None,
        truth=read_truth(root if root.is_dir() else root.parent),
        notes=notes,
        conversions=[c for p in pieces for c in p.conversions],
        trips=trips,
        gear_source="column" if "gear" in frame.columns else None,
        acc_source=acc_source,
    )
    if drive.gear_source is None and drive.has("rpm") and "gear" not in declared:
        derive_gears(drive)
    for column in sorted(missing - {"rpm"}):
        if column == "gear" and drive.gear_source == "rpm":
            continue
        notes.append(f"{root}: {ABSENT_MEANING[column]} ({_how_absent(column, declared)})")
    if drive.acc_derived:
        notes.append(f"{root}: {ABSENT_MEANING['acc']} ({_how_absent('acc', declared)}): {derived_acc.describe(DT)}")
    return drive


def _how_absent(column: str, declared: set[str]) -> str:
    return f"{column} {'declared absent' if column in declared else 'not in the file'}"


@dataclass(frozen=True)
class _Options:
    columns: dict[str, str]
    drop_invalid: bool
    min_samples: int


@dataclass
class _Piece:
    """One validated file: columns without `time`, local `segment` numbers from 0."""

    frame: pd.DataFrame
    format: str
    source: str
    notes: list[str] = field(default_factory=list)
    conversions: list[units.Conversion] = field(default_factory=list)


def _source_files(root: Path) -> tuple[list[Path], bool]:
    """The CSV files behind `root` and whether they are the benchmark's official train/validation split."""
    if root.is_file():
        return [root], False
    if not root.is_dir():
        raise DataError(f"{root}: no such file or folder")
    train, validation = root / BENCHMARK_TRAIN, root / BENCHMARK_VALIDATION
    if train.is_file() and validation.is_file():
        return [train, validation], True
    files = log_files(root)
    if not files:
        raise DataError(
            f"{root}: folder holds no *.csv file (nor .csv.gz, .csv.bz2, .csv.xz, .csv.zip; nor {BENCHMARK_TRAIN} "
            f"and {BENCHMARK_VALIDATION})"
        )
    return files, False


def _check_same_layout(pieces: list[_Piece]) -> None:
    first = pieces[0]
    for p in pieces[1:]:
        if p.format != first.format or list(p.frame.columns) != list(first.frame.columns):
            raise DataError(
                f"{p.source}: columns {', '.join(p.frame.columns)} ({p.format}) differ from "
                f"{first.source}: {', '.join(first.frame.columns)} ({first.format}); "
                f"files concatenated from one folder must share one layout"
            )


def _concat(pieces: list[_Piece]) -> tuple[pd.DataFrame, list[Trip]]:
    """Concatenate files, renumber segments globally and regenerate time as k*dt; one trip per file."""
    frames, trips, offset, start = [], [], 0, 0
    for p in pieces:
        frames.append(p.frame.assign(segment=p.frame["segment"] + offset))
        offset = int(frames[-1]["segment"].iloc[-1]) + 1
        trips.append(Trip(p.source, start, start + len(p.frame)))
        start += len(p.frame)
    frame = pd.concat(frames, ignore_index=True)
    frame.insert(0, "time", np.arange(len(frame), dtype=np.float64) * DT)
    return frame, trips


def read_truth(folder: Path) -> dict[str, Any] | None:
    """The simulator's truth.json of a drive's folder (docs/simulator.md), or None where there is none."""
    path = folder / TRUTH_FILE
    if not path.is_file():
        return None
    try:
        truth = json.loads(path.read_text(encoding="utf-8-sig"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(truth, dict):
        raise DataError(f"{path}: expected a JSON object, found {type(truth).__name__}")
    return truth


def _load_file(path: Path, opts: _Options) -> _Piece:
    """Read one CSV, trying UTF-8 (BOM allowed) first and Latin-1 as the fallback."""
    kind = compression(path)
    for encoding in ENCODINGS:
        try:
            piece = _load_encoded(path, encoding, opts)
        except UnicodeDecodeError:
            continue
        except DECOMPRESSION_ERRORS as exc:
            if kind is None:
                raise
            raise DataError(f"{path}: damaged {kind} file ({exc})") from exc
        if encoding != ENCODINGS[0]:
            piece.notes.append(f"{path}: not valid UTF-8, decoded as Latin-1")
        if kind is not None:
            piece.notes.append(f"{path}: {kind}-compressed, read as the CSV it holds")
        return piece
    raise AssertionError("unreachable: latin-1 decodes every byte")  # pragma: no cover


def _load_encoded(path: Path, encoding: str, opts: _Options) -> _Piece:
    src = str(path)
    header = sniff(path, encoding)
    fmt, selected, conversions = select_columns(src, header.names, opts.columns)
    conversions = apply_units_row(header, selected, conversions)
    raw = read_table(path, encoding, header, selected)
    notes: list[str] = list(header.notes)
    values = to_numeric(src, raw, header, selected, notes)
    conversions = stamp_conversions(src, raw, header, selected, conversions, notes)
    values = strip_trailing_blank(values)
    for conv in conversions:
        if conv.factor != 1.0:
            values[conv.column] = values[conv.column] * conv.factor
    n = len(next(iter(values.values())))
    if n == 0:
        raise DataError(f"{src}: header only, no data rows (only empty fields after line {header.skip})")
    if n < opts.min_samples:
        raise DataError(
            f"{src}: {n} data row(s), fewer than min_samples={opts.min_samples} (the model's history window)"
        )
    rows = Rows(src, n, header.skip + 1, np.arange(n))
    values = fill_multirate(values, rows, notes)
    values, segment = handle_invalid(values, rows, opts.drop_invalid, notes)
    values, segment = drop_reverse(values, segment, rows, notes)
    values = spread_coarse_stamps(values, rows, notes)  # before drop_repeated: equal stamps are not repeats here
    values, segment = drop_repeated(values, segment, rows, notes)
    check_values(values, rows, notes)
    trip_mass = check_mass_column(values, rows)
    segment, needs_regrid = check_time(values, segment, rows, notes)
    values, segment = drop_fills(values, segment, rows, notes)
    check_units(values, segment, rows)
    if needs_regrid:
        values, segment = regrid(values, segment, rows, notes)
    if trip_mass is not None:  # the declared constant exactly, whatever the resampler's filter rounded
        values[MASS] = np.full(len(values["vel"]), trip_mass)
    if fmt == "generic" and "time" not in values:
        notes.append(f"{src}: no time column, 20 Hz assumed")
    frame = _build_frame(values, segment)
    if len(frame) < opts.min_samples:
        raise DataError(
            f"{src}: only {len(frame)} sample(s) remain after cleaning, fewer than "
            f"min_samples={opts.min_samples} (the model's history window)"
        )
    return _Piece(frame, fmt, src, notes, conversions)


def _build_frame(values: dict[str, np.ndarray], segment: np.ndarray) -> pd.DataFrame:
    """The output columns in contract order; time is added by `_concat`."""
    order = [c for c in ("vel", "trq", "brk", "gear", "acc", "alt", "rpm", MASS, *ALT_WINDOW_COLUMNS) if c in values]
    order += [c for c in values if c.startswith(TRUTH_PREFIX)]
    data: dict[str, np.ndarray] = {c: values[c].astype(np.float64) for c in order}
    if "gear" in data:
        data["gear"] = np.round(values["gear"]).astype(np.int64)
    _, local = np.unique(segment, return_inverse=True)
    data["segment"] = local.astype(np.int64)
    return pd.DataFrame(data)
