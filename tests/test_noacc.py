"""Logs without an accelerometer: the target is dv/dt of the speed (docs/data.md, No accelerometer).

A simulated drive written without its acc column: the derived target against the simulator's true dv/dt
(its noise is the Savitzky-Golay derivative's noise gain times the speed noise), a fit through the CLI with
no spec (b* = 0, kinematic, no acc-lag), `evaluate`/`predict` on it, the road load against the same drive's
fit with its accelerometer, and the options that need an accelerometer refused.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from clitools import CONTRACT, MINUTES, SEED, assert_bad_input, cli, leftovers
from phvehicle.datasets import derived_acc
from phvehicle.datasets.io import load_drive
from phvehicle.datasets.schema import DT, DataError

NO_ACC = [c for c in CONTRACT if c != "acc"]
# the wheel-speed chain reduced to its white noise and CAN quantum: no tyre-radius scale, no ABS filter, no latency
SPEED_NOISE_ONLY = ("speed_scale", "latency", "channel_filters")


def _simulate(minutes: float = MINUTES, off: tuple[str, ...] = ()):
    from phvehicle.datasets.simulator import simulate

    return simulate(SEED, minutes, off=off)


@pytest.fixture(scope="module")
def noacc_csv(tmp_path_factory):
    """The 4-minute sedan drive as a logger without an accelerometer writes it, and the same drive with it."""
    sim = _simulate()
    folder = tmp_path_factory.mktemp("noacc")
    sim.frame[NO_ACC].to_csv(folder / "noacc.csv", index=False)
    sim.frame[CONTRACT].to_csv(folder / "acc.csv", index=False)
    return folder


def test_derived_target_noise_is_the_filters_noise_gain_times_the_speed_noise(tmp_path):
    """With the speed's only error its white noise (sigma 0.03 m/s, SAE J1939 chain), the target's error
    splits into that noise times the filter's noise gain sqrt(sum c_j^2) and the true dynamics above the
    2 Hz band (the same filter applied to the true speed): nothing else (no segment, rate or end artefact)."""
    sim = _simulate(off=SPEED_NOISE_ONLY)
    path = tmp_path / "drive.csv"
    sim.frame[NO_ACC + ["true_vel", "true_acc"]].to_csv(path, index=False)
    drive = load_drive(path)
    assert drive.acc_source == "speed" and "acc" not in drive.present and "acc" not in drive.absent
    f = drive.frame
    a, v, v_true, a_true = f["acc"].to_numpy(), f["vel"].to_numpy(), f["true_vel"].to_numpy(), f["true_acc"].to_numpy()
    moving = (v > 1.0) & (v_true > 1.0)
    rms = lambda x: float(np.sqrt(np.mean(x[moving] ** 2)))  # noqa: E731
    expected_noise = derived_acc.noise_gain(DT) * sim.truth["speed_noise_std_mps"]
    assert expected_noise == pytest.approx(3.787 * 0.03, rel=1e-3)  # cubic over 13 samples at 20 Hz
    in_band = derived_acc.derive_acc(v_true, f["segment"].to_numpy(), DT)
    # the RMS of ~4000 samples of a 13-tap filtered noise: a standard error of about 3 %, 10 % is > 3 s.e.
    assert rms(a - in_band) == pytest.approx(expected_noise, rel=0.10)
    # noise and the removed band are independent: their errors add in quadrature (10 %: the same sampling error)
    assert rms(a - a_true) <= 1.10 * np.hypot(expected_noise, rms(in_band - a_true))


def test_the_derivative_stays_inside_each_file(tmp_path):
    """Two files of a folder: one ends at 20 m/s, the next starts at rest. A derivative across the boundary
    would read -20 m/s in 0.05 s (-400 m/s^2); within each file the speed is linear, so dv/dt is exact."""
    t = np.arange(200) * DT
    pd.DataFrame({"time": t, "vel": 10.0 + 0.5 * t, "trq": 50.0}).to_csv(tmp_path / "a.csv", index=False)
    pd.DataFrame({"time": t, "vel": 1.0 * t, "trq": 50.0}).to_csv(tmp_path / "b.csv", index=False)
    drive = load_drive(tmp_path)
    acc, seg = drive.column("acc"), drive.frame["segment"].to_numpy()
    np.testing.assert_allclose(acc[seg == 0], 0.5, atol=1e-9)
    np.testing.assert_allclose(acc[seg == 1], 1.0, atol=1e-9)
    assert list(drive.frame.columns[:5]) == ["time", "vel", "trq", "acc", "segment"]


def test_a_folder_mixing_logged_and_derived_acc_is_refused(tmp_path, noacc_csv):
    (tmp_path / "a.csv").write_bytes((noacc_csv / "acc.csv").read_bytes())
    (tmp_path / "b.csv").write_bytes((noacc_csv / "noacc.csv").read_bytes())
    with pytest.raises(DataError, match="share one layout"):
        load_drive(tmp_path)


@pytest.fixture(scope="module")
def noacc_run(noacc_csv, tmp_path_factory):
    from phvehicle.cli import main

    out = tmp_path_factory.mktemp("runs") / "noacc"
    assert main(["fit", str(noacc_csv / "noacc.csv"), "--out", str(out), "--quiet", "--set", "blackbox=false",
                 "--set", "bootstrap=0"]) == 0
    return out


def test_fit_without_acc_end_to_end(noacc_run):
    """`phvehicle fit FILE` with no spec and no --columns: b* = 0 by construction (not an estimate), kinematic,
    no alignment, and the run says so in its notes, warnings and report."""
    m = json.loads((noacc_run / "metrics.json").read_text())
    assert m["data"]["acc_source"] == "speed"
    assert m["bias"]["b_star"] == 0.0 and all(t["b_star"] == 0.0 and t["basis"] == derived_acc.BASIS
                                              for t in m["bias"]["per_trip"])
    assert m["acc_frame"]["decision"] == "kinematic" and m["acc_frame"]["kappa"] == 0.0
    assert m["acc_alignment"]["applied"] is False and m["acc_alignment"]["how"].startswith("none")
    assert m["noise_estimate"]["noise_std_mps2"] is None and "floor" not in m.get("rmse_ratios", {})
    assert any("no accelerometer" in n and "b* = 0" in n for n in m["notes"])
    assert any("Savitzky-Golay" in w for w in m["warnings"])
    assert "no accelerometer" in (noacc_run / "report.md").read_text()
    assert json.loads((noacc_run / "model" / "state.json").read_text())["b_star"] == 0.0
    assert 0.0 < m["rmse_val"]["proposed"] < 1.0


def test_evaluate_and_predict_without_acc(noacc_run, noacc_csv, capsys, tmp_path):
    o = cli(["evaluate", noacc_run, noacc_csv / "noacc.csv", "--json"], capsys)
    assert o.rc == 0, o.err
    res = json.loads(o.out)
    assert res["b_star_from_run"] == 0.0 and 0.0 < res["rmse"]["proposed"] < 1.0
    assert not any("accelerometer" in w and "run" in w for w in res["warnings"])
    o = cli(["evaluate", noacc_run, noacc_csv / "acc.csv", "--json"], capsys)  # an accelerometer on new data
    assert o.rc == 0, o.err
    assert any("trained on dv/dt of the speed" in w for w in json.loads(o.out)["warnings"])
    o = cli(["predict", noacc_run, noacc_csv / "noacc.csv", "--out", tmp_path / "p.csv"], capsys)
    assert o.rc == 0, o.err
    table = pd.read_csv(tmp_path / "p.csv")
    drive = load_drive(noacc_csv / "noacc.csv")
    ends = table["time"].to_numpy() / DT
    np.testing.assert_allclose(table["acc_corrected"], drive.column("acc")[np.rint(ends).astype(int)], atol=1e-5)


def test_inspect_reports_the_derived_target(noacc_csv, capsys):
    o = cli(["inspect", noacc_csv / "acc.csv", "--columns", "acc=none"], capsys)
    assert o.rc == 0, o.err
    assert "acceleration: none logged; the target acceleration is dv/dt from the speed" in o.out
    assert "bias b* = 0.00000" in o.out and "kinematic" in o.out
    o = cli(["inspect", noacc_csv / "noacc.csv", "--json"], capsys)
    info = json.loads(o.out)
    assert info["acc_source"] == "speed" and info["bias_b_star"] == 0.0 and "acc" not in info["channels"]


@pytest.mark.parametrize("argv, pattern", [
    (["--set", "acc_frame=specific"], "--acc-frame specific describes an accelerometer"),
    (["--set", "acc_lag=0.3"], "--acc-lag 0.3 shifts the accelerometer"),
])
def test_options_that_need_an_accelerometer_are_refused(noacc_csv, tmp_path, capsys, argv, pattern):
    path = noacc_csv / "noacc.csv"
    out = tmp_path / "run"
    o = cli(["fit", path, "--out", out, "--quiet", "--set", "blackbox=false", *argv], capsys)
    assert_bad_input(o, path, None, None, pattern)
    assert not out.exists() and not leftovers(tmp_path)
    o = cli(["fit", noacc_csv / "acc.csv", "--columns", "acc=none", "--out", out, "--quiet", "--set", "blackbox=false", *argv],
            capsys)
    assert_bad_input(o, noacc_csv / "acc.csv", None, None, pattern)


def test_acc_lag_off_and_acc_frame_kinematic_are_accepted(noacc_csv):
    from phvehicle.datasets.preprocessing import check_options

    drive = load_drive(noacc_csv / "noacc.csv")
    check_options(drive, "auto", "kinematic", "off")  # true of a derivative of the speed: nothing to refuse


def test_road_load_without_acc_lies_within_the_fit_with_accs_bootstrap_interval(tmp_path):
    """Dropping the accelerometer must not move A and C by more than their own sampling uncertainty: the no-acc
    fit's A and C lie inside the 95 % block-bootstrap intervals of the same drive's fit with its accelerometer.
    The two targets differ by the speed noise through the derivative (0.11 m/s^2), the accelerometer's errors
    that b* does not remove (drift, body pitch) and the speed's scale error (1-2 %), all smaller than the
    unobservable forces and the excitation that set the interval. Stage 1 only: A and C are its output."""
    from phvehicle.models.postprocess import clamp_parameters
    from phvehicle.models.spec import DEFAULT_SPEC, load_spec
    from phvehicle.report.evaluation import road_load_coefficients
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    sim = _simulate(minutes=8.0)
    path = tmp_path / "drive.csv"
    sim.frame[CONTRACT].to_csv(path, index=False)
    cfg = TrainConfig()

    def road_load(columns: dict[str, str], bootstrap: bool):
        s = pipeline._setup(load_drive(path, columns), load_spec(DEFAULT_SPEC), cfg)
        values, res = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
        values, _ = clamp_parameters(values, s.template.params)
        unc = pipeline._uncertainty(s.spec, s.prep, s.ends.train, cfg, s.template, values, res) if bootstrap else None
        return road_load_coefficients(values, s.prep.scales, s.spec.mass), unc, s.prep

    (a_acc, c_acc), unc, prep_acc = road_load({}, True)
    (a_no, c_no), _, prep_no = road_load({"acc": "none"}, False)
    assert prep_acc.bias.b_star != 0.0 and prep_no.bias.b_star == 0.0
    ia, ic = unc.intervals["road_load_A_N"], unc.intervals["road_load_C_N_per_mps2"]
    assert ia.lo <= a_no <= ia.hi, (a_no, a_acc, ia)
    assert ic.lo <= c_no <= ic.hi, (c_no, c_acc, ic)


def test_a_fleet_vehicle_reads_its_trips_through_the_same_loader(tmp_path, noacc_csv):
    """`fleet` pools a vehicle's trips with `load_drive`: without acc each trip's target is dv/dt, and the
    pooled drive keeps acc_source (b* = 0 for every trip); a vehicle mixing the two targets is refused."""
    from phvehicle.fleet.inputs import Trip, Vehicle
    from phvehicle.fleet.loading import load_vehicle

    both = Vehicle("v", (Trip(noacc_csv / "noacc.csv"), Trip(noacc_csv / "acc.csv")))
    drive, ranges = load_vehicle(both, "acc=none")
    assert drive.acc_derived and len(ranges) == 2
    np.testing.assert_allclose(drive.column("acc")[ranges[1].start:ranges[1].stop],
                               load_drive(noacc_csv / "noacc.csv").column("acc"))
    with pytest.raises(DataError, match="must share one target"):
        load_vehicle(both, None)


def test_real_ev_log_derived_target_follows_its_accelerometer():
    """The BMW i3's 10 Hz speed (0.01 km/h resolution) differentiated on the 20 Hz grid against the car's own
    accelerometer: correlation above 0.9, what docs/diagnostics.md expects of an accelerometer against dv/dt."""
    from conftest import REAL

    trip = REAL / "bmw_i3" / "TripA01.csv"
    if not trip.is_file():
        pytest.skip("the shared real logs are not here")
    columns = "time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],brk=none,gear=none"
    from phvehicle.datasets.io import parse_column_map

    logged = load_drive(trip, parse_column_map(columns + ",acc=Longitudinal Acceleration [m/s^2]"))
    derived = load_drive(trip, parse_column_map(columns + ",acc=none"))
    assert derived.acc_derived and not logged.acc_derived and derived.n == logged.n
    moving = logged.column("vel") > 1.0
    assert np.corrcoef(logged.column("acc")[moving], derived.column("acc")[moving])[0, 1] > 0.9
