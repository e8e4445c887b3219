"""A new channel = one builder + one registry entry + one spec table: a toy channel, declared in this
file only, shows up in `model show`, in Phi, in the fused plan, in the diagnostics and in the figures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from conftest import SCALES, random_params, random_series
from phvehicle.cli import main
from phvehicle.models import channels as ch
from phvehicle.models import registry
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.fused import fused_model
from phvehicle.models.nnadapter import nn
from phvehicle.models.postprocess import diagnostics
from phvehicle.models.spec import SpecError, spec_from_dict
from phvehicle.models.vehicle import build_vehicle, momentum_balance
from phvehicle.training.regressors import backbone_regressors


@dataclass(frozen=True)
class ToySpec:  # the spec table [toy]
    enabled: bool = True
    gain: float = 1.0


def toy_channel(ctx: ch.GraphInputs) -> ch.Channel:  # the builder: a_toy = c_toy v~ >= 0, a linear drag
    v = ctx.vel.last() / ctx.scale["v_scale"]
    c = nn.Parameter("c_toy", values=ch._init(ctx.init, "c_toy", np.array([0.0])))
    return ch.Channel("toy", c * v, {"c_toy": ch.ParamInfo((1,), ch.NONNEG, "toy")}, ("vel",), "toy linear drag")


def _toy_fold(fc: registry.FoldContext) -> registry.Fold:
    cols = np.zeros((fc.n_u, 1))
    cols[fc.rows("vel", 1, 1), 0] = fc.params["c_toy"].reshape(-1)[0] / fc.scales["v_scale"]
    return registry.Fold(cols)


TOY = registry.ChannelKind(  # the registry entry
    "toy", -1, "a_toy", lambda s: "F_toy", ToySpec, toy_channel, lambda s: {"vel": "toy"}, dissipative=True,
    regressor_windows=lambda s: {"vel": 1},
    regressors=lambda s, w, sc: ([("c_toy", (w["vel"][:, 0, 0] / sc["v_scale"])[:, None])], None),
    fold=_toy_fold, energy="toy_dissipated", tex=r"F_\mathrm{toy}", color="tab:cyan")


@pytest.fixture
def toy():
    with registry.registered(TOY):
        yield TOY
    nn.clearNames()


@pytest.fixture
def toy_vehicle(toy):
    spec = spec_from_dict({"toy": {"gain": 2.0}})
    vm = build_vehicle(spec, SCALES, with_losses=False)
    values = random_params(vm, seed=2)
    values["c_toy"] = np.array([0.07])
    vm = build_vehicle(spec, SCALES, values, with_losses=False)
    series = random_series(400, seed=3)
    ends = np.arange(30, 400)
    return vm, series, ends, graph_windows(vm, series, ends)


def test_toy_channel_in_the_spec_and_model_show(toy, tmp_path, capsys):
    path = tmp_path / "toy.toml"
    path.write_text("[toy]\ngain = 3.0\n")
    assert main(["model", "show", "--model", str(path)]) == 0
    out = capsys.readouterr().out
    assert "- F_brake - F_toy + F_res) / M" in out
    assert "toy       -> a_toy    inputs vel: toy linear drag" in out and "c_toy" in out
    assert spec_from_dict({"toy": {"gain": 3.0}}).table("toy") == ToySpec(gain=3.0)
    assert "toy" not in [k.name for k in registry.present(spec_from_dict({"toy": {"enabled": False}}))]
    with pytest.raises(SpecError, match=r"unknown key \[toy\] gian"):
        spec_from_dict({"toy": {"gian": 1.0}})


def test_toy_channel_enters_the_balance_phi_and_the_fused_plan(toy_vehicle):
    vm, series, ends, w = toy_vehicle
    out = run_graph(vm, w, float64=True)
    v = w["vel"][:, -1, 0] / SCALES["v_scale"]
    c_toy = vm.parameter_values()["c_toy"][0]  # 0.07 as the float32 graph holds it
    assert abs(c_toy - 0.07) < 1e-8
    np.testing.assert_allclose(out["a_toy"], c_toy * v, rtol=1e-12)
    balance = momentum_balance({k: out[registry.kind(k).output] for k in vm.channels})
    np.testing.assert_allclose(out["a_hat"], balance, rtol=0, atol=1e-12)  # enters eq. (18) with its minus sign
    reg = backbone_regressors(vm.spec, SCALES, series, ends)
    assert "c_toy" in reg.blocks
    # the profile grade is the fixed term (the graph holds -g in float32, Phi's fixed term in float64)
    np.testing.assert_allclose(reg.phi @ reg.pack(vm.parameter_values()), out["a_fir"] - out["a_grade"], rtol=0, atol=1e-9)
    fused = fused_model(vm, __import__("torch").float64)
    assert "a_toy" in fused.layout()["outputs"]
    got = fused.predict(w)
    for key in ("a_toy", "a_fir", "a_hat"):
        np.testing.assert_allclose(got[key], out[key], rtol=0, atol=1e-9, err_msg=key)
    np.testing.assert_allclose(fused.predict_a_hat(w), out["a_hat"], rtol=0, atol=1e-9)


def test_toy_channel_in_the_diagnostics_and_the_figures(toy_vehicle):
    from phvehicle.report.figures import fig_forces
    from phvehicle.report.plotdata import PlotData

    vm, series, ends, w = toy_vehicle
    out = run_graph(vm, w, float64=True)
    v, M = w["vel"][:, -1, 0], vm.spec.mass
    values = vm.parameter_values()
    d = diagnostics(out, v, series["grade"][ends], None, M, 0.05, values, vm.params)
    np.testing.assert_allclose(d["energy"]["toy_dissipated_kWh"], np.sum(v * M * out["a_toy"]) * 0.05 / 3.6e6, rtol=1e-12)
    assert d["power_identity_rms_error_W"] < 1e-6 * d["port_power_rms_W"]  # eq. (22) closes with the toy channel
    values["c_toy"] = np.array([-0.01])  # outside its bound: counted, and v F_toy < 0 on every moving sample
    bad = diagnostics({**out, "a_toy": -out["a_toy"]}, v, None, None, M, 0.05, values, vm.params)
    assert bad["dissipativity_violations"] - d["dissipativity_violations"] == 1 + int(np.sum(v > 0))

    forces = {k: M * out[registry.kind(k).output] for k in vm.channels}
    n = len(ends)
    pd = PlotData(t=np.arange(n) * 0.05, v=v, a_meas=out["a_hat"], a_hat=out["a_hat"], a_fir=out["a_fir"], a_bb=None,
                  forces=forces, K=0.5 * M * v ** 2, U=None, H=None, kernels={}, brake_kernel=None, history={},
                  selected_epoch=0, v_int_hat=v, v_int_meas=v, v_free=None, noise_std=None)
    fig = fig_forces(pd)
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert r"$-F_\mathrm{toy}$" in labels
    assert any(lab == "Σ channels $= M\\hat a$" for lab in fig.axes[1].get_legend_handles_labels()[1])
