"""The graph against independent numpy evaluations of eq. (18), and the model spec."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import SCALES, random_params, random_series
from phvehicle.cli import main
from phvehicle.datasets.windows import make_windows, valid_ends
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.postprocess import clamp_parameters, diagnostics
from phvehicle.models.spec import SpecError, load_spec, spec_from_dict
from phvehicle.models.vehicle import build_vehicle
from phvehicle.training.nnfit import load_runs
from phvehicle.training.regressors import backbone_regressors

G = 9.81


def numpy_eq18(p: dict, s: dict, w: dict, n_h: int = 25, vh: int = 5) -> dict[str, np.ndarray]:
    """Eq. (18) and the channels (29)-(31), (33), (43) written out in numpy, window index 0 = oldest."""
    trq, gear = w["trq"][:, :, 0], np.rint(w["gear"][:, -1, 0]).astype(int)
    tn = trq[:, -n_h:] / s["trq_scale"]
    kernels = np.stack([p[f"wd_g{g}"][:, 0] for g in range(7)])  # (7, n_h)
    a_drive = np.einsum("bk,bk->b", tn, kernels[gear])
    v = w["vel"][:, -1, 0] / s["v_scale"]
    a_road = p["c0"][0] + p["c2"][0] * v ** 2
    bn = w["brk"][:, -n_h:, 0] / s["brk_scale"]
    a_brake = bn @ p["wb"][:, 0]
    a_grade = -G * w["grade"][:, -1, 0]
    feats = {
        "drive_history": tn,
        "drive_increments": (trq[:, -n_h:] - trq[:, -n_h - 1:-1]) / s["trq_scale"],
        "brake_history": bn,
        "altitude": w["grade"][:, -vh:, 0] / s["grade_scale"],
        "velocity_history": w["vel"][:, -vh:, 0] / s["v_scale"],
        "velocity": v[:, None],
        "gear_onehot": np.eye(7)[gear],
    }
    h = sum(z @ p[f"res_W1_{k}"] for k, z in feats.items()) + p["res_b1"]
    h = np.tanh(np.tanh(h) @ p["res_W2"] + p["res_b2"])
    a_res = 0.45 * np.tanh(h @ p["res_W3"] + p["res_b3"])[:, 0]
    a_fir = a_grade + a_drive - a_road - a_brake
    return {"a_hat": a_fir + a_res, "a_fir": a_fir, "a_drive": a_drive, "a_road": a_road,
            "a_brake": a_brake, "a_grade": a_grade, "a_res": a_res}


@pytest.fixture(scope="module")
def model_and_windows():
    spec = load_spec()
    vm = build_vehicle(spec, SCALES)
    vm = build_vehicle(spec, SCALES, random_params(vm))
    series = random_series(600)
    ends = np.arange(30, 600)
    return vm, series, ends, graph_windows(vm, series, ends)


def test_graph_equals_numpy_eq18(model_and_windows):
    vm, series, ends, w = model_and_windows
    ref = numpy_eq18(vm.parameter_values(), SCALES, w)
    out = run_graph(vm, w, float64=True)
    assert np.std(ref["a_res"]) > 0.05 and np.std(ref["a_drive"]) > 0.05  # every channel is active
    for key, value in ref.items():
        np.testing.assert_allclose(out[key], value, rtol=0, atol=1e-6, err_msg=key)
    out32 = run_graph(vm, w)
    np.testing.assert_allclose(out32["a_hat"], ref["a_hat"], atol=5e-5)


def test_nnodely_datasets_see_the_same_windows():
    spec = load_spec()
    vm = build_vehicle(spec, SCALES)
    series = random_series(400, seed=3)
    seg = np.r_[np.zeros(200, int), np.ones(200, int)]
    history = max(vm.windows.values())
    ends = valid_ends(seg, history, mask=series["vel"] > 8)
    names = load_runs(vm.modely, series, ends, history, "t")
    ours = make_windows(series, vm.windows, ends)
    theirs = {k: np.concatenate([vm.modely._data[n][k] for n in names]) for k in vm.windows}
    for k in vm.windows:
        assert theirs[k].shape == ours[k].shape
        np.testing.assert_allclose(theirs[k], ours[k], rtol=0, atol=1e-9, err_msg=k)
    assert not np.any(np.diff(ends) == 1) or len(names) >= 2  # runs split at the segment boundary


def test_local_window_grade_graph():
    spec = spec_from_dict({"grade": {"mode": "local_window"}, "residual": {"enabled": False}})
    vm = build_vehicle(spec, SCALES)
    vm = build_vehicle(spec, SCALES, random_params(vm))
    vals = vm.parameter_values()  # as stored (float32-representable)
    series = random_series(200, alt_window=True)
    ends = np.arange(30, 200)
    out = run_graph(vm, graph_windows(vm, series, ends), float64=True)
    expected = series["alt"][ends] @ vals["wg"][:, 0] + vals["bg"][0]
    np.testing.assert_allclose(out["a_grade"], expected, atol=1e-9)
    reg = backbone_regressors(spec, SCALES, series, ends)
    np.testing.assert_allclose(reg.phi @ reg.pack(vals), out["a_fir"], atol=1e-9)


def test_disabling_brake_removes_it_everywhere(tmp_path, capsys):
    path = tmp_path / "nobrake.toml"
    path.write_text("[brake]\nenabled = false\n")
    vm = build_vehicle(load_spec(path), SCALES)
    assert "brake" not in vm.channels and "wb" not in vm.params
    assert "brk" in vm.windows  # the residual still reads the brake history
    assert main(["model", "show", "--model", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert "brake" not in info["channels"] and "wb" not in info["parameters"]
    assert "F_brake" not in info["momentum_balance"] and info["history"] == 25
    w = graph_windows(vm, random_series(100), np.arange(30, 100))
    out = run_graph(vm, w)
    assert "a_brake" not in out
    d = diagnostics(out, w["vel"][:, -1, 0], None, None, 1500.0, 0.05, vm.parameter_values(), vm.params)
    assert d["dissipativity_violations"] == 0


def test_model_show_json_lists_parameters(capsys):
    assert main(["model", "show", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["channels"] == ["grade", "drive", "road", "brake", "residual"]
    assert info["parameters"]["c0"] == {"shape": [1], "constraint": "nonneg", "channel": "road"}
    assert info["parameters"]["wb"]["constraint"] == "nonneg" and info["parameters"]["wd_g3"]["shape"] == [25, 1]
    assert info["momentum_balance"].startswith("a_hat = (-M g h'(s) + F_drive - F_road - F_brake + F_res) / M")


def test_n_h_follows_the_spec():
    spec = spec_from_dict({"vehicle": {"n_h": 10}, "residual": {"enabled": False}})
    vm = build_vehicle(spec, SCALES)
    assert vm.params["wb"].shape == (10, 1) and vm.windows["trq"] == 10


@pytest.mark.parametrize("text, key", [
    ("[vehicle]\nn_h = 0\n", "n_h"),
    ("[residual]\nbound_mps2 = -1.0\n", "bound_mps2"),
    ("[road]\nterms = ['c3']\n", "terms"),
    ("[wind]\nenabled = true\n", "wind"),
    ("[brake]\ncolour = 'red'\n", "colour"),
    ("[vehicle]\nmass_kg = 'heavy'\n", "mass_kg"),
    ("[drive]\ngears = [1, 1]\n", "gears"),
    ("[grade]\nmode = 'magic'\n", "mode"),
    ("[vehicle\n", "invalid TOML"),
])
def test_bad_specs_exit_2_naming_the_key(tmp_path, capsys, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SpecError, match=key):
        load_spec(path)
    assert main(["model", "show", "--model", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert key in err and str(path) in err and len(err.splitlines()) == 1


def test_clamp_projects_and_reports_the_correction():
    vm = build_vehicle(load_spec(), SCALES)
    vals = vm.parameter_values()
    vals["c0"] = np.array([-0.02])
    vals["wb"][3, 0] = -0.5
    vals["wd_g0"][0, 0] = 0.1
    clamped, worst = clamp_parameters(vals, vm.params)
    assert clamped["c0"][0] == 0 and clamped["wb"].min() == 0 and np.all(clamped["wd_g0"] == 0)
    assert worst == pytest.approx(0.5)
    assert clamp_parameters(clamped, vm.params)[1] == 0.0


def test_power_identity_closes_and_violations_counted(model_and_windows):
    vm, series, ends, w = model_and_windows
    out = run_graph(vm, w)
    v = w["vel"][:, -1, 0]
    d = diagnostics(out, v, w["grade"][:, -1, 0], None, 1500.0, 0.05, vm.parameter_values(), vm.params)
    assert d["power_identity_rms_error_W"] < 1e-2
    assert d["dissipativity_violations"] == 0
    assert d["residual_power_rms_W"] == pytest.approx(np.sqrt(np.mean((v * 1500 * out["a_res"]) ** 2)))
    bad = vm.parameter_values()
    bad["c2"] = np.array([-0.01])
    assert diagnostics(out, v, None, None, 1500.0, 0.05, bad, vm.params)["dissipativity_violations"] == 1


def test_data_gear_missing_from_spec_is_refused(short_drive_dir, tmp_path, capsys):
    path = tmp_path / "gears.toml"
    path.write_text("[drive]\ngears = [1, 2, 3, 4, 5]\n")
    code = main(["fit", str(short_drive_dir / "drive.csv"), "--model", str(path), "--out", str(tmp_path / "r"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "gear" in err and "[6]" in err
    assert not (tmp_path / "r").exists()


def test_free_run_matches_the_sequential_euler_loop_through_a_stop():
    """The Picard block solver equals v_{k+1} = max(v_k + dt a_hat_k, 0) step by step."""
    from phvehicle.models.freerun import free_run

    spec = load_spec()
    vm = build_vehicle(spec, SCALES)
    vals = random_params(vm, seed=5)
    vals["wb"] = np.full_like(vals["wb"], 0.3)  # strong braking: the speed reaches 0 and is clamped
    vm = build_vehicle(spec, SCALES, vals)
    n = 260
    series = random_series(n, seed=9)
    series["vel"] = np.full(n, 3.0)
    series["brk"] = np.r_[np.zeros(60), np.full(80, 8.0), np.zeros(n - 140)]
    ends = np.arange(30, n - 1)
    fr = free_run(vm, series, ends, 0.05, chunk=70)
    sim, ref = series["vel"].copy(), []
    for k in ends:
        ref.append(sim[k])
        a = run_graph(vm, graph_windows(vm, {**series, "vel": sim}, np.array([k])))["a_hat"][0]
        sim[k + 1] = max(sim[k] + 0.05 * a, 0.0)
    ref = np.array(ref)
    assert np.sum(ref == 0) > 5  # the stop really happened
    np.testing.assert_allclose(fr.v, ref, atol=1e-5)
    assert fr.max_change < 1e-6
    import torch

    from phvehicle.models.fused import fused_model

    fused = free_run(vm, series, ends, 0.05, chunk=70, predict=fused_model(vm, torch.float64).predict_a_hat)
    np.testing.assert_allclose(fused.v, ref, atol=1e-5)  # the evaluation's fast path: same trajectory
    horizons = free_run(vm, series, ends, 0.05, horizon=50)
    starts = ends[::50]
    np.testing.assert_allclose(horizons.v[::50], series["vel"][starts])  # every horizon restarts measured
