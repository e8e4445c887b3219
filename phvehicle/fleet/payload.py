"""Payload per trip from the drive gain (docs/fleet.md, "Payload per trip").

Every force channel of eq. (18) is a force divided by the mass. With the pooled model's channel
accelerations at the nominal mass, a trip driven at mass M_k sees the mass-independent forces scaled by
gamma_k = M_fit / M_k: the drive, the brake and the aerodynamic part of the road load (c2, c1), while the
grade term g h'(s) and the rolling part c0 (a force proportional to M) stay. Per trip,

    a_bar - (a_grade - c0 + a_res) = gamma_k (a_drive - a_brake - (a_road - c0)) + beta_k,

by least squares over the trip's moving windows, beta_k absorbing the trip's accelerometer bias. Then
Delta m_k = M_ref (gamma_ref / gamma_k - 1), gamma_ref the mean gain of the reference trips (driven at the
nominal mass M_ref) or, without reference trips, 1 (the pooled fit's mass). The uncertainty is a block
jackknife over 30 s blocks (the windows overlap and the errors are correlated in time).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from phvehicle.models.registry import kinds

BLOCK_WINDOWS = 600  # 30 s at 20 Hz: longer than the 1.25 s windows and the error's correlation time
MAX_BLOCKS = 20


@dataclass(frozen=True)
class TripGain:
    gain: float  # gamma_k = M_fit / M_k
    gain_sd: float
    windows: int


def trip_gain(outputs: Mapping[str, np.ndarray], target: np.ndarray, c0: float) -> TripGain:
    """gamma_k and its jackknife standard deviation from one trip's windows (`outputs` of the graph)."""
    sign = {k.name: float(k.sign) for k in kinds()}  # as the channels enter eq. (18)
    output = {k.name: k.output for k in kinds()}
    zeros = np.zeros_like(target)
    part = lambda name: np.asarray(outputs.get(output[name], zeros), dtype=np.float64)  # noqa: E731
    aero = part("road") - c0
    scaled = sign["drive"] * part("drive") + sign["brake"] * part("brake") + sign["road"] * aero
    fixed = sign["grade"] * part("grade") + sign["road"] * c0 + sign["residual"] * part("residual")
    y = np.asarray(target, dtype=np.float64) - fixed
    n = y.size
    if n < 2 * BLOCK_WINDOWS // 10 or not np.any(scaled):
        return TripGain(float("nan"), float("nan"), int(n))
    gain = _slope(scaled, y)
    blocks = int(np.clip(n // BLOCK_WINDOWS, 2, MAX_BLOCKS))
    parts = np.array_split(np.arange(n), blocks)
    leave = np.array([_slope(np.delete(scaled, p), np.delete(y, p)) for p in parts])
    sd = float(np.sqrt((blocks - 1) / blocks * np.sum((leave - leave.mean()) ** 2)))
    return TripGain(gain, sd, int(n))


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y = gamma x + beta."""
    xc, yc = x - x.mean(), y - y.mean()
    den = float(np.dot(xc, xc))
    return float(np.dot(xc, yc) / den) if den > 0 else float("nan")


def payloads(gains: list[TripGain], reference: list[bool], mass_kg: float) -> tuple[list[float], list[float], str]:
    """Delta m_k [kg] and its standard deviation per trip, and the reference used (docs/fleet.md)."""
    g = np.array([t.gain for t in gains])
    sd = np.array([t.gain_sd for t in gains])
    ref = np.array(reference, dtype=bool) & np.isfinite(g)
    if ref.any():
        w = 1.0 / np.maximum(sd[ref], 1e-12) ** 2
        g_ref = float(np.sum(w * g[ref]) / np.sum(w))
        sd_ref = float(np.sqrt(1.0 / np.sum(w))) if ref.sum() > 1 else 0.0  # one reference trip: Delta m = 0 there
        label = f"reference trips ({int(ref.sum())}) at the nominal mass {mass_kg:g} kg"
    else:
        g_ref, sd_ref = 1.0, 0.0
        label = f"the pooled fit's mass (nominal {mass_kg:g} kg, the mean mass over the training distance)"
    dm = mass_kg * (g_ref / g - 1.0)
    dm_sd = mass_kg * np.sqrt((g_ref * sd / g ** 2) ** 2 + (sd_ref / g) ** 2)
    if ref.sum() == 1:  # the single reference trip defines the zero: its own gain noise is in every other trip
        dm_sd = np.where(ref, 0.0, mass_kg * np.sqrt((g_ref * sd / g ** 2) ** 2 + (sd[ref][0] / g) ** 2))
    return dm.tolist(), dm_sd.tolist(), label
