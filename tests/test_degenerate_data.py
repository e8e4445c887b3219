"""Degenerate but valid drives: each degenerate property is warned about or refused before training, named
(docs/reliability.md, "Degenerate data")."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from clitools import MINUTES, SEED, assert_bad_input, assert_no_traceback, cli, csv_text, strict_json
from corruptions import base4, case_dir  # noqa: F401 (fixtures)

def _degenerate_drive() -> tuple[pd.DataFrame, pd.DataFrame]:
    """A flat route (simulated), no braking and no 6th gear in training, standing still 55 % of the time.

    Returns the degenerate drive and the same drive with its original gears and brake (for predict)."""
    from phvehicle.datasets import simulator as sm
    from phvehicle.datasets.simulator import route

    real = route._altitude

    def flat(rng, s, flat_at, *args, **kwargs):
        alt, grade = real(rng, s, flat_at, *args, **kwargs)
        return np.full_like(alt, 250.0), np.zeros_like(grade)

    route._altitude = flat
    try:
        # the idealised continuous altitude sensor: the realistic 1 Hz GNSS with its steps alone reads
        # about 0.25 % of grade on a flat road, next to the 0.3 % the flat-route check uses
        sim = sm.simulate(SEED, MINUTES, off=["gnss"])
    finally:
        route._altitude = real
    f = sim.frame.copy()
    s = np.concatenate(([0.0], np.cumsum(f["vel"].to_numpy()[:-1]) * 0.05))
    train = s / 1000 < s[-1] / 1000 * 36.0 / 55.7  # the scaled official training segment
    k = int(1.25 * len(f))
    pad = pd.DataFrame({c: np.repeat(f[c].iloc[:1].to_numpy(), k) for c in f.columns})
    pad["vel"], pad["brk"] = 0.0, 0.0
    pad["acc"] = sim.truth["accel_bias_mps2"] + np.random.default_rng(0).normal(0, 0.02, k)
    original = pd.concat([pad, f], ignore_index=True)
    original["time"] = np.arange(len(original)) * 0.05
    f.loc[train, "brk"] = 0.0
    f.loc[train & (f["gear"] == 6), "gear"] = 5
    degenerate = pd.concat([pad, f], ignore_index=True)
    degenerate["time"] = original["time"]
    return degenerate, original


def test_degenerate_drive_warns_for_each_case(tmp_path, capsys):
    """Each degenerate property is named in metrics.json "warnings" and on stderr; gear 6, never seen
    in training, is flagged per sample by predict and left out of evaluate's RMSE."""
    degenerate, original = _degenerate_drive()
    data, other = tmp_path / "degenerate.csv", tmp_path / "original.csv"
    degenerate.to_csv(data, index=False)
    original.to_csv(other, index=False)
    run = tmp_path / "run"
    o = cli(["fit", data, "--out", run, "--set", "blackbox=false", "--quiet"], capsys)
    assert_no_traceback(o)
    assert o.rc == 0, o.err
    m = strict_json((run / "metrics.json").read_text())
    w = "\n".join(m["warnings"])
    print("\n" + w)
    for expected in (r"no braking in the training segment", r"gear\(s\) \[6\] have fewer than 100 training windows",
                     r"gear\(s\) \[6\] appear in validation", r"stands still \(v < 1 m/s\) in 5\d% of the samples",
                     r"flat route: the grade h'\(s\) has RMS 0\.\d\d%", r"stage 1 is ill-conditioned: condition number inf"):
        assert re.search(expected, w), (expected, m["warnings"])
        assert re.search(expected, o.err), expected
    assert m["stage1"]["unidentified_gears"] == [6]
    assert m["stage1"]["condition_number"] is None  # inf: reported in the warning, never written as inf
    assert 0 < m["stage1"]["condition_number_with_ridge"] < 1e6
    np.testing.assert_allclose(m["parameters"]["brake_kernel"], 0.0, atol=1e-9)  # set by the ridge: zero
    np.testing.assert_allclose(m["parameters"]["drive_kernels"]["6"], 0.0, atol=1e-9)

    pred = tmp_path / "pred.csv"
    o = cli(["predict", run, other, "--out", pred], capsys)
    assert o.rc == 0 and "gear(s) [6] were not identified" in o.err, o.err
    p = pd.read_csv(pred)
    gear = original["gear"].to_numpy()[np.rint(p["time"] / 0.05).astype(int)]
    assert (p["flag_unfitted_gear"] == (gear == 6)).all() and p["flag_unfitted_gear"].sum() > 100
    o = cli(["evaluate", run, other, "--json"], capsys)
    info = strict_json(o.out)
    assert o.rc == 0 and any("flagged" in x for x in info["warnings"])


@pytest.mark.parametrize("name, pattern", [("1.3 km drive", r"covers 1\.\d\d km"),
                                           ("constant signals (10 m/s, one gear)", "constant signals"),
                                           ("vehicle never moves", r"covers 0\.00 km")])


def test_unusable_drives_are_refused_before_training(name, pattern, case_dir, tmp_path, capsys, monkeypatch):
    path, args = case_dir[name]
    import phvehicle.training.pipeline as pipeline

    reached = []
    monkeypatch.setattr(pipeline, "_identify", lambda *a, **k: reached.append(1))  # training must not start
    o = cli(["fit", path, "--out", tmp_path / "r", "--set", "blackbox=false"], capsys)
    assert_bad_input(o, path, "vel", None, pattern)
    assert not reached and not (tmp_path / "r").exists()


def test_brake_only_at_standstill_is_flagged(base4, tmp_path):
    """Braking only while standing (the hold at a stop) identifies no brake kernel: fit warns."""
    from phvehicle.training.checks import fit_data_checks
    from phvehicle.datasets.io import load_drive
    from phvehicle.models.spec import load_spec
    from phvehicle.training.config import TrainConfig

    d = base4.assign(brk=np.where(base4["vel"] < 0.5, 8.0, 0.0))
    path = tmp_path / "hold.csv"
    path.write_text(csv_text(d))
    (warning,) = fit_data_checks(load_drive(path), TrainConfig(), load_spec())
    assert "brake is applied only while standing" in warning
    d = base4.assign(brk=0.0)
    d.to_csv(path, index=False)
    assert fit_data_checks(load_drive(path), TrainConfig(), load_spec()) == []  # "no braking" is the pipeline's


def test_too_little_driving_is_refused(tmp_path, capsys):
    """Standing for 10 minutes, then 30 s at 90 m/s (2.7 km): too few moving training samples."""
    n_stand, n_move = 12000, 600
    vel = np.r_[np.zeros(n_stand), np.full(n_move, 90.0)]
    n = vel.size
    acc = np.random.default_rng(0).normal(0.0, 0.05, n)  # a sensor's noise: a constant acc is no reading (rule 11)
    df = pd.DataFrame({"time": np.arange(n) * 0.05, "vel": vel, "trq": np.where(vel > 0, 80.0, 0.0), "brk": 0.0,
                       "gear": np.where(vel > 0, 6, 0), "alt": 200.0, "acc": acc})
    path = tmp_path / "standing.csv"
    path.write_text(csv_text(df))
    o = cli(["fit", path, "--out", tmp_path / "r", "--set", "blackbox=false"], capsys)
    assert_bad_input(o, path, "vel", None, r"only \d+ samples with v >= 1 m/s in the training segment")


def test_ill_conditioned_stage1_is_reported_and_ridge_bounds_it():
    """Two nearly collinear regressors: the condition number is huge, the ridge term bounds it and
    splits the weight evenly instead of producing two large opposite values."""
    from phvehicle.models.channels import ParamInfo
    from phvehicle.training.regressors import Regression
    from phvehicle.training.stage1 import solve_lsq

    rng = np.random.default_rng(0)
    x = rng.normal(size=4000)
    phi = np.column_stack([x, x + 1e-7 * rng.normal(size=x.size)])
    reg = Regression(phi, np.zeros(x.size), {"w": slice(0, 2)})
    infos = {"w": ParamInfo((2, 1), "signed", "drive")}
    res = solve_lsq(reg, 2.0 * x, infos, 3e-5)
    assert res.cond > 1e6 and res.cond_ridge < 1e3
    np.testing.assert_allclose(res.values["w"].ravel(), [1.0, 1.0], atol=1e-3)

    from types import SimpleNamespace

    from phvehicle.training.checks import fit_result_warnings

    fake = SimpleNamespace(prep=SimpleNamespace(splits=SimpleNamespace(train=np.ones(3, bool)), grade=None,
                                                drive=SimpleNamespace(has_alt_window=False)),
                           spec=SimpleNamespace(grade=SimpleNamespace(enabled=False), drive=SimpleNamespace(enabled=False)),
                           stage1_final=res, config=SimpleNamespace(lambda_fir=3e-5))
    (warning,) = fit_result_warnings(fake)
    assert f"condition number {res.cond:.3g}" in warning and f"bounds it to {res.cond_ridge:.3g}" in warning


def test_an_inverted_drive_command_is_warned_about():
    """Negative drive gains in every gear with training windows (beyond their intervals) mean the command's
    sign is inverted: a warning naming the way out; a gear without windows, a positive gain, an interval that
    reaches 0 or a pedal map give none."""
    from types import SimpleNamespace

    from phvehicle.training.checks import inverted_command
    from phvehicle.training.uncertainty import Interval

    drive = SimpleNamespace(enabled=True, pedal_map=False, gears=(1, 2), input="trq")
    values = {"wd_g1": np.full(25, -0.01), "wd_g2": np.full(25, 0.02)}

    def result(windows, uncertainty=None, **kw):
        return SimpleNamespace(spec=SimpleNamespace(drive=SimpleNamespace(**{**vars(drive), **kw})),
                               gear_windows=windows, uncertainty=uncertainty, values=values)

    (warning,) = inverted_command(result({1: 800, 2: 0}))
    assert "gear 1: -0.25" in warning and "--columns trq=-<file column>" in warning and "gear 2" not in warning
    assert inverted_command(result({1: 800, 2: 300})) == []  # gear 2's gain is positive
    assert inverted_command(result({1: 800, 2: 0}, pedal_map=True)) == []
    wide = SimpleNamespace(intervals={"drive_gain_g1": Interval(-0.25, 0.2, -0.6, 0.05, "m/s^2")})
    assert inverted_command(result({1: 800, 2: 0}, wide)) == []  # 0 is inside its interval
