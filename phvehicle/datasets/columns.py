"""Map a file's columns onto the contract's canonical names: the `--columns` map, header matching, units.

`parse_column_map` reads the user's `--columns` text; `select_columns` finds each canonical (and `true_*`)
column in a header and reads its unit (stated, written in the header, or SI assumed). The contract is in
`docs/data.md`.
"""

from __future__ import annotations

import unicodedata
from dataclasses import replace

from . import units
from .schema import ALT_WINDOW_COLUMNS, GENERIC_COLUMNS, TRUTH_COLUMNS, TRUTH_PREFIX, DataError

NONE = "none"  # the value of a `--columns` entry that declares a contract column absent
# `--columns acc=-ax`: the file column negated (an axis mounted backwards, deceleration logged as positive)
NEGATABLE = ("vel", "trq", "brk", "alt", "acc", "rpm")
CANONICAL_COLUMNS: tuple[str, ...] = (*GENERIC_COLUMNS, *ALT_WINDOW_COLUMNS)
_SHOWN_COLUMNS = 30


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
    return check_column_map(out)


def check_column_map(columns: dict[str, str]) -> dict[str, str]:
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
    sources = [fold_name(units.split_stated_unit(v)[0]) for v in out.values() if v != NONE]
    twice = sorted({s for s in sources if sources.count(s) > 1})
    if twice:
        raise DataError(f"--columns: file column '{twice[0]}' is mapped to more than one canonical name")
    return out


def trim_name(name: str) -> str:
    """NFC, no surrounding whitespace/quotes/BOM."""
    return unicodedata.normalize("NFC", str(name)).strip().strip("\ufeff\"'").strip()


def fold_name(name: str) -> str:
    """Header-name normal form: trimmed and case-folded."""
    return trim_name(name).casefold()


def label(canon: str, name: str) -> str:
    return f"'{canon}'" if fold_name(name) == canon else f"'{canon}' (file column '{name}')"


def select_columns(src: str, names: list[str], colmap: dict[str, str]
                    ) -> tuple[str, dict[str, int], list[units.Conversion]]:
    """Decide the format, map canonical (and `true_*`) names to header positions and read their units.

    A mapped file column matches a header name exactly or, failing that, the header name without its unit
    (`vel=Velocity` finds `Velocity [km/h]`); an unmapped canonical name matches the same way (`vel [km/h]`).
    """
    norm = [fold_name(n) for n in names]
    bare = [fold_name(units.split_header_unit(trim_name(n))[0]) for n in names]

    def match(want: str) -> list[int]:
        want = fold_name(want)
        return [i for i, n in enumerate(norm) if n == want] or [i for i, n in enumerate(bare) if n == want]

    selected: dict[str, int] = {}
    stated: dict[str, str | None] = {}
    negated: set[str] = set()
    for canon, value in colmap.items():  # mapped columns first: they claim their file columns
        if value == NONE:
            continue
        hits, unit = match(value), None
        if not hits and value.startswith("-"):  # '-ax' is the column 'ax' negated (unless a column is named '-ax')
            if canon not in NEGATABLE:
                raise DataError(f"--columns '{canon}={value}': '{canon}' cannot be negated (a leading '-' negates "
                                f"{', '.join(NEGATABLE)})")
            value = value[1:].strip()
            negated.add(canon)
            hits = match(value)
        if not hits:  # 'Speed:kmh' is the column 'Speed' in km/h (unless a column is named 'Speed:kmh')
            name, unit = units.split_stated_unit(value)
            hits = match(name) if unit is not None else []
            if not hits:
                raise DataError(
                    f"{src}: column '{name if unit is not None else value}' given for '{canon}' in --columns is not "
                    f"in the file; columns found: {_shown(names)}"
                )
        if len(hits) > 1:
            raise DataError(f"{src}: column '{trim_name(names[hits[0]])}' appears {len(hits)} times in the header")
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
            selected.setdefault(known.get(n, TRUTH_PREFIX + trim_name(names[i])[len(TRUTH_PREFIX):]), i)
    fmt = "benchmark" if all(c in selected for c in ALT_WINDOW_COLUMNS) else "generic"
    drop = ("alt",) if fmt == "benchmark" else ALT_WINDOW_COLUMNS
    selected = {k: v for k, v in selected.items() if k not in drop}
    _require(src, fmt, selected, colmap, names)
    conversions = [_conversion(src, c, names[i], stated.get(c), c in negated) for c, i in selected.items()
                   if c in GENERIC_COLUMNS and c != "gear"]
    return fmt, selected, conversions


def _conversion(src: str, column: str, file_column: str, stated: str | None, negated: bool = False) -> units.Conversion:
    """The unit of one selected column: stated in --columns, else written in the header, else SI assumed;
    `negated` (--columns '<column>=-<file column>') multiplies the factor by -1."""
    conv = _unit_conversion(src, column, file_column, stated)
    return replace(conv, factor=-conv.factor, negated=True) if negated else conv


def _unit_conversion(src: str, column: str, file_column: str, stated: str | None) -> units.Conversion:
    """The column's unit and its factor to SI."""
    name = trim_name(file_column)
    header = units.split_header_unit(name)[1]
    where = f"{src}: column {label(column, file_column)}"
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
