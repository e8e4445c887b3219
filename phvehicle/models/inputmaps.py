"""The numpy twins of the nonlinear input maps the vehicle graph computes inside itself (`channels`).

Stage 1's regressors (`registry`) and the fused evaluator's packing (`fused`) read the same maps, so they
live here once, numpy only: the brake's motion gate (eq. 31 amended) and the pedal map's ramps and
traction hyperbola (eq. 29 extended). Constants are rounded to float32 where the graph holds them so.
"""

from __future__ import annotations

import numpy as np


def motion_gate(v: np.ndarray, gate_speed_mps: float) -> np.ndarray:
    """gamma(v) = clip(v / v_g, 0, 1), the graph's gate of each brake tap."""
    return np.clip(np.asarray(v, dtype=np.float64) / gate_speed_mps, 0.0, 1.0)


def pedal_ramps(command: np.ndarray, knots: tuple[float, ...]) -> list[np.ndarray]:
    """max(T - kappa_j, 0) for every knot, the graph's pedal-map windows."""
    x = np.asarray(command, dtype=np.float64)
    return [np.maximum(x - float(np.float32(k)), 0.0) for k in knots]


def pedal_hyperbola(command: np.ndarray, v: np.ndarray, knee_mps: float) -> np.ndarray:
    """T v_k / max(v, v_k) per tap, the graph's traction-hyperbola window."""
    k = float(np.float32(knee_mps))
    return np.asarray(command, dtype=np.float64) * k / np.maximum(np.asarray(v, dtype=np.float64), k)
