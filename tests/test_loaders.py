"""Tests of the drive-log loaders (phvehicle.datasets.io): formats, tolerances, every validation rule."""

from __future__ import annotations

import json
import re
import tempfile
import unicodedata
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import (
    ALT_WINDOW_COLUMNS,
    DT,
    MAX_GEAR,
    MAX_SPEED_MPS,
    NEGATIVE_SPEED_NOISE,
    DataError,
)

FIXTURES = Path(__file__).parent / "fixtures"
BENCHMARK = FIXTURES / "benchmark_small.csv"
GENERIC = FIXTURES / "generic_small.csv"
SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lancia_delta_sample.csv"
DOCS = Path(__file__).resolve().parents[1] / "docs" / "data.md"


def line(row: int) -> int:
    """CSV line number of 0-based data row `row` in a file with one header line."""
    return row + 2


def generic() -> pd.DataFrame:
    return pd.read_csv(GENERIC)


def write(tmp_path: Path, df: pd.DataFrame, name: str = "drive.csv", **kwargs) -> Path:
    path = tmp_path / name
    df.to_csv(path, index=False, **kwargs)
    return path


def write_text(tmp_path: Path, text: str, name: str = "drive.csv", encoding: str = "utf-8") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode(encoding))
    return path


def expect_error(path: Path, column: str | None, row: int | None, *patterns: str, **kwargs) -> str:
    """Load `path`, expect a one-line DataError naming the file, the column and the first bad line."""
    with pytest.raises(DataError, match=re.escape(path.name)) as info:
        load_drive(path, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    if column is not None:
        assert f"'{column}'" in message
    if row is not None:
        assert re.search(rf"first at line\(s\) {line(row)}\b", message), message
    for pattern in patterns:
        assert re.search(pattern, message), (pattern, message)
    return message


# --------------------------------------------------------------------------------------------------
# parse_column_map


def test_parse_column_map_example() -> None:
    assert parse_column_map("vel=Speed,acc=accx,brk=none") == {"vel": "Speed", "acc": "accx", "brk": "none"}


def test_parse_column_map_trims_and_normalises() -> None:
    assert parse_column_map(" VEL = Speed [m/s] , gear=NONE ") == {"vel": "Speed [m/s]", "gear": "none"}
    assert parse_column_map(None) == {}
    assert parse_column_map("  ") == {}


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("vel", "bad entry 'vel'"),
        ("vel=", "bad entry 'vel='"),
        ("=Speed", "bad entry '=Speed'"),
        ("vel=a,,acc=b", "bad entry ''"),
        ("speed=Speed", "unknown canonical column 'speed'"),
        ("vel=none", "'vel' is required"),
        ("vel=a,vel=b", "'vel' is given twice"),
        ("vel=Speed,acc=SPEED", "mapped to more than one"),
    ],
)
def test_parse_column_map_errors(text: str, pattern: str) -> None:
    with pytest.raises(DataError, match=re.escape(pattern)):
        parse_column_map(text)


# --------------------------------------------------------------------------------------------------
# Formats


def test_benchmark_fixture() -> None:
    drive = load_drive(BENCHMARK)
    raw = pd.read_csv(BENCHMARK)
    assert drive.format == "benchmark"
    assert drive.n == len(raw)
    assert list(drive.frame.columns) == ["time", "vel", "trq", "brk", "gear", "acc", *ALT_WINDOW_COLUMNS, "segment"]
    assert drive.has_alt_window and not drive.has("alt")
    np.testing.assert_array_equal(drive.alt_window(), raw[list(ALT_WINDOW_COLUMNS)].to_numpy())
    np.testing.assert_allclose(drive.frame["time"], np.arange(drive.n) * DT)
    assert drive.frame["gear"].dtype == np.int64 and drive.frame["segment"].dtype == np.int64
    assert set(drive.frame["segment"]) == {0}
    assert drive.official_split is None and drive.truth is None and drive.absent == frozenset()
    assert any("transient" in note for note in drive.notes)


def test_generic_fixture() -> None:
    drive = load_drive(GENERIC)
    raw = generic()
    assert drive.format == "generic"
    assert list(drive.frame.columns) == ["time", "vel", "trq", "brk", "gear", "acc", "alt", "true_F_road", "segment"]
    assert "lat" not in drive.frame  # extra columns are ignored, true_* are kept
    assert drive.has_truth
    for name, column in (("vel", "vel"), ("trq", "trq"), ("brk", "brk"), ("alt", "alt"), ("acc", "acc"),
                         ("true_F_road", "true_f_road")):  # known truth names are stored in canonical case
        assert drive.frame[name].dtype == np.float64
        np.testing.assert_array_equal(drive.frame[name], raw[column])
    np.testing.assert_array_equal(drive.frame["gear"], raw["gear"])
    assert drive.notes == []


def test_time_is_regenerated_from_zero(tmp_path: Path) -> None:
    df = generic()
    df["time"] = 1000.0 + df["time"] + np.random.default_rng(0).uniform(-5e-4, 5e-4, len(df))  # jitter < 2 %
    drive = load_drive(write(tmp_path, df))
    np.testing.assert_allclose(drive.frame["time"], np.arange(len(df)) * DT)


def test_generic_without_time_assumes_20_hz(tmp_path: Path) -> None:
    drive = load_drive(write(tmp_path, generic().drop(columns="time")))
    np.testing.assert_allclose(drive.frame["time"], np.arange(drive.n) * DT)
    assert any("no time column, 20 Hz assumed" in note for note in drive.notes)


@pytest.mark.skipif(not SAMPLE.is_file(), reason="shared real sample not available")
def test_real_lancia_delta_sample() -> None:
    drive = load_drive(SAMPLE)
    data_lines = [s for s in SAMPLE.read_text(encoding="utf-8-sig").splitlines()[1:] if s.strip()]
    assert drive.format == "benchmark"
    assert drive.n == len(data_lines)  # the file holds 100 data lines
    assert sorted(drive.frame["gear"].unique().tolist()) == [5]
    assert (drive.frame["brk"] == 0).all()
    assert drive.frame["vel"].between(13.0, 14.5).all()
    assert (drive.frame["alt11"] == 0).all()
    transient = [note for note in drive.notes if "transient" in note]
    assert transient and "first at line(s) 2" in transient[0]


# --------------------------------------------------------------------------------------------------
# Folders


def test_benchmark_folder_official_split(tmp_path: Path) -> None:
    raw = pd.read_csv(BENCHMARK)
    (tmp_path / "trainingset").mkdir()
    (tmp_path / "validationset").mkdir()
    raw.iloc[:70].to_csv(tmp_path / "trainingset" / "TrainingData.csv", index=False)
    raw.iloc[70:].to_csv(tmp_path / "validationset" / "ValidationData.csv", index=False)
    raw.iloc[:30].to_csv(tmp_path / "other.csv", index=False)  # ignored: the official split wins
    drive = load_drive(tmp_path)
    assert drive.format == "benchmark"
    assert drive.source == str(tmp_path)
    assert drive.official_split == 70
    assert drive.frame["segment"].tolist() == [0] * 70 + [1] * (len(raw) - 70)
    np.testing.assert_array_equal(drive.frame["vel"], raw["vel"])
    np.testing.assert_allclose(drive.frame["time"], np.arange(len(raw)) * DT)


def test_folder_of_csv_files_sorted_and_segmented(tmp_path: Path) -> None:
    df = generic()
    df.iloc[120:].to_csv(tmp_path / "b.csv", index=False)  # written first, read second
    df.iloc[:120].to_csv(tmp_path / "a.csv", index=False)
    (tmp_path / "readme.txt").write_text("not a drive")
    drive = load_drive(tmp_path)
    assert drive.official_split is None
    assert drive.frame["segment"].tolist() == [0] * 120 + [1] * 80
    np.testing.assert_array_equal(drive.frame["vel"], df["vel"])


def test_folder_with_mixed_layouts(tmp_path: Path) -> None:
    generic().to_csv(tmp_path / "a.csv", index=False)
    pd.read_csv(BENCHMARK).to_csv(tmp_path / "b.csv", index=False)
    with pytest.raises(DataError, match=r"b\.csv: columns .* differ from .*a\.csv"):
        load_drive(tmp_path)


def test_folder_without_csv(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"no \*\.csv file"):
        load_drive(tmp_path)


def test_missing_path(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="no such file or folder"):
        load_drive(tmp_path / "nope.csv")


# --------------------------------------------------------------------------------------------------
# Column mapping, tolerated input variations


def test_column_mapping_and_none(tmp_path: Path) -> None:
    df = generic().rename(columns={"vel": "Speed [m/s]", "acc": "AccX"}).drop(columns=["brk", "gear"])
    path = write(tmp_path, df)
    drive = load_drive(path, parse_column_map("vel=Speed [m/s],acc=accx,brk=none,gear=none"))
    assert drive.absent == frozenset({"brk", "gear"})
    assert "brk" not in drive.frame and "gear" not in drive.frame
    assert not drive.has("brk") and drive.has("vel")
    np.testing.assert_array_equal(drive.frame["vel"], generic()["vel"])
    with pytest.raises(DataError, match="'brk' is not available"):
        drive.column("brk")


def test_declared_none_column_present_in_file_is_left_out() -> None:
    drive = load_drive(GENERIC, {"alt": "none"})
    assert "alt" not in drive.frame and drive.absent == frozenset({"alt"})


def test_time_none_ignores_time_column(tmp_path: Path) -> None:
    df = generic()
    df["time"] = df["time"] * 3.0  # would be an off-rate error if it were read
    drive = load_drive(write(tmp_path, df), {"time": "none"})
    assert drive.n == len(df) and "time" not in drive.absent
    np.testing.assert_allclose(drive.frame["time"], np.arange(len(df)) * DT)


def test_mapped_column_not_in_file(tmp_path: Path) -> None:
    expect_error(write(tmp_path, generic()), None, None, r"'Speedo' given for 'vel'", r"columns found: time, vel",
                 columns={"vel": "Speedo"})


def test_unicode_header_names(tmp_path: Path) -> None:
    df = generic().rename(columns={"vel": "Geschwindigkeit_ü", "acc": "加速度"})
    path = write(tmp_path, df)
    nfd = unicodedata.normalize("NFD", "GESCHWINDIGKEIT_Ü")  # other normal form and case: same name
    drive = load_drive(path, {"vel": nfd, "acc": "加速度"})
    np.testing.assert_array_equal(drive.frame["acc"], generic()["acc"])


def test_latin1_file_is_decoded(tmp_path: Path) -> None:
    text = GENERIC.read_text().replace("vel,", "Geschw_ü,", 1)
    drive = load_drive(write_text(tmp_path, text, encoding="latin-1"), {"vel": "geschw_ü"})
    assert drive.n == 200 and any("Latin-1" in note for note in drive.notes)


def test_bom_quotes_whitespace_and_case_in_header(tmp_path: Path) -> None:
    lines = GENERIC.read_text().splitlines()
    lines[0] = ' "Time" , "VEL",Trq ,"BRK",gear,  ALT,"acc",lat,TRUE_F_ROAD'
    drive = load_drive(write_text(tmp_path, "\ufeff" + "\r\n".join(lines) + "\r\n"))
    expected = load_drive(GENERIC).frame
    pd.testing.assert_frame_equal(drive.frame, expected)


def test_semicolon_and_decimal_comma(tmp_path: Path) -> None:
    path = write(tmp_path, generic(), sep=";", decimal=",")
    assert "0,05;" in path.read_text()
    pd.testing.assert_frame_equal(load_drive(path).frame, load_drive(GENERIC).frame)


def test_semicolon_with_decimal_point(tmp_path: Path) -> None:
    path = write(tmp_path, generic(), sep=";")
    pd.testing.assert_frame_equal(load_drive(path).frame, load_drive(GENERIC).frame)


def test_trailing_blank_lines(tmp_path: Path) -> None:
    drive = load_drive(write_text(tmp_path, GENERIC.read_text() + "\n\n   \n\n"))
    assert drive.n == 200


def test_blank_line_inside_data_is_reported_at_its_line(tmp_path: Path) -> None:
    lines = GENERIC.read_text().splitlines()
    lines.insert(line(50) - 1, "")
    expect_error(write_text(tmp_path, "\n".join(lines)), "time", 50, "--drop-invalid")


def test_duplicate_header_column(tmp_path: Path) -> None:
    text = GENERIC.read_text().replace("lat,", "VEL,", 1)
    expect_error(write_text(tmp_path, text), "vel", None, "appears 2 times")


def test_truth_json_is_loaded(tmp_path: Path) -> None:
    path = write(tmp_path, generic())
    (tmp_path / "truth.json").write_text(json.dumps({"mass": 1500.0, "c0": 0.1}))
    assert load_drive(path).truth == {"mass": 1500.0, "c0": 0.1}


@pytest.mark.parametrize(
    ("content", "pattern"), [("{mass: 1}", "not valid JSON"), ("[1, 2]", "expected a JSON object")]
)
def test_bad_truth_json(tmp_path: Path, content: str, pattern: str) -> None:
    path = write(tmp_path, generic())
    (tmp_path / "truth.json").write_text(content)
    with pytest.raises(DataError, match=pattern):
        load_drive(path)


def test_loader_writes_nothing(tmp_path: Path) -> None:
    path = write(tmp_path, generic())
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    load_drive(path, drop_invalid=True, resample=True)
    load_drive(tmp_path)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before


# --------------------------------------------------------------------------------------------------
# Validation rules, in the order of docs/data.md


def test_empty_file(tmp_path: Path) -> None:
    expect_error(write_text(tmp_path, ""), None, None, "empty file")
    expect_error(write_text(tmp_path, "\n \n", name="blank.csv"), None, None, "empty file")


def test_header_only(tmp_path: Path) -> None:
    expect_error(write_text(tmp_path, GENERIC.read_text().splitlines()[0] + "\n\n"), None, None, "header only")


def test_fewer_samples_than_history_window(tmp_path: Path) -> None:
    path = write(tmp_path, generic().iloc[:10])
    expect_error(path, None, None, r"10 data row\(s\), fewer than min_samples=25")
    assert load_drive(path, min_samples=10).n == 10


@pytest.mark.parametrize("column", ["trq", "vel"])  # without acc the target is dv/dt (test_noacc.py)
def test_missing_required_column(tmp_path: Path, column: str) -> None:
    message = expect_error(write(tmp_path, generic().drop(columns=column)), column, None,
                           r"missing required column", r"columns found: time, ", rf"--columns {column}=<file column>")
    assert f"{column}=none" not in message  # these cannot be declared absent


@pytest.mark.parametrize("column, meaning", [("brk", "the brake channel is off"), ("gear", "single speed"),
                                             ("alt", "a flat road is assumed")])
def test_missing_optional_column_is_absent_with_a_note(tmp_path: Path, column: str, meaning: str) -> None:
    drive = load_drive(write(tmp_path, generic().drop(columns=column)))
    assert column in drive.absent and column not in drive.present and not drive.has(column)
    assert column not in drive.frame.columns
    assert any(meaning in note and f"({column} not in the file)" in note for note in drive.notes), drive.notes


def test_non_numeric_value(tmp_path: Path) -> None:
    df = generic().astype({"vel": object})
    df.loc[8, "vel"] = "abc"
    df.loc[12, "vel"] = "n/v"
    expect_error(write(tmp_path, df), "vel", 8, r"non-numeric text in 2 row\(s\)", r"first bad value 'abc'")


def test_non_numeric_value_names_the_file_column(tmp_path: Path) -> None:
    df = generic().rename(columns={"acc": "AccX"}).astype({"AccX": object})
    df.loc[30, "AccX"] = "1.2.3"
    expect_error(write(tmp_path, df), "acc", 30, r"file column 'AccX'", r"'1\.2\.3'", columns={"acc": "AccX"})


def test_nan_and_inf(tmp_path: Path) -> None:
    df = generic()
    df.loc[[30, 31], "acc"] = np.nan
    df.loc[50, "acc"] = np.inf
    df.loc[60, "trq"] = -np.inf
    expect_error(write(tmp_path, df), "acc", 30, r"NaN/inf or empty value in 3 row\(s\)", r"also in trq",
                 r"--drop-invalid")


def test_drop_invalid_rows_of_a_timed_file_are_time_gaps(tmp_path: Path) -> None:
    """With a time column a dropped block is a gap: up to 3 missing samples bridged, 4 or more a new segment."""
    df = generic()
    df.loc[[30, 31], "acc"] = np.nan
    df.loc[50, "trq"] = np.inf
    df.loc[120:123, "vel"] = np.nan  # 4 rows: a step of 5 sample steps
    drive = load_drive(write(tmp_path, df), drop_invalid=True)
    assert drive.frame["segment"].value_counts().sort_index().tolist() == [120, len(df) - 124]
    kept = np.setdiff1d(np.arange(124, len(df)), [])
    np.testing.assert_allclose(drive.frame["vel"].to_numpy()[120:], df["vel"].to_numpy()[kept])
    inside = drive.frame["vel"].to_numpy()[29:33]  # bridged linearly between rows 29 and 32
    np.testing.assert_allclose(np.diff(inside), np.diff(inside)[0], atol=1e-9)
    note = next(n for n in drive.notes if "dropped" in n)
    assert re.search(r"dropped 7 rows with NaN/inf \(7 row\(s\), first at line\(s\) 32, 33, 52", note)
    assert "a dropped block is a time gap" in note
    assert any("gap(s) longer than 4 sample steps" in n and "first at line(s) 126" in n for n in drive.notes)


def test_drop_invalid_without_time_starts_new_segments(tmp_path: Path) -> None:
    df = generic().drop(columns="time")
    df.loc[[30, 31], "acc"] = np.nan
    df.loc[50, "trq"] = np.inf
    drive = load_drive(write(tmp_path, df), drop_invalid=True)
    kept = np.setdiff1d(np.arange(len(df)), [30, 31, 50])
    assert drive.n == kept.size
    assert drive.frame["segment"].tolist() == [0] * 30 + [1] * 18 + [2] * (len(df) - 51)
    np.testing.assert_array_equal(drive.frame["vel"], df["vel"].to_numpy()[kept])
    np.testing.assert_allclose(drive.frame["time"], np.arange(drive.n) * DT)
    note = next(n for n in drive.notes if "dropped" in n)
    assert note.endswith("each dropped block starts a new segment")


def test_a_lone_dash_is_a_missing_value(tmp_path: Path) -> None:
    """A logger app's "no reading" ('-', Torque Pro) is missing, not text: the NaN rule, or --drop-invalid."""
    df = generic().astype({"vel": object})
    df.loc[[40, 90], "vel"] = "-"
    df.loc[60, "vel"] = "--"
    expect_error(write(tmp_path, df), "vel", 40, r"NaN/inf or empty value in 3 row\(s\)")
    drive = load_drive(write(tmp_path, df), drop_invalid=True)
    assert drive.frame["segment"].nunique() == 1 and drive.n == len(df)


def test_drop_invalid_keeps_original_line_numbers_in_later_errors(tmp_path: Path) -> None:
    df = generic()
    df.loc[5, "acc"] = np.nan
    df["gear"] = df["gear"].astype(float)
    df.loc[40, "gear"] = 2.5
    expect_error(write(tmp_path, df), "gear", 40, "non-integer gear", drop_invalid=True)


def test_drop_invalid_leaving_too_few_rows(tmp_path: Path) -> None:
    df = generic().iloc[:30].copy()
    df.loc[10:, "acc"] = np.nan
    expect_error(write(tmp_path, df), None, None, r"only 10 sample\(s\) remain", drop_invalid=True)


@given(st.sets(st.integers(min_value=0, max_value=199), max_size=40))
@settings(max_examples=30, deadline=None)
def test_drop_invalid_segments_split_at_long_dropped_blocks(bad: set[int]) -> None:
    """A 10 Hz file: a run of 4 or more dropped rows (a step over 4 sample steps) starts a segment."""
    df = generic()
    df["time"] = np.arange(len(df)) * 0.1
    df.loc[sorted(bad), "vel"] = np.nan
    keep = ~np.isin(np.arange(len(df)), sorted(bad))
    idx = np.flatnonzero(keep)
    assume(idx.size >= 25 and not np.any(np.diff(idx) == 4))  # a step of exactly 4 sample steps is the edge
    cuts = int(np.sum(np.diff(idx) > 4))
    with tempfile.TemporaryDirectory() as folder:
        drive = load_drive(write(Path(folder), df), drop_invalid=True, min_samples=1)
    assert drive.frame["segment"].nunique() == cuts + 1
    segment = drive.frame["segment"].to_numpy()
    assert np.all(np.diff(segment) >= 0) and np.all(np.diff(segment) <= 1)


def test_time_duplicate(tmp_path: Path) -> None:
    df = generic()
    df.loc[40, "time"] = df.loc[39, "time"]
    expect_error(write(tmp_path, df), "time", 40, "not strictly increasing")


def test_clock_set_back_starts_a_new_segment(tmp_path: Path) -> None:
    """A clock reset (time jumps back by more than a gap would skip forward) is a segment break, not an error;
    a step back of one sample is still an unsorted file."""
    df = generic()
    df.loc[100:, "time"] = df.loc[100:, "time"] - 200.0
    drive = load_drive(write(tmp_path, df))
    assert drive.n == len(df)
    assert drive.frame["segment"].tolist() == [0] * 100 + [1] * (len(df) - 100)
    np.testing.assert_array_equal(drive.frame["vel"], df["vel"].to_numpy())
    note = next(n for n in drive.notes if "clock set back" in n)
    assert f"first at line(s) {line(100)}" in note and "by up to 199.9 s" in note  # 200 s less one 0.05 s step


def test_exactly_repeated_rows_are_dropped(tmp_path: Path) -> None:
    """A record written twice (time and every value equal) is dropped with a note; a repeated time with other
    values is still refused (test_time_duplicate)."""
    df = generic()
    twice = pd.concat([df.iloc[:41], df.iloc[40:41], df.iloc[41:]], ignore_index=True)
    drive = load_drive(write(tmp_path, twice))
    ref = load_drive(write(tmp_path, df, name="ref.csv"))
    pd.testing.assert_frame_equal(drive.frame, ref.frame)
    note = next(n for n in drive.notes if "repeat the previous row" in n)
    assert f"dropped 1 row(s)" in note and f"first at line(s) {line(41)}" in note


def test_time_unsorted(tmp_path: Path) -> None:
    df = generic()
    df.loc[[60, 61], "time"] = df.loc[[61, 60], "time"].to_numpy()
    expect_error(write(tmp_path, df), "time", 61, "not strictly increasing", resample=True)


def test_time_rate_outside_accepted_range(tmp_path: Path) -> None:
    df = generic()
    df["time"] = np.arange(len(df)) * 0.5
    expect_error(write(tmp_path, df), "time", None, r"sample rate 2 Hz \(median step 0.5 s\) is outside the accepted 5-200 Hz")


def test_time_in_milliseconds(tmp_path: Path) -> None:
    df = generic()
    df["time"] = np.arange(len(df)) * 50.0
    expect_error(write(tmp_path, df), "time", None, "looks like milliseconds", r"--columns time=<file column>:ms")


def test_resample_off_rate(tmp_path: Path) -> None:
    df = generic()
    df["time"] = np.arange(len(df)) * 0.1
    drive = load_drive(write(tmp_path, df))
    vel, gear = drive.frame["vel"].to_numpy(), drive.frame["gear"].to_numpy()
    assert drive.n == 2 * len(df) - 1
    inner = slice(20, -20)  # away from the filter's edges; a band-limited filter departs from linear by < 1 cm/s at the kinks
    np.testing.assert_allclose(vel[::2][inner], df["vel"].to_numpy()[inner], atol=1e-2)
    mid = 0.5 * (df["vel"].to_numpy()[:-1] + df["vel"].to_numpy()[1:])
    np.testing.assert_allclose(vel[1::2][inner], mid[inner], atol=1e-2)
    np.testing.assert_array_equal(gear[1::2], df["gear"].to_numpy()[:-1])  # previous value
    np.testing.assert_allclose(drive.frame["time"], np.arange(drive.n) * DT)
    assert any("resampled (anti-aliased polyphase FIR) 200 rows at 10 Hz" in note for note in drive.notes)


def test_time_gap_starts_a_new_segment(tmp_path: Path) -> None:
    df = generic().drop(index=range(100, 110)).reset_index(drop=True)
    drive = load_drive(write(tmp_path, df))
    assert drive.frame["segment"].value_counts().sort_index().tolist() == [100, len(df) - 100]
    np.testing.assert_allclose(drive.frame["vel"], df["vel"])  # on the 20 Hz grid: rows kept as they are
    assert any(re.search(r"gap\(s\) longer than 4 sample steps .* first at line\(s\) 102 .* longest 0.55 s; "
                         r"each starts a new segment", note) for note in drive.notes), drive.notes


def test_resample_bridges_gap(tmp_path: Path) -> None:
    full = generic()
    df = full.drop(index=range(100, 102)).reset_index(drop=True)  # a step of 3 dt: bridged
    drive = load_drive(write(tmp_path, df))
    assert drive.n == len(full) and drive.frame["segment"].nunique() == 1
    kept = np.setdiff1d(np.arange(len(full)), range(100, 102))
    np.testing.assert_allclose(drive.frame["vel"].to_numpy()[kept], full["vel"].to_numpy()[kept])
    inside = drive.frame["vel"].to_numpy()[99:103]
    np.testing.assert_allclose(np.diff(inside), np.diff(inside)[0])  # linear between rows 99 and 103
    assert (drive.frame["gear"].to_numpy()[100:102] == full["gear"][99]).all()
    assert any("interpolated" in note and "bridged 1 short gap(s) up to 0.15 s" in note for note in drive.notes)


def test_resample_bridges_a_dropped_row(tmp_path: Path) -> None:
    df = generic()
    df["time"] = np.arange(len(df)) * 0.1
    df.loc[100, "acc"] = np.nan
    drive = load_drive(write(tmp_path, df), drop_invalid=True, resample=True)
    assert drive.frame["segment"].nunique() == 1 and drive.n == 2 * len(df) - 1


def test_reversing_rows_are_dropped_with_a_new_segment(tmp_path: Path) -> None:
    """A parking manoeuvre (signed speed below -0.5 m/s, or gear -1) leaves the forward-motion model's data."""
    df = generic()
    df.loc[20:24, "vel"] = -2.0
    df.loc[60:61, "gear"] = -1
    drive = load_drive(write(tmp_path, df))
    kept = np.setdiff1d(np.arange(len(df)), [20, 21, 22, 23, 24, 60, 61])
    assert drive.n == kept.size
    np.testing.assert_array_equal(drive.frame["vel"], df["vel"].to_numpy()[kept])
    assert drive.frame["segment"].tolist() == [0] * 20 + [1] * 35 + [2] * (len(df) - 62)
    note = next(n for n in drive.notes if "reversing" in n)
    assert "speed below -0.5 m/s or gear -1" in note and f"7 row(s), first at line(s) {line(20)}" in note


def test_mostly_negative_speed_is_a_sign_convention_error(tmp_path: Path) -> None:
    df = generic()
    df["vel"] = -df["vel"]
    expect_error(write(tmp_path, df), "vel", None, r"sign convention flipped")


def test_negative_speed_noise_is_clipped(tmp_path: Path) -> None:
    df = generic()
    df.loc[[20, 21], "vel"] = -0.9 * NEGATIVE_SPEED_NOISE
    drive = load_drive(write(tmp_path, df))
    assert (drive.frame["vel"].iloc[[20, 21]] == 0).all() and (drive.frame["vel"] >= 0).all()
    note = next(n for n in drive.notes if "clipped" in n)
    assert f"first at line(s) {line(20)}, {line(21)}" in note


def test_gear_letters_park_neutral_reverse(tmp_path: Path) -> None:
    """A transmission position signal: P and N are neutral (0), R is reverse (its rows are dropped)."""
    df = generic()
    df["gear"] = df["gear"].astype(str)
    df.loc[0:9, "gear"] = "P"
    df.loc[100:104, "gear"] = "n"
    df.loc[150:152, "gear"] = "R"
    drive = load_drive(write(tmp_path, df))
    kept = np.setdiff1d(np.arange(len(df)), [150, 151, 152])
    assert drive.n == kept.size
    gear = drive.frame["gear"].to_numpy()
    assert (gear[:10] == 0).all() and (gear[100:105] == 0).all()
    np.testing.assert_array_equal(gear[10:100], df["gear"].to_numpy()[10:100].astype(float))
    assert any("gear letters N, P, R read as" in n and "18 row(s)" in n for n in drive.notes)
    assert any("reversing (gear -1)" in n for n in drive.notes)
    df.loc[50, "gear"] = "D"
    expect_error(write(tmp_path, df), "gear", 50, r"first bad value 'D'", r"a drive position such as 'D' names no gear")


@pytest.mark.parametrize(("value", "pattern"), [(2.5, r"non-integer gear .* first value 2\.5"),
                                                (MAX_GEAR + 1, rf"gear outside 0\.\.{MAX_GEAR} .* first value 13"),
                                                (-2, r"gear outside 0\.\.\d+ .* first value -2")])
def test_bad_gear(tmp_path: Path, value: float, pattern: str) -> None:
    df = generic().astype({"gear": float})
    df.loc[70, "gear"] = value
    expect_error(write(tmp_path, df), "gear", 70, pattern)


def test_speed_in_kmh(tmp_path: Path) -> None:
    df = generic()
    df.loc[5:, "vel"] = df.loc[5:, "vel"] * 3.6 + MAX_SPEED_MPS
    expect_error(write(tmp_path, df), "vel", 5, r"looks like km/h; state the unit with --columns vel=<file column>:kmh")


def test_negative_brake(tmp_path: Path) -> None:
    df = generic()
    df.loc[150, "brk"] = -1.0
    expect_error(write(tmp_path, df), "brk", 150, r"negative brake command", r"min -1")
    assert "never positive" not in expect_error(write(tmp_path, df), "brk", 150)


def test_brake_logged_negative_is_refused_with_the_way_out(tmp_path: Path) -> None:
    """A brake that is never positive (braking logged as negative pressure): the error says how to negate it,
    and brk=-brk loads the clean drive."""
    df = generic()
    assert df["brk"].max() > 0
    path = write(tmp_path, df.assign(brk=-df["brk"]))
    first = int(np.flatnonzero(df["brk"].to_numpy() > 0)[0])
    expect_error(path, "brk", first, r"it is never positive", r"--columns brk=-<file column>")
    drive = load_drive(path, parse_column_map("brk=-brk"))
    np.testing.assert_array_equal(drive.column("brk"), load_drive(GENERIC).column("brk"))


def test_brake_rounding_noise_is_clipped(tmp_path: Path) -> None:
    df = generic()
    df.loc[150, "brk"] = -1e-7  # within 1e-6 * max|brk|
    assert load_drive(write(tmp_path, df)).frame["brk"].min() == 0.0


def test_brake_that_never_reads_zero_gets_a_note(tmp_path: Path) -> None:
    """A zero offset of the brake sensor (+0.5 on a 12.5 maximum) acts like a constant brake force: noted."""
    df = generic()
    clean = load_drive(write(tmp_path, df))
    assert not any("never reads 0" in n for n in clean.notes)
    df["brk"] = df["brk"] + 0.5
    note = next(n for n in load_drive(write(tmp_path, df)).notes if "never reads 0" in n)
    assert "'brk'" in note and "below 0.5 (4% of the largest value)" in note


def test_brake_zero_noise_is_clipped_with_a_note(tmp_path: Path) -> None:
    """A pressure sensor's zero error around a released brake: within 2 % of the largest value (12.5)."""
    df = generic()
    df.loc[[150, 151], "brk"] = [-0.2, -0.05]
    drive = load_drive(write(tmp_path, df))
    assert drive.frame["brk"].min() == 0.0
    note = next(n for n in drive.notes if "small negative brake" in n)
    assert "'brk'" in note and f"2 row(s), first at line(s) {line(150)}" in note and "-0.25" in note
    df.loc[150, "brk"] = -0.3  # outside the band
    expect_error(write(tmp_path, df), "brk", 150, r"beyond the zero noise band -0.25")


def test_large_acceleration_is_a_note_not_an_error(tmp_path: Path) -> None:
    df = generic()
    df.loc[[0, 1, 2], "acc"] = [20.0, 40.0, -16.0]
    drive = load_drive(write(tmp_path, df))
    note = next(n for n in drive.notes if "transient" in n)
    assert "'acc'" in note and "3 row(s), first at line(s) 2, 3, 4" in note
    np.testing.assert_array_equal(drive.frame["acc"].iloc[:3], [20.0, 40.0, -16.0])


def test_constant_signals_are_valid(tmp_path: Path) -> None:
    df = generic()
    for name in ("vel", "trq", "brk", "gear", "alt", "acc"):
        df[name] = df[name].iloc[0]
    drive = load_drive(write(tmp_path, df))
    assert drive.n == len(df) and drive.notes == []


def test_messages_are_one_line_even_for_multiline_input(tmp_path: Path) -> None:
    with pytest.raises(DataError) as info:
        load_drive(tmp_path / "a\nb.csv")
    assert "\n" not in str(info.value)


def test_docs_examples_run(monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOCS.read_text(), flags=re.S)
    assert blocks
    monkeypatch.chdir(DOCS.parents[1])
    for block in blocks:
        exec(compile(block, str(DOCS), "exec"), {})


def test_60k_rows_load(tmp_path: Path) -> None:
    header, *body = BENCHMARK.read_text().splitlines()
    path = write_text(tmp_path, "\n".join([header, *body * 500]) + "\n")
    drive = load_drive(path)  # its speed is measured by benchmarks/run_benchmarks.py, not asserted here
    assert drive.n == 60_000
