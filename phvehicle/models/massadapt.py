"""Online estimation of a trip's mass: recursive least squares with forgetting on the ratio r = M / m.

At a trip mass m = M / r the balance is affine in r (docs/equations.md, "A declared trip mass"):

    a_k (1 + e_k r) = w_k + r f_k,     e_k = gamma_m(G_k) - 1,

with w_k the channels per unit mass (grade, rolling resistance) and f_k the mass-independent forces over M
(drive, inertia, aerodynamic drag, brake, residual). So a_k - w_k = r (f_k - e_k a_k) is a scalar linear
regression in r, the drive-gain ratio of the mass-estimation literature (Vahidi, Stefanopoulou & Peng 2005,
"Recursive least squares with forgetting for online estimation of vehicle mass and road grade: theory and
experiments", Vehicle System Dynamics 43(1)). w and f come from the model itself (`split_at_ratio`).

Strictly causal: the prediction at window k uses r_{k-1}, estimated from the targets of windows before k, never
the target of k; the estimate is then updated with window k. Every trip starts again from its prior (r = 1, the
nominal mass), since each trip has its own mass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FORGETTING = 0.999  # lambda: a memory of 1 / (1 - lambda) = 1000 windows, 50 s at 20 Hz
PRIOR_STD = 0.25  # of r before a trip's first window: a payload of about +-25 % of M is plausible a priori
R_LIMITS = (0.4, 2.0)  # m between M / 2 and 2.5 M: an estimate outside is held at the limit


@dataclass(frozen=True)
class MassTrace:
    """Per window: the adapted prediction and the estimate of r it used (from the windows before it)."""

    a_hat: np.ndarray
    ratio: np.ndarray  # r_{k-1} used at window k
    mass_kg: np.ndarray  # M / r_{k-1}

    def final_mass(self, trips: np.ndarray) -> list[float]:
        """The last estimate of each trip (the mass the next window of that trip would use)."""
        return [float(self.mass_kg[trips == t][-1]) for t in np.unique(trips)]


def split_at_ratio(a_r1: np.ndarray, a_r2: np.ndarray, excess: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """(w, f) from the model's prediction at r = 1 and at r = 2: N(r) = a(r) (1 + e r) = w + r f."""
    n1 = np.asarray(a_r1) * (1.0 + np.asarray(excess))
    n2 = np.asarray(a_r2) * (1.0 + 2.0 * np.asarray(excess))
    f = n2 - n1
    return n1 - f, f


def adapt(target: np.ndarray, w: np.ndarray, f: np.ndarray, excess: np.ndarray | float, trips: np.ndarray,
          use: np.ndarray, noise_std: float, nominal_kg: float, forgetting: float = FORGETTING,
          prior_std: float = PRIOR_STD) -> MassTrace:
    """Scalar RLS with exponential forgetting over the windows in order; `use` marks the windows whose target
    updates the estimate (moving, identified gear), `noise_std` the model's one-step error [m/s^2]."""
    n = len(target)
    e = np.broadcast_to(np.asarray(excess, dtype=np.float64), (n,))
    a_hat, used = np.empty(n), np.empty(n)
    var = noise_std ** 2
    theta, p, trip = 1.0, prior_std ** 2, None
    for k in range(n):
        if trips[k] != trip:  # a new trip, a new mass
            theta, p, trip = 1.0, prior_std ** 2, trips[k]
        used[k] = theta
        a_hat[k] = (w[k] + theta * f[k]) / (1.0 + e[k] * theta)
        if not use[k]:
            continue
        phi, y = f[k] - e[k] * target[k], target[k] - w[k]
        gain = p * phi / (forgetting * var + phi * p * phi)
        theta = float(np.clip(theta + gain * (y - phi * theta), *R_LIMITS))
        p = min((p - gain * phi * p) / forgetting, prior_std ** 2)  # no wind-up beyond the prior without excitation
    return MassTrace(a_hat, used, nominal_kg / used)
