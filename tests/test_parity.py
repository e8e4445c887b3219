"""Every implementation of the forward pass against the canonical one, as one matrix (docs/equations.md,
"Implementations of the forward pass"): implementation x model spec.

Canonical: the nnodely graph in float64. Derived: the float32 graph as trained, the stage-1
regressors (a_FIR = Phi theta + fixed), the stage-2 graph over the frozen backbone with its feature
graph, the fused evaluator (float64, float32, its a_hat path, its numpy step). Generated: the
standalone torch module, ONNX and the nnodely JSON round trip.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from conftest import SCALES, random_params, random_series, with_border_gears
from phvehicle.models import export, fused
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.spec import load_spec, spec_from_dict
from phvehicle.models.vehicle import TARGET, build_vehicle

SPECS = {
    "default": None,  # the motion-gated brake (eq. 31 amended: taps count with clip(v / v_g, 0, 1))
    "brake_ungated": {"brake": {"motion_gate": False}},  # the paper's eq. (31) exactly
    "brake_off": {"brake": {"enabled": False}},
    "local_window_grade": {"grade": {"mode": "local_window"}},
    "single_gear": {"drive": {"gears": [1]}},
    "regen_kernels": {"drive": {"regen": True}},  # a second kernel per gear on min(T, 0)
    # ramp kernels per gear on max(T - kappa_j, 0), knots not float32-exact (the graph holds them in float32)
    "pedal_map_kernels": {"drive": {"pedal_map": True, "pedal_knots": [-10.3, 25.7, 61.1]}},
    # one knot on a single gear with the traction hyperbola T v_k / max(v, v_k) (knee inside the speeds), brake ungated
    "pedal_hyperbola": {"drive": {"gears": [1], "pedal_map": True, "pedal_knots": [20.0], "pedal_power": True,
                                  "pedal_knee_mps": 12.3}, "brake": {"motion_gate": False}},
    "residual_off": {"residual": {"enabled": False}},
    # eq. (18) over gamma_m(G) M: one factor per gear from neutral up (gear 2 not in the spec), and one for a single speed
    "mass_factor_per_gear": {"vehicle": {"mass_factor": [1.02, 1.31, 1.16, 1.09, 1.06, 1.04, 1.03]},
                             "drive": {"gears": [1, 3, 4, 5, 6]}},
    "mass_factor_single_speed": {"vehicle": {"mass_factor": 1.05}, "drive": {"gears": [1]}},
    "c0_c1_c2_short_kernels": {"vehicle": {"n_h": 10}, "road": {"terms": ["c0", "c1", "c2"]},
                               "residual": {"hidden": [16, 8, 4], "features": ["drive_history", "velocity"]}},
}
# (implementation, tolerance against the float64 graph [m/s^2]); float32 paths are within float32 rounding
IMPLEMENTATIONS = {
    "graph_float32": 5e-6, "stage1_regressors": 1e-6, "stage2_frozen_graph": 5e-6,
    "fused_float64": 1e-9, "fused_float32": 1e-6, "fused_a_hat_path": 1e-6, "fused_numpy_step": 1e-9,
    "standalone_torch": 5e-6, "onnx": 5e-6, "json_roundtrip": 5e-6,
}


@pytest.fixture(scope="module", params=list(SPECS))
def case(request, tmp_path_factory):
    raw = SPECS[request.param]
    spec = load_spec() if raw is None else spec_from_dict(raw)
    base = build_vehicle(spec, SCALES)
    values = random_params(base, seed=3)
    if spec.residual.enabled:  # the zero-initialised last layer made active, as in a fitted model
        last = f"res_W{len(spec.residual.hidden) + 1}"
        values[last] = np.random.default_rng(4).normal(0, 0.3, base.params[last].shape)
    vm = build_vehicle(spec, SCALES, values)
    n = 900
    series = random_series(n, seed=5, alt_window="alt" in vm.windows)
    if spec.drive.gears == (1,):
        series["gear"] = np.minimum(series["gear"], 1.0)
    series = with_border_gears(series)
    series["trq_regen"] = np.minimum(series["trq"], 0.0)  # as Prepared.series derives it
    assert np.mean(series["trq_regen"] < 0) > 0.1
    assert np.mean(series["trq"] > 61.1) > 0.1  # every ramp is active on a share of the taps
    ends = np.arange(max(vm.windows.values()) + 2, n)
    w = graph_windows(vm, series, ends)
    ref = run_graph(vm, w, float64=True)
    assert np.std(ref["a_hat"]) > 0.05
    return dict(name=request.param, vm=vm, series=series, ends=ends, w=w, ref=ref,
                folder=tmp_path_factory.mktemp(f"parity-{request.param}"))


def _outputs(impl: str, c: dict) -> dict[str, np.ndarray]:
    vm, w = c["vm"], c["w"]
    inputs = {k: v for k, v in w.items() if k != TARGET}
    if impl == "graph_float32":
        return run_graph(vm, w)
    if impl == "stage1_regressors":
        from phvehicle.training.regressors import backbone_regressors

        reg = backbone_regressors(vm.spec, SCALES, c["series"], c["ends"])
        a_fir = reg.phi @ reg.pack(vm.parameter_values()) + reg.fixed
        gear = c["series"]["gear"][c["ends"]]  # Phi reads integer gears of the spec (the data contract)
        idx = np.flatnonzero((gear == np.rint(gear)) & np.isin(gear, [0, *vm.spec.drive.gears]))
        return {"a_fir": a_fir[idx]}, idx
    if impl == "stage2_frozen_graph":
        if "residual" not in vm.channels:
            pytest.skip("no residual: stage 2 does not run")
        from phvehicle.models.features import FeatureMap, stack_first_layer
        from phvehicle.models.channels import inverse_mass_factor_at
        from phvehicle.models.frozen import BACKBONE_INPUT, INVERSE_MASS_INPUT, build_frozen
        from phvehicle.training.stage2 import first_layer_layout, residual_values

        fmap = FeatureMap(vm.spec, SCALES)
        z = fmap(c["series"], c["ends"])
        layout = first_layer_layout(vm)
        start = stack_first_layer(residual_values(vm), layout, "res")
        a_fir = run_graph(vm, w)["a_fir"]
        tr = build_frozen(vm.spec, SCALES, start, z.shape[1], 7)
        x = {"z": z[:, None, :], BACKBONE_INPUT: a_fir[:, None, None], TARGET: np.zeros((len(z), 1, 1))}
        inv = inverse_mass_factor_at(vm.spec, c["series"], c["ends"])
        if inv is not None:
            x[INVERSE_MASS_INPUT] = inv[:, None, None]
        return run_graph(tr, x)
    if impl.startswith("fused"):
        model = fused.fused_model(vm, torch.float32 if impl in ("fused_float32", "fused_a_hat_path") else torch.float64)
        if impl == "fused_a_hat_path":
            return {"a_hat": model.predict_a_hat(inputs)}
        if impl == "fused_numpy_step":
            idx = np.arange(0, len(c["ends"]), 41)
            return {"a_hat": np.array([model.step({k: v[i:i + 1] for k, v in inputs.items()}) for i in idx])}, idx
        return model.predict(inputs)
    if impl == "standalone_torch":
        return export.call_standalone(export.load_standalone(export.export_torch(vm, c["folder"])), inputs)
    if impl == "onnx":
        return export.run_onnx(export.export_onnx(vm, c["folder"]), inputs)
    if impl == "json_roundtrip":
        loaded = export.load_model_json(export.save_model_json(vm, c["folder"]))
        return run_graph(replace(export.inference_model(vm), modely=loaded), inputs)
    raise AssertionError(impl)


@pytest.mark.parametrize("impl", list(IMPLEMENTATIONS))
def test_implementation_agrees_with_the_canonical_graph(impl, case):
    got = _outputs(impl, case)
    ref = case["ref"]
    if isinstance(got, tuple):  # a subsample
        got, idx = got
        ref = {k: v[idx] for k, v in ref.items()}
    assert got, impl
    generated = impl in ("standalone_torch", "onnx", "json_roundtrip", "fused_float64", "fused_float32")
    if generated:  # every output of the inference graph, none missing, none extra
        assert set(got) == set(ref), (sorted(got), sorted(ref))
    for key in got:
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=IMPLEMENTATIONS[impl], err_msg=f"{impl} {key}")
