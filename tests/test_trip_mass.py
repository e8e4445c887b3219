"""A declared trip mass m in eq. (18) (docs/equations.md, "A declared trip mass"): the drive, inertia, aerodynamic,
brake and residual forces do not depend on m (times r = M / m in acceleration units), rolling resistance and
grade are per unit mass, the effective mass is m + (gamma_m - 1) M.

Here: the physics of the graph against its nominal-mass channels, Phi theta = the graph and the stage-2 graph =
the full graph with r != 1, the exports, recovery from data made at several masses, the spec without a declared
mass unchanged, and the bad-input rules (one line, exit 2, nothing written).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from conftest import SCALES, random_params, random_series
from phvehicle.cli import main
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.spec import spec_from_dict
from phvehicle.models.vehicle import build_vehicle

M = 1500.0
SPECS = {
    "default_terms": {"drive": {"gears": [1, 2, 3]}},
    # c1 (rolling, per unit mass) beside c2 (aerodynamic, a force), a per-gear mass factor, a local-window grade
    "c0_c1_c2_mass_factor": {"drive": {"gears": [1, 2, 3]}, "road": {"terms": ["c0", "c1", "c2"]},
                             "vehicle": {"mass_factor": [1.03, 1.30, 1.12, 1.06]}},
    "aero_only_single_speed": {"drive": {"gears": [1]}, "road": {"terms": ["c2"]}, "vehicle": {"mass_factor": 1.05}},
}


def _spec(raw: dict, trip_mass: bool):
    raw = {**raw, "vehicle": {**raw.get("vehicle", {}), "mass_kg": M, "trip_mass": trip_mass}}
    return spec_from_dict(raw)


def _series(n: int, seed: int, gears: tuple[int, ...]) -> dict[str, np.ndarray]:
    s = random_series(n, seed=seed)
    s["gear"] = np.rint(np.clip(s["gear"], 0, max(gears)))
    s["trq_regen"] = np.minimum(s["trq"], 0.0)
    trip = np.arange(n) * 4 // n  # four trips of 1100 to 1950 kg, constant within each
    s["mass"] = np.array([1100.0, 1500.0, 1820.0, 1950.0])[trip]
    return s


@pytest.fixture(scope="module", params=list(SPECS))
def case(request):
    raw = SPECS[request.param]
    nominal = _spec(raw, False)
    values = random_params(build_vehicle(nominal, SCALES), seed=3)
    last = f"res_W{len(nominal.residual.hidden) + 1}"
    values[last] = np.random.default_rng(4).normal(0, 0.3, np.shape(values[last]))
    at_m = build_vehicle(_spec(raw, True), SCALES, values)
    at_M = build_vehicle(nominal, SCALES, values)
    n = 1200
    series = _series(n, 5, nominal.drive.gears)
    ends = np.arange(max(at_m.windows.values()) + 2, n)
    ref = run_graph(at_m, graph_windows(at_m, series, ends), float64=True)
    nom = run_graph(at_M, graph_windows(at_M, series, ends), float64=True)
    return dict(name=request.param, spec=at_m.spec, vm=at_m, nominal=at_M, values=values, series=series, ends=ends,
                ref=ref, nom=nom)


def test_the_graph_scales_the_forces_by_M_over_m_and_keeps_rolling_and_grade(case):
    """a(m) = (a_grade - a_roll + r (a_drive - a_aero - a_brake + a_res)) / (1 + (gamma_m - 1) r), computed here
    from the nominal-mass graph's own channel outputs: the law of docs/equations.md, independently of the code."""
    spec, values, nom, ref = case["spec"], case["values"], case["nom"], case["ref"]
    ends, s = case["ends"], case["series"]
    r = M / s["mass"][ends]
    v = s["vel"][ends] / float(np.float32(SCALES["v_scale"]))  # the graph holds its scales in float32
    live = case["nominal"].parameter_values()  # as the graph holds them (float32)
    coef = {t: float(np.ravel(live[t])[0]) for t in spec.road.terms}
    roll = coef.get("c0", 0.0) + coef.get("c1", 0.0) * v
    aero = coef.get("c2", 0.0) * v * v
    np.testing.assert_allclose(roll + aero, nom["a_road"], rtol=0, atol=1e-12)
    from phvehicle.models.channels import inverse_mass_factor_at

    inv = inverse_mass_factor_at(spec, s, ends)
    excess = np.zeros(len(ends)) if inv is None else (1.0 / inv - 1.0).astype(np.float32)  # gamma_m - 1, a float32 Constant
    force = nom["a_drive"] - aero - nom["a_brake"] + nom["a_res"]
    expect = (nom["a_grade"] - roll + r * force) / (1.0 + excess * r)
    np.testing.assert_allclose(ref["a_hat"], expect, rtol=0, atol=1e-9)
    np.testing.assert_allclose(ref["a_road"], roll + r * aero, rtol=0, atol=1e-12)
    assert np.std(r) > 0.1 and np.max(np.abs(ref["a_hat"] - nom["a_hat"])) > 0.05  # the mass matters here
    at_nominal = s["mass"][ends] == M  # r = 1: the nominal-mass graph (1 / gamma_m and gamma_m - 1 are float32 Constants)
    np.testing.assert_allclose(ref["a_hat"][at_nominal], nom["a_hat"][at_nominal], rtol=0, atol=1e-7)


def test_stage1_regressors_equal_the_graph_with_r_not_1(case):
    """Phi theta + fixed = a_FIR of the float64 graph at the declared masses, to 1e-6 m/s^2 as in
    tests/test_parity.py (the graph holds -g, the scales and the gate in float32)."""
    from phvehicle.training.regressors import backbone_regressors

    vm, s, ends = case["vm"], case["series"], case["ends"]
    reg = backbone_regressors(vm.spec, SCALES, s, ends)
    a_fir = reg.phi @ reg.pack(vm.parameter_values()) + reg.fixed
    np.testing.assert_allclose(a_fir, case["ref"]["a_fir"], rtol=0, atol=1e-6)


def test_stage2_frozen_graph_equals_the_full_graph_with_r_not_1(case):
    """The residual-only training graph over the frozen a_FIR, with its per-window factor r / (1 + (gamma_m - 1) r)."""
    from phvehicle.models.features import FeatureMap, stack_first_layer
    from phvehicle.models.frozen import BACKBONE_INPUT, INVERSE_MASS_INPUT, build_frozen
    from phvehicle.training.stage2 import first_layer_layout, residual_set, residual_values

    vm, s, ends = case["vm"], case["series"], case["ends"]
    z = FeatureMap(vm.spec, SCALES)(s, ends)
    data = residual_set(vm, z, s, ends)
    tr = build_frozen(vm.spec, SCALES, stack_first_layer(residual_values(vm), first_layer_layout(vm), "res"), z.shape[1], 7)
    x = {"z": z[:, None, :], BACKBONE_INPUT: data.a_fir[:, None, None], TARGET_ZERO: np.zeros((len(z), 1, 1)),
         INVERSE_MASS_INPUT: data.inverse_mass_factor[:, None, None]}
    got = run_graph(tr, x)["a_hat"]
    np.testing.assert_allclose(got, case["ref"]["a_hat"], rtol=0, atol=5e-6)  # float32, as the parity matrix


TARGET_ZERO = "acc"


def test_torch_and_onnx_exports_take_the_mass_input(case, tmp_path):
    from phvehicle.models import export

    vm = case["vm"]
    w = {k: v for k, v in graph_windows(vm, case["series"], case["ends"]).items() if k != "acc"}
    assert "mass" in export.inference_model(vm).input_names
    for got in (export.call_standalone(export.load_standalone(export.export_torch(vm, tmp_path)), w),
                export.run_onnx(export.export_onnx(vm, tmp_path), w)):
        np.testing.assert_allclose(got["a_hat"], case["ref"]["a_hat"], rtol=0, atol=5e-6)
    with pytest.raises(export.ExportError, match="trip mass"):
        from phvehicle.models import fused

        fused.fused_plan(vm)


def test_without_a_declared_mass_the_graph_has_no_mass_input_and_data_at_M_changes_nothing(case):
    """The nominal spec's graph reads no `mass`; a trip-mass graph on data without a mass is at r = 1."""
    assert "mass" not in case["nominal"].windows and "mass" in case["vm"].windows
    s = {k: v for k, v in case["series"].items() if k != "mass"}
    got = run_graph(case["vm"], graph_windows(case["vm"], s, case["ends"]), float64=True)
    np.testing.assert_allclose(got["a_hat"], case["nom"]["a_hat"], rtol=0, atol=1e-7)


def test_stage1_recovers_the_parameters_from_trips_at_several_masses():
    """Data made by eq. (18) at four declared masses (1100-1950 kg): stage 1 with the masses returns the true
    kernels and road load; at the nominal mass it cannot (the payload's share of the forces goes into them)."""
    from phvehicle.training import stage1
    from phvehicle.training.regressors import backbone_regressors

    raw = {"drive": {"gears": [1, 2, 3]}, "residual": {"enabled": False}, "brake": {"motion_gate": False},
           "road": {"terms": ["c0", "c1", "c2"]}}
    truth = _spec(raw, True)
    values = random_params(build_vehicle(truth, SCALES), seed=2)
    vm = build_vehicle(truth, SCALES, values)
    n = 6000
    series = _series(n, 2, truth.drive.gears)
    ends = np.arange(max(vm.windows.values()) + 2, n)
    target = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_fir"]
    for spec, exact in ((truth, True), (_spec(raw, False), False)):
        infos = build_vehicle(spec, SCALES).params
        res = stage1.solve_lsq_blocks(lambda e: backbone_regressors(spec, SCALES, series, e), ends, target,
                                      infos, 1e-12, series["gear"][ends], spec.drive.gears)
        errs = {k: float(np.max(np.abs(np.ravel(res.values[k]) - np.ravel(values[k])))) for k in ("c0", "c1", "c2", "wd_g2")}
        if exact:
            assert max(errs.values()) < 1e-6, errs
        else:
            assert max(errs.values()) > 1e-3, errs


# --------------------------------------------------------------------------------------------------
# data: the `mass` column and its refusals


def _trip_csvs(folder, drive_csv, masses):
    """The short drive cut into len(masses) files, each with a constant `mass` column (None: no column)."""
    frame = pd.read_csv(drive_csv)
    folder.mkdir()
    paths = []
    cuts = np.linspace(0, len(frame), len(masses) + 1).astype(int)
    for i, m in enumerate(masses):
        part = frame.iloc[cuts[i]:cuts[i + 1]].copy()
        if m is not None:
            part["load"] = m
        path = folder / f"trip{i}.csv"
        part.to_csv(path, index=False)
        paths.append(path)
    return paths


def test_the_loader_reads_a_mapped_mass_column_per_trip(short_drive_dir, tmp_path):
    from phvehicle.datasets.io import load_drive

    _trip_csvs(tmp_path / "trips", short_drive_dir / "drive.csv", [1400.0, 1875.0])
    drive = load_drive(tmp_path / "trips", {"mass": "load"})
    assert drive.has("mass")
    for trip, m in zip(drive.trip_list(), (1400.0, 1875.0)):
        assert np.all(drive.column("mass")[trip.start:trip.stop] == m)


@pytest.mark.parametrize("masses, match", [
    ([1400.0, 0.0], r"column 'mass': 0 is not a mass in \(0, 1e\+06\] kg in .* row\(s\), first at line\(s\) 2"),
    ([1400.0, -20.0], r"column 'mass': -20 is not a mass"),
    ([1400.0, None], r"trip1.csv: column 'mass': no declared trip mass, but .*trip0.csv declares one"),
    ([1400.0, "changes"], r"trip1.csv: column 'mass': the declared mass changes within the trip \(1500 kg, then 1900 kg"),
])
def test_bad_declared_mass_exits_2_with_one_line_and_writes_nothing(short_drive_dir, tmp_path, capsys, masses, match):
    import re

    changes = "changes" in masses
    paths = _trip_csvs(tmp_path / "trips", short_drive_dir / "drive.csv", [m if m != "changes" else 1500.0 for m in masses])
    if changes:
        frame = pd.read_csv(paths[1])
        frame.loc[frame.index[len(frame) // 2:], "load"] = 1900.0
        frame.to_csv(paths[1], index=False)
    cols = "mass=load"
    if None in masses:  # the second file lacks the column, so the first names it `mass` (matched unmapped)
        pd.read_csv(paths[0]).rename(columns={"load": "mass"}).to_csv(paths[0], index=False)
        cols = None
    out = tmp_path / "run"
    argv = ["fit", str(tmp_path / "trips"), "--out", str(out), "--quiet", "--set", "blackbox=false"]
    if cols:
        argv += ["--columns", cols]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
    assert not out.exists()


# --------------------------------------------------------------------------------------------------
# a manifest with trip_mass_kg as fit's DATA, end to end


def _manifest(tmp_path, paths, masses) -> "Path":
    lines = ["vehicle,path,trip_mass_kg"] + [f"car,{p},{'' if m is None else m}" for p, m in zip(paths, masses)]
    path = tmp_path / "manifest.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("masses, match", [
    ([1600.0, None], r"manifest line 3, column 'trip_mass_kg': empty for .*trip1.csv, but line 2 declares one"),
    ([1600.0, -3.0], r"manifest.csv: manifest line 3, column 'trip_mass_kg': '-3.0' is not a mass in \(0, 1e6\] kg"),
])
def test_bad_manifest_trip_mass_exits_2_and_writes_nothing(short_drive_dir, tmp_path, capsys, masses, match):
    import re

    paths = _trip_csvs(tmp_path / "trips", short_drive_dir / "drive.csv", [None, None])
    out = tmp_path / "run"
    assert main(["fit", str(_manifest(tmp_path, paths, masses)), "--out", str(out), "--quiet", "--set", "blackbox=false"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and re.search(match, err), err
    assert not out.exists()


def test_fit_a_manifest_with_trip_masses_end_to_end(short_drive_dir, tmp_path):
    """`fit manifest.csv` with trip_mass_kg: the run's spec reads the mass, the power identity still closes, and
    `predict` writes forces that sum to (m + (gamma_m - 1) M) a_hat = m a_hat with the trip's own m."""
    import json

    paths = _trip_csvs(tmp_path / "trips", short_drive_dir / "drive.csv", [None, None])
    manifest = _manifest(tmp_path, paths, [1500.0, 1890.0])
    out = tmp_path / "run"
    assert main(["fit", str(manifest), "--out", str(out), "--quiet", "--set", "blackbox=false", "--set", "epochs=20",
                 "--set", "split=files:1"]) == 0
    from phvehicle.models.spec import load_spec

    assert load_spec(out / "model" / "resolved.toml").vehicle.trip_mass
    m = json.loads((out / "metrics.json").read_text())
    d = m["diagnostics"]
    assert d["dissipativity_violations"] == 0 and d["power_identity_rms_error_W"] < 1e-6 * d["port_power_rms_W"]
    pred = tmp_path / "pred.csv"
    assert main(["predict", str(out), str(manifest), "--out", str(pred)]) == 0
    p = pd.read_csv(pred)
    total = p.F_drive_N - p.F_road_N - p.F_brake_N + p.F_grade_N + p.F_residual_N
    mass = np.where(p.time < p.time.iloc[-1] / 2, 1500.0, 1890.0)  # the second half is trip 1 (equal halves)
    np.testing.assert_allclose(total, mass * p.a_hat, rtol=1e-5, atol=0.05)
    assert "mass_factor" not in p  # gamma_m = 1: M_eff = m
