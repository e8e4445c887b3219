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
from phvehicle.datasets.units import FOOT, G0, KMH, KNOT, MPH

from conftest import REAL  # noqa: E402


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


def test_phone_app_export_knots_milli_g_and_dashes(tmp_path: Path) -> None:
    """A phone OBD app's export (like Torque Pro): 'Device Time' stamps, '(Meters/second)', knots, milli-g,
    and '-' where a channel had no reading in a row (--drop-invalid bridges the scattered rows)."""
    df = drive_frame(rate=10.0)
    stamps = pd.Timestamp("2016-06-18 15:12:31") + pd.to_timedelta(df.time, unit="s")
    speed = (df.vel / KNOT).round(4).astype(object)
    speed[3::7] = "-"
    body = pd.DataFrame({"Device Time": stamps.dt.strftime("%d-%b-%Y %H:%M:%S.%f").str[:-3],
                         "GPS Speed (Meters/second)": df.vel, "Speed (GPS)(knots)": speed,
                         "Torque(Nm)": df.trq, "Acceleration Sensor(X axis)(mg)": df.acc / G0 * 1e3,
                         "Altitude": df.alt})
    path = tmp_path / "trackLog.csv"
    body.to_csv(path, index=False)
    columns = ("time=Device Time,vel=Speed (GPS)(knots),trq=Torque(Nm),acc=Acceleration Sensor(X axis)(mg),"
               "alt=Altitude")
    with pytest.raises(DataError, match=r"column 'vel': NaN/inf or empty value in 57 row\(s\), first at line\(s\) 5, 12,"):
        load_drive(path, parse_column_map(columns))
    drive = load_drive(path, parse_column_map(columns), drop_invalid=True)
    assert drive.frame["segment"].nunique() == 1
    reference = load_drive(path, parse_column_map(columns.replace("Speed (GPS)(knots)", "GPS Speed (Meters/second)")))
    assert drive.n == reference.n
    for name in ("vel", "acc"):  # the bridged rows are interpolated: close, not equal
        error = np.sqrt(np.mean((drive.column(name) - reference.column(name)) ** 2))
        assert error < 1e-3 * np.std(reference.column(name)), (name, error)
    described = {c.column: c.describe() for c in drive.conversions}
    assert described["vel"] == "vel <- 'Speed (GPS)(knots)' [knots, header]: x 0.514444 -> m/s"
    assert described["acc"] == "acc <- 'Acceleration Sensor(X axis)(mg)' [mg, header]: x 0.00980665 -> m/s^2"
    assert {c.column: c.describe() for c in reference.conversions}["vel"].endswith("[Meters/second, header]: already SI")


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


def test_an_acc_that_points_backwards_is_refused_and_negated_on_request(tmp_path: Path) -> None:
    """acc = -dv/dt (a sensor mounted reversed): a one-line error with the way out; `acc=-AccX` loads the clean
    drive exactly and says so; a column named '-x' is matched as it is; time and gear cannot be negated."""
    df = drive_frame()
    path = tmp_path / "reversed.csv"
    df.assign(acc=-df.acc).rename(columns={"acc": "AccX"}).to_csv(path, index=False)
    with pytest.raises(DataError) as info:
        load_drive(path, parse_column_map("acc=AccX"))
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: column 'acc'") and "correlation -1.00" in message
    assert "acc points backwards" in message and "--columns acc=-<file column>" in message
    drive = load_drive(path, parse_column_map("acc=-AccX"))
    np.testing.assert_allclose(drive.column("acc"), df.acc, rtol=1e-12, atol=1e-15)
    (conv,) = [c for c in drive.conversions if c.column == "acc"]
    assert conv.negated and conv.factor == -1.0 and "negated (--columns)" in conv.describe()
    literal = tmp_path / "literal.csv"
    df.rename(columns={"acc": "-AccX"}).to_csv(literal, index=False)
    np.testing.assert_allclose(load_drive(literal, parse_column_map("acc=-AccX")).column("acc"), df.acc, rtol=1e-12)
    for entry in ("gear=-gear", "time=-time"):
        with pytest.raises(DataError, match="cannot be negated"):
            load_drive(path, parse_column_map(f"acc=-AccX,{entry}"))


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
     r"m/s, km/h, mph, ft/s, kn \(speed\)"),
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


@pytest.mark.parametrize("seed", [3, 11])
def test_gears_derived_from_a_5_hz_log_in_whole_km_h(tmp_path: Path, seed: int) -> None:
    """An OBD-like log: every fourth sample (5 Hz, resampled up to 20 Hz) and speed in whole km/h."""
    frame, truth = sim_with_rpm(seed)
    slow = frame.iloc[::4].copy()
    slow["time"] = np.arange(len(slow)) * 0.2
    slow["vel"] = np.round(slow["vel"] * 3.6)
    path = tmp_path / "obd.csv"
    slow.rename(columns={"vel": "Speed [km/h]", "rpm": "Engine RPM [RPM]"}).to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("vel=Speed [km/h],rpm=Engine RPM [RPM]"))
    assert len(drive.gear_ratios) == 6
    gear = drive.frame["gear"].to_numpy()
    n = min(gear.size, truth.size)
    moving = drive.column("vel")[:n] > 1.0
    accuracy = float(np.mean(gear[:n][moving] == truth[:n][moving]))
    assert accuracy >= 0.98, accuracy


def test_gear_clusters_from_ratios_alone() -> None:
    rng = np.random.default_rng(0)
    true = np.array([300.0, 180.0, 120.0, 90.0])
    g = rng.integers(0, 4, 5000)
    v = rng.uniform(3, 30, 5000)
    rpm = v * true[g] * (1 + 0.005 * rng.standard_normal(5000))
    ratios = gear_ratios(rpm / v)
    np.testing.assert_allclose(ratios, true, rtol=0.005)
    assert np.mean(assign_gears(v, rpm, ratios, np.zeros(5000)) == g + 1) > 0.999


def test_one_exact_ratio_is_one_gear() -> None:
    """A single-speed car's motor speed (or a noiseless ratio) fills one histogram bin at the edge: still a gear."""
    v = np.random.default_rng(1).uniform(3, 30, 3000)
    for rpm in (v * 120.0, np.round(v * 900.0)):
        ratios = gear_ratios(rpm / v)
        assert ratios.size == 1
        assert np.mean(assign_gears(v, rpm, ratios, np.zeros(v.size)) == 1) == 1.0


def test_launch_slip_is_first_gear_at_any_speed() -> None:
    """A tall first gear (the race car's 314 rpm per m/s) slips at a 3000 rpm launch until 9.6 m/s: first
    gear all the way while the car accelerates; the same ratio while decelerating is neutral (idle)."""
    ratios = np.array([313.8, 229.6, 181.0])
    v = np.linspace(0.6, 14.0, 400)
    rpm = np.maximum(3000.0, v * ratios[0])
    launch = assign_gears(v, rpm, ratios, np.full(v.size, 4.0))
    assert np.all(launch == 1), v[launch != 1]
    coast = assign_gears(v[v < 4.5], np.full(int(np.sum(v < 4.5)), 1500.0), ratios, np.full(int(np.sum(v < 4.5)), -2.0))
    assert np.all(coast == 0)


@pytest.mark.parametrize("rate", [25.0, 100.0, 10.0])
def test_a_resampled_shift_is_never_neutral(tmp_path: Path, rate: float) -> None:
    """Upshifts in a log at its own rate: the anti-aliasing filter would blend the two gears' rpm into
    in-between ratios (neutral) around every shift; the ratio of the logged samples is kept instead."""
    t = np.arange(0.0, 60.0, 1.0 / rate)
    v = 10.0 + 0.3 * t
    per = np.where((t % 12.0) < 6.0, 300.0, 200.0)  # a shift every 6 s, between two ratios 50 % apart
    frame = pd.DataFrame({"clock": t, "speed": v, "cmd": 100.0, "ax": 0.3, "eng": v * per})
    path = tmp_path / "shifts.csv"
    frame.to_csv(path, index=False)
    drive = load_drive(path, parse_column_map("time=clock,vel=speed,trq=cmd,acc=ax,rpm=eng,brk=none,alt=none"))
    gear = drive.frame["gear"].to_numpy()
    assert set(np.unique(gear)) == {1, 2}
    grid = np.arange(gear.size) * drive.dt
    expected = np.where((grid % 12.0) < 6.0, 1, 2)
    assert np.sum(gear != expected) <= 10 * (1 + int(20.0 / rate)), np.flatnonzero(gear != expected)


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


# --------------------------------------------------------------------------------------------------
# Accelerometer frame, bias per trip, splits


@pytest.fixture(scope="module")
def sim30():
    from phvehicle.datasets.simulator import simulate

    return simulate(3, 30.0)


def sim_drive(sim, kappa: float = 0.0, trips: int = 1, biases: tuple[float, ...] = ()):
    """The simulated drive as a Drive, its accelerometer sensing kappa x g sin(theta) (truth: true_grade), cut into
    `trips` files with their own extra bias."""
    from phvehicle.datasets.schema import Drive, Trip

    f = sim.frame.copy()
    f["acc"] = f["acc"] + kappa * 9.81 * f["true_grade"]
    bounds = np.linspace(0, len(f), trips + 1).astype(int)
    f["segment"] = np.repeat(np.arange(trips), np.diff(bounds))
    for i, b in enumerate(biases):
        f.loc[bounds[i]:bounds[i + 1] - 1, "acc"] += b
    return Drive(frame=f, source="sim", format="generic",
                 trips=[Trip(f"trip{i}.csv", int(a), int(b)) for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))])


@pytest.mark.parametrize("kappa, decision", [(0.0, "kinematic"), (0.5, "partial"), (1.0, "specific")])
def test_accelerometer_frame_is_detected_and_removed(sim30, kappa: float, decision: str) -> None:
    """A kinematic, half-compensated and raw accelerometer on the same simulated drive: kappa within 2 s.e.
    (and 0.03) of the truth, the decision, and a target whose error against the true dv/dt is the sensor noise."""
    from phvehicle.datasets.preprocessing import prepare

    prep = prepare(sim_drive(sim30, kappa))
    frame = prep.acc_frame
    assert frame.decision == decision
    assert abs(frame.kappa_hat - kappa) < max(2 * frame.kappa_se, 0.03), frame
    true_acc = sim30.frame["true_acc"].to_numpy()
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    floor = rms(prepare(sim_drive(sim30, 0.0), acc_frame="kinematic").acc_bar - true_acc)  # the sensor's own errors
    err = prep.acc_bar - true_acc
    gravity = 9.81 * sim30.frame["true_grade"].to_numpy()
    # beside the sensor: what a kappa error of the detector's own bound leaves of g sin(theta), and what the
    # removal adds, kappa g times the error of the grade estimated from the GNSS altitude
    slack = np.hypot(max(2 * frame.kappa_se, 0.03) * rms(gravity - gravity.mean()),
                     frame.kappa * 9.81 * rms(prep.grade - sim30.frame["true_grade"].to_numpy()))
    assert abs(err.mean()) < 0.01 and rms(err) <= 1.01 * np.hypot(floor, slack)  # bias and gravity removed
    if kappa:  # stating the wrong frame leaves kappa g sin(theta) in the target, independent of the sensor's errors
        wrong = prepare(sim_drive(sim30, kappa), acc_frame="kinematic")
        assert wrong.acc_frame.decision == "kinematic"
        left = kappa * rms(gravity - gravity.mean())
        assert rms(wrong.acc_bar - true_acc) == pytest.approx(np.hypot(floor, left), rel=0.1)
    forced = prepare(sim_drive(sim30, kappa), acc_frame="specific")
    assert forced.acc_frame.kappa == 1.0


def test_bias_per_trip_never_integrates_across_files(sim30) -> None:
    """Three trips with their own offset: each b* is found (eq. 35 within the trip); one b* for all is not."""
    from phvehicle.datasets.preprocessing import estimate_bias, prepare

    extra = (0.03, -0.02, 0.05)
    drive = sim_drive(sim30, trips=3, biases=extra)
    prep = prepare(drive, split="files:1")
    # the truth's offset holds the bias drift's mean over the training segment; each trip's own offset holds the
    # drift's mean over that trip instead (OU, 0.01 m/s^2, 900 s: the trips differ by up to about 0.005)
    noise = sim30.hidden["acc_noise"]
    bounds = np.linspace(0, len(noise), 4).astype(int)
    base = sim30.truth["accel_bias_mps2"] - float(np.mean(noise[prep.splits.train]))
    true = np.array([base + float(np.mean(noise[a:b])) for a, b in zip(bounds[:-1], bounds[1:])])
    got = [t.b_star for t in prep.trip_bias]
    np.testing.assert_allclose(got, np.asarray(extra) + true, atol=0.004)
    assert [t.basis for t in prep.trip_bias] == ["training", "training", "whole trip"]
    one = estimate_bias(drive.column("acc"), drive.column("vel"), drive.dt, prep.splits.train)
    assert np.max(np.abs(np.asarray(got[:2]) - one)) > 0.02  # a single b* cannot serve both training trips
    # eq. (35)'s own objective on each trip's estimation samples: the correction never makes it worse
    for trip in prep.trip_bias:
        assert trip.vel_rmse_corrected <= trip.vel_rmse_raw and trip.vel_rmse_corrected < 0.5 * trip.vel_rmse_raw
    b = prep.bias
    assert b.vel_rmse_corrected_estimation < 0.5 * b.vel_rmse_raw_estimation


@pytest.mark.parametrize("rule, train_km", [("paper", None), ("fraction:0.5", 0.5), ("files:1", None)])
def test_split_rules(sim30, rule: str, train_km) -> None:
    from phvehicle.datasets.splits import distance_splits

    drive = sim_drive(sim30, trips=3)
    s = np.concatenate(([0.0], np.cumsum(drive.column("vel")[:-1] * drive.dt)))
    sp = distance_splits(s, None, rule, drive.trips, "sim")
    total = s[-1] / 1000
    if rule == "paper":
        assert sp.train_end_km == pytest.approx(total * 36.0 / 55.7)
    elif rule.startswith("fraction"):
        assert sp.train_end_km == pytest.approx(0.5 * total)
    else:
        assert sp.val.sum() == drive.trips[2].stop - drive.trips[2].start and not sp.val[: drive.trips[2].start].any()
    assert sp.fit_end_km == pytest.approx(sp.train_end_km * 30 / 36)
    assert not (sp.fit & sp.monitor).any() and ((sp.fit | sp.monitor) == sp.train).all()


def test_auto_split_keeps_the_paper_proportion_beyond_55_7_km() -> None:
    from phvehicle.datasets.splits import distance_splits

    s = np.linspace(0, 150_000.0, 10_001)
    assert distance_splits(s, None, "paper").train_end_km == 36.0  # 24 % trains: the folder
    auto = distance_splits(s, None, "auto")
    assert auto.train_end_km == pytest.approx(150 * 36.0 / 55.7) and auto.rule.startswith("auto: fraction")
    short = np.linspace(0, 40_000.0, 1001)
    assert distance_splits(short, None, "auto").train_end_km == distance_splits(short, None, "paper").train_end_km


@pytest.mark.parametrize("text, pattern", [("files:0", "integer >= 1"), ("fraction:1.5", "between 0 and 1"),
                                           ("distance", "unknown split")])
def test_bad_split_rules(text: str, pattern: str) -> None:
    from phvehicle.datasets.splits import parse_split

    with pytest.raises(DataError, match=pattern):
        parse_split(text)


# --------------------------------------------------------------------------------------------------
# the command line: one-line errors, exit 2, nothing written


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    from phvehicle.cli import main

    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def two_files(tmp_path: Path) -> Path:
    folder = tmp_path / "trips"
    folder.mkdir()
    for i in range(2):
        drive_frame(n=3000, seed=i).to_csv(folder / f"t{i}.csv", index=False)  # 1.5 km each
    return folder


@pytest.mark.parametrize("inspect_args, fit_args, pattern", [
    (["--split", "files:2"], ["--set", "split=files:2"],
     r"trips: --split files:2 holds out 2 file\(s\), but the drive has only 2 file\(s\) \(t0.csv, t1.csv\)"),
    (["--columns", "vel=vel:furlong"], ["--columns", "vel=vel:furlong"],
     r"unknown unit 'furlong' for vel \(speed\); known units: m/s, km/h"),
    (["--columns", "alt=none", "--acc-frame", "specific"], ["--columns", "alt=none", "--set", "acc_frame=specific"],
     r"trips: --acc-frame specific needs an altitude column"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path: Path, capsys, inspect_args: list[str],
                                                      fit_args: list[str], pattern: str) -> None:
    folder = two_files(tmp_path)
    for command in (["inspect", folder, *inspect_args],
                    ["fit", folder, "--out", tmp_path / "run", "--quiet", "--set", "blackbox=false", *fit_args]):
        rc, out, err = cli(command, capsys)
        assert rc == 2 and re.search(pattern, err) and err.count("\n") == 1, err
        assert not (tmp_path / "run").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trips"]


def test_inspect_reports_conversions_trips_bias_and_frame(tmp_path: Path, capsys) -> None:
    folder = two_files(tmp_path)
    for f in folder.iterdir():
        df = pd.read_csv(f)
        df["vel"] /= KMH
        df.rename(columns={"vel": "Speed [km/h]"}).to_csv(f, index=False)
    rc, out, err = cli(["inspect", folder, "--columns", "vel=Speed", "--split", "files:1"], capsys)
    assert rc == 0, err
    assert "unit: vel <- 'Speed [km/h]' [km/h, header]: x 0.277778 -> m/s" in out
    speed = r"; speed RMSE raw \d+\.\d{3}, corrected \d+\.\d{3} m/s\)"
    assert re.search(r"b\* t0.csv: [+-]\d\.\d{5} m/s\^2 \(training, \d+ samples" + speed, out)
    assert re.search(r"b\* t1.csv: [+-]\d\.\d{5} m/s\^2 \(whole trip, 3000 samples" + speed, out)
    assert "on the samples b* was estimated on (eq. 35): raw " in out
    assert "split files:1" in out and "accelerometer frame: " in out


def test_kappa_outside_zero_one_takes_the_nearest_physical_frame(sim30) -> None:
    """No sensor senses gravity negatively or more than fully: an estimate outside 0..1 (beyond 2 s.e.) is not
    used as a grade gain; the nearest of 0 and 1 is, with a warning. Inside, the estimate is used (partial)."""
    from phvehicle.datasets.accframe import decide
    from phvehicle.datasets.preprocessing import prepare

    below, above, inside = decide("auto", -0.15, 0.023, 1000), decide("auto", 1.3, 0.05, 500), decide("auto", 0.5, 0.05, 500)
    assert (below.decision, below.kappa, below.bounded) == ("kinematic", 0.0, True) and "outside 0..1" in below.reason
    assert (above.decision, above.kappa, above.bounded) == ("specific", 1.0, True)
    assert (inside.decision, inside.kappa, inside.bounded) == ("partial", 0.5, False)
    assert not decide("auto", -0.03, 0.02, 1000).bounded  # within the tolerance of 0: plain kinematic
    flat = decide("auto", -1589.0, 376.0, 53, grade_rms=0.0)  # a log whose altitude never changes
    assert (flat.decision, flat.kappa, flat.bounded) == ("kinematic", 0.0, False) and "a flat route" in flat.reason
    assert decide("specific", 0.3, 0.1, 100, grade_rms=0.0).kappa == 1.0  # a stated frame stands
    prep = prepare(sim_drive(sim30, -0.3))  # acc = dv/dt - 0.3 g h' + bias: a sign the physics rules out
    assert prep.acc_frame.decision == "kinematic" and prep.acc_frame.kappa_hat < -0.2
    assert any("outside 0..1" in w for w in prep.warnings)
