"""Stretches a logger held or interpolated instead of measuring (datasets/fills.py, docs/data.md rule 11).

The fixture imitates a 10 Hz EV log written with two decimals (speed in km/h, acceleration in m/s^2): noisy
channels, a climb, standstills; the fills are the two kinds seen in public logs: a gap closed by linear
interpolation of every channel, and a logger that holds its last record while the car drives on.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from phvehicle.datasets.fills import FILL_MIN_S_NO_ACC
from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import DataError

COLS = "time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],acc=Acc [m/s^2],brk=none,gear=none"
NO_ACC = COLS.replace("acc=Acc [m/s^2]", "acc=none")
RATE = 10.0


def ev_log(minutes: float = 12.0, seed: int = 3) -> pd.DataFrame:
    """Stop-and-go and cruising, with accelerometer noise (0.05 m/s^2) and two-decimal rounding."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(minutes * 60 * RATE)) / RATE
    target = np.clip(14.0 + 10.0 * np.sin(2 * np.pi * t / 240.0) + 4.0 * np.sin(2 * np.pi * t / 37.0), 0.0, None)
    target[(t % 300.0) < 20.0] = 0.0  # a stop every 5 minutes
    v = np.zeros_like(t)
    for k in range(1, t.size):  # a driver following the target with a first-order lag
        v[k] = max(v[k - 1] + (target[k] - v[k - 1]) / 4.0 / RATE, 0.0)
    a = np.gradient(v, t)
    trq = (1440 * (a + 0.1) + 0.4 * v**2) / 27.0
    return pd.DataFrame({
        "Time [s]": np.round(t, 2),
        "Velocity [km/h]": np.round(3.6 * v, 2),
        "Elevation [m]": np.round(500.0 + 0.02 * np.cumsum(v) / RATE, 2),
        "Motor Torque [Nm]": np.round(trq + rng.normal(0, 0.5, t.size), 2),
        "Acc [m/s^2]": np.round(a + rng.normal(0, 0.05, t.size), 2),
    })


def interpolate(df: pd.DataFrame, lo: int, hi: int) -> pd.DataFrame:
    """Rows lo+1..hi-1 replaced by the line between rows lo and hi, rounded as the logger writes."""
    out = df.copy()
    w = (np.arange(lo + 1, hi) - lo) / (hi - lo)
    for c in df.columns[1:]:
        out.loc[lo + 1:hi - 1, c] = np.round(df[c][lo] + w * (df[c][hi] - df[c][lo]), 2)
    return out


def hold(df: pd.DataFrame, lo: int, hi: int) -> pd.DataFrame:
    """Rows lo+1..hi-1 repeat row lo's values (time runs on)."""
    out = df.copy()
    for c in df.columns[1:]:
        out.loc[lo + 1:hi - 1, c] = df[c][lo]
    return out


def load(tmp_path: Path, df: pd.DataFrame, cols: str = COLS, name: str = "trip.csv"):
    path = tmp_path / name
    df.to_csv(path, sep=";", index=False)
    return load_drive(path, parse_column_map(cols))


def fill_note(drive) -> str:
    notes = [n for n in drive.notes if "held or interpolated by the logger" in n]
    assert len(notes) <= 1
    return notes[0] if notes else ""


def moving_row(df: pd.DataFrame, after: int, speed_kmh: float = 30.0) -> int:
    return int(np.flatnonzero((df["Velocity [km/h]"].to_numpy() > speed_kmh) & (np.arange(len(df)) >= after))[0])


def test_the_clean_log_has_no_fill(tmp_path: Path) -> None:
    """Noisy channels at two decimals, standstills (every channel constant, v = 0) included: nothing dropped."""
    df = ev_log()
    drive = load(tmp_path, df)
    assert fill_note(drive) == ""
    assert drive.frame["segment"].nunique() == 1
    assert fill_note(load(tmp_path, df, NO_ACC, "noacc.csv")) == ""


def test_an_interpolated_gap_is_dropped_and_splits_the_trip(tmp_path: Path) -> None:
    """A 60 s gap closed by straight lines in every channel: exactly the line's rows go, the trip becomes two
    segments, and the rest loads as the clean file does."""
    df = ev_log()
    lo = moving_row(df, 1500)
    hi = lo + 600
    drive = load(tmp_path, interpolate(df, lo, hi))
    note = fill_note(drive)
    assert "acc on a line" in note or "every channel repeated" in note
    dropped = int(note.split(" row(s)")[0].rsplit(" ", 1)[1])
    assert hi - lo - 1 <= dropped <= hi - lo + 1 + 2  # the filled rows and at most the two end samples on the line
    assert f"first at line(s) {lo + 2}," in note or f"first at line(s) {lo + 3}," in note  # line 2 is row 0
    assert drive.frame["segment"].nunique() == 2
    clean = load(tmp_path, df, name="clean.csv")
    assert abs((clean.n - drive.n) - 2 * dropped) <= 4  # 10 Hz rows -> 20 Hz samples


def test_interpolation_on_a_jittered_clock_is_found(tmp_path: Path) -> None:
    """The line is a line in time, not in row number: +-10 % jitter of the time stamps changes nothing."""
    df = ev_log()
    rng = np.random.default_rng(11)
    df["Time [s]"] = np.round(df["Time [s]"] + rng.uniform(-0.01, 0.01, len(df)), 3)
    lo = moving_row(df, 2000)
    hi = lo + 300
    t = df["Time [s]"].to_numpy()
    out = df.copy()
    w = (t[lo + 1:hi] - t[lo]) / (t[hi] - t[lo])
    for c in df.columns[1:]:
        out.loc[lo + 1:hi - 1, c] = np.round(df[c][lo] + w * (df[c][hi] - df[c][lo]), 2)
    assert "held or interpolated" in fill_note(load(tmp_path, out))


def test_a_frozen_logger_is_dropped(tmp_path: Path) -> None:
    """The logger holds its last record for the last 2 minutes while the car drives on (speed > 30 km/h):
    the acceleration follows the (frozen) speed, so it is the every-channel rule that catches it."""
    df = ev_log()
    lo = moving_row(df, len(df) - 1500)
    drive = load(tmp_path, hold(df, lo, len(df)))
    note = fill_note(drive)
    assert "every channel repeated" in note and "does not follow" not in note
    assert drive.frame["segment"].nunique() == 1
    clean = load(tmp_path, df.iloc[:lo + 1], name="head.csv")
    assert 0 <= clean.n - drive.n <= 6  # the line may take in up to 2 real rows before the hold (4 samples at 20 Hz)


def test_a_parked_logger_holding_is_kept(tmp_path: Path) -> None:
    """Every channel constant while standing (v = 0): nothing to drop (the car measures nothing by moving)."""
    df = ev_log()
    stop = int(np.flatnonzero(df["Velocity [km/h]"].to_numpy() == 0.0)[20])
    assert fill_note(load(tmp_path, hold(df, stop, stop + 160))) == ""


def test_a_stuck_accelerometer_is_dropped(tmp_path: Path) -> None:
    """Only acc freezes (the others keep measuring) for 30 s of driving: dropped as not following the speed."""
    df = ev_log()
    lo = moving_row(df, 3000)
    out = df.copy()
    out.loc[lo + 1:lo + 300, "Acc [m/s^2]"] = df["Acc [m/s^2]"][lo]
    note = fill_note(load(tmp_path, out))
    assert "acc on a line that does not follow the speed" in note and "every channel" not in note


def test_an_accelerometer_that_never_moves_is_refused(tmp_path: Path) -> None:
    """acc = 0 throughout (a logger writing 0 for a missing sensor): a one-line error with the way out."""
    df = ev_log().assign(**{"Acc [m/s^2]": 0.0})
    with pytest.raises(DataError, match=r"trip.csv: column 'acc': linear in time \(or constant\) and not following "
                                        r"the speed in 100% of the moving rows .*declare acc=none"):
        load(tmp_path, df)
    assert load(tmp_path, df, NO_ACC, "noacc.csv").acc_source == "speed"


def test_without_an_accelerometer_only_long_fills_count(tmp_path: Path) -> None:
    """Without acc, every channel must lie on a line for FILL_MIN_S_NO_ACC: a 20 s constant-torque launch whose
    speed is a straight line at 0.01 km/h resolution is driving; a 60 s hold is a fill."""
    df = ev_log()
    lo = moving_row(df, 2000, 10.0)
    launch = df.copy()
    n = int(20 * RATE)
    launch.loc[lo:lo + n, "Velocity [km/h]"] = np.round(df["Velocity [km/h]"][lo] + 3.6 * 1.2 * np.arange(n + 1) / RATE, 2)
    launch.loc[lo:lo + n, "Motor Torque [Nm]"] = 250.0
    assert FILL_MIN_S_NO_ACC > 20
    assert fill_note(load(tmp_path, launch, NO_ACC, "launch.csv")) == ""
    lo = moving_row(df, 4000)
    held = fill_note(load(tmp_path, hold(df, lo, lo + 600), NO_ACC, "held.csv"))
    assert "every channel on a line" in held and "up to 60 s" in held
