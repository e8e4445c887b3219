"""[drive] pedal_map: ramp kernels on max(T - kappa_j, 0) per gear, a linear spline of the static map from a
pedal position to wheel force (eq. 29 extended), resolved from the command's unit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import REAL
from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.models.resolve import PEDAL_KNOT_FRACTIONS, pedal_auto, resolve_knots, resolve_spec
from phvehicle.models.spec import load_spec, spec_from_dict

DT = 0.05
A_MAX = 3.0  # m/s^2 at full pedal
C0, C2 = 0.15, 2.0e-3  # road load per unit mass: m/s^2 and 1/m
LAG = np.exp(-np.arange(10) / 3.0) / np.exp(-np.arange(10) / 3.0).sum()  # the driveline's response, 0.5 s


def static_map(u: np.ndarray) -> np.ndarray:
    """A concave part-load map: A (1.6 x - 0.6 x^2), x = pedal / 100 (wheel force per unit mass)."""
    x = np.asarray(u) / 100.0
    return A_MAX * (1.6 * x - 0.6 * x * x)


MAX_CURVATURE = A_MAX * 1.2 / 100.0 ** 2  # |f''| per %^2


def _pedal_drive(path: Path, minutes: float, seed: int, header: str) -> Path:
    """A drive whose pedal maps to acceleration through `static_map` and the lag `LAG`; kinematic accelerometer."""
    rng = np.random.default_rng(seed)
    n = int(minutes * 60 / DT)
    levels, t = [], 0
    while t < n:
        d = int(rng.uniform(2.0, 8.0) / DT)
        levels.append(np.full(d, rng.choice([0.0, rng.uniform(0, 100)], p=[0.25, 0.75])))
        t += d
    raw = np.concatenate(levels)[:n]
    pedal = np.zeros(n)
    for k in range(1, n):  # the driver's foot: first order, 0.3 s
        pedal[k] = pedal[k - 1] + DT / 0.3 * (raw[k] - pedal[k - 1])
    drive = np.convolve(static_map(pedal), LAG)[:n]
    v, acc = np.zeros(n), np.zeros(n)
    for k in range(n - 1):
        a = drive[k] - C0 - C2 * v[k] ** 2
        if v[k] <= 0.0 and a < 0.0:
            a = 0.0
        acc[k] = a
        v[k + 1] = max(v[k] + DT * a, 0.0)
    acc[-1] = acc[-2]
    frame = pd.DataFrame({"time": np.arange(n) * DT, "vel": v, header: pedal,
                          "acc": acc + rng.normal(0, 0.05, n)})
    frame.to_csv(path, index=False)
    return path


def _columns(header: str) -> dict:
    return parse_column_map(f"time=time,vel=vel,trq={header},acc=acc,brk=none,gear=none,alt=none")


@pytest.fixture(scope="module")
def pedal_drive(tmp_path_factory):
    path = _pedal_drive(tmp_path_factory.mktemp("pedal") / "drive.csv", 12.0, 3, "throttle(%)")
    return load_drive(path, _columns("throttle(%)"))


def test_pedal_auto_follows_the_command_unit(pedal_drive, tmp_path):
    t = load_spec().drive
    on, why = pedal_auto(pedal_drive, t)
    assert on and "pedal position (%)" in why
    frame = pedal_drive.frame
    for header in ("torque[Nm]", "torque"):  # a torque command, with its unit or none (the contract's torque)
        path = tmp_path / f"{header[:6]}.csv"
        pd.DataFrame({"time": frame["time"], "vel": frame["vel"], header: frame["trq"], "acc": frame["acc"]}).to_csv(path, index=False)
        assert pedal_auto(load_drive(path, _columns(header)), t) == (False, None)
    for header, on in (("Throttle Position", True), ("APP_sensor", True), ("accel_pedal", True),
                       ("engine_torque", False), ("Throttle Position [Nm]", False)):  # no unit: the name decides
        path = tmp_path / "named.csv"
        pd.DataFrame({"time": frame["time"], "vel": frame["vel"], header: frame["trq"], "acc": frame["acc"]}).to_csv(path, index=False)
        assert pedal_auto(load_drive(path, _columns(header)), t)[0] is on, header
    path = tmp_path / "torque.csv"
    stated = load_drive(path, parse_column_map("time=time,vel=vel,trq=torque:%,acc=acc,brk=none,gear=none,alt=none"))
    assert pedal_auto(stated, t)[0]  # `--columns trq=<column>:%` states it
    res = resolve_spec(load_spec(), pedal_drive)
    assert res.spec.drive.pedal_map and "drive.pedal_knots" in res.spec.auto  # knots wait for the training split
    assert res.spec.drive.pedal_power  # one kernel (no gear signal): the traction hyperbola too
    geared = resolve_spec(spec_from_dict({"drive": {"gears": [1, 2]}}), pedal_drive).spec
    assert geared.drive.pedal_map and not geared.drive.pedal_power  # a kernel per gear: the pedal map alone
    off = resolve_spec(spec_from_dict({"drive": {"pedal_map": False}}), pedal_drive).spec
    assert not off.drive.pedal_map and off.drive.pedal_knots == () and not off.drive.pedal_power and off.resolved


def test_knots_at_fixed_fractions_of_the_training_range(pedal_drive):
    spec = resolve_spec(load_spec(), pedal_drive).spec
    trq = pedal_drive.column("trq")
    train = np.arange(trq.size) < trq.size // 2
    out, note = resolve_knots(spec, trq, train)
    lo, hi = trq[train].min(), trq[train].max()
    np.testing.assert_allclose(out.drive.pedal_knots, [lo + f * (hi - lo) for f in PEDAL_KNOT_FRACTIONS], rtol=1e-6)
    assert "drive.pedal_knots" not in out.auto and "training range" in note
    explicit = spec_from_dict({"drive": {"pedal_map": True, "pedal_knots": [40.0]}})
    assert resolve_knots(explicit, trq, train)[0].drive.pedal_knots == (40.0,)


def _stage1(drive, spec):
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    cfg = TrainConfig(bootstrap_replicates=0)
    s = pipeline._setup(drive, spec, cfg)
    values, _ = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
    return s, values


def test_stage1_recovers_a_nonlinear_static_pedal_map(pedal_drive):
    """The fitted static map, sum w_d T~ + sum_j sum w_pj max(T - kappa_j, 0)~, against the true concave map:
    within the interpolation bound of a linear spline, h^2/8 max|f''| (h the knot spacing), on the inner 90 % of
    the training range, where the linear kernel of eq. (29) alone misses it by several times that. The drive's
    force does not depend on speed here, so the traction hyperbola is off (as on a drive with a gear signal)."""
    s, values = _stage1(pedal_drive, spec_from_dict({"drive": {"pedal_power": False}}))
    knots = s.spec.drive.pedal_knots
    assert s.spec.drive.pedal_map and len(knots) == 2 and any("pedal map knots" in n for n in s.notes)
    scale = s.prep.scales["trq_scale"]
    trq = s.series["trq"][s.prep.splits.train]
    lo, hi = trq.min(), trq.max()
    u = np.linspace(lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo), 19)  # inside the training range
    fitted = values["wd_g1"].sum() * u / scale
    for j, k in enumerate(knots, start=1):
        fitted = fitted + values[f"wp{j}_g1"].sum() * np.maximum(u - k, 0.0) / scale
    bound = (knots[1] - knots[0]) ** 2 / 8 * MAX_CURVATURE
    err = np.max(np.abs(fitted - static_map(u)))
    assert err < bound, (err, bound)
    assert abs(values["c0"][0] - C0) < 0.05, values["c0"]

    off, lin = _stage1(pedal_drive, spec_from_dict({"drive": {"pedal_map": False}}))
    assert "wp1_g1" not in off.template.params and not off.spec.drive.pedal_map
    lin_err = np.max(np.abs(lin["wd_g1"].sum() * u / scale - static_map(u)))
    assert lin_err > 3 * bound, (lin_err, bound)


AV21 = REAL / "iac_av21" / "Putnam_park2023_run4_2.csv"


@pytest.mark.skipif(not AV21.exists(), reason="the shared real logs are absent")
def test_race_car_log_gets_a_pedal_map_that_lowers_the_backbone_error():
    """The AV-21's throttle_ped_cmd(%) is a pedal position: auto turns the map on, and the structured
    backbone's validation error falls below that of the linear kernel."""
    from phvehicle.models.evaluate import graph_windows, run_graph
    from phvehicle.models.vehicle import build_vehicle

    drive = load_drive(AV21, parse_column_map("time=time(s),vel=vx(m/s),trq=throttle_ped_cmd(%),brk=brake_ped_cmd(kPa),"
                                              "acc=ax(m/s^2),gear=none,alt=none"))
    rmse = {}
    for on in (True, False):
        s, values = _stage1(drive, spec_from_dict({"drive": {"pedal_map": on}}).with_mass(780.0))
        vm = build_vehicle(s.spec, s.prep.scales, values, with_losses=False)
        a_fir = run_graph(vm, graph_windows(vm, s.series, s.ends.val))["a_fir"]
        rmse[on] = float(np.sqrt(np.mean((a_fir - s.series["acc"][s.ends.val]) ** 2)))
    assert rmse[True] < 0.97 * rmse[False], rmse


def test_a_pedal_run_predicts_evaluates_and_exports_with_the_logged_inputs_only(tmp_path, capsys):
    """fit -> predict -> evaluate -> export on a pedal drive (ramps + hyperbola): the run stores its knots, the
    forces sum to the balance, and the standalone module and the fused evaluator take only the logged windows
    (the ramps and the hyperbola are computed inside them) and agree with the run's graph."""
    import json

    import torch

    from phvehicle.cli import main
    from phvehicle.models import export, fused
    from phvehicle.models.evaluate import graph_windows, run_graph
    from phvehicle.report.apply import _prepared
    from phvehicle.report.loadrun import load_run

    data = _pedal_drive(tmp_path / "drive.csv", 4.0, 5, "throttle(%)")
    cols = "time=time,vel=vel,trq=throttle(%),acc=acc,brk=none,gear=none,alt=none"
    run = tmp_path / "run"
    assert main(["fit", str(data), "--columns", cols, "--out", str(run), "--set", "bootstrap=0", "--set", "blackbox=false",
                 "--set", "stage1=lsq"]) == 0
    stored = (run / "model" / "resolved.toml").read_text()
    assert "pedal_map = true" in stored and "pedal_power = true" in stored and "pedal_knots = [" in stored
    assert json.loads((run / "metrics.json").read_text())["parameters"]["pedal_knots"]
    out = tmp_path / "pred.csv"
    assert main(["predict", str(run), str(data), "--columns", cols, "--out", str(out)]) == 0
    p = pd.read_csv(out)
    mass = json.loads((run / "model" / "state.json").read_text())["mass_kg"]
    np.testing.assert_allclose(p.F_drive_N - p.F_road_N + p.F_residual_N, mass * p.a_hat, atol=0.05)
    capsys.readouterr()
    assert main(["evaluate", str(run), str(data), "--columns", cols, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rmse"]["proposed"] < 0.2

    loaded = load_run(run)
    prep, ends = _prepared(loaded, load_drive(data, _columns("throttle(%)")))
    w = graph_windows(loaded.model, prep.series(), ends)
    inputs = {k: v for k, v in w.items() if k != "acc"}
    assert set(inputs) == {"vel", "trq", "gear"}
    ref = run_graph(loaded.model, w)["a_hat"]
    module = export.load_standalone(export.export_torch(loaded.model, tmp_path / "torch"))
    np.testing.assert_allclose(export.call_standalone(module, inputs)["a_hat"], ref, atol=5e-6)
    np.testing.assert_allclose(fused.fused_model(loaded.model, torch.float32).predict_a_hat(inputs), ref, atol=1e-5)
