"""Drive logs as common loggers write them (docs/data.md, "File format"): text time stamps, a units row under the
header, a metadata preamble before it (MoTeC i2, AiM Race Studio CSV exports), with tab or `;` delimiters,
decimal commas, a byte-order mark and CRLF line ends. Every fixture is written here."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from phvehicle.datasets.clock import parse_stamps
from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import DataError
from phvehicle.datasets.units import G0, KMH

RATE = 20.0
N = 200


def signals(n: int = N, rate: float = RATE) -> pd.DataFrame:
    """A consistent drive in SI units: speed 8-12 m/s, acc = dv/dt, a gentle climb."""
    t = np.arange(n) / rate
    vel = 10.0 + 2.0 * np.sin(2 * np.pi * t / 8.0)
    acc = 2.0 * 2 * np.pi / 8.0 * np.cos(2 * np.pi * t / 8.0)
    trq = 60.0 + 20.0 * np.cos(2 * np.pi * t / 3.0)
    return pd.DataFrame({"time": t, "vel": vel, "trq": trq, "gear": 3, "alt": 50.0 + 0.02 * np.cumsum(vel) / rate,
                         "acc": acc})


def write_lines(path: Path, lines: list[str], *, crlf: bool = False, bom: bool = False,
                encoding: str = "utf-8") -> Path:
    end = "\r\n" if crlf else "\n"
    path.write_bytes((("\ufeff" if bom else "") + end.join(lines) + end).encode(encoding))
    return path


def cells(values: list[object], sep: str = ",", decimal: str = ".", quote: bool = False) -> str:
    out = []
    for v in values:
        text = f"{v:.9g}" if isinstance(v, float) else str(v)
        if decimal == "," and isinstance(v, float):
            text = text.replace(".", ",")
        out.append(f'"{text}"' if quote else text)
    return sep.join(out)


def load_error(path: Path, columns: str | None = None) -> str:
    with pytest.raises(DataError, match=re.escape(path.name)) as info:
        load_drive(path, parse_column_map(columns))
    message = str(info.value)
    assert "\n" not in message, message
    return message


def reference(tmp_path: Path, df: pd.DataFrame) -> pd.DataFrame:
    """The frame the same signals give from a plain SI file (the contract's own layout)."""
    path = tmp_path / "plain.csv"
    df.to_csv(path, index=False, float_format="%.9g")
    return load_drive(path).frame


def stamps(start: str, df: pd.DataFrame, fmt: str) -> list[str]:
    return list((pd.Timestamp(start) + pd.to_timedelta(df.time, unit="s")).dt.strftime(fmt))


# --------------------------------------------------------------------------------------------------
# 1. text time stamps


@pytest.mark.parametrize("start, fmt, sep, decimal", [
    ("2023-08-15T14:32:01.123Z", "%Y-%m-%dT%H:%M:%S.%fZ", ",", "."),
    ("2023-08-15 14:32:01.123", "%Y-%m-%d %H:%M:%S.%f", ",", "."),
    ("2023-08-15T14:32:01.123+02:00", "%Y-%m-%dT%H:%M:%S.%f%z", ",", "."),
    ("2023-08-15 14:32:01.123", "%Y-%m-%d %H:%M:%S,%f", ";", ","),  # ISO 8601's decimal comma
    ("2023-08-15 14:32:01.123", "%H:%M:%S.%f", "\t", ","),
    ("2023-08-15 14:32:01.123", "%d-%b-%Y %H:%M:%S.%f", ",", "."),  # inferred, unambiguous (a month name)
])
def test_text_time_stamps_are_seconds_from_the_first_sample(tmp_path: Path, start: str, fmt: str, sep: str,
                                                           decimal: str) -> None:
    """A 1 s hole after row 99 must show as a 1.05 s step: the stamps were read as seconds, not rows."""
    df = signals()
    df.loc[100:, "time"] += 1.0
    text = stamps(start, df, fmt)
    lines = [sep.join(["time", "vel", "trq", "gear", "alt", "acc"])]
    lines += [cells([s, *row], sep, decimal) for s, row in zip(text, df.drop(columns="time").itertuples(index=False))]
    drive = load_drive(write_lines(tmp_path / "stamps.csv", lines))
    assert list(drive.frame.segment.unique()) == [0, 1]
    gap = next(n for n in drive.notes if "gap(s)" in n)
    assert "in 1 row(s), first at line(s) 102" in gap and "longest 1.05 s" in gap, gap
    parsed = next(n for n in drive.notes if "text time stamps read as" in n)
    assert "seconds from the first sample (span 10.95 s)" in parsed, parsed
    assert drive.n == N
    np.testing.assert_allclose(drive.column("vel"), df.vel, rtol=1e-8)


def test_utc_offset_change_midway_is_one_continuous_clock(tmp_path: Path) -> None:
    """Daylight saving ends during the drive: +02:00 -> +01:00 at the same UTC instant flow is not a gap."""
    df = signals()
    utc = pd.Timestamp("2023-10-29T00:59:55Z") + pd.to_timedelta(df.time, unit="s")
    local = [t.tz_convert("Europe/Berlin").strftime("%Y-%m-%dT%H:%M:%S.%f%z") for t in utc]
    assert local[0].endswith("+0200") and local[-1].endswith("+0100")
    df["time"] = local
    path = tmp_path / "dst.csv"
    df.to_csv(path, index=False)
    drive = load_drive(path)
    assert drive.n == N and set(drive.frame.segment) == {0}
    assert any("with UTC offsets, converted to UTC" in n for n in drive.notes)


def test_time_of_day_passing_midnight_stays_monotonic(tmp_path: Path) -> None:
    df = signals(n=400, rate=25.0)  # 16 s at 25 Hz, across midnight: resampled onto 20 Hz
    numeric = reference(tmp_path, df)
    df["time"] = stamps("2023-08-15 23:59:52.000", df, "%H:%M:%S.%f")
    path = tmp_path / "tod.csv"
    df.to_csv(path, index=False)
    drive = load_drive(path)
    assert drive.n == 320 and set(drive.frame.segment) == {0}
    note = next(n for n in drive.notes if "time of day" in n)
    assert "passing midnight at 1 row(s), first at line(s) 202" in note, note
    pd.testing.assert_frame_equal(drive.frame, numeric, rtol=1e-6)


def test_parse_stamps_values() -> None:
    text = pd.Series(["23:59:59.5", "nan", "0:00:00.25", "00:00:01", "12:00:00"], dtype="string")
    present = np.array([True, False, True, True, True])
    notes: list[str] = []
    seconds = parse_stamps(text, present, "x.csv: column 'time'", 2, notes)
    np.testing.assert_allclose(seconds, [0.0, np.nan, 0.75, 1.5, 12 * 3600 + 0.5])
    iso = pd.Series(["2023-08-15T14:32:01.123+02:00", "2023-08-15T12:32:02.373Z"], dtype="string")
    np.testing.assert_allclose(parse_stamps(iso, np.ones(2, bool), "x", 2, notes), [0.0, 1.25])


@pytest.mark.parametrize("values, pattern", [
    (["2023-08-15T14:32:01Z", "2023-08-15T14:32:01.05"],
     r"column 'time' \(file column 'Timestamp'\): ISO 8601 time stamps with a UTC offset from line 2, but 1 row\(s\), "
     r"first at line\(s\) 23 lack one; first such value '2023-08-15T14:32:01.05'"),
    (["2023-08-15 14:32:01", "14:32:01.05"],
     r"column 'time' \(file column 'Timestamp'\): text time stamps: 1 row\(s\), first at line\(s\) 23 do not match "
     r"the first stamp's format \(ISO 8601 date-times without a time zone.*first bad value '14:32:01.05'"),
    (["14:32:01", "14:32:xx"], r"text time stamps: 1 row\(s\), first at line\(s\) 23 do not match .*time of day"),
    (["14:32:01", "25:00:00"], r"first at line\(s\) 23 do not match .*first bad value '25:00:00'"),
    (["08/07/2023 14:32:01", "08/07/2023 14:32:02"],
     r"text time stamp '08/07/2023 14:32:01' at line 2 is ambiguous \(day-first %d/%m/%Y %H:%M:%S or month-first"),
    (["Tue Aug 15 14:32:01 GMT+02:00 2023", "x"],
     r"column 'time' \(file column 'Timestamp'\): non-numeric text in 40 row\(s\), first at line\(s\) 2, 3, 4, 5, 6 "
     r"\(\+35 more\); first bad value 'Tue Aug 15 14:32:01 GMT\+02:00 2023'; a time column holds numbers or text time "
     r"stamps: ISO 8601"),
])
def test_unparseable_or_mixed_stamps_are_one_line_errors(tmp_path: Path, values: list[str], pattern: str) -> None:
    df = signals(n=40)
    column = [values[0]] * 21 + [values[1]] * 19
    if values[0].startswith(("2023", "14:32")):  # valid stamps advance: only the named row is bad
        base = pd.Timestamp("2023-08-15 14:32:01") + pd.to_timedelta(df.time, unit="s")
        fmt = {"2023-08-15T14:32:01Z": "%Y-%m-%dT%H:%M:%S.%fZ", "2023-08-15 14:32:01": "%Y-%m-%d %H:%M:%S.%f",
               "14:32:01": "%H:%M:%S.%f"}[values[0]]
        column = list(base.dt.strftime(fmt))
        column[21] = values[1]
    df["time"] = column
    path = tmp_path / "bad.csv"
    df.rename(columns={"time": "Timestamp"}).to_csv(path, index=False)
    message = load_error(path, "time=Timestamp")
    assert re.search(pattern, message), message


def test_bad_stamp_is_exit_2_in_inspect(tmp_path: Path, capsys) -> None:
    from phvehicle.cli import main

    df = signals()
    df["time"] = stamps("2023-08-15 14:32:01", df, "%Y-%m-%dT%H:%M:%S.%fZ")
    df.loc[150, "time"] = "2023-08-15T14:32:08.5"
    path = tmp_path / "bad.csv"
    df.to_csv(path, index=False)
    rc = main(["inspect", str(path)])
    out, err = capsys.readouterr()
    assert rc == 2 and err.count("\n") == 1, err
    assert f"{path}: column 'time': ISO 8601 time stamps with a UTC offset" in err and "line(s) 152" in err, err


def test_a_time_unit_is_not_applied_to_text_stamps(tmp_path: Path, capsys) -> None:
    """Stamps are read in seconds: 'Device Time (ms)' of a Torque-app-like log keeps its 20 Hz with a note and a
    stamp line in the conversions; a unit stated with --columns on stamps is a one-line error (exit 2)."""
    from phvehicle.cli import main

    df = signals()
    numeric = reference(tmp_path, df)
    df["time"] = stamps("2023-08-15 14:32:01", df, "%d-%b-%Y %H:%M:%S.%f")
    path = tmp_path / "torque_app.csv"
    df.rename(columns={"time": "Device Time (ms)"}).to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("time=Device Time (ms)"))
    pd.testing.assert_frame_equal(drive.frame, numeric, rtol=1e-6)
    assert any("text time stamps, so the unit 'ms' in its name is not applied" in n for n in drive.notes)
    (conv,) = [c for c in drive.conversions if c.column == "time"]
    assert conv.describe() == "time <- 'Device Time (ms)' [text time stamps]: read as seconds from the first stamp"
    out_dir = tmp_path / "run"
    rc = main(["fit", str(path), "--columns", "time=Device Time (ms):ms", "--out", str(out_dir)])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and not out_dir.exists(), err
    assert "holds text time stamps" in err and "drop ':ms'" in err, err


# --------------------------------------------------------------------------------------------------
# 2. a units row under the header


def units_row_file(path: Path, df: pd.DataFrame, header: list[str], unit_row: list[str], sep: str = ",",
                   decimal: str = ".", **kwargs) -> Path:
    lines = [sep.join(header), sep.join(unit_row)]
    lines += [cells(list(row), sep, decimal) for row in df.itertuples(index=False)]
    return write_lines(path, lines, **kwargs)


def in_file_units(df: pd.DataFrame) -> pd.DataFrame:
    out = df.copy()
    out["vel"] = df.vel / KMH
    out["acc"] = df.acc / G0
    return out


def test_units_row_is_read_as_if_the_header_said_it(tmp_path: Path) -> None:
    df = signals()
    path = units_row_file(tmp_path / "units.csv", in_file_units(df), ["Time", "Speed", "Torque", "Gear", "Alt", "AccX"],
                          ["s", "km/h", "Nm", "", "m", "G"])
    columns = "vel=Speed,trq=Torque,alt=Alt,acc=AccX"
    drive = load_drive(path, parse_column_map(columns))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    described = {c.column: c.describe() for c in drive.conversions}
    assert described["vel"] == "vel <- 'Speed' [km/h, units row]: x 0.277778 -> m/s"
    assert described["acc"] == "acc <- 'AccX' [G, units row]: x 9.80665 -> m/s^2"
    assert described["time"] == "time <- 'Time' [s, units row]: already SI"
    note = next(n for n in drive.notes if "units row" in n)
    assert "line 2 under the header is a units row" in note and "Speed [km/h]" in note, note
    same = path.with_name("same.csv")  # the header saying it gives the same frame
    in_file_units(df).set_axis(["Time [s]", "Speed [km/h]", "Torque [Nm]", "Gear", "Alt [m]", "AccX [G]"],
                               axis=1).to_csv(same, index=False, float_format="%.9g")
    header = load_drive(same, parse_column_map(columns))
    pd.testing.assert_frame_equal(header.frame, drive.frame)
    assert [(c.unit, c.factor) for c in header.conversions] == [(c.unit, c.factor) for c in drive.conversions]


def test_units_row_keeps_physical_line_numbers_in_errors(tmp_path: Path) -> None:
    df = in_file_units(signals()).astype({"vel": object})
    df.loc[57, "vel"] = "fast"
    path = units_row_file(tmp_path / "units.csv", df, ["time", "vel", "trq", "gear", "alt", "acc"],
                          ["s", "km/h", "Nm", "-", "m", "g"])
    message = load_error(path)
    assert message.endswith("column 'vel' (file column 'vel [km/h]'): non-numeric text in 1 row(s), first at "
                            "line(s) 60; first bad value 'fast'")
    assert path.read_text().splitlines()[59].split(",")[1] == "fast"


@pytest.mark.parametrize("entries", [("sec", "m/s", "N.m", "-", "ft", "m/s/s"), ("[s]", "(m/s)", "%", "", "m", "m/s2"),
                                     ("hh:mm:ss.sss", "m/s", "", "", "m", "m/s^2")])
def test_units_row_spellings(tmp_path: Path, entries: tuple[str, ...]) -> None:
    """Brackets around an entry, '-' and clock formats (no unit), 'm/s' (a unit, not a clock format)."""
    df = signals()
    body = df.assign(alt=df.alt / 0.3048) if "ft" in entries else df
    path = units_row_file(tmp_path / "units.csv", body, ["time", "vel", "trq", "gear", "alt", "acc"], list(entries))
    drive = load_drive(path)
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    sources = {c.column: c.source for c in drive.conversions}
    assert sources["vel"] == "units row" and sources["time"] == ("assumed" if ":" in entries[0] else "units row")


def test_stated_unit_wins_over_the_units_row(tmp_path: Path) -> None:
    df = signals()
    path = units_row_file(tmp_path / "units.csv", in_file_units(df), ["time", "Speed", "trq", "gear", "alt", "acc"],
                          ["s", "mph", "Nm", "", "m", "g"])
    drive = load_drive(path, parse_column_map("vel=Speed:kmh"))
    np.testing.assert_allclose(drive.column("vel"), df.vel, rtol=1e-8)
    assert {c.column: c.source for c in drive.conversions}["vel"] == "--columns"


def test_header_unit_differing_from_units_row_is_an_error(tmp_path: Path) -> None:
    df = signals()
    path = units_row_file(tmp_path / "units.csv", in_file_units(df),
                          ["time", "Speed [mph]", "trq", "gear", "alt", "acc"], ["s", "km/h", "Nm", "", "m", "g"])
    message = load_error(path, "vel=Speed")
    assert message == (f"{path}: column 'Speed [mph]' (header line 1) says 'mph' in its name, but the units row "
                       f"(line 2) says 'km/h'; correct one of them, or state the unit with --columns "
                       f"vel=Speed:<unit>")
    drive = load_drive(path, parse_column_map("vel=Speed:kmh"))  # stating it settles it
    np.testing.assert_allclose(drive.column("vel"), df.vel, rtol=1e-8)
    agree = units_row_file(tmp_path / "agree.csv", in_file_units(df),
                           ["time", "Speed (KPH)", "trq", "gear", "alt", "acc"], ["s", "km/h", "Nm", "", "m", "g"])
    np.testing.assert_allclose(load_drive(agree, parse_column_map("vel=Speed")).column("vel"), df.vel, rtol=1e-8)


def test_unknown_unit_in_units_row_lists_known_ones(tmp_path: Path) -> None:
    path = units_row_file(tmp_path / "units.csv", signals(), ["time", "vel", "trq", "gear", "alt", "acc"],
                          ["s", "furlong/h", "Nm", "", "m", "m/s^2"])
    message = load_error(path)
    assert "column 'vel' (file column 'vel [furlong/h]'): unknown unit 'furlong/h' for vel (speed); known units: " \
           "m/s, km/h, mph, ft/s, kn (speed)" in message, message


# --------------------------------------------------------------------------------------------------
# 3. a metadata preamble (MoTeC i2, AiM Race Studio)

MOTEC_PREAMBLE = [
    '"Format","MoTeC CSV File",,,"Workbook","Putnam.ldx"',
    '"Venue","Putnam",,,"Worksheet","Straight"',
    '"Vehicle","Car 7",,,"Vehicle Desc",""',
    '"Log Date","15/08/2023",,,"Origin Time","0.000","s"',
    '"Log Time","14:32:01",,,"Start Time","0.000","s"',
    '"Sample Rate","20.000",,,"End Time","9.950","s"',
    '"Duration","9.950","s"',
    '"Beacon Markers","3.25","6.75"',
    "",
    "",
]
AIM_PREAMBLE = ['"Format","AiM CSV File"', '"Session","Race 1"', '"Vehicle","DR01"',
                '"Date","Tuesday, August 15, 2023"', '"Time","14:32"', '"Sample Rate","20"', '"Duration","9.950"',
                '"Segment","Session"', ""]
CHANNELS = ["Time", "Ground Speed", "Engine Torque", "Gear", "Altitude", "G Force Long", "Lap"]


def logger_file(path: Path, df: pd.DataFrame, preamble: list[str], *, sep: str = ",", decimal: str = ".",
                units: tuple[str, ...] = ("s", "km/h", "Nm", "", "m", "G", ""), blank_after_units: int = 2,
                **kwargs) -> Path:
    """A MoTeC/AiM-like export: preamble, blank lines, quoted header, units row, blank lines, quoted data."""
    body = in_file_units(df)
    lines = [p.replace(",", sep) for p in preamble]
    lines += [cells(CHANNELS, sep, quote=True), cells(list(units), sep, quote=True)] + [""] * blank_after_units
    lines += [cells([*row, 1], sep, decimal, quote=True) for row in body.itertuples(index=False)]
    return write_lines(path, lines, **kwargs)


MAP = "vel=Ground Speed,trq=Engine Torque,alt=Altitude,acc=G Force Long"


@pytest.mark.parametrize("preamble", [MOTEC_PREAMBLE, AIM_PREAMBLE], ids=["motec", "aim"])
def test_logger_export_with_preamble_and_units_row(tmp_path: Path, preamble: list[str]) -> None:
    df = signals()
    path = logger_file(tmp_path / "export.csv", df, preamble,
                       units=("sec" if preamble is AIM_PREAMBLE else "s", "km/h", "Nm", "", "m", "G", ""))
    drive = load_drive(path, parse_column_map(MAP))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    header = len(preamble) + 1
    assert any(f"lines 1-{header - 1} before the header (line {header}): a preamble" in n for n in drive.notes)
    assert any(f"line {header + 1} under the header is a units row" in n for n in drive.notes)


@pytest.mark.parametrize("sep, decimal, crlf, bom", [
    (",", ".", True, True),
    (";", ",", True, False),
    ("\t", ",", False, True),
    ("\t", ".", True, False),
    (";", ".", False, False),
])
def test_preamble_units_row_with_delimiters_decimal_commas_bom_crlf(tmp_path: Path, sep: str, decimal: str,
                                                                  crlf: bool, bom: bool) -> None:
    df = signals()
    path = logger_file(tmp_path / "export.csv", df, MOTEC_PREAMBLE, sep=sep, decimal=decimal, crlf=crlf, bom=bom)
    drive = load_drive(path, parse_column_map(MAP))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)


def test_preamble_with_iso_stamps_semicolons_and_decimal_commas(tmp_path: Path) -> None:
    df = signals()
    body = in_file_units(df)
    lines = ['"Logger";"DL-1"', '"Firmware";"2.1"', "", "Zeit;Geschwindigkeit;Moment;Gang;Höhe;Beschleunigung"]
    lines += ["s;km/h;Nm;;m;g", ""]
    lines += [cells([s, *row[1:]], ";", ",") for s, row in
              zip(stamps("2023-08-15 14:32:01", df, "%Y-%m-%dT%H:%M:%S,%f+02:00"), body.itertuples(index=False))]
    path = write_lines(tmp_path / "log.csv", lines, crlf=True, encoding="latin-1")
    drive = load_drive(path, parse_column_map("time=Zeit,vel=Geschwindigkeit,trq=Moment,gear=Gang,alt=Höhe,"
                                              "acc=Beschleunigung"))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    assert any("ISO 8601 date-times with UTC offsets" in n for n in drive.notes)


RACECHRONO = [
    "This file is created using RaceChrono v8.0.0 ( http://www.racechrono.com/ ).",
    "Format,3",
    'Session title,"Putnam 15.8."',
    "Session type,Lap timing",
    "Driver name,",
    "Created,15/08/2023,14:32",
    "Note,",
    "",
    "Timestamp (s),Lap (#),Speed (GPS),Torque (Nm),Gear,Altitude (m),Longitudinal acceleration",
    "unix time,,km/h,N.m,,m,G",
    ",,100: gps,200: obd,200: obd,100: gps,300: imu",
]


def test_racechrono_units_and_channel_source_rows(tmp_path: Path) -> None:
    """A units row with a channel-source row under it; 'Timestamp (s)' keeps its own unit over 'unix time', and
    'Speed (GPS)' (no unit in its name) takes km/h from the units row."""
    df = signals()
    body = in_file_units(df)
    lines = list(RACECHRONO)
    lines += [cells([f"{1.6921e9 + row[0]:.3f}", "", *row[1:]]) for row in body.itertuples(index=False)]
    path = write_lines(tmp_path / "session.csv", lines)
    drive = load_drive(path, parse_column_map("time=Timestamp,vel=Speed (GPS),trq=Torque,alt=Altitude,"
                                              "acc=Longitudinal acceleration"))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    described = {c.column: c.describe() for c in drive.conversions}
    assert described["vel"] == "vel <- 'Speed (GPS)' [km/h, units row]: x 0.277778 -> m/s"
    assert described["time"] == "time <- 'Timestamp (s)' [s, header]: already SI"
    assert any("line 11 between the units row and the data: text, not data: ignored" in n
               for n in drive.notes), drive.notes
    assert any("absolute time" in n for n in drive.notes)


def test_quoted_preamble_field_spanning_lines_keeps_every_row(tmp_path: Path) -> None:
    df = signals()
    preamble = [*MOTEC_PREAMBLE[:2], '"Comment","wet track,', 'new tyres",,,"Session","2"', *MOTEC_PREAMBLE[2:]]
    path = logger_file(tmp_path / "export.csv", df, preamble)
    drive = load_drive(path, parse_column_map(MAP))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)


def test_preamble_errors_name_physical_lines(tmp_path: Path) -> None:
    df = signals()
    path = logger_file(tmp_path / "export.csv", df, MOTEC_PREAMBLE)
    lines = path.read_text().splitlines()
    first_data = len(MOTEC_PREAMBLE) + 5  # preamble, header, units row, two blank lines: 1-based line 15
    assert lines[first_data - 1].startswith('"0"')
    lines[first_data + 30 - 1] = lines[first_data + 30 - 1].replace('"3"', '""', 1)
    message = load_error(write_lines(path, lines), MAP)
    assert f"column 'gear': NaN/inf or empty value in 1 row(s), first at line(s) {first_data + 30}" in message, message


def test_without_units_row_blank_lines_after_a_preamble_header_are_skipped(tmp_path: Path) -> None:
    df = signals()
    lines = ['"Venue","Putnam"', '"Driver","A. N. Other"', "", "time,vel,trq,gear,alt,acc", ""]
    lines += [cells(list(row)) for row in df.itertuples(index=False)]
    drive = load_drive(write_lines(tmp_path / "log.csv", lines))
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df), rtol=1e-7)
    assert not any("units row" in n for n in drive.notes)


# --------------------------------------------------------------------------------------------------
# files that loaded before load the same way


def test_text_column_in_the_first_row_keeps_the_first_line_as_header(tmp_path: Path) -> None:
    df = signals()
    df["event"] = ""
    df.loc[0, "event"] = "start"
    path = tmp_path / "events.csv"
    df.to_csv(path, index=False, float_format="%.9g")
    drive = load_drive(path)
    pd.testing.assert_frame_equal(drive.frame, reference(tmp_path, df.drop(columns="event")))
    assert [n.replace("events.csv", "plain.csv") for n in drive.notes] == load_drive(tmp_path / "plain.csv").notes


def test_the_last_text_line_before_the_data_is_the_header(tmp_path: Path) -> None:
    """A text line that is no units row, directly above the data, is the header: the line above is a preamble."""
    df = signals()
    lines = ["time,vel,trq,gear,alt,acc", "start,of,the,drive,log,here"]
    lines += [cells(list(row)) for row in df.itertuples(index=False)]
    message = load_error(write_lines(tmp_path / "d.csv", lines))
    assert re.search(r"missing required column\(s\) 'vel' \[m/s\], 'trq' \[driveline command, any unit\].*; "
                     r"columns found: start, of, the, drive, log, here", message), message


def test_units_row_alone_without_data_is_no_header(tmp_path: Path) -> None:
    path = write_lines(tmp_path / "d.csv", ["time,vel,trq,gear,alt,acc", "s,km/h,Nm,,m,g"])
    assert "column 'time': non-numeric text in 1 row(s), first at line(s) 2; first bad value 's'" in load_error(path)


def test_blank_line_after_a_plain_header_is_still_a_row(tmp_path: Path) -> None:
    df = signals()
    lines = ["time,vel,trq,gear,alt,acc", ""] + [cells(list(row)) for row in df.itertuples(index=False)]
    message = load_error(write_lines(tmp_path / "d.csv", lines))
    assert "column 'time': NaN/inf or empty value in 1 row(s), first at line(s) 2" in message, message


def test_inspect_reads_a_logger_export_and_refuses_a_unit_conflict(tmp_path: Path, capsys) -> None:
    from phvehicle.cli import main

    path = logger_file(tmp_path / "export.csv", signals(), MOTEC_PREAMBLE)
    assert main(["inspect", str(path), "--columns", MAP]) == 0
    out, err = capsys.readouterr()
    assert "unit: vel <- 'Ground Speed' [km/h, units row]: x 0.277778 -> m/s" in out, out
    assert "line 12 under the header is a units row" in out
    assert "lines 1-10 before the header (line 11): a preamble" in out
    text = path.read_text().replace('"Ground Speed"', '"Ground Speed [mph]"', 1)
    bad = write_lines(tmp_path / "bad.csv", text.splitlines())
    assert main(["inspect", str(bad), "--columns", MAP]) == 2
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "column 'Ground Speed [mph]' (header line 11) says 'mph' in its name, but the " \
                                      "units row (line 12) says 'km/h'" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv", "export.csv"]


def test_bracketed_qualifiers_are_names_not_units(tmp_path: Path) -> None:
    """'Time (UTC)' with ISO stamps, 'Speed (GPS)' in m/s, 'Torque (ECU)': no unit in the header, SI assumed;
    a km/h speed so named is still caught, and an unknown bracketed unit is still an error."""
    df = signals()
    stamps = (pd.Timestamp("2024-05-01T10:00:00Z") + pd.to_timedelta(df["time"], unit="s")).dt.strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    lines = ["Time (UTC),Speed (GPS),Torque (ECU),Gear,Altitude [m],AccX [m/s^2]"]
    lines += [cells([t, v, q, int(g), a, x]) for t, v, q, g, a, x in zip(stamps, df.vel, df.trq, df.gear, df.alt, df.acc)]
    path = write_lines(tmp_path / "qualified.csv", lines)
    cols = "time=Time (UTC),vel=Speed (GPS),trq=Torque (ECU),gear=Gear,alt=Altitude [m],acc=AccX [m/s^2],brk=none"
    drive = load_drive(path, parse_column_map(cols))
    ref = reference(tmp_path, df)
    np.testing.assert_allclose(drive.frame["vel"], ref["vel"], rtol=1e-6)
    conv = {c.column: c for c in drive.conversions}
    assert conv["vel"].source == "assumed" and conv["vel"].factor == 1.0 and conv["time"].source == "stamps"
    kmh = [cells([t, v * 3.6 + 60, q, int(g), a, x]) for t, v, q, g, a, x in zip(stamps, df.vel, df.trq, df.gear, df.alt, df.acc)]
    assert "km/h" in load_error(write_lines(tmp_path / "kmh.csv", [lines[0], *kmh]), cols)
    bad = write_lines(tmp_path / "furlong.csv", [lines[0].replace("(GPS)", "(furlong/h)"), *lines[1:]])
    assert "unknown unit 'furlong/h'" in load_error(bad, cols.replace("(GPS)", "(furlong/h)"))


def test_logger_export_with_gear_letters_in_the_data_rows(tmp_path: Path) -> None:
    """A MoTeC-like export whose gear channel writes 'N' between numbers: the data block is still found
    (a few short status codes among numbers are data), and the letters are read as gears."""
    df = signals()
    gear = ["N" if i < 20 else "3" for i in range(len(df))]
    lines = ['"Format","MoTeC CSV File"', '"Venue","Test"', "", '"Time","Speed","Torque","Gear","Altitude","AccX"',
             '"s","km/h","Nm","","m","m/s^2"', ""]
    lines += [cells([t, v * 3.6, q, g, a, x]) for t, v, q, g, a, x in zip(df.time, df.vel, df.trq, gear, df.alt, df.acc)]
    drive = load_drive(write_lines(tmp_path / "motec.csv", lines),
                       parse_column_map("time=Time,vel=Speed,trq=Torque,gear=Gear,alt=Altitude,acc=AccX,brk=none"))
    assert drive.n == len(df)
    np.testing.assert_allclose(drive.frame["vel"], df.vel, rtol=1e-6)
    assert (drive.frame["gear"].iloc[:20] == 0).all() and (drive.frame["gear"].iloc[20:] == 3).all()
    assert any("gear letters N" in n for n in drive.notes)


def test_a_clock_coarser_than_the_rows_is_spread_within_each_tick(tmp_path: Path) -> None:
    """A 10 Hz logger stamping whole seconds ('10:00:00' ten times): the rows of each tick are spread evenly,
    so the drive equals the one with exact stamps (the first tick is partial: logging began mid-second)."""
    n = 1200
    t = np.arange(n) * 0.1 + 0.35
    v = 12 + 6 * np.sin(t / 30)
    body = pd.DataFrame({"vel": v, "trq": 50 + 20 * np.sin(t / 5), "acc": np.gradient(v, t)})
    stamps = (pd.Timestamp("2024-05-01 10:00:00") + pd.to_timedelta(np.floor(t), unit="s")).strftime("%H:%M:%S")
    body.assign(time=stamps).to_csv(tmp_path / "coarse.csv", index=False)
    body.assign(time=t).to_csv(tmp_path / "exact.csv", index=False)
    coarse, exact = load_drive(tmp_path / "coarse.csv"), load_drive(tmp_path / "exact.csv")
    pd.testing.assert_frame_equal(coarse.frame, exact.frame, rtol=1e-9)
    note = next(x for x in coarse.notes if "clock ticks every 1 s" in x)
    assert "median 10 rows per tick" in note and "0.1 s apart (10 Hz)" in note
    repeated = body.assign(time=t)
    repeated.loc[500, "time"] = repeated.loc[499, "time"]  # one repeated stamp is still an unsorted file
    repeated.to_csv(tmp_path / "repeated.csv", index=False)
    with pytest.raises(DataError, match="not strictly increasing"):
        load_drive(tmp_path / "repeated.csv")
