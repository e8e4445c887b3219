"""Read drive logs (generic CSV, the Da Lio et al. benchmark format, folders) into a validated `Drive`.

The loader only reads: it never writes a file. Every problem in the input raises `DataError` with one
line naming the file, the column and the first offending CSV lines. The contract is documented in
`docs/data.md`.
"""

from __future__ import annotations

import csv
import json
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import units
from .resample import resample_segment
from .schema import (
    ABSENT_MEANING,
    ALT_WINDOW_COLUMNS,
    DT,
    GENERIC_COLUMNS,
    MAX_GEAR,
    MAX_RATE_HZ,
    MAX_SPEED_MPS,
    MIN_RATE_HZ,
    NEGATIVE_SPEED_NOISE,
    RATE_TOLERANCE,
    SAMPLE_RATE_HZ,
    TRUTH_COLUMNS,
    TRUTH_PREFIX,
    DataError,
    Drive,
    Trip,
    first_rows,
)

NONE = "none"  # the value of a `--columns` entry that declares a contract column absent
BENCHMARK_TRAIN = Path("trainingset") / "TrainingData.csv"
BENCHMARK_VALIDATION = Path("validationset") / "ValidationData.csv"
TRUTH_FILE = "truth.json"
ACC_TRANSIENT = 15.0  # m/s^2; larger |acc| is kept but reported (the benchmark's filter start-up transient)
# Physically impossible magnitudes are refused (a corrupted field or a wrong unit), never fitted:
MAX_ACC_MPS2 = 100.0  # about 10 g, 2.5 x the largest filter transient of the real benchmark
MAX_ALTITUDE_M = 10_000.0  # |alt| of a road, in m (feet or a projected coordinate would exceed it)
MAX_ALT_WINDOW_M = 1_000.0  # |alt1..alt21|: a local window relative to the current point
MAX_ABS_VALUE = 1e12  # trq, brk (any unit) and true_* columns: beyond this a value is corrupted
# Unit consistency of vel and acc: the slope of dv/dt against acc over one-second windows of motion
UNIT_WINDOW = 20  # samples (1 s)
UNIT_MIN_WINDOWS = 200  # fewer moving windows: too little to judge
UNIT_MIN_CORRELATION = 0.9
UNIT_BANDS = (  # slope band -> column, diagnosis (a slope near 1 is consistent)
    (2.0, 2.5, "vel", "vel looks like mph; state the unit with --columns vel=<file column>:mph"),
    (3.0, 4.3, "vel", "vel looks like km/h (or ft/s); state the unit with --columns vel=<file column>:kmh"),
    (7.5, 12.5, "acc", "acc looks like it is in g; state the unit with --columns acc=<file column>:g"),
    (0.2, 0.75, "time", "the time column runs too fast for vel and acc: check its unit or clock (or is acc in ft/s^2?)"),
)
GAP_FACTOR = 1.5  # a time step longer than GAP_FACTOR x the median step misses samples (bridged by interpolation)
SEGMENT_GAP_FACTOR = 4.0  # a step longer than this x the median step (3 or more missing samples) starts a segment
JITTER_TOLERANCE = 0.1  # a 20 Hz log whose steps all lie within dt (1 +- this) is used as is
EPOCH_S = 1e8  # a time column starting beyond this many seconds (about 3 years) is absolute epoch time
GEAR_INTEGER_TOL = 1e-6
CANONICAL_COLUMNS: tuple[str, ...] = (*GENERIC_COLUMNS, *ALT_WINDOW_COLUMNS)
_DELIMITERS = (",", ";", "\t")
_NAN_TOKENS = frozenset({"", "nan", "+nan", "-nan", "na", "n/a", "#n/a", "null", "none", "nat"})
_ENCODINGS = ("utf-8-sig", "latin-1")  # latin-1 decodes any byte string: the last resort
_SHOWN_COLUMNS = 30


# --------------------------------------------------------------------------------------------------
# Column map


def parse_column_map(text: str | None) -> dict[str, str]:
    """'vel=Speed:kmh,acc=accx,brk=none' -> {'vel': 'Speed:kmh', 'acc': 'accx', 'brk': 'none'}.

    A `:unit` suffix states the file column's unit (see `units.py`). Raises DataError on bad syntax,
    unknown canonical names and unknown units.
    """
    if text is None or not text.strip():
        return {}
    out: dict[str, str] = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        key, value = key.strip().lower(), value.strip()
        if not sep or not key or not value:
            raise DataError(
                f"--columns {text!r}: bad entry {item.strip()!r}; expected canonical=file_column "
                f"entries separated by commas, e.g. 'vel=Speed,brk=none'"
            )
        if key in out:
            raise DataError(f"--columns {text!r}: '{key}' is given twice")
        out[key] = value
    return _check_column_map(out)


def _check_column_map(columns: dict[str, str]) -> dict[str, str]:
    """Normalise keys and `none`, reject unknown canonical names and impossible declarations."""
    out = {str(k).strip().lower(): str(v).strip() for k, v in columns.items()}
    out = {k: NONE if v.lower() == NONE else v for k, v in out.items()}
    for key, value in out.items():
        if key not in CANONICAL_COLUMNS:
            raise DataError(
                f"--columns: unknown canonical column '{key}'; known: {', '.join(GENERIC_COLUMNS)}, "
                f"alt1..alt{len(ALT_WINDOW_COLUMNS)}"
            )
        if not value:
            raise DataError(f"--columns: empty file column for '{key}'")
        if value == NONE and not GENERIC_COLUMNS.get(key, ("", True, False))[2]:
            raise DataError(f"--columns: '{key}' is required and cannot be declared {key}=none")
        name, unit = units.split_stated_unit(value)
        if unit is not None:
            if not name or name.lower() == NONE:
                raise DataError(f"--columns '{key}={value}': a unit needs a file column, e.g. {key}=<file column>:{unit}")
            units.resolve(key, unit, f"--columns '{key}={value}'")
    sources = [_norm(units.split_stated_unit(v)[0]) for v in out.values() if v != NONE]
    twice = sorted({s for s in sources if sources.count(s) > 1})
    if twice:
        raise DataError(f"--columns: file column '{twice[0]}' is mapped to more than one canonical name")
    return out


def _trim(name: str) -> str:
    """NFC, no surrounding whitespace/quotes/BOM."""
    return unicodedata.normalize("NFC", str(name)).strip().strip("\ufeff\"'").strip()


def _norm(name: str) -> str:
    """Header-name normal form: trimmed and case-folded."""
    return _trim(name).casefold()


# --------------------------------------------------------------------------------------------------
# Public entry point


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
    derived gears (`gears.derive_gears`).
    """
    from .gears import derive_gears

    colmap = _check_column_map(columns or {})
    root = Path(path)
    files, official = _source_files(root)
    opts = _Options(colmap, drop_invalid, min_samples)
    pieces = [_load_file(f, opts) for f in files]
    _check_same_layout(pieces)
    frame, trips = _concat(pieces)
    declared = {k for k, v in colmap.items() if v == NONE and k != "time"}
    missing = {c for c, (_, required, _) in GENERIC_COLUMNS.items()
               if c not in ("time", "rpm") and not required and c not in frame.columns}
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
        absent=frozenset(declared | missing),
        official_split=len(pieces[0].frame) if official else None,
        truth=_read_truth(root if root.is_dir() else root.parent),
        notes=notes,
        conversions=[c for p in pieces for c in p.conversions],
        trips=trips,
        gear_source="column" if "gear" in frame.columns else None,
    )
    if drive.gear_source is None and drive.has("rpm") and "gear" not in declared:
        derive_gears(drive)
    for column in sorted(missing - {"rpm"}):
        if column == "gear" and drive.gear_source == "rpm":
            continue
        how = "declared absent" if column in declared else "not in the file"
        notes.append(f"{root}: {ABSENT_MEANING[column]} ({column} {how})")
    return drive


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
    files = sorted(p for p in root.glob("*.csv") if p.is_file())
    if not files:
        raise DataError(
            f"{root}: folder holds no *.csv file (nor {BENCHMARK_TRAIN} and {BENCHMARK_VALIDATION})"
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


def _read_truth(folder: Path) -> dict[str, Any] | None:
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


# --------------------------------------------------------------------------------------------------
# One file: sniff, select columns, read, validate


@dataclass(frozen=True)
class _Header:
    names: list[str]  # as written in the file (whitespace stripped)
    skip: int  # physical lines up to and including the header line
    sep: str
    decimal: str


@dataclass
class _Rows:
    """Maps rows of the (possibly reduced) data back to CSV line numbers for messages."""

    source: str
    n_rows: int  # data rows read from the file
    offset: int  # CSV line number of data row 0
    kept: np.ndarray  # indices of the rows still present

    def lines(self, mask: np.ndarray) -> str:
        full = np.zeros(self.n_rows, dtype=bool)
        full[self.kept[np.asarray(mask, dtype=bool)]] = True
        return first_rows(full, offset=self.offset)


def _load_file(path: Path, opts: _Options) -> _Piece:
    """Read one CSV, trying UTF-8 (BOM allowed) first and Latin-1 as the fallback."""
    for encoding in _ENCODINGS:
        try:
            piece = _load_encoded(path, encoding, opts)
        except UnicodeDecodeError:
            continue
        if encoding != _ENCODINGS[0]:
            piece.notes.append(f"{path}: not valid UTF-8, decoded as Latin-1")
        return piece
    raise AssertionError("unreachable: latin-1 decodes every byte")  # pragma: no cover


def _load_encoded(path: Path, encoding: str, opts: _Options) -> _Piece:
    src = str(path)
    header = _sniff(path, encoding)
    fmt, selected, conversions = _select_columns(src, header.names, opts.columns)
    raw = _read_table(path, encoding, header, selected)
    values = _to_numeric(src, raw, header, selected)
    values = _strip_trailing_blank(values)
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
    rows = _Rows(src, n, header.skip + 1, np.arange(n))
    notes: list[str] = []
    values, segment = _handle_invalid(values, rows, opts.drop_invalid, notes)
    _check_values(values, rows, notes)
    segment, regrid = _check_time(values, segment, rows, notes)
    _check_units(values, segment, rows)
    if regrid:
        values, segment = _regrid(values, segment, rows, notes)
    if fmt == "generic" and "time" not in values:
        notes.append(f"{src}: no time column, 20 Hz assumed")
    frame = _build_frame(values, segment)
    if len(frame) < opts.min_samples:
        raise DataError(
            f"{src}: only {len(frame)} sample(s) remain after cleaning, fewer than "
            f"min_samples={opts.min_samples} (the model's history window)"
        )
    return _Piece(frame, fmt, src, notes, conversions)


def _sniff(path: Path, encoding: str) -> _Header:
    """Find the header line, the delimiter and the decimal mark.

    Leading blank lines are skipped. Lines starting with `#` before the data are comments, except the
    last one when the next line already holds numbers: then it is the header (`# time(s),x(m),...`).
    """
    with open(path, encoding=encoding, newline="") as fh:
        skip, line, comment = 0, "", None
        while True:
            line = fh.readline()
            skip += 1
            if not line:
                break
            text = line.strip(" \t\r\n\ufeff")
            if not text:
                continue
            if text.startswith("#"):
                comment = (skip, text.lstrip("#").strip())
                continue
            break
        if not line and comment is None:
            raise DataError(f"{path}: empty file (no header line, no data)")
        sample = [fh.readline() for _ in range(20)]
        if comment is not None and (not line or _looks_numeric(line)):
            if line:
                sample = [line, *sample]
            skip, line = comment[0], comment[1]
        has_data = any(s.strip() for s in sample) or any(s.strip() for s in fh)
    if not has_data:
        raise DataError(f"{path}: header only, no data rows (line {skip} is the header)")
    line = line.lstrip("\ufeff")
    sep = max(_DELIMITERS, key=line.count)
    names = [n.strip() for n in next(csv.reader([line], delimiter=sep))]
    decimal = "," if sep != "," and any("," in s for s in sample) else "."
    return _Header(names, skip, sep, decimal)


def _looks_numeric(line: str) -> bool:
    """True when the first field of a line is a number (a data line, not a header)."""
    sep = max(_DELIMITERS, key=line.count)
    first = line.strip(" \t\r\n\ufeff").split(sep)[0].strip().strip("\"'")
    try:
        float(first.replace(",", ".") if sep != "," else first)
    except ValueError:
        return False
    return True


def _select_columns(src: str, names: list[str], colmap: dict[str, str]
                    ) -> tuple[str, dict[str, int], list[units.Conversion]]:
    """Decide the format, map canonical (and `true_*`) names to header positions and read their units.

    A mapped file column matches a header name exactly or, failing that, the header name without its unit
    (`vel=Velocity` finds `Velocity [km/h]`); an unmapped canonical name matches the same way (`vel [km/h]`).
    """
    norm = [_norm(n) for n in names]
    bare = [_norm(units.split_header_unit(_trim(n))[0]) for n in names]

    def match(want: str) -> list[int]:
        want = _norm(want)
        return [i for i, n in enumerate(norm) if n == want] or [i for i, n in enumerate(bare) if n == want]

    selected: dict[str, int] = {}
    stated: dict[str, str | None] = {}
    for canon, value in colmap.items():  # mapped columns first: they claim their file columns
        if value == NONE:
            continue
        hits, unit = match(value), None
        if not hits:  # 'Speed:kmh' is the column 'Speed' in km/h (unless a column is named 'Speed:kmh')
            name, unit = units.split_stated_unit(value)
            hits = match(name) if unit is not None else []
            if not hits:
                raise DataError(
                    f"{src}: column '{name if unit is not None else value}' given for '{canon}' in --columns is not "
                    f"in the file; columns found: {_shown(names)}"
                )
        if len(hits) > 1:
            raise DataError(f"{src}: column '{_trim(names[hits[0]])}' appears {len(hits)} times in the header")
        selected[canon], stated[canon] = hits[0], unit
    claimed = set(selected.values())
    for canon in CANONICAL_COLUMNS:
        if canon in colmap:
            continue
        hits = [i for i in match(canon) if i not in claimed]
        if len(hits) > 1:
            raise DataError(f"{src}: column '{canon}' appears {len(hits)} times in the header")
        if hits:
            selected[canon] = hits[0]
    taken = {norm[i] for i in selected.values()}
    for i, n in enumerate(norm):
        if n.startswith(TRUTH_PREFIX) and n not in taken:
            known = {c.casefold(): c for c in TRUTH_COLUMNS}
            selected.setdefault(known.get(n, TRUTH_PREFIX + _trim(names[i])[len(TRUTH_PREFIX):]), i)
    fmt = "benchmark" if all(c in selected for c in ALT_WINDOW_COLUMNS) else "generic"
    drop = ("alt",) if fmt == "benchmark" else ALT_WINDOW_COLUMNS
    selected = {k: v for k, v in selected.items() if k not in drop}
    _require(src, fmt, selected, colmap, names)
    conversions = [_conversion(src, c, names[i], stated.get(c)) for c, i in selected.items()
                   if c in GENERIC_COLUMNS and c != "gear"]
    return fmt, selected, conversions


def _conversion(src: str, column: str, file_column: str, stated: str | None) -> units.Conversion:
    """The unit of one selected column: stated in --columns, else written in the header, else SI assumed."""
    name = _trim(file_column)
    header = units.split_header_unit(name)[1]
    where = f"{src}: column {_label(column, file_column)}"
    if stated is not None:
        text, how = stated, "--columns"
    elif header is not None:
        text, how = header, "header"
    else:
        text, how = units.last_word_unit(name, column), "header"
    unit = units.resolve(column, text, where)
    quantity = units.QUANTITIES.get(column)
    if quantity is None:
        return units.Conversion(column, name, text or "", "", 1.0, how if text else "assumed")
    si = units.SI_NAME[quantity]
    if unit is None:
        return units.Conversion(column, name, si, si, 1.0, "assumed")
    return units.Conversion(column, name, text or unit.name, si, unit.factor, how)


def _require(src: str, fmt: str, selected: dict[str, int], colmap: dict[str, str], names: list[str]) -> None:
    """Every required contract column is present or declared absent."""
    missing = [
        c
        for c, (_, required, _) in GENERIC_COLUMNS.items()
        if required and c not in selected and colmap.get(c) != NONE and not (fmt == "benchmark" and c == "alt")
    ]
    if not missing:
        return
    described = ", ".join(f"'{c}' [{GENERIC_COLUMNS[c][0]}]" for c in missing)
    how = f"map with --columns {','.join(f'{c}=<file column>' for c in missing)}"
    optional = [c for c in missing if GENERIC_COLUMNS[c][2]]
    if optional:
        how += f" or declare absent with --columns {','.join(f'{c}=none' for c in optional)}"
    raise DataError(f"{src}: missing required column(s) {described}; columns found: {_shown(names)}; {how}")


def _shown(names: list[str]) -> str:
    shown = ", ".join(names[:_SHOWN_COLUMNS]) or "(none)"
    return shown + (f" (+{len(names) - _SHOWN_COLUMNS} more)" if len(names) > _SHOWN_COLUMNS else "")


def _read_table(path: Path, encoding: str, header: _Header, selected: dict[str, int]) -> pd.DataFrame:
    """Read the data lines; blank lines are kept as rows so that row i is CSV line header.skip + 1 + i."""
    width = len(header.names)
    try:
        return pd.read_csv(
            path,
            sep=header.sep,
            decimal=header.decimal,
            header=None,
            names=[f"c{i}" for i in range(width)],
            usecols=[f"c{i}" for i in sorted(set(selected.values()))],
            skiprows=header.skip,
            skip_blank_lines=False,
            skipinitialspace=True,
            index_col=False,
            encoding=encoding,
            engine="c",
        )
    except pd.errors.ParserError as exc:
        raise DataError(f"{path}: malformed CSV after header line {header.skip} (pandas: {exc})") from exc


def _to_numeric(src: str, raw: pd.DataFrame, header: _Header, selected: dict[str, int]) -> dict[str, np.ndarray]:
    """Selected columns as float64 arrays; text that is not a number raises DataError."""
    values: dict[str, np.ndarray] = {}
    for canon, pos in selected.items():
        col = raw[f"c{pos}"]
        if pd.api.types.is_numeric_dtype(col):
            values[canon] = col.to_numpy(dtype=np.float64)
            continue
        text = col.astype("string").str.strip()
        if header.sep != ",":
            text = text.str.replace(",", ".", regex=False)
        num = pd.to_numeric(text, errors="coerce")
        bad = (num.isna() & text.notna() & ~text.str.lower().isin(_NAN_TOKENS)).to_numpy(dtype=bool)
        if bad.any():
            first = text[bad].iloc[0]
            raise DataError(
                f"{src}: column {_label(canon, header.names[pos])}: non-numeric text in "
                f"{first_rows(bad, offset=header.skip + 1)}; first bad value {first!r}"
            )
        values[canon] = num.to_numpy(dtype=np.float64, na_value=np.nan)
    return values


def _label(canon: str, name: str) -> str:
    return f"'{canon}'" if _norm(name) == canon else f"'{canon}' (file column '{name}')"


def _strip_trailing_blank(values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop trailing rows without any value (trailing blank lines)."""
    filled = ~np.column_stack([np.isnan(v) for v in values.values()]).all(axis=1)
    end = int(np.flatnonzero(filled)[-1]) + 1 if filled.any() else 0
    return {k: v[:end] for k, v in values.items()}


def _handle_invalid(
    values: dict[str, np.ndarray], rows: _Rows, drop_invalid: bool, notes: list[str]
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Reject NaN/inf, or drop those rows and start a new segment after each dropped block.

    Dropping updates `rows.kept`, so that later messages still name the original CSV lines.
    """
    invalid = {k: ~np.isfinite(v) for k, v in values.items()}
    bad = np.logical_or.reduce(list(invalid.values()))
    n = bad.size
    if not bad.any():
        return values, np.zeros(n, dtype=np.int64)
    columns = sorted((k for k in values if invalid[k].any()), key=lambda k: int(np.argmax(invalid[k])))
    if not drop_invalid:
        first = columns[0]
        also = f" (also in {', '.join(columns[1:])})" if len(columns) > 1 else ""
        raise DataError(
            f"{rows.source}: column '{first}': NaN/inf or empty value in {rows.lines(invalid[first])}{also}; "
            f"fix the file or pass --drop-invalid (drop_invalid=True) to drop these rows"
        )
    kept = np.flatnonzero(~bad)
    notes.append(
        f"{rows.source}: dropped {int(bad.sum())} rows with NaN/inf ({rows.lines(bad)}; "
        f"columns {', '.join(columns)}); each dropped block starts a new segment"
    )
    rows.kept = kept
    segment = np.concatenate([[0], np.cumsum(np.diff(kept) > 1)]).astype(np.int64) if kept.size else kept
    return {k: v[kept] for k, v in values.items()}, segment


def _check_values(values: dict[str, np.ndarray], rows: _Rows, notes: list[str]) -> None:
    """Units and ranges of vel, gear, brk and acc (clips sensor noise in place)."""
    if values["vel"].size == 0:
        return
    _check_speed(values, rows, notes)
    if "gear" in values:
        _check_gear(values["gear"], rows)
    if "brk" in values:
        _check_brake(values, rows)
    _check_magnitudes(values, rows)
    big = np.abs(values["acc"]) > ACC_TRANSIENT
    if big.any():
        notes.append(
            f"{rows.source}: column 'acc': |acc| > {ACC_TRANSIENT:g} m/s^2 in {rows.lines(big)}, "
            f"max {np.abs(values['acc']).max():.4g} m/s^2; kept as is (a filter start-up transient looks like this)"
        )


def _check_magnitudes(values: dict[str, np.ndarray], rows: _Rows) -> None:
    """Refuse values no drive log can hold (they would dominate every statistic and the fit)."""
    for name, v in values.items():
        if name == "acc":
            limit, why = MAX_ACC_MPS2, "m/s^2 (about 10 g, no road vehicle accelerates like that: check the unit)"
        elif name == "alt":
            limit, why = MAX_ALTITUDE_M, "m (not a road altitude in m: feet? a projected coordinate?)"
        elif name in ALT_WINDOW_COLUMNS:
            limit, why = MAX_ALT_WINDOW_M, "m (not a local altitude window relative to the current point)"
        elif name in ("trq", "brk") or name.startswith(TRUTH_PREFIX):
            limit, why = MAX_ABS_VALUE, "(any unit: an implausibly large value, most likely a corrupted field)"
        else:  # time, vel and gear have their own rules
            continue
        huge = np.abs(v) > limit
        if huge.any():
            worst = float(v[huge][np.argmax(np.abs(v[huge]))])
            raise DataError(
                f"{rows.source}: column '{name}': |value| above {limit:g} {why} in {rows.lines(huge)}, "
                f"largest {worst:.4g}; fix or remove these rows"
            )


def _check_speed(values: dict[str, np.ndarray], rows: _Rows, notes: list[str]) -> None:
    vel = values["vel"]
    fast = vel > MAX_SPEED_MPS
    if fast.any():
        raise DataError(
            f"{rows.source}: column 'vel': speed above {MAX_SPEED_MPS:g} m/s in {rows.lines(fast)}, "
            f"max {vel.max():.4g}: looks like km/h; state the unit with --columns vel=<file column>:kmh"
        )
    reverse = vel < -NEGATIVE_SPEED_NOISE
    if reverse.any():
        raise DataError(
            f"{rows.source}: column 'vel': negative speed below -{NEGATIVE_SPEED_NOISE:g} m/s in "
            f"{rows.lines(reverse)}, min {vel.min():.4g}; the model needs forward speed >= 0"
        )
    noise = vel < 0
    if noise.any():
        notes.append(
            f"{rows.source}: column 'vel': clipped small negative speed (>= -{NEGATIVE_SPEED_NOISE:g} m/s, "
            f"sensor noise) to 0 in {rows.lines(noise)}"
        )
        values["vel"] = np.maximum(vel, 0.0)


def _check_gear(gear: np.ndarray, rows: _Rows) -> None:
    fractional = np.abs(gear - np.round(gear)) > GEAR_INTEGER_TOL
    if fractional.any():
        raise DataError(
            f"{rows.source}: column 'gear': non-integer gear in {rows.lines(fractional)}, "
            f"first value {gear[fractional][0]:g}; gear must be an integer (0 = neutral)"
        )
    outside = (gear < 0) | (gear > MAX_GEAR)
    if outside.any():
        raise DataError(
            f"{rows.source}: column 'gear': gear outside 0..{MAX_GEAR} in {rows.lines(outside)}, "
            f"first value {int(gear[outside][0])}"
        )


def _check_brake(values: dict[str, np.ndarray], rows: _Rows) -> None:
    brk = values["brk"]
    tol = max(1e-6 * float(np.abs(brk).max()), 1e-9)
    negative = brk < -tol
    if negative.any():
        raise DataError(
            f"{rows.source}: column 'brk': negative brake command in {rows.lines(negative)}, "
            f"min {brk.min():.4g}; the brake signal must be >= 0"
        )
    values["brk"] = np.maximum(brk, 0.0)  # rounding noise within the tolerance


def _check_units(values: dict[str, np.ndarray], segment: np.ndarray, rows: _Rows) -> None:
    """Refuse a speed (or acceleration) column whose unit disagrees with the other one.

    Over one-second windows of motion the speed change must match the mean acceleration: a slope of
    dv/dt against acc near 3.6 means vel is in km/h, near 9.81 that acc is in g (a correlation above
    0.9 is required, so noisy or unrelated signals are left alone).
    """
    v, a = values["vel"], values["acc"]
    t = values["time"] if "time" in values and v.size > 1 else np.arange(v.size) * DT
    step = np.diff(t, append=t[-1] + DT) if v.size else np.zeros(0)
    n = max(int(round(UNIT_WINDOW * DT / float(np.median(step)))), 1) if v.size else UNIT_WINDOW
    if v.size <= n + UNIT_MIN_WINDOWS or segment.size != v.size:
        return
    k = np.arange(v.size - n)
    ok = (segment[k] == segment[k + n]) & (v[k] > 1.0) & (v[k + n] > 1.0)
    if int(ok.sum()) < UNIT_MIN_WINDOWS:
        return
    csum = np.concatenate(([0.0], np.cumsum(a * step)))  # the left Riemann integral of acc, in the file's time
    span = t[k + n] - t[k]
    x = ((csum[k + n] - csum[k]) / span)[ok]
    y = ((v[k + n] - v[k]) / span)[ok]
    x, y = x - x.mean(), y - y.mean()
    sxx, syy = float(x @ x), float(y @ y)
    if not (sxx > 0.0 and syy > 0.0):
        return
    slope, corr = float(x @ y) / sxx, float(x @ y) / np.sqrt(sxx * syy)
    if corr < UNIT_MIN_CORRELATION:
        return
    for lo, hi, column, diagnosis in UNIT_BANDS:
        if lo <= slope <= hi:
            used = np.zeros(v.size, dtype=bool)
            used[k[ok]] = True
            raise DataError(
                f"{rows.source}: column '{column}': the speed changes {slope:.3g} x as fast as the integral of "
                f"'acc' (correlation {corr:.2f}, one-second windows of motion in {rows.lines(used)}); "
                f"{diagnosis}"
            )


def _check_time(values: dict[str, np.ndarray], segment: np.ndarray, rows: _Rows,
                notes: list[str]) -> tuple[np.ndarray, bool]:
    """Check a timed file's clock (docs/data.md, "Rates"); return its segments and whether it needs `_regrid`.

    Time must increase strictly. The median step gives the file's rate, which must lie in 5-200 Hz. A step
    longer than SEGMENT_GAP_FACTOR median steps starts a new segment. A 20 Hz file with regular steps is
    used as is; any other is brought onto the grid.
    """
    if "time" not in values or values["time"].size < 2:
        return segment, False
    t = values["time"]
    step = np.diff(t)
    backwards = np.concatenate([[False], step <= 0])
    if backwards.any():
        raise DataError(
            f"{rows.source}: column 'time': not strictly increasing (duplicate or unsorted time) in "
            f"{rows.lines(backwards)}; sort the file and remove duplicate rows"
        )
    if t[0] > EPOCH_S:
        notes.append(f"{rows.source}: column 'time': absolute time (starts at {t[0]:.6g} s, epoch seconds); "
                     "the time origin is dropped")
    inner = segment[1:] == segment[:-1]
    if not inner.any():
        return segment, False
    median = float(np.median(step[inner]))
    _check_rate(median, step, inner, rows)
    cut = np.concatenate([[False], inner & (step > SEGMENT_GAP_FACTOR * median)])
    if cut.any():
        notes.append(
            f"{rows.source}: column 'time': gap(s) longer than {SEGMENT_GAP_FACTOR:g} sample steps "
            f"({SEGMENT_GAP_FACTOR * median:.4g} s) in {rows.lines(cut)} (the rows after each gap), longest "
            f"{step[cut[1:]].max():.4g} s; each starts a new segment"
        )
        segment = segment + np.cumsum(cut)
        inner = segment[1:] == segment[:-1]
    on_rate = abs(median / DT - 1.0) <= RATE_TOLERANCE
    regular = bool(np.all(np.abs(step[inner] / DT - 1.0) <= JITTER_TOLERANCE))
    return segment, not (on_rate and regular)


def _regrid(values: dict[str, np.ndarray], segment: np.ndarray, rows: _Rows,
            notes: list[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Resample every segment onto the 20 Hz grid (anti-aliased when the rate differs), with a note."""
    t = values["time"]
    step = np.diff(t)
    inner = segment[1:] == segment[:-1]
    median = float(np.median(step[inner])) if inner.any() else DT
    on_rate = abs(median / DT - 1.0) <= RATE_TOLERANCE
    bridged = inner & (step > GAP_FACTOR * median)
    out, out_segment = _resample(values, segment)
    what = "resampled (anti-aliased polyphase FIR)" if not on_rate else "interpolated"
    extra = f", bridged {int(bridged.sum())} short gap(s) up to {step[bridged].max():.4g} s" if bridged.any() else ""
    jitter = float(np.max(np.abs(step[inner] / median - 1.0))) if inner.any() else 0.0
    notes.append(
        f"{rows.source}: column 'time': {what} {t.size} rows at {1.0 / median:.4g} Hz (median step {median:.4g} s, "
        f"steps within +-{jitter:.0%}) onto the {SAMPLE_RATE_HZ:g} Hz grid -> {out_segment.size} rows{extra}"
    )
    return out, out_segment


def _check_rate(median: float, step: np.ndarray, inner: np.ndarray, rows: _Rows) -> None:
    rate = 1.0 / median
    if MIN_RATE_HZ * (1.0 - RATE_TOLERANCE) <= rate <= MAX_RATE_HZ * (1.0 + RATE_TOLERANCE):
        return
    hint = ""
    for unit, factor in (("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        if MIN_RATE_HZ <= 1.0 / (median * factor) <= MAX_RATE_HZ:
            hint = (f"; median step {median:.4g} looks like {'milliseconds' if unit == 'ms' else unit}: state the unit "
                    f"with --columns time=<file column>:{unit}")
            break
    off = np.concatenate([[False], inner & ((step > 1.0 / MIN_RATE_HZ) | (step < 1.0 / MAX_RATE_HZ))])
    raise DataError(
        f"{rows.source}: column 'time': sample rate {rate:.4g} Hz (median step {median:.4g} s) is outside the "
        f"accepted {MIN_RATE_HZ:g}-{MAX_RATE_HZ:g} Hz, steps in {rows.lines(off)}{hint}"
    )


def _resample(values: dict[str, np.ndarray], segment: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Each segment onto t0 + k*DT (`resample.resample_segment`); brake and speed stay >= 0."""
    t = values["time"]
    starts = np.flatnonzero(np.concatenate([[True], segment[1:] != segment[:-1]]))
    ends = np.concatenate([starts[1:], [t.size]])
    parts: dict[str, list[np.ndarray]] = {k: [] for k in values}
    segs: list[np.ndarray] = []
    for a, b in zip(starts, ends):
        ts = t[a:b]
        n, out = resample_segment(ts, {k: v[a:b] for k, v in values.items() if k != "time"}, DT)
        out["time"] = ts[0] + DT * np.arange(n)
        for k in values:
            parts[k].append(out[k])
        segs.append(np.full(n, segment[a], dtype=np.int64))
    res = {k: np.concatenate(v) for k, v in parts.items()}
    for name in ("vel", "brk"):  # the filter's ringing must not create reverse speed or negative braking
        if name in res:
            res[name] = np.maximum(res[name], 0.0)
    return res, np.concatenate(segs)


def _build_frame(values: dict[str, np.ndarray], segment: np.ndarray) -> pd.DataFrame:
    """The output columns in contract order; time is added by `_concat`."""
    order = [c for c in ("vel", "trq", "brk", "gear", "acc", "alt", "rpm", *ALT_WINDOW_COLUMNS) if c in values]
    order += [c for c in values if c.startswith(TRUTH_PREFIX)]
    data: dict[str, np.ndarray] = {c: values[c].astype(np.float64) for c in order}
    if "gear" in data:
        data["gear"] = np.round(values["gear"]).astype(np.int64)
    _, local = np.unique(segment, return_inverse=True)
    data["segment"] = local.astype(np.int64)
    return pd.DataFrame(data)
