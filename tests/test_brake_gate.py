"""The friction brake's motion gate (eq. 31 amended): a brake held at standstill decelerates nothing."""

from __future__ import annotations

import numpy as np
import torch

from conftest import SCALES, random_params
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.export import inference_model
from phvehicle.models.fused import FusedVehicle, fused_plan
from phvehicle.models.spec import load_spec, spec_from_dict
from phvehicle.models.vehicle import build_vehicle
from phvehicle.training.regressors import backbone_regressors


def _stop_and_go(n: int = 2400, seed: int = 0) -> dict[str, np.ndarray]:
    """Speed through stops (0 for seconds, then pull-away), the brake held hard while standing."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.05
    v = np.clip(12.0 * np.sin(2 * np.pi * t / 40.0) + 3.0, 0.0, None) + 0.0 * rng.normal(size=n)
    brk = np.where(v == 0.0, 30.0, np.clip(rng.normal(2.0, 2.0, n), 0.0, None))
    return {"vel": v, "trq": rng.normal(0, 60, n), "brk": brk, "gear": rng.integers(1, 7, n).astype(float),
            "grade": rng.normal(0, 0.02, n), "acc": rng.normal(0, 0.5, n)}


def test_gated_brake_agrees_in_graph_regressors_and_fused_export():
    spec = load_spec()  # the gate is on by default
    assert spec.brake.motion_gate and spec.brake.gate_speed_mps == 0.5
    base = build_vehicle(spec, SCALES)
    vm = build_vehicle(spec, SCALES, random_params(base, seed=3))
    series = _stop_and_go()
    ends = np.arange(max(vm.windows.values()) - 1, len(series["vel"]))
    w = graph_windows(vm, series, ends)
    out = run_graph(vm, w, float64=True)
    assert np.any((w["vel"][:, :, 0] < 0.5).any(axis=1) & (out["a_brake"] > 0))  # partly gated windows
    reg = backbone_regressors(spec, SCALES, series, ends)
    theta = reg.pack(vm.parameter_values())
    np.testing.assert_allclose(reg.phi @ theta + reg.fixed, out["a_fir"], atol=1e-6)  # float32 -g of the graph
    fused = FusedVehicle(fused_plan(inference_model(vm)), dtype=torch.float64)
    got = fused.predict(w)
    np.testing.assert_allclose(got["a_brake"], out["a_brake"], atol=1e-9)
    np.testing.assert_allclose(got["a_hat"], out["a_hat"], atol=1e-6)
    k = int(np.argmax(w["vel"][:, :, 0].min(axis=1) < 0.5))
    assert abs(fused.step({n: x[k] for n, x in w.items()}) - out["a_hat"][k]) < 1e-6


def test_a_brake_held_at_standstill_gives_no_phantom_deceleration_at_pull_away():
    """Held 30 units while stopped, released at pull-away: gated, the brake force is 0 while the
    released car accelerates; the paper's ungated FIR still decelerates it for 1.25 s."""
    n = 200
    v = np.concatenate([np.zeros(100), np.linspace(0.0, 10.0, 100)])
    series = {"vel": v, "brk": np.where(v == 0.0, 30.0, 0.0), "trq": np.zeros(n), "gear": np.ones(n),
              "grade": np.zeros(n)}
    ends = np.arange(100, 125)  # the first 1.25 s after pull-away
    for gate, expect_zero in ((True, True), (False, False)):
        spec = spec_from_dict({"brake": {"motion_gate": gate}, "residual": {"enabled": False}, "drive": {"gears": [1]}})
        vm = build_vehicle(spec, SCALES, {"wb": np.full((25, 1), 0.02)})
        a_brake = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_brake"]
        if expect_zero:
            assert np.all(a_brake == 0.0)
        else:
            assert a_brake[0] > 0.5 and np.all(a_brake[:-1] > 0)  # 0.02 x 25 taps x 30 / brk_scale 4
