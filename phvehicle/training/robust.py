"""Robust stage 1: iteratively reweighted bounded ridge least squares (an M-estimator on eq. 41-42).

theta* = argmin (1 / sum w) sum_k w_k (Phi_k theta + fixed_k - a_bar_k)^2 + lambda_FIR ||theta||^2, bounds of
eq. (42), with w_k = psi(r_k / sigma) / (r_k / sigma) recomputed from the residuals r_k of the previous
solution and sigma a robust noise scale: 1.4826 MAD(r), or, for a drive without a brake channel, 1.4826
median(r_k | r_k > 0), from the side unlogged braking cannot reach (`robust_scale`). Every iteration is the bounded ridge solve of
`stage1` at weights w_k, by the weighted normal equations (Cholesky + BVLS, the blocked QR when they are
ill-conditioned); the reported solve is the blocked QR. Each weight function stops when the residuals'
relative change is at most ACC = 1e-4 (MASS::rlm) or after MAX_ITER iterations. Weights (standard
95 %-Gaussian-efficiency constants):

- Huber, c = 1.345: w = min(1, c / |u|); bounded influence, never zero.
- Tukey bisquare, c = 4.685: w = (1 - (u / c)^2)^2 for |u| < c, else 0. Redescending: a deceleration the
  observed channels cannot explain at all (an unlogged friction brake, a kerb) gets weight 0 and stops
  biasing the road load. It starts from the converged Huber solution (IRLS for a redescending weight
  needs a good start). An unexplained braking event ramps in and out, so with Tukey weights the zero
  weight is finally extended EVENT_MARGIN_S = 0.5 s to either side of every run of downweighted windows
  (a brake's pressure rise or release takes 0.2-0.5 s) and the solve repeated once.
"""

from __future__ import annotations

import os
from typing import Callable

import numpy as np
from scipy.linalg import solve_triangular
from scipy.optimize import lsq_linear

from phvehicle.models.channels import ParamInfo
from phvehicle.training.regressors import Regression
from phvehicle.training.stage1 import BLOCK, Stage1Result, _bounds, _fold, _solve_reduced

WEIGHTS = ("huber", "tukey")
TUNING = {"huber": 1.345, "tukey": 4.685}
MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian from its median absolute deviation
MAX_ITER = 50  # per weight function
# Stop rule of MASS::rlm (Venables & Ripley, Modern Applied Statistics with S, 4th ed. 2002, sec. 6.5;
# rlm's defaults acc = 1e-4, test.vec = "resid"): ||r_i - r_(i-1)|| / ||r_(i-1)|| <= ACC.
ACC = 1e-4
# The iterations solve the normal equations while cond(Phi^T W Phi / sum w + lambda I) <= GRAM_MAX_COND
# (the solution then keeps ~8 of float64's 16 digits); above it, the QR path.
GRAM_MAX_COND = 1e8
def _cache_bytes() -> int:
    """Regressor blocks are kept in memory below this size, rebuilt every iteration above it: an eighth of the
    machine's memory (a fleet runs a few vehicles at once), at most 4 GiB, at least 256 MiB (without sysconf)."""
    try:
        physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return CACHE_MIN_BYTES
    return int(min(CACHE_MAX_BYTES, max(CACHE_MIN_BYTES, physical // 8)))


CACHE_MIN_BYTES, CACHE_MAX_BYTES = 256 * 2 ** 20, 4 * 2 ** 30
CACHE_BYTES = _cache_bytes()
DOWNWEIGHTED = 0.5  # a window with w below this counts as downweighted in the report
# An unexplained braking event ramps in and out (brake pressure rise and release take 0.2-0.5 s): the
# windows next to a rejected one belong to the same event but have residuals the bisquare does not reject.
# Tukey's zero weight is therefore extended EVENT_MARGIN_S to either side of each run of downweighted windows.
EVENT_MARGIN_S = 0.5
EVENT_MIN_S = 0.25  # a run of downweighted windows this long is an event (white-noise tails are single windows)


def weight(kind: str, u: np.ndarray) -> np.ndarray:
    """IRLS weight of the standardised residuals u = r / sigma."""
    c = TUNING[kind]
    a = np.abs(u)
    if kind == "huber":
        return np.minimum(1.0, c / np.maximum(a, 1e-300))
    return np.where(a < c, (1.0 - (u / c) ** 2) ** 2, 0.0)


SCALES = ("mad", "upper")


def robust_scale(r: np.ndarray, side: str = "mad") -> float:
    """The noise scale of the residuals r, floored so that a perfect fit keeps finite weights.

    "mad": sigma = 1.4826 median |r - median r|. "upper": sigma = 1.4826 median(r_k | r_k > 0), the
    half of the residuals an unlogged brake cannot reach. Both are consistent for Gaussian noise
    centred at 0; under contamination on the negative side only (decelerations no channel explains)
    the MAD grows with the contamination and widens the bisquare's rejection bound c sigma, the upper
    scale does not."""
    if side == "upper":
        pos = r[r > 0]
        spread = float(np.median(pos)) if pos.size else 0.0
    else:
        spread = float(np.median(np.abs(r - np.median(r)))) if r.size else 0.0
    return max(MAD_TO_SIGMA * spread, 1e-9)


def event_mask(ends: np.ndarray, flagged: np.ndarray, margin: int, min_run: int = 1) -> np.ndarray:
    """`flagged` widened by `margin` window ends to either side, within contiguous runs of `ends`; only runs
    of at least `min_run` consecutive flagged windows are events (an isolated noise tail is not widened)."""
    out = flagged.copy()
    if margin <= 0 or not flagged.any():
        return out
    run_start = np.flatnonzero(flagged & ~np.concatenate(([False], flagged[:-1] & (np.diff(ends) == 1))))
    seeds = np.zeros_like(flagged)
    for a in run_start:
        b = a
        while b + 1 < flagged.size and flagged[b + 1] and ends[b + 1] == ends[b] + 1:
            b += 1
        if b - a + 1 >= min_run:
            seeds[a:b + 1] = True
    idx = np.flatnonzero(seeds)
    for k in range(-margin, margin + 1):
        j = idx + k
        ok = (j >= 0) & (j < ends.size)
        same = np.abs(ends[j[ok]] - ends[idx[ok]]) == abs(k)  # no gap between the two window ends
        out[j[ok][same]] = True
    return out


def _row_groups(reg: Regression) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The rows of one block of regressors grouped by which parameter blocks are nonzero (a window in gear
    3 has zeros in every other gear's kernel, one without braking in the brake window): (rows, columns,
    Phi[rows][:, columns]). Phi^T W Phi is the sum of the groups' products on their columns, exactly."""
    names = list(reg.blocks)
    if not names or reg.phi.shape[0] == 0:
        return []
    active = np.stack([np.any(reg.phi[:, reg.blocks[n]] != 0, axis=1) for n in names], axis=1)
    patterns, which = np.unique(active, axis=0, return_inverse=True)
    groups = []
    for k, pattern in enumerate(patterns):
        cols = [np.arange(reg.blocks[n].start, reg.blocks[n].stop) for n, on in zip(names, pattern) if on]
        if cols:
            rows, cols_k = np.flatnonzero(which.ravel() == k), np.concatenate(cols)
            groups.append((rows, cols_k, reg.phi[np.ix_(rows, cols_k)]))
    return groups


def _gram_solve(gram: np.ndarray, rhs: np.ndarray, bounds: tuple[np.ndarray, np.ndarray], lam: float) -> np.ndarray | None:
    """theta of eq. (41)-(42) from the weighted normal equations (Phi^T W Phi / sum w, Phi^T W y / sum w):
    BVLS on the Cholesky factor L^T of H = Phi^T W Phi / sum w + lambda I, with L^T theta = L^-1 Phi^T W y /
    sum w, which has the objective of the QR path up to a constant. None when cond(H) > GRAM_MAX_COND,
    where squaring the condition number would cost digits the QR path keeps."""
    p = gram.shape[0]
    h = gram + lam * np.eye(p)
    if not (lam > 0 and (np.trace(gram) + lam) / lam <= GRAM_MAX_COND):  # the ridge bounds cond(H) by this
        ev = np.linalg.eigvalsh(h)
        if not (ev[0] > 0 and ev[-1] / ev[0] <= GRAM_MAX_COND):
            return None
    chol = np.linalg.cholesky(h)
    z = solve_triangular(chol, rhs, lower=True)
    return lsq_linear(chol.T, z, bounds=bounds, method="bvls").x


def solve_irls_blocks(regressors: Callable[[np.ndarray], Regression], ends: np.ndarray, target: np.ndarray,
                      infos: dict[str, ParamInfo], lam: float, kind: str, gear_at_ends: np.ndarray | None = None,
                      gears: tuple[int, ...] = (), block: int = BLOCK, margin: int = 0, acc: float = ACC,
                      gram: bool = True, scale: str = "mad", prior: np.ndarray | None = None) -> Stage1Result:
    """Eq. (41)-(42) with robust weights (`kind` in WEIGHTS); `Stage1Result.weights` holds the final w_k
    per window (in `ends` order), `robust` the scale, the iterations and how many windows were downweighted.
    With Tukey weights and `margin` > 0 (window ends; the pipeline passes EVENT_MARGIN_S), the windows within
    `margin` of a downweighted run get weight 0 too, and the solve is repeated once. `scale` is the
    noise scale's estimator (`robust_scale`): "upper" for a drive whose braking is not logged. `prior` (1 or 0
    per window, `unlogged.released_mask`) leaves windows out of every solve and of the scale; the margin
    also widens its runs of 0 (a brake's release ramp).

    Each weight function iterates until the residuals' relative change ||r_i - r_(i-1)|| / ||r_(i-1)|| is
    at most `acc` (MASS::rlm's rule, default ACC) or MAX_ITER times. With `gram` the iterations solve the
    weighted normal equations, accumulated per block and row group (`_row_groups`, `_gram_solve`; the
    QR path when ill-conditioned), and only the row groups are kept; the start (plain LSQ) and the
    reported solve at the final weights are the blocked QR of `stage1`. `gram=False` is the QR path
    throughout, the reference. Regressors are kept in memory below CACHE_BYTES, rebuilt above it."""
    if kind not in WEIGHTS:
        raise ValueError(f"robust stage 1: weight must be one of {WEIGHTS}, got {kind!r}")
    if scale not in SCALES:
        raise ValueError(f"robust stage 1: scale must be one of {SCALES}, got {scale!r}")
    n = len(ends)
    chunks = [slice(lo, lo + block) for lo in range(0, max(n, 1), block)]
    probe = regressors(ends[:1]) if n else None
    keep = n * max(probe.phi.shape[1] if n else 0, 1) * 8 <= CACHE_BYTES
    dense: dict[int, Regression] = {}  # the reference path's cache
    grouped: dict[int, tuple[np.ndarray, list]] = {}  # the fast path's: (a_bar - fixed, row groups)

    def phi(i: int) -> Regression:
        if i in dense:
            return dense[i]
        reg = regressors(ends[chunks[i]])
        if keep and not gram:
            dense[i] = reg
        if keep and gram and i not in grouped:
            grouped[i] = (target[chunks[i]] - reg.fixed, _row_groups(reg))
        return reg

    def groups(i: int) -> tuple[np.ndarray, list]:
        if i not in grouped:
            reg = phi(i)  # keeps its row groups when `keep`
            if i not in grouped:
                return target[chunks[i]] - reg.fixed, _row_groups(reg)
        return grouped[i]

    def residuals(theta: np.ndarray) -> np.ndarray:
        r = np.empty(n)
        for i, sl in enumerate(chunks):
            if gram:
                y, groups_i = groups(i)
                r_i = y.copy()
                for rows, cols, sub in groups_i:
                    r_i[rows] -= sub @ theta[cols]
                r[sl] = r_i
            else:
                reg_i = phi(i)
                r[sl] = target[sl] - reg_i.fixed - reg_i.phi @ theta
        return r

    def solve_qr(w: np.ndarray) -> tuple[Stage1Result, np.ndarray]:
        row_scale = np.sqrt(w / max(float(w.sum()), 1e-300))
        r_aug, reg = None, None
        for i, sl in enumerate(chunks):
            reg = phi(i)
            r_aug = _fold(r_aug, reg.phi, target[sl] - reg.fixed, row_scale[sl])
        res = _solve_reduced(r_aug, reg, n, infos, lam, gear_at_ends, gears)
        return res, reg.pack(res.values)

    def solve_fast(w: np.ndarray) -> tuple[Stage1Result | None, np.ndarray]:
        """theta at weights w by the normal equations; (Stage1Result, theta) of the QR path when refused."""
        sw = max(float(w.sum()), 1e-300)
        g, b = np.zeros((p, p)), np.zeros(p)
        for i, sl in enumerate(chunks):
            y, groups_i = groups(i)
            w_i = w[sl] / sw
            for rows, cols, sub in groups_i:
                pw = sub.T * w_i[rows]
                g[np.ix_(cols, cols)] += pw @ sub
                b[cols] += pw @ y[rows]
        theta = _gram_solve(g, b, bounds, lam) if p else None
        return solve_qr(w) if theta is None else (None, theta)

    step = solve_fast if gram else solve_qr
    base = np.ones(n) if prior is None else np.asarray(prior, dtype=np.float64)
    kept = base > 0
    w = base.copy()
    res, theta = solve_qr(w)  # the plain LSQ start, as reported by `stage1`
    p, bounds = theta.size, (_bounds(probe, infos) if n else None)
    solved = True  # `res` is the QR solve at the current weights
    r = residuals(theta)
    history: list[dict[str, float]] = []
    per_stage: dict[str, int] = {}
    converged = True
    for stage in (["huber"] if kind == "huber" else ["huber", "tukey"]):
        per_stage[stage], done = 0, False
        for _ in range(MAX_ITER):
            sigma = robust_scale(r[kept], scale)
            w_new = weight(stage, r / sigma) * base
            if not w_new.sum() > 0:
                break
            change = float(np.max(np.abs(w_new - w))) if n else 0.0
            w = w_new
            res_i, theta = step(w)
            res, solved = (res_i, True) if res_i is not None else (res, False)
            r_old, r = r, residuals(theta)
            delta = float(np.sqrt(np.sum((r - r_old) ** 2) / max(float(np.sum(r_old ** 2)), 1e-20)))
            per_stage[stage] += 1
            history.append({"weight": stage, "sigma": sigma, "max_weight_change": change, "residual_change": delta})
            if delta <= acc:
                done = True
                break
        converged = converged and done
    widened = 0
    if kind == "tukey" and margin > 0:  # a run of left-out windows (prior 0) is widened too
        low = w < DOWNWEIGHTED
        events = event_mask(ends, low, margin, max(1, margin * EVENT_MIN_S / EVENT_MARGIN_S))
        widened = int(np.sum(events & ~low))  # windows of weight >= 0.5 the margin set to 0
        w = np.where(events, 0.0, w)
        solved = False
    if not solved:
        res, theta = solve_qr(w)  # the reported solve: the blocked QR at the final weights
        r = residuals(theta)
    res.weights = w
    res.left_out = ~kept if prior is not None else None
    res.residuals = r
    res.rmse_fit = float(np.sqrt(np.mean(r ** 2))) if n else 0.0
    res.robust = {
        "weight": kind, "tuning_constant": TUNING[kind], "scale_estimator": scale,
        "scale_mps2": robust_scale(r[kept], scale),
        "iterations": len(history), "iterations_per_stage": per_stage, "converged": converged,
        "stop_rule": f"relative residual change <= {acc:g} (MASS::rlm), at most {MAX_ITER} per weight function",
        "last_residual_change": history[-1]["residual_change"] if history else 0.0,
        "windows": n, "event_margin_windows": margin if kind == "tukey" else 0,
        "widened": widened,
        "left_out": int(np.sum(~kept)),
        "downweighted": int(np.sum((w < DOWNWEIGHTED) & kept)), "rejected": int(np.sum((w == 0.0) & kept)),
        "effective_windows": float(w.sum()), "rmse_fit_weighted": float(np.sqrt(np.sum(w * r ** 2) / max(w.sum(), 1e-300))),
        "mean_residual_downweighted_mps2": (float(np.mean(r[(w < DOWNWEIGHTED) & kept]))
                                            if np.any((w < DOWNWEIGHTED) & kept) else None),
    }
    return res
