"""The registry of named corrupted files: each case's builder and what `inspect`, `fit` and `predict` must do.

docs/reliability.md's case table is printed from it (`python tests/corruptions.py`; a test checks the page).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd
import pytest

from clitools import CONTRACT, REPO, contract_frame, csv_text, simulated

DOC = REPO / "docs" / "reliability.md"

@dataclass(frozen=True)
class Accept:
    """Succeeds. `same`: loads to exactly the clean file's frame (and predicts the same CSV)."""

    same: bool = False
    note: str = ""  # a substring of one of the notes `inspect` prints

    def describe(self, command: str) -> str:
        if command == "fit":
            return "trains"
        text = "ok" + (", = clean" if self.same else "")
        return text + (f" (note: {self.note})" if self.note and command == "inspect" else "")


@dataclass(frozen=True)
class Reject:
    """Exit 2, one line naming the file, `column` and first `line` (None where not applicable)."""

    column: str | None
    line: int | None
    pattern: str = ""

    def describe(self, command: str = "") -> str:
        where = " ".join(x for x in (f"'{self.column}'" if self.column else "",
                                     f"line {self.line}" if self.line else "") if x)
        return "exit 2" + (f": {where}" if where else "")


@dataclass(frozen=True)
class Case:
    name: str
    group: str
    build: Callable[[pd.DataFrame], tuple[str | bytes, list[str]]]
    inspect: Accept | Reject
    fit: Accept | Reject | None = None  # None: as inspect
    predict: Accept | Reject | None = None

    def expect(self, command: str) -> Accept | Reject:
        return getattr(self, command) or self.inspect


def set_value(df: pd.DataFrame, rows, column: str, value) -> pd.DataFrame:
    out = df.astype({column: object}) if isinstance(value, str) else df.copy()
    if isinstance(value, float) and out[column].dtype.kind == "i":
        out = out.astype({column: float})
    out.loc[rows, column] = value
    return out


def plain(df: pd.DataFrame, args: list[str] | None = None) -> tuple[str, list[str]]:
    return csv_text(df), args or []


def with_header(df: pd.DataFrame, names: list[str], **kwargs) -> str:
    text = csv_text(df, **kwargs)
    return kwargs.get("sep", ",").join(names) + "\n" + text.split("\n", 1)[1]


def everything_at_once(df: pd.DataFrame) -> tuple[bytes, list[str]]:
    """`;` and decimal comma, BOM, odd and unicode header names, CRLF, extra columns, blank lines."""
    extra = df.assign(comment="ok", Breite=45.0)
    names = ['"Time"', " VEL ", "Trq", "Bremse_ß", "GEAR", "alt", "acc", "comment", "Breite"]
    cols = [*df.columns]
    order = [*cols, "comment", "Breite"]
    if len(order) != len(names):  # true_* columns of the simulator file are kept with their names
        names = names[:7] + cols[7:] + names[7:]
    text = "\n\n" + with_header(extra[order], names, sep=";", decimal=",") + "\n\n\n"
    return "\ufeff".encode() + text.replace("\n", "\r\n").encode(), ["--columns", "brk=bremse_ß"]


def _blank_line_inside(df: pd.DataFrame) -> tuple[str, list[str]]:
    lines = csv_text(df).split("\n")
    lines.insert(1001, "")  # after data row 999 (line 1001): the blank line is line 1002
    return "\n".join(lines), []


def _unsorted(df: pd.DataFrame) -> pd.DataFrame:
    out = df.copy()
    out.loc[200:209, "time"] = out.loc[200:209, "time"].to_numpy()[::-1]
    return out


def _constant(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(vel=10.0, trq=50.0, brk=0.0, gear=3, alt=300.0, acc=0.0)


def _held(df: pd.DataFrame, row: int, n: int) -> pd.DataFrame:
    """Rows row+1..row+n repeat row `row` (a logger that lost its bus); the time runs on."""
    out = df.copy()
    cols = [c for c in df.columns if c != "time"]
    out.loc[row + 1:row + n, cols] = df.loc[row, cols].to_numpy()
    return out


def _latin1(df: pd.DataFrame) -> tuple[bytes, list[str]]:
    return with_header(df, ["time", "Geschw_ü", *CONTRACT[2:]]).encode("latin-1"), ["--columns", "vel=geschw_ü"]


def _unicode_mapped(df: pd.DataFrame) -> tuple[str, list[str]]:
    names = ["Zeit_秒", "Geschwindigkeit_Ü", "Moment", "Bremse", "Gang", "Höhe", "Beschleunigung_ẍ"]
    cmap = "time=zeit_秒,vel=geschwindigkeit_ü,trq=moment,brk=bremse,gear=gang,alt=höhe,acc=beschleunigung_ẍ"
    return with_header(df, names), ["--columns", cmap]


def _unit_mps(df: pd.DataFrame, column: str, factor: float) -> pd.DataFrame:
    return df.assign(**{column: df[column] * factor})


def _stamped(df: pd.DataFrame) -> pd.DataFrame:
    """The time column as ISO 8601 text stamps."""
    when = pd.Timestamp("2023-08-15 14:32:01") + pd.to_timedelta(df["time"], unit="s")
    return df.assign(time=when.dt.strftime("%Y-%m-%dT%H:%M:%S.%f"))


def _jitter(df: pd.DataFrame) -> pd.DataFrame:
    return df.assign(time=df["time"] + np.random.default_rng(0).uniform(-5e-4, 5e-4, len(df)))


BRK_REQUIRED = Reject("brk", None, "brake channel")
GEAR7 = Reject("gear", 3002, r"\[7\]")
SHORT = Reject("vel", None, r"covers \d+\.\d+ km")

CASES: list[Case] = [
    # columns
    Case("missing column acc", "columns", lambda d: plain(d.drop(columns="acc")),
         Accept(note="the target acceleration is dv/dt from the speed")),
    Case("missing columns vel and trq", "columns", lambda d: plain(d.drop(columns=["vel", "trq"])),
         Reject("vel", None, r"missing required column\(s\) 'vel'.*'trq'")),
    Case("missing column brk", "columns", lambda d: plain(d.drop(columns="brk")),
         Accept(note="the brake channel is off"), Accept(), BRK_REQUIRED),
    Case("brk declared absent (--columns brk=none)", "columns",
         lambda d: plain(d.drop(columns="brk"), ["--columns", "brk=none"]), Accept(), Accept(), BRK_REQUIRED),
    Case("missing time column", "columns", lambda d: plain(d.drop(columns="time")),
         Accept(same=True, note="no time column, 20 Hz assumed")),
    Case("extra columns (text and numbers)", "columns",
         lambda d: plain(d.assign(comment="x;y", lat=45.1, Unnamed=np.arange(len(d)))), Accept(same=True)),
    Case("duplicated column name", "columns", lambda d: (with_header(d, ["time", "vel", "vel", *CONTRACT[3:]]), []),
         Reject("vel", None, "appears 2 times")),
    # text in numeric columns
    Case("text in vel", "text", lambda d: plain(set_value(d, 100, "vel", "abc")), Reject("vel", 102, "non-numeric")),
    Case("text in gear (drive position D)", "text", lambda d: plain(set_value(d, 3000, "gear", "D")),
         Reject("gear", 3002, "non-numeric")),
    Case("gear letter N (neutral)", "text", lambda d: plain(set_value(d, 3000, "gear", "N")), Accept(note="gear letters N")),
    Case("clock time in time", "text", lambda d: plain(set_value(d, 10, "time", "00:00:10")), Reject("time", 12)),
    Case("number with unit in acc", "text", lambda d: plain(set_value(d, 50, "acc", "0.3 m/s2")), Reject("acc", 52)),
    # NaN and inf
    Case("NaN block in acc", "nan/inf", lambda d: plain(set_value(d, slice(100, 150), "acc", np.nan)),
         Reject("acc", 102, "NaN/inf")),
    Case("inf block in trq", "nan/inf", lambda d: plain(set_value(d, slice(2000, 2010), "trq", np.inf)),
         Reject("trq", 2002, "NaN/inf")),
    Case("-inf in alt", "nan/inf", lambda d: plain(set_value(d, 4000, "alt", -np.inf)), Reject("alt", 4002)),
    Case("empty fields in brk", "nan/inf", lambda d: plain(set_value(d, slice(500, 505), "brk", "")), Reject("brk", 502)),
    Case("blank line inside the data", "nan/inf", _blank_line_inside, Reject(None, 1002, "NaN/inf")),
    Case("NaN block with --drop-invalid", "nan/inf",
         lambda d: plain(set_value(d, slice(2000, 2050), "acc", np.nan), ["--drop-invalid"]),
         Accept(note="dropped 51 rows with NaN/inf")),
    # time
    Case("duplicated time", "time", lambda d: plain(set_value(d, 101, "time", float(d.time[100]))),
         Reject("time", 103, "not strictly increasing")),
    Case("unsorted time", "time", lambda d: plain(_unsorted(d)), Reject("time", 203, "not strictly increasing")),
    Case("gap in time (2 s)", "time", lambda d: plain(d.assign(time=d.time + 2.0 * (d.index >= 1000))),
         Accept(note="each starts a new segment")),
    Case("short gap in time (0.1 s)", "time", lambda d: plain(d.assign(time=d.time + 0.1 * (d.index >= 1000))),
         Accept(note="bridged 1 short gap(s)")),
    Case("10 Hz log", "time", lambda d: plain(d.iloc[::2]), Accept(note="resampled (anti-aliased polyphase FIR) 2400 rows at 10 Hz")),
    Case("4 Hz log", "time", lambda d: plain(d.iloc[::5]), Reject("time", 3, "sample rate 4 Hz")),
    Case("time scaled by 2 (inconsistent with vel and acc)", "time", lambda d: plain(d.assign(time=d.time * 2)),
         Reject("time", None, "runs too fast for vel and acc")),
    Case("time in milliseconds", "time", lambda d: plain(d.assign(time=d.time * 1000)),
         Reject("time", None, "milliseconds")),
    Case("time jitter below 2 %", "time", lambda d: plain(_jitter(d)), Accept(same=True)),
    Case("text stamps under a 'ms' header", "time",
         lambda d: (with_header(_stamped(d), ["time (ms)", *CONTRACT[1:]]), ["--columns", "time=time (ms)"]),
         Accept(note="the unit 'ms' in its name is not applied")),
    Case("a unit stated on text stamps", "time", lambda d: plain(_stamped(d), ["--columns", "time=time:ms"]),
         Reject("time", None, "holds text time stamps")),
    # gear
    Case("gear 0 (neutral) while driving", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", 0)), Accept()),
    Case("gear 7 (not in the model spec)", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", 7)),
         Accept(), Accept(), GEAR7),  # fit: `gears = "auto"` learns a 7th kernel (flagged as weak)
    Case("gear 2.5", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", 2.5)),
         Reject("gear", 3002, "non-integer")),
    Case("gear -1 (reverse)", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", -1)), Accept(note="reversing")),
    Case("gear -2", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", -2)), Reject("gear", 3002, "outside 0..12")),
    Case("gear 13", "gear", lambda d: plain(set_value(d, slice(3000, 3100), "gear", 13)), Reject("gear", 3002, "outside 0..12")),
    # speed
    Case("reversing (-5 m/s)", "speed", lambda d: plain(set_value(d, slice(300, 310), "vel", -5.0)),
         Accept(note="reversing")),
    Case("negative speed noise (-0.2 m/s at standstill)", "speed",
         lambda d: plain(set_value(d, slice(0, 20), "vel", -0.2)), Accept(same=True, note="clipped small negative speed")),
    Case("absurd speed (500 m/s)", "speed", lambda d: plain(set_value(d, slice(300, 310), "vel", 500.0)),
         Reject("vel", 302, "above 100 m/s")),
    Case("speed in km/h (max 79)", "speed", lambda d: plain(_unit_mps(d, "vel", 3.6)), Reject("vel", None, "km/h")),
    Case("speed in mph", "speed", lambda d: plain(_unit_mps(d, "vel", 2.23694)), Reject("vel", None, "mph")),
    Case("acceleration in g", "speed", lambda d: plain(_unit_mps(d, "acc", 1 / 9.81)), Reject("acc", None, "in g")),
    Case("acceleration sign reversed", "speed", lambda d: plain(_unit_mps(d, "acc", -1.0)),
         Reject("acc", None, "points backwards")),
    Case("acceleration sign reversed, negated with --columns acc=-acc", "speed",
         lambda d: plain(_unit_mps(d, "acc", -1.0), ["--columns", "acc=-acc"]), Accept(same=True)),
    # constant signals
    Case("constant signals (10 m/s, one gear)", "constant", lambda d: plain(_constant(d)), Accept(),
         Reject("vel", None, "constant signals"), Accept()),
    Case("vehicle never moves", "constant", lambda d: plain(d.assign(vel=0.0, acc=0.02)),
         Reject("vel", None, "never moves"), SHORT, Accept()),
    Case("no braking (brk all 0)", "constant", lambda d: plain(d.assign(brk=0.0)), Accept()),
    Case("logger froze for 20 s while driving (every channel held)", "constant", lambda d: plain(_held(d, 2000, 400)),
         Accept(note="held or interpolated by the logger")),
    Case("acc written as 0 throughout (no sensor)", "constant", lambda d: plain(d.assign(acc=0.0)),
         Reject("acc", None, "no accelerometer reading")),
    # size
    Case("empty file", "size", lambda d: ("", []), Reject(None, None, "empty file")),
    Case("blank lines only", "size", lambda d: ("\n\n \n", []), Reject(None, None, "empty file")),
    Case("header only", "size", lambda d: (",".join(CONTRACT) + "\n", []), Reject(None, None, "header only")),
    Case("single row", "size", lambda d: plain(d.iloc[:1]), Reject(None, None, r"1 data row\(s\)")),
    Case("24 rows", "size", lambda d: plain(d.iloc[:24]), Reject(None, None, "fewer than min_samples=25")),
    Case("25 rows, standing", "size", lambda d: plain(d.iloc[:25]), Reject("vel", None, "never moves"), SHORT,
         Reject(None, None, "history window of 26 samples")),
    Case("1.3 km drive", "size", lambda d: plain(d.iloc[:1500]), Accept(), SHORT, Accept()),
    # huge values
    Case("huge trq (1e300)", "huge", lambda d: plain(set_value(d, slice(200, 210), "trq", 1e300)),
         Reject("trq", 202, r"above 1e\+12")),
    Case("huge acc (1e6 m/s^2)", "huge", lambda d: plain(set_value(d, slice(200, 210), "acc", 1e6)),
         Reject("acc", 202, "above 100 m/s")),
    Case("huge alt (1e7 m)", "huge", lambda d: plain(set_value(d, slice(200, 210), "alt", 1e7)),
         Reject("alt", 202, "above 10000 m")),
    Case("1e999 (overflows to inf) in brk", "huge", lambda d: plain(set_value(d, 200, "brk", "1e999")),
         Reject("brk", 202, "NaN/inf")),
    Case("large but plausible (acc transient 40, trq in N mm)", "huge",
         lambda d: plain(set_value(_unit_mps(d, "trq", 1000.0), [0, 1, 2], "acc", 40.0)), Accept(note="transient")),
    # delimiters, encodings, header names
    Case("semicolon delimiter, decimal comma", "format", lambda d: (csv_text(d, sep=";", decimal=","), []), Accept(same=True)),
    Case("semicolon delimiter, decimal point", "format", lambda d: (csv_text(d, sep=";"), []), Accept(same=True)),
    Case("tab delimiter", "format", lambda d: (csv_text(d, sep="\t"), []), Accept(same=True)),
    Case("UTF-8 BOM", "format", lambda d: ("\ufeff".encode() + csv_text(d).encode(), []), Accept(same=True)),
    Case("odd header names (quotes, case, spaces)", "format",
         lambda d: (with_header(d, ['"Time"', " VEL ", "Trq ", "'BRK'", "  Gear", "ALT", '"acc"']), []), Accept(same=True)),
    Case("unicode header names, mapped with --columns", "format", _unicode_mapped, Accept(same=True)),
    Case("unicode header name, not mapped", "format",
         lambda d: (with_header(d, ["time", "Geschwindigkeit_Ü", *CONTRACT[2:]]), []), Reject("vel", None, "missing required")),
    Case("Latin-1 file, mapped header", "format", _latin1, Accept(same=True, note="Latin-1")),
    Case("trailing blank lines", "format", lambda d: (csv_text(d) + "\n\n   \n\n", []), Accept(same=True)),
    Case("trailing empty rows (,,,)", "format", lambda d: (csv_text(d) + ",,,,,,\n" * 3, []), Accept(same=True)),
    Case("leading blank lines", "format", lambda d: ("\n\n" + csv_text(d), []), Accept(same=True)),
    Case("CRLF line ends", "format", lambda d: (csv_text(d).replace("\n", "\r\n"), []), Accept(same=True)),
    Case("all of the above at once", "format", everything_at_once, Accept(same=True)),
    Case("unbalanced quote", "format", lambda d: (csv_text(d).replace("\n0.1", '\n"0.1', 1), []),
         Reject(None, None, "malformed CSV")),
    Case("binary garbage", "format", lambda d: (bytes(range(256)) * 40, []), Reject(None, None, "missing required")),
]


def case_table() -> str:
    rows = ["| # | group | case | inspect | fit | predict |", "|---|---|---|---|---|---|"]
    for i, c in enumerate(CASES, 1):
        cells = [c.expect(k).describe(k) for k in ("inspect", "fit", "predict")]
        rows.append(f"| {i} | {c.group} | {c.name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


@pytest.fixture(scope="module")
def base4() -> pd.DataFrame:
    return contract_frame(simulated())


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory, base4) -> dict[str, tuple[Path, list[str]]]:
    """Every named case written to its own folder (so truth.json and neighbours never interfere)."""
    root = tmp_path_factory.mktemp("cases")
    files = {}
    for i, c in enumerate(CASES):
        content, args = c.build(base4)
        folder = root / f"c{i:02d}"
        folder.mkdir()
        path = folder / "drive.csv"
        path.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
        files[c.name] = (path, args)
    clean = root / "clean"
    clean.mkdir()
    (clean / "drive.csv").write_text(csv_text(base4), encoding="utf-8")
    files["clean"] = (clean / "drive.csv", [])
    return files


if __name__ == "__main__":  # print the case table of docs/reliability.md
    print(case_table())
