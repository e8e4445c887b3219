"""The vehicle as an nnodely graph: force channels combined by the fixed momentum balance, eq. (18).

`momentum_balance` is the only place where channels meet. `build_vehicle` declares the inputs, the
channels, the three nnodely models (backbone, residual, full) and, optionally, the training losses
of eq. (41) and eq. (46).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from phvehicle.models import channels as ch
from phvehicle.models import registry
from phvehicle.models import nnadapter
from phvehicle.models.nnadapter import nn
from phvehicle.models.spec import ModelSpec

TARGET = "acc"  # the corrected acceleration a_bar of eq. (34); only the losses read it
SCALE_NAMES = ("v_scale", "trq_scale", "brk_scale", "grade_scale", "alt_scale", "s_a")


def momentum_balance(streams: Mapping[str, Any], backbone: Any = None, inverse_mass_factor: Any = None) -> Any:
    """Eq. (18): a_hat = (-M g h'(s) + F_drive - F_road - F_brake + F_res) / (gamma_m M).

    At a declared trip mass the streams are those of `at_trip_mass` and the divisor is the trip's
    effective mass m + (gamma_m - 1) M (`channels.inverse_mass_factor_at_trip_mass`).

    a_hat = sum over the registered channel kinds c of sign_c * streams[c], in the order of eq. (18);
    every stream is already a force divided by M (see `channels`), and a channel that is missing
    or None is left out. The sum is divided by the mass factor gamma_m(G_k) (`inverse_mass_factor` =
    1 / gamma_m; None is the paper's static mass, gamma_m = 1). Without the residual this is the
    structured backbone a_FIR of eq. (21)/(38). Stage 2 passes a frozen, already evaluated backbone as
    `backbone` (= a_FIR) instead of the backbone channels, which is eq. (43): a_hat = a_FIR + Delta a_res.
    The streams may be nnodely streams, tensors, arrays or numbers: the fused evaluator folds its linear
    parts through this same function.
    """
    order = [k for k in registry.kinds() if k.backbone]
    if backbone is not None and any(streams.get(k.name) is not None for k in order):
        raise ValueError("momentum_balance: give the backbone channels or a precomputed backbone, not both")
    signed_terms = [(k.sign, streams.get(k.name)) for k in order]
    signed_terms += [(k.sign, streams.get(k.name)) for k in registry.kinds() if not k.backbone]
    total = None
    for sign, term in signed_terms:
        if term is None:
            continue
        if total is None:
            total = term if sign > 0 else -term
        else:
            total = total + term if sign > 0 else total - term
    if total is not None and inverse_mass_factor is not None:
        total = total * inverse_mass_factor
    if backbone is None:
        return total
    return backbone if total is None else backbone + total


def at_trip_mass(kind: Any, channel: ch.Channel, r: Any) -> Any:
    """A channel's stream at the declared trip mass m = M / r (docs/equations.md, "A declared trip mass"):

        F_c / m = w_c + r f_c,

    with w_c its part per unit mass (grade, rolling resistance: unchanged) and f_c = F_c / M its
    mass-independent force part (drive, inertia, aerodynamic drag, brake, residual: times M / m)."""
    if kind.weight:
        return channel.stream
    if channel.split is None:
        return r * channel.stream
    weight, force = channel.split
    if force is None:
        return weight
    return r * force if weight is None else weight + r * force


@dataclass
class VehicleModel:
    """An nnodely `Modely` holding the vehicle graph, with what the rest of the package needs to know."""

    spec: ModelSpec
    scales: dict[str, float]
    modely: Any
    channels: dict[str, ch.Channel]
    windows: dict[str, int] = field(default_factory=dict)  # input name -> samples per window
    with_losses: bool = True

    @property
    def params(self) -> dict[str, ch.ParamInfo]:
        """Every declared parameter with its shape and sign constraint, in channel order."""
        out: dict[str, ch.ParamInfo] = {}
        for c in self.channels.values():
            out.update(c.params)
        return out

    def parameter_values(self) -> dict[str, np.ndarray]:
        """Current parameter values (the live torch tensors) as float64 arrays of the declared shapes."""
        live = nnadapter.live_parameters(self.modely)
        return {n: live[n].reshape(info.shape) for n, info in self.params.items()}

    @property
    def input_names(self) -> list[str]:
        """Inputs of the inference model (the target excluded)."""
        return [n for n in self.windows if n != TARGET]


@nnadapter.quietly
def build_vehicle(
    spec: ModelSpec,
    scales: Mapping[str, float],
    params: Mapping[str, Any] | None = None,
    *,
    seed: int = 7,
    with_losses: bool = True,
    workspace: str | None = None,
) -> VehicleModel:
    """Declare and neuralize the vehicle graph of `spec`.

    `scales` holds the normalisation constants of the official training segment (SCALE_NAMES);
    `params` optionally gives parameter values (a fitted or loaded model). With `with_losses` the
    graph also carries the loss 'fit_fir' (eq. 41) that the stage-1 gradient path trains; stage 2
    trains the residual's losses of eq. (46) in `frozen.build_frozen`. The inference/export graph is
    built with `with_losses=False`.
    """
    nn.clearNames()
    init = {k: np.asarray(v, dtype=np.float64).tolist() for k, v in (params or {}).items()}
    scale = {k: nn.Constant(k, values=[float(scales[k])]) for k in SCALE_NAMES if k in scales}
    grade_mode = spec.grade.mode if spec.grade.enabled else None
    wants_alt = spec.residual.enabled and "altitude" in spec.residual.features
    ctx = ch.GraphInputs(
        spec=spec,
        vel=nn.Input("vel"),
        drive=nn.Input(spec.drive.input) if spec.drive.enabled or _res_uses(spec, "drive") else None,
        gear=nn.Input("gear") if spec.drive.enabled or _res_uses(spec, "gear_onehot") else None,
        brake=nn.Input(spec.brake.input) if spec.brake.enabled or _res_uses(spec, "brake_history") else None,
        grade=nn.Input("grade") if grade_mode == "profile" or (wants_alt and spec.grade.mode == "profile") else None,
        alt=nn.Input("alt", dimensions=ch.N_ALT_WINDOW) if spec.grade.mode == "local_window" and (grade_mode or wants_alt) else None,
        scale=scale,
        init=init,
        seed=seed,
        mass=nn.Input("mass") if spec.vehicle.trip_mass else None,
    )
    kinds = registry.present(spec)
    built: dict[str, ch.Channel] = {k.name: k.build(ctx) for k in kinds}
    r = ch.mass_ratio(ctx)
    if r is None:
        streams = {n: c.stream for n, c in built.items()}
        inv_m = ch.inverse_mass_factor(ctx)
    else:  # eq. (18) at the declared trip mass
        streams = {k.name: at_trip_mass(k, built[k.name], r) for k in kinds}
        inv_m = ch.inverse_mass_factor_at_trip_mass(ctx, r)
    a_fir = momentum_balance({k.name: streams[k.name] for k in kinds if k.backbone}, inverse_mass_factor=inv_m)
    a_hat = momentum_balance(streams, inverse_mass_factor=inv_m)

    m = nn.Modely(visualizer=None, seed=seed, workspace=workspace)
    m.addModel("backbone", [nn.Output("a_fir", a_fir)] + [nn.Output(k.output, streams[k.name]) for k in kinds if k.backbone])
    for k in kinds:
        if not k.backbone:
            m.addModel(k.name, [nn.Output(k.output, streams[k.name])])
    m.addModel("full", [nn.Output("a_hat", a_hat)])
    if with_losses:
        m.addMinimize("fit_fir", a_fir, nn.Input(TARGET).last(), "mse")
    m.neuralizeModel(spec.vehicle.sample_time_s)
    return VehicleModel(spec, dict(scales), m, built, nnadapter.input_windows(m), with_losses)


def add_residual_losses(m: Any, a_hat: Any, residual: Any, s_a: Any, target: Any) -> None:
    """Eq. (46): 'fit' = mean(((a_hat - a_bar) / s_a)^2) and 'pen' = mean((Delta a_res / s_a)^2)."""
    m.addMinimize("fit", a_hat / s_a, target / s_a, "mse")
    res = residual / s_a
    m.addMinimize("pen", res, 0.0 * res, "mse")


def _res_uses(spec: ModelSpec, feature_prefix: str) -> bool:
    return spec.residual.enabled and any(f.startswith(feature_prefix) for f in spec.residual.features)

