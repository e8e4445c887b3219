"""The stage-2 training graph: the residual over the frozen backbone, eq. (43)-(46).

In stage 2 the backbone a_FIR is frozen (section 4) and z_k is parameter-free (`features`), so both
are evaluated once per window and enter this graph as inputs:

    a_hat = momentum_balance({"residual": B tanh(f(z_k))}, backbone=a_FIR, inverse_mass_factor=1 / gamma_m(G_k))

with the same MLP f, the same losses 'fit' and 'pen' of eq. (46) and the same parameters as the full
vehicle graph, except that the first layer's per-group weights `res_W1_<group>` are one matrix
`res_W1_z` here (`features.stack_first_layer` / `split_first_layer`). Every epoch then costs the
MLP alone instead of the backbone's FIRs, gear selection and window slicing.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from phvehicle.models import channels as ch
from phvehicle.models.features import FEATURE_INPUT, feature_input
from phvehicle.models import nnadapter
from phvehicle.models.nnadapter import nn
from phvehicle.models.spec import ModelSpec
from phvehicle.models.vehicle import TARGET, VehicleModel, add_residual_losses, momentum_balance

BACKBONE_INPUT = "a_fir_in"  # the frozen backbone's a_FIR per window
# the residual's factor per window: 1 / gamma_m(G_k) with a mass factor (eq. 18), r / (1 + (gamma_m - 1) r)
# at a declared trip mass m = M / r (docs/equations.md)
INVERSE_MASS_INPUT = "inv_mass_factor_in"


@nnadapter.quietly
def build_frozen(spec: ModelSpec, scales: Mapping[str, float], residual_values: Mapping[str, np.ndarray],
                 dim: int, seed: int) -> VehicleModel:
    """The residual-only training graph with the given (stacked) residual values as its start."""
    nn.clearNames()
    init = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in residual_values.items()}
    f, params = ch.mlp(feature_input(dim), spec.residual.hidden, "res", np.random.default_rng(seed),
                       zero_last=True, owner="residual", init=init)
    residual = ch.bounded(spec, f)
    scaled = ch.inverse_mass_factors(spec) is not None or spec.vehicle.trip_mass
    inv_m = nn.Input(INVERSE_MASS_INPUT).last() if scaled else None
    a_hat = momentum_balance({"residual": residual}, backbone=nn.Input(BACKBONE_INPUT).last(), inverse_mass_factor=inv_m)
    m = nn.Modely(visualizer=None, seed=seed)
    m.addModel("residual", [nn.Output("a_res", residual)])
    m.addModel("full", [nn.Output("a_hat", a_hat)])
    add_residual_losses(m, a_hat, residual, nn.Constant("s_a", values=[float(scales["s_a"])]), nn.Input(TARGET).last())
    m.neuralizeModel(spec.vehicle.sample_time_s)
    channel = ch.Channel("residual", residual, params, (FEATURE_INPUT,))
    return VehicleModel(spec, dict(scales), m, {"residual": channel}, nnadapter.input_windows(m))
