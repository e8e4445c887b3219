"""Real logs as they come (issue 10, data side): units in headers and in --columns, `#` headers, rates of
5-200 Hz with anti-aliased resampling, jitter, gaps, channels that follow the data, gears from rpm."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from phvehicle.datasets.gears import assign_gears, gear_ratios
from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import DataError
from phvehicle.datasets.units import FOOT, G0, KMH, MPH

# the shared real logs next to the project (../shared), also seen from a git worktree further down
REAL = next((p / "shared" / "data" / "real" for p in Path(__file__).resolve().parents
             if (p / "shared" / "data" / "real").is_dir()), Path("/nonexistent"))


def drive_frame(n: int = 400, rate: float = 20.0, seed: int = 0) -> pd.DataFrame:
    """A smooth, consistent drive in SI units: speed 8-12 m/s, acc = dv/dt, a gentle hill."""
    t = np.arange(n) / rate
    vel = 10.0 + 2.0 * np.sin(2 * np.pi * t / 20.0)
    acc = 2.0 * 2 * np.pi / 20.0 * np.cos(2 * np.pi * t / 20.0)
    rng = np.random.default_rng(seed)
    return pd.DataFrame({"time": t, "vel": vel, "trq": 50 + 10 * rng.standard_normal(n), "brk": 0.0,
                         "gear": 3, "alt": 100 + 0.01 * np.cumsum(vel) / rate, "acc": acc})


def write_text(path: Path, text: str, encoding: str = "utf-8") -> Path:
    path.write_bytes(text.encode(encoding))
    return path


# --------------------------------------------------------------------------------------------------
# Units


def test_header_units_semicolon_latin1_crlf_are_converted(tmp_path: Path) -> None:
    """A file like the BMW i3 logs: ';', Latin-1 (°C), CRLF, units in brackets, km/h, ft and g."""
    df = drive_frame()
    body = pd.DataFrame({"Time [s]": df.time, "Velocity [km/h]": df.vel / KMH, "Elevation [ft]": df.alt / FOOT,
                         "Motor Torque [Nm]": df.trq, "Accel [g]": df.acc / G0, "Temp [°C]": 20.0})
    path = write_text(tmp_path / "trip.csv", body.to_csv(sep=";", index=False, lineterminator="\r\n"), "latin-1")
    drive = load_drive(path, parse_column_map("time=Time [s],vel=Velocity [km/h],alt=Elevation [ft],"
                                              "trq=Motor Torque [Nm],acc=Accel [g]"))
    np.testing.assert_allclose(drive.column("vel"), df.vel, rtol=1e-12)
    np.testing.assert_allclose(drive.column("alt"), df.alt, rtol=1e-12)
    np.testing.assert_allclose(drive.column("acc"), df.acc, rtol=1e-12, atol=1e-15)
    described = {c.column: c.describe() for c in drive.conversions}
    assert described["vel"] == "vel <- 'Velocity [km/h]' [km/h, header]: x 0.277778 -> m/s"
    assert described["alt"] == "alt <- 'Elevation [ft]' [ft, header]: x 0.3048 -> m"
    assert described["acc"] == "acc <- 'Accel [g]' [g, header]: x 9.80665 -> m/s^2"
    assert "passed through" in described["trq"]
    assert drive.present == {"vel", "trq", "alt", "acc"} and drive.absent == {"brk", "gear"}
    assert any("not valid UTF-8, decoded as Latin-1" in note for note in drive.notes)


def test_unit_without_brackets_name_matches_and_stated_unit(tmp_path: Path) -> None:
    """`vel=Velocity` finds 'Velocity (MPH)'; 'AccX Gs' is in g; a stated unit wins over none."""
    df = drive_frame()
    body = pd.DataFrame({"t_ms": df.time * 1e3, "Velocity (MPH)": df.vel / MPH, "trq": df.trq, "AccX Gs": df.acc / G0,
                         "speed2": df.vel / KMH})
    path = tmp_path / "d.csv"
    body.to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("time=t_ms:ms,vel=Velocity,acc=AccX Gs"))
    np.testing.assert_allclose(drive.column("vel"), df.vel, rtol=1e-12)
    np.testing.assert_allclose(drive.column("acc"), df.acc, rtol=1e-12, atol=1e-15)
    assert drive.n == len(df)  # time in ms: 20 Hz, taken as is
    other = load_drive(path, parse_column_map("time=t_ms:ms,vel=speed2:kph,acc=AccX Gs"))
    np.testing.assert_allclose(other.column("vel"), df.vel, rtol=1e-12)
    assert [c.source for c in other.conversions if c.column in ("time", "vel")] == ["--columns", "--columns"]


@pytest.mark.parametrize("unit, factor", [("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("µs", 1e-6)])
def test_time_units_and_epoch(tmp_path: Path, unit: str, factor: float) -> None:
    df = drive_frame(rate=25.0)
    df["time"] = (1.692e9 + df["time"]) / factor
    path = tmp_path / "d.csv"
    df.rename(columns={"time": f"time ({unit})"}).to_csv(path, index=False, float_format="%.17g")
    drive = load_drive(path)
    assert drive.n == 320  # 16 s at 25 Hz -> 20 Hz
    assert any("absolute time" in note and "epoch seconds" in note for note in drive.notes)


def test_hash_header_line_with_comments_before_it(tmp_path: Path) -> None:
    df = drive_frame()
    header = "# time(s),vx(m/s),trq,ax(m/s^2)"
    rows = "\n".join(f"{a:.6f},{b:.6f},{c:.6f},{d:.6f}" for a, b, c, d in zip(df.time, df.vel, df.trq, df.acc))
    path = write_text(tmp_path / "race.csv", f"# logger 1.2, car 7\n{header}\n{rows}\n")
    drive = load_drive(path, parse_column_map("time=time(s),vel=vx(m/s),acc=ax(m/s^2)"))
    assert drive.n == len(df)
    np.testing.assert_allclose(drive.column("vel"), df.vel, atol=1e-6)


@pytest.mark.parametrize("header, columns, pattern", [
    ("Speed [furlong/h]", "vel=Speed [furlong/h]",
     r"column 'vel' \(file column 'Speed \[furlong/h\]'\): unknown unit 'furlong/h' for vel \(speed\); known units: "
     r"m/s, km/h, mph, ft/s \(speed\)"),
    ("Speed [s]", "vel=Speed [s]", r"unit 's' is a unit of time, but vel is a speed"),
])
def test_unknown_header_unit_is_one_line_error(tmp_path: Path, header: str, columns: str, pattern: str) -> None:
    df = drive_frame().rename(columns={"vel": header})
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    with pytest.raises(DataError, match=re.escape(path.name)) as info:
        load_drive(path, parse_column_map(columns))
    assert re.search(pattern, str(info.value)) and "\n" not in str(info.value), str(info.value)


@pytest.mark.parametrize("text, pattern", [
    ("vel=Speed:furlong", r"--columns 'vel=Speed:furlong': unknown unit 'furlong' for vel \(speed\); known units: m/s"),
    ("acc=AccX:kmh", r"unit 'kmh' is a unit of speed, but acc is a acceleration"),
    ("vel=:kmh", r"a unit needs a file column"),
])
def test_unknown_stated_unit(text: str, pattern: str) -> None:
    with pytest.raises(DataError, match=pattern):
        parse_column_map(text)


def test_command_units_pass_through(tmp_path: Path) -> None:
    df = drive_frame().rename(columns={"trq": "throttle_ped_cmd(%)", "brk": "brake_ped_cmd(kPa)"})
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("trq=throttle_ped_cmd(%),brk=brake_ped_cmd(kPa)"))
    np.testing.assert_array_equal(drive.column("trq"), df["throttle_ped_cmd(%)"])
    assert {c.column: c.unit for c in drive.conversions}["brk"] == "kPa"


# --------------------------------------------------------------------------------------------------
# Rates


def amplitude(y: np.ndarray, f: float, dt: float) -> float:
    t = np.arange(y.size) * dt
    return float(2 * abs(np.mean(y * np.exp(-2j * np.pi * f * t))))


def test_100hz_vibration_does_not_alias(tmp_path: Path) -> None:
    """15 Hz at 100 Hz would fold to 5 Hz at 20 Hz; the anti-aliasing filter removes it (>= 40 dB)."""
    rate, n = 100.0, 12_000
    t = np.arange(n) / rate
    slow = 0.5 * np.sin(2 * np.pi * 1.0 * t)
    df = pd.DataFrame({"time": t, "vel": 10 + 0.5 / (2 * np.pi) * (1 - np.cos(2 * np.pi * t)), "trq": 50.0,
                       "acc": slow + 1.0 * np.sin(2 * np.pi * 15.0 * t)})
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    drive = load_drive(path)
    acc = drive.column("acc")[100:-100]  # away from the segment ends
    alias, kept = amplitude(acc, 5.0, drive.dt), amplitude(acc, 1.0, drive.dt)
    naive = amplitude(df["acc"].to_numpy()[::5][100:-100], 5.0, drive.dt)
    assert naive > 0.9  # what plain decimation would keep of the 1.0 m/s^2 vibration
    assert alias < 0.01  # at most 1 % of it reaches 5 Hz
    assert kept == pytest.approx(0.5, rel=0.01)  # the passband is untouched
    assert any("resampled (anti-aliased polyphase FIR) 12000 rows at 100 Hz" in note for note in drive.notes)


@pytest.mark.parametrize("rate", [5.0, 10.0, 25.0, 50.0, 200.0])
def test_rates_5_to_200_hz_with_jitter(tmp_path: Path, rate: float) -> None:
    """Jittered time stamps (+-30 % of a step) at any rate in range give the 20 Hz signal."""
    rng = np.random.default_rng(1)
    n = int(60 * rate)
    t = np.cumsum(np.full(n, 1.0 / rate) * (1 + 0.3 * rng.uniform(-1, 1, n)))
    f = 0.3  # Hz: inside every rate's passband
    df = pd.DataFrame({"time": t, "vel": 10 + np.sin(2 * np.pi * f * t), "trq": 1.0,
                       "acc": 2 * np.pi * f * np.cos(2 * np.pi * f * t)})
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False, float_format="%.9f")
    drive = load_drive(path)
    grid = t[0] + np.arange(drive.n) * drive.dt
    inner = slice(100, -100)  # 5 s from the ends: the filter's start-up
    np.testing.assert_allclose(drive.column("vel")[inner], (10 + np.sin(2 * np.pi * f * grid))[inner], atol=5e-3)


def test_rate_above_200_hz_is_refused(tmp_path: Path) -> None:
    df = drive_frame(rate=500.0)
    path = tmp_path / "d.csv"
    df.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"d.csv: column 'time': sample rate 500 Hz .* outside the accepted 5-200 Hz"):
        load_drive(path)


# --------------------------------------------------------------------------------------------------
# Channels follow the data; gears from rpm


def sim_with_rpm(seed: int, minutes: float = 15.0) -> tuple[pd.DataFrame, np.ndarray]:
    """A simulated drive with an engine-speed column built from its truth: rpm = v x 60 i_G / (2 pi r) in
    gear (at least idle, the launch speed while the clutch slips), idle in neutral, 5 rpm noise, 1 rpm steps."""
    from phvehicle.datasets.simulator import simulate

    sim = simulate(seed, minutes)
    f, truth = sim.frame, sim.truth
    per = np.array([0.0] + [truth["gear_ratios"][str(g)] * 60 / (2 * math.pi * truth["tyre_radius_m"])
                            for g in range(1, 7)])
    gear, v = f["gear"].to_numpy(), f["true_vel"].to_numpy()
    idle, launch = truth["car"]["idle_rpm"], truth["car"]["launch_rpm"]
    rpm = np.where(gear > 0, np.maximum(v * per[gear], idle), idle)
    rpm = np.where((gear == 1) & (v * per[1] < launch), launch, rpm)
    rpm = np.round(rpm + np.random.default_rng(seed).normal(0.0, 5.0, rpm.size))
    out = f.drop(columns=[c for c in f.columns if c.startswith("true_")]).drop(columns="gear")
    out["rpm"] = rpm
    return out, gear


@pytest.mark.parametrize("seed", [3, 11])
def test_gears_derived_from_rpm(tmp_path: Path, seed: int) -> None:
    frame, truth = sim_with_rpm(seed)
    path = tmp_path / "d.csv"
    frame.rename(columns={"rpm": "Engine Speed [1/min]"}).to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("rpm=Engine Speed [1/min]"))
    assert drive.gear_source == "rpm" and drive.has("gear") and "gear" in drive.present
    assert len(drive.gear_ratios) == 6
    gear = drive.frame["gear"].to_numpy()
    moving = drive.column("vel") > 1.0
    accuracy = float(np.mean(gear[moving] == truth[moving]))
    assert accuracy >= 0.98, accuracy
    assert any("6 gear(s) derived from rpm / vel" in note for note in drive.notes)


def test_gear_clusters_from_ratios_alone() -> None:
    rng = np.random.default_rng(0)
    true = np.array([300.0, 180.0, 120.0, 90.0])
    g = rng.integers(0, 4, 5000)
    v = rng.uniform(3, 30, 5000)
    rpm = v * true[g] * (1 + 0.005 * rng.standard_normal(5000))
    ratios = gear_ratios(rpm / v)
    np.testing.assert_allclose(ratios, true, rtol=0.005)
    assert np.mean(assign_gears(v, rpm, ratios, np.zeros(5000)) == g + 1) > 0.999


def test_declared_gear_none_with_rpm_derives_nothing(tmp_path: Path) -> None:
    frame, _ = sim_with_rpm(3, minutes=3.0)
    path = tmp_path / "d.csv"
    frame.to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("gear=none"))
    assert drive.gear_source is None and not drive.has("gear") and drive.has("rpm")


@pytest.mark.skipif(not REAL.is_dir(), reason="shared real logs absent")
def test_real_logs_load_with_units_and_rates() -> None:
    bmw = load_drive(REAL / "bmw_i3", parse_column_map(
        "time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],acc=Longitudinal Acceleration [m/s^2]"))
    assert len(bmw.trips) == 4 and bmw.present == {"vel", "trq", "alt", "acc"}
    assert 30.0 < bmw.column("vel").max() < 45.0  # 152 km/h in m/s
    iac = load_drive(REAL / "iac_av21" / "Putnam_park2023_run4_2.csv", parse_column_map(
        "time=time(s),vel=vx(m/s),trq=throttle_ped_cmd(%),brk=brake_ped_cmd(kPa),acc=ax(m/s^2)"))
    assert iac.n == pytest.approx(11_900 * 20 / 25, abs=2) and iac.present == {"vel", "trq", "brk", "acc"}
