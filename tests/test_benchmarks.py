"""The benchmark harness runs (smoke, no timings asserted); the fused evaluator is scripted and checks its
inputs; the tracing helper matches the export. Parity of every implementation: tests/test_parity.py."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, SCALES, random_params, random_series, with_border_gears
from phvehicle.models import export, fused
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.spec import load_spec
from phvehicle.models.vehicle import build_vehicle

sys.path.insert(0, str(REPO / "benchmarks"))
from tracing import trace_standalone  # noqa: E402

def _vehicle():
    spec = load_spec()
    vm = build_vehicle(spec, SCALES, with_losses=False)
    vals = random_params(vm, seed=3)  # Glorot-initialised residual layers, backbone kernels ~ N(0, 0.05)
    if spec.residual.enabled:  # the zero-initialised last layer made active, as in a fitted model
        last = f"res_W{len(spec.residual.hidden) + 1}"
        vals[last] = np.random.default_rng(4).normal(0, 0.3, vm.params[last].shape)
    return build_vehicle(spec, SCALES, vals, with_losses=False)


def _windows(vm, n=1500):
    series = with_border_gears(random_series(n, seed=5, alt_window="alt" in vm.windows))
    ends = np.arange(max(vm.windows.values()) + 2, n)
    w = graph_windows(vm, series, ends)
    w.pop("acc", None)
    return w


def test_fused_evaluator_is_scripted_and_rejects_bad_windows():
    vm = _vehicle()
    model = fused.fused_model(vm)
    assert getattr(model, "_scripted", None) is not None
    w = _windows(vm, 300)
    with pytest.raises(export.ExportError, match="trq"):
        model.pack({k: (v[:, 1:] if k == "trq" else v) for k, v in w.items()})
    with pytest.raises(export.ExportError, match="missing input 'brk'"):
        model.pack({k: v for k, v in w.items() if k != "brk"})


def test_traced_standalone_matches_the_export(tmp_path):
    vm = _vehicle()
    w = _windows(vm, 400)
    module = export.load_standalone(export.export_torch(vm, tmp_path))
    order = export.onnx_input_order(vm)
    traced, names = trace_standalone(module, {k: v[:1] for k, v in w.items()}, order=order)
    assert names == order
    with torch.inference_mode():
        out = traced(*[torch.as_tensor(w[k], dtype=torch.float32) for k in order]).reshape(-1).double().numpy()
    np.testing.assert_allclose(out, run_graph(vm, w)["a_hat"], rtol=0, atol=1e-6)


@pytest.mark.slow
def test_harness_smoke(tmp_path):
    """`run_benchmarks.py --smoke` runs every section on a 3-minute drive and writes the markdown."""
    out, work = tmp_path / "performance.md", tmp_path / "work"
    proc = subprocess.run([sys.executable, str(REPO / "benchmarks" / "run_benchmarks.py"), "--smoke", "--out", str(out),
                           "--workdir", str(work)], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = out.read_text()
    for heading in ("## Targets", "## Machine", "## 1. Pipeline stages", "## 2. Side by side", "## 3. Scaling",
                    "## 4. Inference"):
        assert heading in text
    results = json.loads((work / "results.json").read_text())
    assert {"stages", "compare", "scaling", "inference", "machine"} <= set(results)
    parity = results["inference"]["parity_max_abs_mps2"]
    assert parity["fused_f64_vs_nnodely_f64 (all outputs)"] <= 1e-9
    # float32 rounding: a few ulp (4.8e-7 each) of outputs that reach 2-4 m/s^2 on the simulated drive
    assert parity["fused_f32_vs_nnodely_f32 (all outputs)"] <= 4e-6
    assert Path(results["stages"]["runs"][0]["argv"][3]).joinpath("metrics.json").exists()


def test_trait_scenarios_static_mass_is_a_counterfactual_that_restores_the_physics():
    """benchmarks/trait_scenarios.py: --static-mass simulates M_eff(G) = M (no rotating inertia) and leaves the
    simulator's physics as it was; the summary counts a drive only when both A and C are within 10 %."""
    from trait_scenarios import static_mass, summary

    from phvehicle.datasets.simulator import simulate

    physical = simulate(7, 1.0).truth
    with static_mass():
        static = simulate(7, 1.0).truth
    again = simulate(7, 1.0).truth
    assert set(static["effective_mass_per_gear"].values()) == {static["mass_kg"]}
    assert min(physical["effective_mass_per_gear"].values()) > 1.02 * physical["mass_kg"]  # wheels alone: J_w / r^2
    assert physical["effective_mass_per_gear"]["1"] > 1.15 * physical["mass_kg"]  # first gear: + J_e i_1^2 / r^2
    assert again["effective_mass_per_gear"] == physical["effective_mass_per_gear"]
    rows = [{"scenario": "sedan", "background": "none", "trait": "logged", "A_err": a, "C_err": c}
            for a, c in ((-9.0, 2.0), (-11.0, 1.0), (3.0, -10.5), (10.0, -10.0))]
    line = summary(rows)[2]
    assert line.endswith("| 2 of 4 |") and "-1.8 % (-11 to +10)" in line


def test_gap_regimes_are_disjoint_and_find_the_shift() -> None:
    """benchmarks/gap_by_regime.py: every window in exactly one regime; a gear change, then braking, by priority."""
    from gap_by_regime import regimes, since_shift

    n_h = 5
    gear = np.array([3] * 20 + [4] * 20)
    brake = np.zeros(40)
    brake[30] = 100.0
    vel = np.full(40, 20.0)
    vel[8] = 3.0
    ends = np.arange(n_h - 1, 40)
    masks = regimes(gear, brake, vel, ends, n_h)
    stack = np.stack(list(masks.values()))
    assert np.all(stack.sum(axis=0) == 1)
    shift = ends[masks["gear change in the history"]]
    np.testing.assert_array_equal(shift, np.arange(20, 24))
    np.testing.assert_array_equal(ends[masks["braking in the history"]], np.arange(30, 35))
    np.testing.assert_array_equal(ends[masks["v < 5 m/s"]], [8])
    np.testing.assert_array_equal(since_shift(gear, np.array([5, 20, 23, 39])), [10**9, 0, 3, 19])

