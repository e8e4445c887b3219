"""The ground truth of one simulation: parameters and summary statistics as JSON."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np
import pandas as pd

from phvehicle.datasets.schema import SAMPLE_RATE_HZ
from phvehicle.datasets.simulator.parameters import DECIMATION, G, INTERNAL_RATE_HZ, Car, Driver, Sensors
from phvehicle.datasets.simulator.route import Route


def _count_stops(v: np.ndarray, dt: float, min_s: float = 1.0) -> int:
    """Standstill episodes (true speed == 0 for >= min_s) that follow motion."""
    still = v <= 0.0
    edges = np.flatnonzero(np.diff(still.astype(np.int8)) != 0) + 1
    bounds = np.concatenate(([0], edges, [v.size]))
    count = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        if still[a] and a > 0 and (b - a) * dt >= min_s:
            count += 1
    return count


def _jsonable(x: Any) -> Any:
    """Convert numpy scalars / tuples recursively into plain JSON types."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_jsonable(v) for v in x.tolist()]
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x)
    return x


def effect_stats(car: Car, hist: dict[str, np.ndarray]) -> dict[str, float]:
    """Size of the nonlinear driveline and brake effects over the moving 100 Hz steps."""
    moving = hist["v"] > 0.0
    dev, spin = hist["torque_deviation"][moving], hist["F_spin"][moving]
    k = car.brake_mu_speed_coeff

    def rms(x: np.ndarray) -> float:
        return float(np.sqrt(np.mean(x**2))) if x.size else 0.0

    def mu(v: float) -> float:  # pad friction relative to the reference speed
        return (1.0 + k * car.brake_mu_ref_speed_mps) / (1.0 + k * v)

    return {
        "engine_torque_deviation_rms_Nm": rms(dev),
        "engine_torque_deviation_max_Nm": float(np.max(np.abs(dev))) if dev.size else 0.0,
        "gearbox_drag_force_rms_N": rms(spin),
        "gearbox_drag_force_max_N": float(np.max(spin)) if spin.size else 0.0,
        "engine_braking_to_driving_gain_ratio": 1.0 / car.driveline_efficiency**2,
        "brake_mu_factor_at_0_mps": mu(0.0),
        "brake_mu_factor_at_30_mps": mu(30.0),
    }


def make_truth(seed: int, minutes: float, car: Car, driver: Driver, route: Route, sens: Sensors,
               frame: pd.DataFrame, correction: tuple[float, float],
               effects: dict[str, float] | None = None) -> dict[str, Any]:
    """The ground-truth parameters and summary statistics of one simulation."""
    dt = 1.0 / SAMPLE_RATE_HZ
    m_eff = car.effective_mass()
    gear = frame["gear"].to_numpy()
    v = frame["true_vel"].to_numpy()
    dist = float(frame["true_s"].iloc[-1]) if len(frame) else 0.0
    reached = route.stops < dist
    truth: dict[str, Any] = {
        "seed": int(seed),
        "minutes": float(minutes),
        "sample_rate_hz": SAMPLE_RATE_HZ,
        "internal_rate_hz": INTERNAL_RATE_HZ,
        "distance_km": dist / 1000.0,
        "mean_speed_mps": float(np.mean(v)) if v.size else 0.0,
        "mass_kg": car.mass_kg,
        "effective_mass_per_gear": {str(g): m_eff[g] for g in range(len(m_eff))},
        "road_load_A_N": car.road_load_A_N,
        "road_load_C_N_per_mps2": car.road_load_C_N_per_mps2,
        "road_load_form": "F_road = A + C v^2 while rolling; static reaction in [0, A] at standstill",
        "gear_ratios": {str(g + 1): q for g, q in enumerate(car.gear_ratios)},
        "tyre_radius_m": car.tyre_radius_m,
        "g_mps2": G,
        "accel_bias_mps2": sens.accel_bias_mps2,
        "accel_noise_std_mps2": sens.accel_noise_std_mps2,
        "speed_noise_std_mps": sens.speed_noise_std_mps,
        "alt_noise_std_m": sens.alt_noise_std_m,
        "car": asdict(car),
        "driver": asdict(driver),
        "sensors": asdict(sens),
        "route": {
            "length_m": route.length_m,
            "speed_factor": route.speed_factor,
            "stops_m": route.stops[reached],
            "stop_waits_s": route.waits[reached],
            "max_abs_grade": float(np.max(np.abs(frame["true_grade"]))) if len(frame) else 0.0,
        },
        "n_stops": _count_stops(v, dt),
        "time_in_gear_s": {str(g): float(np.sum(gear == g) * dt) for g in range(len(m_eff))},
        "n_shifts": int(np.sum(np.diff(gear) != 0)),
        "drive_force_consistency_max_N": correction[0],
        "drive_force_consistency_rms_N": correction[1],
        "nonlinear_effects": effects or {},
        "filter": {"type": "gaussian FIR, zero phase", "sigma_s": sens.filter_sigma_s,
                   "decimation": DECIMATION},
        "sign_convention": "M_eff(gear) true_acc = true_F_drive - true_F_road - true_F_brake + true_F_grade",
    }
    return _jsonable(truth)
