"""Read one CSV file's text: find the header line, the delimiter and the decimal mark, read the numbers.

Loggers write more than a header: a metadata preamble before it (MoTeC, AiM: `"Venue","Putnam"`), a units
row under it (`"s","km/h",...`), blank lines before the data. `sniff` finds the header and the first data
line (docs/data.md, "File format"). Nothing here judges values: `checks.py` and `clock.py` do that on the
arrays `to_numeric` returns.
"""

from __future__ import annotations

import csv
import itertools
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd

from . import units
from .clock import ACCEPTED_STAMPS, parse_stamps, stamp_format
from .columns import label
from .compressed import compression, open_text
from .schema import DataError, first_rows

_DELIMITERS = (",", ";", "\t")
# a lone dash is a logger app's "no reading" in a data row (Torque Pro writes "-"), and "no unit" in a units row
DASHES = frozenset({"-", "--"})
NAN_TOKENS = frozenset({"", "nan", "+nan", "-nan", "na", "n/a", "#n/a", "null", "none", "nat"}) | DASHES
ENCODINGS = ("utf-8-sig", "latin-1")  # latin-1 decodes any byte string: the last resort
HEAD_LINES = 2000  # a preamble and header are looked for in this many first lines
BLOCK = 3  # the data starts at a data line followed by this many more (blank lines between them allowed)
MAX_UNIT_CHARS = 16  # an entry of a units row is short ('km/h', 'm/s/s', '1/min')
# A data row may hold a few short status codes among its numbers (a gear letter 'N', 'ON'/'OFF'); a header
# or units row is mostly text
MAX_CODE_CHARS = 3
MAX_CODE_SHARE = 0.25
# units of logger channels that pass through (commands, temperatures, ...): they mark a units row too
OTHER_UNITS = frozenset({"%", "rpm", "1/min", "nm", "n.m", "n m", "kpa", "mpa", "pa", "bar", "mbar", "psi", "deg",
                         "°", "°c", "degc", "°f", "v", "mv", "a", "hz", "n", "kn", "kw", "w", "l", "l/h", "lambda",
                         "rad", "rad/s", "deg/s", "°/s", "kg", "mm", "cm", "bit", "raw", "user"})
# a units-row entry naming a clock format, not a unit ('hh:mm:ss.sss', 'UTC'): the column keeps its name
_CLOCK_UNIT = re.compile(r"(?i)utc|gmt|local(?:\s*time)?|[hmsdy]{1,4}(?:[:. -][hmsdy]{1,4})+")  # not '/': m/s
_STAMP_FIELD = re.compile(r"(?:\d{4}-\d{2}-\d{2}[T ])?\d{1,2}:\d{2}(?::\d{2}(?:[.,]\d+)?)?"
                          r"\s*(?:Z|[+-]\d{2}(?::?\d{2})?)?"
                          r"|\d{1,4}[-/.][A-Za-z0-9]{2,9}[-/.]\d{2,4}[ T]\d{1,2}:\d{2}(?::\d{2}(?:[.,]\d+)?)?")


@dataclass(frozen=True)
class Header:
    names: list[str]  # as written in the file (whitespace stripped), with a units row's unit appended
    skip: int  # physical lines before the first data row (the header, a units row, blank lines after them)
    sep: str
    decimal: str
    line: int = 0  # physical line of the header (0: same as `skip`)
    conflicts: dict[int, str] = field(default_factory=dict)  # position -> message: header and units row disagree
    from_units_row: dict[int, str] = field(default_factory=dict)  # position -> the name as written, unit appended
    notes: tuple[str, ...] = ()

    @property
    def header_line(self) -> int:
        return self.line or self.skip


def sniff(path: Path, encoding: str) -> Header:
    """Find the header line, the delimiter, the decimal mark and the first data line.

    Leading blank lines are skipped. Lines starting with `#` before the data are comments, except the
    last one when the next line already holds numbers: then it is the header (`# time(s),x(m),...`).
    When the line after the first header candidate holds no data, a preamble or a units row is looked for
    (`_find_header`).
    """
    header, after, hashed = _first_line_header(path, encoding)
    if hashed:
        return header
    following = next((s for s in after if s.strip(" \t\r\n")), None)
    if following is None or _kind(_fields(following, header.sep), header.sep) in ("data", "empty"):
        return header
    return _find_header(path, encoding, header) or header


def _first_line_header(path: Path, encoding: str) -> tuple[Header, list[str], bool]:
    """The first non-comment line as the header, the 20 lines after it, and whether it was a `#` line."""
    with open_text(path, encoding) as fh:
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
        hashed = comment is not None and (not line or _looks_numeric(line))
        if hashed:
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
    return Header(names, skip, sep, decimal), sample, hashed


def _find_header(path: Path, encoding: str, first: Header) -> Header | None:
    """A header after a preamble, or with a units row under it; None when the first line's reading stands.

    The data block starts at the first data line (every field a number, a time stamp or missing) followed by
    BLOCK more. Walking back from it over blank lines: a text line directly under a text line that names
    at least as many columns as the data rows hold, and whose entries are units, is a units row under that
    header; otherwise the nearest text line naming that many columns is the header. Lines before the header
    are a preamble.
    """
    with open_text(path, encoding) as fh:
        head = [s.lstrip("\ufeff") if i == 0 else s for i, s in enumerate(itertools.islice(fh, HEAD_LINES))]
    start = first.skip - 1  # index of the first header candidate
    for sep in dict.fromkeys((first.sep, *_DELIMITERS)):
        block, found = _search(path, head, start, sep)
        if block:  # this delimiter splits a data block: its header, or None when the first line stands
            return found
    return None


def _search(path: Path, head: list[str], start: int, sep: str) -> tuple[bool, Header | None]:
    """(whether `sep` splits a data block, the header found above it or None)."""
    rows = [_fields(s, sep) if s.strip(" \t\r\n") else None for s in head]
    kinds = [None if r is None else _kind(r, sep) for r in rows]
    data = next((i for i in range(start + 1, len(head)) if _block_starts(kinds, i)), None)
    if data is None:
        return False, None
    width = max(_width(rows[i]) for i in range(data, min(data + 20, len(head))) if kinds[i] == "data")
    names_at, units_at = _locate(rows, kinds, start, data, width)
    if names_at is None or (names_at == start and units_at is None):
        return True, None
    below = units_at if units_at is not None else names_at
    first_data = data if units_at is not None else next(i for i in range(below + 1, len(head)) if rows[i] is not None)
    names = [n.strip() for n in rows[names_at]]
    notes, conflicts, merged = [], {}, []
    if names_at > start:
        shown = ",".join(f for f in rows[start] if f.strip())
        shown = shown if len(shown) <= 60 else shown[:57] + "..."
        notes.append(f"{path}: {_span(start + 1, names_at)} before the header (line {names_at + 1}): a "
                     f"preamble, not data: ignored (first: '{shown}')")
    if units_at is not None:
        written = names
        names, conflicts, merged = _apply_units_row(path, names, rows[units_at], names_at + 1, units_at + 1)
        shown = ", ".join(names[i] for i in merged[:8]) + (f" (+{len(merged) - 8} more)" if len(merged) > 8 else "")
        notes.append(f"{path}: line {units_at + 1} under the header is a units row, read as the columns' units: "
                     f"{shown or 'none'}")
        between = [i for i in range(units_at + 1, data) if rows[i] is not None]
        if between:
            shown = ",".join(f for f in rows[between[0]] if f)
            shown = shown if len(shown) <= 60 else shown[:57] + "..."
            notes.append(f"{path}: {_span(between[0] + 1, between[-1] + 1)} between the units row and the data: "
                         f"text, not data: ignored (first: '{shown}')")
    sample = head[first_data:first_data + 20]
    decimal = "," if sep != "," and any("," in s for s in sample) else "."
    from_row = {i: written[i] for i in merged} if units_at is not None else {}
    return True, Header(names, first_data, sep, decimal, names_at + 1, conflicts, from_row, tuple(notes))


def _span(first: int, last: int) -> str:
    return f"line {first}" if first == last else f"lines {first}-{last}"


def _locate(rows: list[list[str] | None], kinds: list[str | None], start: int, data: int, width: int
            ) -> tuple[int | None, int | None]:
    """(header, units row) line indices above the data line `data`; either may be None.

    In the text and blank lines directly above the data, the nearest header line with a units row under it
    wins (text rows between the units row and the data, like a RaceChrono channel-source row, are then
    skipped). Otherwise the nearest text line naming `width` columns is the header.
    """
    j = data - 1
    while j > start and kinds[j] in (None, "text"):
        if kinds[j] == "text" and kinds[j - 1] == "text" and _names_columns(rows[j - 1], width) \
                and _is_units_row(rows[j]):
            return j - 1, j
        j -= 1
    for j in range(data - 1, start - 1, -1):
        if kinds[j] == "text" and _names_columns(rows[j], width):
            return j, None
    return None, None


def _fields(line: str, sep: str) -> list[str]:
    return [f.strip() for f in next(csv.reader([line.strip("\r\n")], delimiter=sep), [])]


def _number(text: str, sep: str) -> bool:
    try:
        float(text.replace(",", ".") if sep != "," else text)
    except ValueError:
        return False
    return "_" not in text


def _kind(fields: list[str], sep: str) -> str:
    """'data' (numbers, time stamps, missing, and a few status codes), 'empty' (only missing), 'text' (no
    number, no missing token) or 'mixed'."""
    num = text = missing = 0
    codes = True
    for f in fields:
        if not f or f in DASHES:  # a dash marks a data row's missing value and a units row's "no unit"
            continue
        if f.casefold() in NAN_TOKENS:
            missing += 1
        elif _number(f, sep) or _STAMP_FIELD.fullmatch(f):
            num += 1
        else:
            text += 1
            codes = codes and len(f) <= MAX_CODE_CHARS
    if not text:
        return "data" if num else "empty"
    if codes and MAX_CODE_SHARE * (num + text) >= text and num:  # a gear letter 'N', a status 'ON' among numbers
        return "data"
    return "text" if not num and not missing else "mixed"


def _block_starts(kinds: list[str | None], i: int) -> bool:
    if kinds[i] != "data":
        return False
    after = [k for k in kinds[i + 1:] if k is not None][:BLOCK]
    return all(k in ("data", "empty") for k in after)


def _width(fields: list[str]) -> int:
    """Fields up to the last non-empty one."""
    return max((i + 1 for i, f in enumerate(fields) if f), default=0)


def _names_columns(fields: list[str], width: int) -> bool:
    """A header names (at least half of) as many columns as the data rows hold."""
    named = sum(1 for f in fields if f)
    return len(fields) >= width and named >= max(2, (width + 1) // 2) and not fields[0].startswith("#")


def _unit_text(entry: str) -> str:
    """A units-row entry without surrounding brackets; '' for no unit ('-', a clock format like 'hh:mm:ss')."""
    entry = entry.strip()
    if len(entry) > 2 and entry[0] + entry[-1] in ("[]", "()", "{}"):
        entry = entry[1:-1].strip()
    if entry in ("-", "--", "—") or _CLOCK_UNIT.fullmatch(entry) or any(c in entry for c in "[](){}"):
        return ""
    return entry


def _known_unit(text: str) -> bool:
    return units.lookup(text) is not None or units.normalise_unit(text) in OTHER_UNITS


def _is_units_row(fields: list[str]) -> bool:
    entries = [_unit_text(f) for f in fields if f]
    known = [e for e in entries if _known_unit(e)]
    return 2 * len(known) >= len(entries) > 0 and all(len(f) <= MAX_UNIT_CHARS for f in fields)


def _apply_units_row(path: Path, names: list[str], row: list[str], header_line: int, units_line: int
                     ) -> tuple[list[str], dict[int, str], list[int]]:
    """'Speed' over 'km/h' -> 'Speed [km/h]', as if the header said so; a differing unit in the name is a conflict."""
    out, conflicts, merged = list(names), {}, []
    for pos, (name, entry) in enumerate(zip(names, row)):
        unit = _unit_text(entry)
        if not unit or not name:
            continue
        written = units.split_header_unit(name)[1]
        if written is None:  # a last word that is a unit of the same quantity ('speed_kmh' over 'm/s')
            word = name.replace("_", " ").split()[-1]
            uw, uu = units.lookup(word), units.lookup(unit)
            written = word if uw is not None and uu is not None and uw.quantity == uu.quantity else None
        if written is not None and (_known_unit(written) or not _known_unit(unit)):
            # the name's own unit stands ('Timestamp (s)' over 'unix time'); two physical units must agree
            if None not in (units.lookup(written), units.lookup(unit)) and units.lookup(written) != units.lookup(unit):
                bare = units.split_header_unit(name)[0]
                conflicts[pos] = (f"{path}: column '{name}' (header line {header_line}) says '{written}' in its name, "
                                  f"but the units row (line {units_line}) says '{entry}'; correct one of them, or "
                                  f"state the unit with --columns <canonical>={bare}:<unit>")
            continue
        out[pos] = f"{name} [{unit}]"
        merged.append(pos)
    return out, conflicts, merged


def _looks_numeric(line: str) -> bool:
    """True when the first field of a line is a number or a time stamp (a data line, not a header)."""
    sep = max(_DELIMITERS, key=line.count)
    first = line.strip(" \t\r\n\ufeff").split(sep)[0].strip().strip("\"'")
    try:
        float(first.replace(",", ".") if sep != "," else first)
    except ValueError:
        return bool(_STAMP_FIELD.fullmatch(first))
    return True


def apply_units_row(header: Header, selected: dict[str, int], conversions: list[units.Conversion]
                    ) -> list[units.Conversion]:
    """Say where a selected column's unit came from; a header name and units row that disagree are an error,
    unless --columns states the unit."""
    stated = {c.column for c in conversions if c.source == "--columns"}
    for canon, pos in selected.items():
        if pos in header.conflicts and canon not in stated:
            raise DataError(header.conflicts[pos].replace("<canonical>", canon))
    out = []
    for conv in conversions:
        pos = selected[conv.column]
        if pos in header.from_units_row and conv.source == "header":
            conv = replace(conv, file_column=header.from_units_row[pos], source="units row")
        out.append(conv)
    return out


def read_table(path: Path, encoding: str, header: Header, selected: dict[str, int]) -> pd.DataFrame:
    """Read the data lines; blank lines are kept as rows so that row i is CSV line header.skip + 1 + i.

    After a preamble or a units row, pandas starts at the first data line itself: its `skiprows` counts
    records, and a quoted field spanning lines in a preamble would shift every row by one.
    """
    width = len(header.names)
    options = dict(sep=header.sep, decimal=header.decimal, header=None, names=[f"c{i}" for i in range(width)],
                   usecols=[f"c{i}" for i in sorted(set(selected.values()))], skip_blank_lines=False,
                   skipinitialspace=True, index_col=False, engine="c")
    try:
        if not header.line and compression(path) is None:
            return pd.read_csv(path, skiprows=header.skip, encoding=encoding, compression=None, **options)
        with open_text(path, encoding) as fh:
            for _ in range(header.skip):
                fh.readline()
            return pd.read_csv(fh, **options)
    except pd.errors.ParserError as exc:
        where = f"header line {header.skip}" if header.header_line == header.skip else \
            f"line {header.skip} (header line {header.header_line})"
        raise DataError(f"{path}: malformed CSV after {where} (pandas: {exc})") from exc


def to_numeric(src: str, raw: pd.DataFrame, header: Header, selected: dict[str, int],
               notes: list[str] | None = None) -> dict[str, np.ndarray]:
    """Selected columns as float64 arrays; text that is not a number raises DataError.

    A `time` column of text time stamps is read as seconds from its first sample (`clock.parse_stamps`,
    with a note).
    """
    values: dict[str, np.ndarray] = {}
    for canon, pos in selected.items():
        col = raw[f"c{pos}"]
        if pd.api.types.is_numeric_dtype(col):
            values[canon] = col.to_numpy(dtype=np.float64)
            continue
        text, present = _text(col)
        if canon == "time" and is_stamp_column(raw, pos):
            where = f"{src}: column {label(canon, header.names[pos])}"
            values[canon] = parse_stamps(text, present, where, header.skip + 1, [] if notes is None else notes)
            continue
        if canon == "gear":
            text = _gear_letters(text, f"{src}: column {label(canon, header.names[pos])}", notes)
        if header.sep != ",":
            text = text.str.replace(",", ".", regex=False)
        num = pd.to_numeric(text, errors="coerce")
        bad = (num.isna() & text.notna() & ~text.str.lower().isin(NAN_TOKENS)).to_numpy(dtype=bool)
        if bad.any():
            first = text[bad].iloc[0]
            hint = {"time": f"; a time column holds numbers or text time stamps: {ACCEPTED_STAMPS}",
                    "gear": GEAR_TEXT_HINT}.get(canon, "")
            raise DataError(
                f"{src}: column {label(canon, header.names[pos])}: non-numeric text in "
                f"{first_rows(bad, offset=header.skip + 1)}; first bad value {first!r}{hint}"
            )
        values[canon] = num.to_numpy(dtype=np.float64, na_value=np.nan)
    return values


# Gear letters of a transmission's position signal: park and neutral carry no gear (0), reverse is the
# reverse code that `checks.drop_reverse` drops. A drive position (D, S, M) names no gear ratio.
GEAR_LETTERS = {"n": "0", "p": "0", "r": "-1"}
GEAR_TEXT_HINT = ("; a gear column holds integers (0 = neutral, -1 = reverse) or the letters N, P (neutral) and R "
                  "(reverse); a drive position such as 'D' names no gear: map a gear-number column, derive gears "
                  "from engine speed (--columns rpm=<file column>) or declare gear=none")


def _gear_letters(text: pd.Series, where: str, notes: list[str] | None) -> pd.Series:
    """N and P read as 0, R as -1 (GEAR_LETTERS), with a note; anything else is left for the numeric check."""
    key = text.str.casefold()
    letters = key.isin(list(GEAR_LETTERS)).to_numpy(dtype=bool)
    if not letters.any():
        return text
    if notes is not None:
        found = ", ".join(sorted({str(t).upper() for t in text[letters]}))
        notes.append(f"{where}: gear letters {found} read as N, P -> 0 (neutral), R -> -1 (reverse, whose rows are "
                     f"dropped) in {int(letters.sum())} row(s)")
    return text.mask(letters, key.map(GEAR_LETTERS))


def _text(col: pd.Series) -> tuple[pd.Series, np.ndarray]:
    """A column as stripped text, and which of its rows hold a value (not a NaN token)."""
    text = col.astype("string").str.strip()
    return text, (text.notna() & ~text.str.lower().isin(NAN_TOKENS)).to_numpy(dtype=bool)


def is_stamp_column(raw: pd.DataFrame, pos: int) -> bool:
    """Whether file column `pos` holds text time stamps (its first value is one), not numbers."""
    col = raw[f"c{pos}"]
    if pd.api.types.is_numeric_dtype(col):
        return False
    for value in col:  # the first value, not the whole column: this runs on every load
        text = "" if pd.isna(value) else str(value).strip()
        if text and text.lower() not in NAN_TOKENS:
            return _is_stamp(text)
    return False


def stamp_conversions(src: str, raw: pd.DataFrame, header: Header, selected: dict[str, int],
                      conversions: list[units.Conversion], notes: list[str]) -> list[units.Conversion]:
    """A `time` column of text stamps is read in seconds (`clock.parse_stamps`), so no time unit applies to it:
    one stated with --columns is refused, one written in the header is not applied (with a note)."""
    if "time" not in selected or not is_stamp_column(raw, selected["time"]):
        return conversions
    where = f"{src}: column {label('time', header.names[selected['time']])}"
    out = []
    for conv in conversions:
        if conv.column == "time":
            if conv.source == "--columns":
                raise DataError(f"{where} holds text time stamps, read as seconds from their dates and times; the unit "
                                f"'{conv.unit}' stated with --columns applies to numbers only: drop ':{conv.unit}'")
            if conv.unit and conv.unit != "s" and conv.source != "assumed":
                notes.append(f"{where}: text time stamps, so the unit '{conv.unit}' in its name is not applied")
            conv = units.Conversion("time", conv.file_column, "text time stamps", "s", 1.0, "stamps")
        out.append(conv)
    return out


def _is_stamp(value: str) -> bool:
    try:
        return stamp_format(value) is not None
    except ValueError:  # ambiguous: parse_stamps says so
        return True


def strip_trailing_blank(values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop trailing rows without any value (trailing blank lines)."""
    filled = ~np.column_stack([np.isnan(v) for v in values.values()]).all(axis=1)
    end = int(np.flatnonzero(filled)[-1]) + 1 if filled.any() else 0
    return {k: v[:end] for k, v in values.items()}
