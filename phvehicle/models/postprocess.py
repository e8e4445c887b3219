"""The post-processing layer: sign constraints (eq. 26, 42) and port-power diagnostics (eq. 13, 22, 27).

Clamping projects parameters onto their declared bounds and records the largest correction. The
diagnostics turn the graph's channel outputs into forces, port powers and energies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from phvehicle.models.channels import G, ParamInfo
from phvehicle.models.registry import kinds
from phvehicle.models.vehicle import momentum_balance

WINDOW = 25  # samples (1.25 s) over which measured dH/dt and the port power are compared


def clamp_parameters(values: Mapping[str, np.ndarray], infos: Mapping[str, ParamInfo]) -> tuple[dict[str, np.ndarray], float]:
    """Project every constrained parameter onto its bounds (c0, c1, c2, w_b >= 0; neutral kernel = 0).

    Returns the projected values and the largest absolute correction applied (~0 when the solver
    already respected the bounds).
    """
    out: dict[str, np.ndarray] = {}
    worst = 0.0
    for name, value in values.items():
        value = np.asarray(value, dtype=np.float64)
        info = infos.get(name)
        if info is None:
            out[name] = value
            continue
        lo, hi = info.bounds()
        clipped = np.clip(value, lo, hi)
        if value.size:
            worst = max(worst, float(np.max(np.abs(clipped - value))))
        out[name] = clipped
    return out, worst


def bound_violations(values: Mapping[str, np.ndarray], infos: Mapping[str, ParamInfo]) -> int:
    """Number of parameter entries outside their declared bounds."""
    count = 0
    for name, info in infos.items():
        if name in values:
            lo, hi = info.bounds()
            v = np.asarray(values[name])
            count += int(np.sum((v < lo) | (v > hi)))
    return count


@dataclass(frozen=True)
class Forces:
    """Channel forces [N] = M x the channel accelerations (magnitudes for road and brake, as their
    streams), keyed by channel kind, and what eq. (22) needs."""

    channels: dict[str, np.ndarray]  # every registered kind; a disabled channel is zero
    backbone: np.ndarray  # p_dot of the backbone, eq. (21)
    total: np.ndarray  # p_dot of the full predictor, eq. (17)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.channels[name]

    def signed_sum(self, *, port: bool = True, backbone_only: bool = False) -> np.ndarray:
        """Sum of sign_c F_c over the port channels (eq. 15: u_theta), optionally the backbone's only."""
        total = momentum_balance({k.name: self.channels[k.name] for k in kinds()
                                  if (k.port or not port) and (k.backbone or not backbone_only)})
        return np.zeros_like(self.total) if total is None else total

    @property
    def port(self) -> np.ndarray:
        """u_theta of eq. (15)."""
        return self.signed_sum()


def forces(outputs: Mapping[str, np.ndarray], mass: float, mass_factor: np.ndarray | float = 1.0) -> Forces:
    """Forces from graph outputs; a disabled channel contributes zero. The channel streams are F / M; the
    momentum rates are p_dot = gamma_m M a (eq. 18 with the mass factor gamma_m per sample, 1 by default)."""
    n = len(outputs["a_hat"])
    zero = np.zeros(n)
    get = lambda k: mass * np.asarray(outputs.get(k, zero), dtype=np.float64)  # noqa: E731
    return Forces({k.name: get(k.output) for k in kinds()}, mass_factor * get("a_fir"), mass_factor * get("a_hat"))


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if np.size(x) else float("nan")


def storage(v: np.ndarray, altitude: np.ndarray | None, mass: float,
            mass_factor: np.ndarray | float = 1.0) -> dict[str, np.ndarray | None]:
    """Measured storage of eq. (7): K = gamma_m M v^2 / 2, U = M g h, H = K + U (U is None without a profile).
    With a per-gear gamma_m, K steps at a gear change (the clutch's exchange, which no port carries)."""
    K = 0.5 * mass * mass_factor * v ** 2
    U = mass * G * (altitude - altitude[0]) if altitude is not None else None
    return {"K": K, "U": U, "H": K + U if U is not None else None}


def window_rate(x: np.ndarray, dt: float, n: int = WINDOW) -> np.ndarray:
    """(x_k - x_{k-n}) / (n dt) for k >= n."""
    return (x[n:] - x[:-n]) / (n * dt)


def window_mean(x: np.ndarray, n: int = WINDOW) -> np.ndarray:
    """Mean of x_{k-n}..x_{k-1} for k >= n (the left sum matching `window_rate`)."""
    c = np.concatenate(([0.0], np.cumsum(x)))
    return (c[n:-1] - c[:-n - 1]) / n if x.size > n else np.zeros(0)


def diagnostics(outputs: Mapping[str, np.ndarray], v: np.ndarray, grade: np.ndarray | None,
                altitude: np.ndarray | None, mass: float, dt: float,
                values: Mapping[str, np.ndarray], infos: Mapping[str, ParamInfo],
                mass_factor: np.ndarray | float = 1.0) -> dict[str, Any]:
    """Port-power diagnostics over one contiguous stretch of samples.

    - Power identity (Proposition 1, eq. 22): H_dot_model - v (F_drive - F_road - F_brake), with
      H_dot_model = M g h'(s) v + v p_dot_backbone, from the graph's own outputs: only rounding remains.
    - Dissipativity (Corollary 1, eq. 26): samples with v F_road < 0 or v F_brake < 0, plus
      parameter entries outside their bounds.
    - Residual power RMS(v F_res), reported apart from the certificate (section 2.2).
    - The measured storage rate over 1.25 s windows against the model's mean port power v u_theta.
    """
    F = forces(outputs, mass, mass_factor)
    mgh = -F["grade"]  # M g h'(s): the grade channel is -M g h'(s)
    if grade is not None:
        mgh = mass * G * grade
    h_dot_model = mgh * v + v * F.backbone
    identity = h_dot_model - v * F.signed_sum(backbone_only=True)
    violations = int(sum(np.sum(v * F[k.name] < 0) for k in kinds() if k.dissipative))
    violations += bound_violations(values, infos)
    out: dict[str, Any] = {
        "min_road_load_force_N": float(np.min(F["road"])) if "a_road" in outputs else None,
        "dissipativity_violations": violations,
        "residual_power_rms_W": _rms(v * F["residual"]),
        "power_identity_rms_error_W": _rms(identity),
        "port_power_rms_W": _rms(v * F.port),
    }
    st = storage(v, altitude, mass, mass_factor)
    if st["H"] is not None and v.size > WINDOW + 1:
        measured = window_rate(st["H"], dt)
        model = window_mean(v * F.port)
        m = min(measured.size, model.size)
        measured, model = measured[:m], model[:m]
        out["storage_rate_vs_port_power_rms_W"] = _rms(measured - model)
        out["storage_rate_vs_port_power_corr"] = float(np.corrcoef(measured, model)[0, 1]) if m > 2 else float("nan")
    else:
        out["storage_rate_vs_port_power_rms_W"] = None
        out["storage_rate_vs_port_power_corr"] = None
    wh = dt / 3600.0 / 1000.0  # W * samples -> kWh
    energy = {f"{k.energy}_kWh": float(np.sum(v * F[k.name]) * wh) for k in kinds() if k.energy}
    energy |= {
        "kinetic_change_kWh": float((st["K"][-1] - st["K"][0]) / 3.6e6),
        "potential_change_kWh": float((st["U"][-1] - st["U"][0]) / 3.6e6) if st["U"] is not None else None,
    }
    out["energy"] = energy
    return out
