"""Read one CSV file's text: find the header line, the delimiter and the decimal mark, read the numbers.

Nothing here judges values: `checks.py` and `clock.py` do that on the arrays `to_numeric` returns.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .columns import label
from .schema import DataError, first_rows

_DELIMITERS = (",", ";", "\t")
NAN_TOKENS = frozenset({"", "nan", "+nan", "-nan", "na", "n/a", "#n/a", "null", "none", "nat"})
ENCODINGS = ("utf-8-sig", "latin-1")  # latin-1 decodes any byte string: the last resort


@dataclass(frozen=True)
class Header:
    names: list[str]  # as written in the file (whitespace stripped)
    skip: int  # physical lines up to and including the header line
    sep: str
    decimal: str


def sniff(path: Path, encoding: str) -> Header:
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
    return Header(names, skip, sep, decimal)


def _looks_numeric(line: str) -> bool:
    """True when the first field of a line is a number (a data line, not a header)."""
    sep = max(_DELIMITERS, key=line.count)
    first = line.strip(" \t\r\n\ufeff").split(sep)[0].strip().strip("\"'")
    try:
        float(first.replace(",", ".") if sep != "," else first)
    except ValueError:
        return False
    return True


def read_table(path: Path, encoding: str, header: Header, selected: dict[str, int]) -> pd.DataFrame:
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


def to_numeric(src: str, raw: pd.DataFrame, header: Header, selected: dict[str, int]) -> dict[str, np.ndarray]:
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
        bad = (num.isna() & text.notna() & ~text.str.lower().isin(NAN_TOKENS)).to_numpy(dtype=bool)
        if bad.any():
            first = text[bad].iloc[0]
            raise DataError(
                f"{src}: column {label(canon, header.names[pos])}: non-numeric text in "
                f"{first_rows(bad, offset=header.skip + 1)}; first bad value {first!r}"
            )
        values[canon] = num.to_numpy(dtype=np.float64, na_value=np.nan)
    return values


def strip_trailing_blank(values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Drop trailing rows without any value (trailing blank lines)."""
    filled = ~np.column_stack([np.isnan(v) for v in values.values()]).all(axis=1)
    end = int(np.flatnonzero(filled)[-1]) + 1 if filled.any() else 0
    return {k: v[:end] for k, v in values.items()}
