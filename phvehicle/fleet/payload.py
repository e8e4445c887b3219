"""Payload per trip from the drive gain (docs/fleet.md, "Payload per trip").

Every force channel of eq. (18) is a force divided by the mass. With the pooled model's channel
accelerations at the nominal mass, a trip driven at mass M_k sees the mass-independent forces scaled by
gamma_k = M_fit / M_k: the drive, the brake and the aerodynamic part of the road load (c2, c1), while the
grade term g h'(s) and the rolling part c0 (a force proportional to M) stay. Per trip,

    a_bar - (a_grade - c0 + a_res) = gamma_k (a_drive - a_brake - (a_road - c0)) + beta_k,

by least squares over the trip's moving windows, beta_k absorbing the trip's accelerometer bias. Then
Delta m_k = M_ref (gamma_ref / gamma_k - 1), gamma_ref the mean gain of the reference trips (driven at the
nominal mass M_ref) or, without reference trips, the distance-weighted mean gain of all trips. The uncertainty is the
stage-1 bootstrap's: circular blocks of road distance (`uncertainty.slope_replicates`), mapped through
`uncertainty.payload_samples` replicate by replicate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from phvehicle.models.registry import kinds
from phvehicle.training.uncertainty import interval, payload_samples, slope_replicates

MIN_WINDOWS = 120  # 6 s of driving


@dataclass(frozen=True)
class TripGain:
    gain: float  # gamma_k = M_fit / M_k
    replicates: np.ndarray  # its block-bootstrap replicates
    windows: int


def trip_gain(outputs: Mapping[str, np.ndarray], target: np.ndarray, ends: np.ndarray, s: np.ndarray, c0: float,
              block_m: float, replicates: int, seed: int, inverse_mass: np.ndarray | float = 1.0) -> TripGain:
    """gamma_k and its replicates from one trip's windows (`outputs` of the graph at `ends`; `inverse_mass`:
    1 / the mass factor per window, by which eq. (18) divides the channels)."""
    sign = {k.name: float(k.sign) for k in kinds()}  # as the channels enter eq. (18)
    output = {k.name: k.output for k in kinds()}
    zeros = np.zeros_like(target)
    part = lambda name: np.asarray(outputs.get(output[name], zeros), dtype=np.float64)  # noqa: E731
    aero = part("road") - c0
    scaled = sign["drive"] * part("drive") + sign["brake"] * part("brake") + sign["road"] * aero
    fixed = sign["grade"] * part("grade") + sign["road"] * c0 + sign["residual"] * part("residual")
    scaled, fixed = scaled * inverse_mass, fixed * inverse_mass
    y = np.asarray(target, dtype=np.float64) - fixed
    if y.size < MIN_WINDOWS or np.ptp(scaled) == 0:
        return TripGain(float("nan"), np.full(replicates, np.nan), int(y.size))
    gain, reps = slope_replicates(scaled, y, ends, s, block_m=block_m, replicates=replicates, seed=seed)
    return TripGain(gain, reps, int(y.size))


def payloads(gains: list[TripGain], reference: list[bool], mass_kg: float,
             weights: list[float], mass_factor: float = 1.0) -> tuple[list[dict], str]:
    """Delta m_k [kg] with its standard error and 95 % interval per trip, and the reference used
    (`weights`: the trips' distances, for the mean trip when no trip is a reference). A payload adds to the
    effective mass: Delta m = gamma_m M_ref (gamma_ref / gamma_k - 1) with the model's mass factor gamma_m
    (its mean over the windows for a per-gear one; 1 by default, which underestimates Delta m by M_eff / M)."""
    ref = [i for i, (g, r) in enumerate(zip(gains, reference)) if r and np.isfinite(g.gain)]
    if ref:
        var = np.array([np.var(gains[i].replicates, ddof=1) for i in ref])
        w = 1.0 / np.maximum(var, 1e-18)
        g_ref = float(np.sum(w * [gains[i].gain for i in ref]) / np.sum(w))
        rep_ref = np.sum(w[:, None] * np.stack([gains[i].replicates for i in ref]), axis=0) / np.sum(w)
        label = f"reference trips ({len(ref)}) at the nominal mass {mass_kg:g} kg"
    else:  # the vehicle's mean trip: the trips' Delta m average to zero, a bias common to all gains cancels
        use = [i for i, g in enumerate(gains) if np.isfinite(g.gain)]
        w = np.array([float(weights[i]) for i in use]) if use else np.ones(0)
        g_ref = float(np.sum(w * [gains[i].gain for i in use]) / np.sum(w)) if use else 1.0
        rep_ref = (np.sum(w[:, None] * np.stack([gains[i].replicates for i in use]), axis=0) / np.sum(w)) if use else 1.0
        label = f"the vehicle's distance-weighted mean trip (no reference trips; nominal {mass_kg:g} kg)"
    if mass_factor != 1.0:
        label += f", mass factor {mass_factor:.4g}"
    out = []
    for g in gains:
        if not np.isfinite(g.gain):
            out.append({"payload_kg": None, "payload_se_kg": None, "payload_lo_kg": None, "payload_hi_kg": None})
            continue
        m_eff = mass_kg * mass_factor
        iv = interval(float(payload_samples(g.gain / g_ref, m_eff)), payload_samples(g.replicates / rep_ref, m_eff), "kg")
        out.append({"payload_kg": iv.value, "payload_se_kg": iv.se, "payload_lo_kg": iv.lo, "payload_hi_kg": iv.hi})
    return out, label
