"""The command line: every command's help, the data acceptance numbers, and the run commands."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from conftest import SHARED_SAMPLE
from phvehicle.cli import main


@pytest.mark.parametrize("argv", [[], ["simulate"], ["inspect"], ["model"], ["model", "show"], ["fit"],
                                  ["fleet"], ["evaluate"], ["predict"], ["export"]])
def test_every_command_has_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main([*argv, "--help"])
    assert exc.value.code == 0
    assert "usage: phvehicle" in capsys.readouterr().out


def test_simulate_is_deterministic_and_refuses_overwrite(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["simulate", "--out", str(a), "--seed", "3", "--minutes", "2"]) == 0
    assert main(["simulate", "--out", str(b), "--seed", "3", "--minutes", "2"]) == 0
    assert (a / "drive.csv").read_bytes() == (b / "drive.csv").read_bytes()
    assert main(["simulate", "--out", str(a), "--seed", "4", "--minutes", "2"]) == 2
    assert "--force" in capsys.readouterr().err


def test_inspect_default_drive_meets_the_data_acceptance(tmp_path, capsys):
    """b* resolves the bias better than the sensor's own drift (0.01 m/s^2 stationary std); the grade error is
    the GNSS altitude's plus the 150 m smoothing's, and the GNSS part stays below what the fix noise implies
    (0.3 m per 1 Hz fix over a 150 m Savitzky-Golay window at ~20 m/s, ~7 fixes: 0.3 sqrt(12 / (7 * 150^2)) =
    0.0026, plus wander and constellation steps: < 0.005); training ends at 36.0 km."""
    from phvehicle.datasets.preprocessing import grade_profile, road_coordinate

    assert main(["simulate", "--out", str(tmp_path), "--seed", "7", "--minutes", "50"]) == 0
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "drive.csv"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["format"] == "generic" and info["n_samples"] == 60000 and info["sample_rate_hz"] == 20.0
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert abs(info["bias_b_star"] - info["bias_true"]) < truth["sensors"]["accel_bias_drift_std_mps2"]
    f = pd.read_csv(tmp_path / "drive.csv")
    v = f["vel"].to_numpy()
    s, moving = road_coordinate(v, 0.05), v > 0.5
    logged, _ = grade_profile(s, f["alt"].to_numpy(), v, 150.0)
    clean, _ = grade_profile(s, f["true_alt"].to_numpy(), v, 150.0)
    rms = lambda x: float(np.sqrt(np.mean(x[moving] ** 2)))  # noqa: E731
    sensor, smoothing = rms(logged - clean), rms(clean - f["true_grade"].to_numpy())
    assert info["grade_rmse_vs_truth"] == pytest.approx(rms(logged - f["true_grade"].to_numpy()), rel=0.02)
    assert info["grade_rmse_vs_truth"] == pytest.approx(np.hypot(sensor, smoothing), rel=0.25)
    assert sensor < 0.005
    assert abs(info["train_end_km"] - 36.0) < 0.05
    assert info["gears"] == [0, 1, 2, 3, 4, 5, 6]
    assert info["vel_rmse_corrected"] < 0.2 * info["vel_rmse_raw"]
    assert 0 < info["window_inconsistency_mps2"] < 0.1


@pytest.mark.skipif(not SHARED_SAMPLE.exists(), reason="the real Lancia Delta sample is not available")
def test_inspect_reads_the_real_benchmark_sample(capsys):
    assert main(["inspect", str(SHARED_SAMPLE), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    rows = len(pd.read_csv(SHARED_SAMPLE))
    assert info["format"] == "benchmark" and info["n_samples"] == rows and info["gears"] == [5]
    assert any("15" in n for n in info["notes"])  # the filter start-up transient is reported, not fatal


def test_fit_refuses_an_existing_run(fitted_run, capsys):
    before = (fitted_run / "metrics.json").read_bytes()
    assert main(["fit", "--out", str(fitted_run), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (fitted_run / "metrics.json").read_bytes() == before


def test_evaluate_reproduces_the_run_on_its_own_data(fitted_run, short_drive_dir, capsys):
    assert main(["evaluate", str(fitted_run), str(short_drive_dir / "drive.csv"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    m = json.loads((fitted_run / "metrics.json").read_text())
    assert info["diagnostics"]["dissipativity_violations"] == 0
    # evaluated on all moving samples: between the train and validation RMSE of the run
    lo = min(m["rmse_train"]["proposed"], m["rmse_val"]["proposed"]) * 0.9
    hi = max(m["rmse_train"]["proposed"], m["rmse_val"]["proposed"]) * 1.1
    assert lo <= info["rmse"]["proposed"] <= hi
    assert info["b_star_from_run"] == m["bias"]["b_star"]


def test_predict_writes_forces_that_sum_to_the_balance(fitted_run, short_drive_dir, tmp_path):
    out = tmp_path / "pred.csv"
    assert main(["predict", str(fitted_run), str(short_drive_dir / "drive.csv"), "--out", str(out)]) == 0
    p = pd.read_csv(out)
    mass = json.loads((fitted_run / "model" / "state.json").read_text())["mass_kg"]
    total = p.F_drive_N - p.F_road_N - p.F_brake_N + p.F_grade_N + p.F_residual_N
    np.testing.assert_allclose(total, mass * p.a_hat, atol=0.05)  # eq. (17) in N, 6 significant digits
    assert (p.F_road_N >= 0).all() and (p.F_brake_N >= 0).all()
    assert main(["predict", str(fitted_run), str(short_drive_dir / "drive.csv"), "--out", str(out)]) == 2


@pytest.mark.parametrize("fmt, names", [("torch", ["blackbox.py", "vehicle.py"]), ("onnx", ["blackbox.onnx", "vehicle.onnx"]),
                                        ("json", ["vehicle.json"]), ("fused", ["vehicle_fused.pt"])])
def test_export_writes_only_into_the_folder(fitted_run, tmp_path, fmt, names):
    """The vehicle, and for torch and ONNX the run's black box beside it (docs/export.md)."""
    out = tmp_path / fmt
    assert main(["export", str(fitted_run), "--format", fmt, "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == names


def test_profile_grade_model_refuses_benchmark_format(fitted_run, tmp_path, capsys):
    from phvehicle.datasets.simulator import simulate

    sim = simulate(5, 2.0).frame
    bench = pd.DataFrame({"vel": sim.vel, "trq": sim.trq, "brk": sim.brk, "gear": sim.gear,
                          **{f"alt{i}": 0.0 for i in range(1, 22)}, "acc": sim.acc})
    path = tmp_path / "bench.csv"
    bench.to_csv(path, index=False)
    assert main(["evaluate", str(fitted_run), str(path)]) == 2
    err = capsys.readouterr().err
    assert "alt" in err and "local_window" in err


def test_epochs_sets_one_budget_for_the_residual_and_the_black_box(short_drive_dir, tmp_path, capsys):
    """`fit --set epochs=N`: the residual's epoch selection and the black box both train N epochs (patience 80
    cannot stop a run this short), and the run records the budget."""
    out = tmp_path / "e3"
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--out", str(out), "--quiet", "--set", "epochs=3",
                 "--set", "bootstrap=0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["config"]["max_epochs"] == 3 and m["config"]["blackbox_epochs"] == 3
    assert m["epochs_run_selection"] == 3 and 0 <= m["selected_epoch"] <= 3
    hist = pd.read_csv(out / "training_history.csv")
    for stage, epochs in (("select", 3), ("blackbox", 3), ("final", m["selected_epoch"])):
        assert hist.loc[hist["stage"] == stage, "epoch"].tolist() == list(range(1, epochs + 1)), stage


@pytest.mark.parametrize("command", ["fit", "fleet"])
@pytest.mark.parametrize("value", ["0", "-5", "x", "2.5"])
def test_bad_epochs_is_one_line_exit_2(command, value, short_drive_dir, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [command, str(short_drive_dir / ("drive.csv" if command == "fit" else "")), "--out", str(out), "--quiet",
            "--set", f"epochs={value}"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("phvehicle: error: ") and "[protocol] epochs" in err and len(err.splitlines()) == 1
    assert not out.exists()
