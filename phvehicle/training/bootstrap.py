"""Stage 1 re-solved under a circular block bootstrap over road distance (issue 13).

Drive data are correlated along the road, so windows are not resampled one by one. The training
windows are grouped into cells of road distance (`block_m / cells_per_block` long). A replicate draws
circular blocks of `cells_per_block` consecutive cells (Politis & Romano 1992) until it holds as
many cells as the drive, and re-solves the bounded ridge LSQ of eq. (41)-(42) on them.

Eq. (41) needs only the normal-equation pieces, and those add over cells: with the cell sums
G_c = sum Phi_k Phi_k^T, g_c = sum Phi_k y_k and n_c windows, a replicate that holds cell c m_c times
minimises theta^T (sum m_c G_c / N + lambda I) theta - 2 theta^T sum m_c g_c / N, N = sum m_c n_c.
So Phi is built once (the same blocked pass as stage 1) and each replicate costs one small matrix
product and a p x p solve. The bounds act on few entries (c0, c1, c2, w_b): the unbounded ones are
eliminated by their Schur complement, leaving a non-negative least squares on the bounded entries
(`scipy.optimize.nnls`; `lsq_linear` for other bounds), the same minimiser as BVLS on the whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.optimize import lsq_linear, nnls

from phvehicle.models.channels import ParamInfo
from phvehicle.training.regressors import Regression
from phvehicle.training.stage1 import BLOCK

DEFAULT_BLOCK_M = 1000.0  # >= the residual's correlation length, measured in docs/uncertainty.md
DEFAULT_REPLICATES = 200
CELLS_PER_BLOCK = 5  # a block starts on any of 5 cells: a moving, not a fixed, block grid
MAX_CELLS = 400  # bounds the cell Gram stack (400 x p x p doubles, ~100 MB at p = 177)


@dataclass(frozen=True)
class Cells:
    """Contiguous pieces of road, cut per trip: cell c holds samples first[c]:stop[c] of trip[c]."""

    first: np.ndarray  # first sample of each cell (time order)
    stop: np.ndarray  # one past its last sample
    trip: np.ndarray  # trip (stratum) of each cell
    of_end: np.ndarray  # cell of each window end
    cell_m: float
    per_block: int

    @property
    def n(self) -> int:
        return int(self.first.size)


def make_cells(s: np.ndarray, stretches: list[np.ndarray], ends: np.ndarray, block_m: float) -> Cells:
    """Cells of road distance over each trip's stretch of sample indices (contiguous, time order).

    A cell is block_m / CELLS_PER_BLOCK long; on drives long enough to exceed MAX_CELLS cells, fewer
    cells per block are used (down to fixed blocks of block_m), so the block length never shrinks.
    """
    span_m = sum(float(s[x[-1]] - s[x[0]]) for x in stretches if x.size)
    per_block = int(np.clip(np.floor(MAX_CELLS * block_m / max(span_m, 1e-9)), 1, CELLS_PER_BLOCK))
    cell_m = block_m / per_block
    first, stop, trip = [], [], []
    for t, x in enumerate(stretches):
        if not x.size:
            continue
        raw = np.floor((s[x] - s[x[0]]) / cell_m).astype(np.int64)
        _, pos = np.unique(raw, return_index=True)  # raw is non-decreasing along time
        first.append(x[pos])
        stop.append(np.append(x[pos[1:] - 1] + 1, x[-1] + 1))
        trip.append(np.full(pos.size, t))
    first_a, stop_a = np.concatenate(first), np.concatenate(stop)
    of_end = np.searchsorted(first_a, ends, side="right") - 1
    if np.any(of_end < 0) or np.any(ends >= stop_a[np.maximum(of_end, 0)]):
        raise ValueError("a window end lies outside every trip stretch")
    return Cells(first_a, stop_a, np.concatenate(trip), of_end, cell_m, per_block)


def draw_blocks(cells: Cells, replicates: int, seed: int) -> np.ndarray:
    """Ordered cell indices of each replicate (replicates x cells): within each trip, circular blocks of
    `per_block` consecutive cells until the trip's cell count is reached (a stratified bootstrap)."""
    rng = np.random.default_rng(seed)
    parts = []
    for t in np.unique(cells.trip):
        idx = np.flatnonzero(cells.trip == t)
        n = idx.size
        per = min(cells.per_block, n)
        starts = rng.integers(0, n, size=(replicates, -(-n // per)))
        local = ((starts[:, :, None] + np.arange(per)) % n).reshape(replicates, -1)[:, :n]
        parts.append(idx[local])
    return np.concatenate(parts, axis=1)


@dataclass(frozen=True)
class Pieces:
    """Per-cell normal-equation sums of the stage-1 problem and its bounds."""

    gram: np.ndarray  # (cells, p, p)  sum_k w_k Phi_k Phi_k^T
    rhs: np.ndarray  # (cells, p)  sum_k w_k Phi_k y_k, y = a_bar - fixed
    colsum: np.ndarray  # (cells, p)  sum_k w_k Phi_k: how a shift of b* moves rhs
    count: np.ndarray  # (cells,)  sum_k w_k (windows without weights)
    lo: np.ndarray
    hi: np.ndarray
    blocks: dict[str, slice]


def cell_pieces(regressors: Callable[[np.ndarray], Regression], ends: np.ndarray, target: np.ndarray,
                of_end: np.ndarray, n_cells: int, infos: dict[str, ParamInfo],
                weights: np.ndarray | None = None, block: int = BLOCK) -> Pieces:
    """Phi built `block` windows at a time (as stage 1 does) and summed per cell."""
    gram = rhs = colsum = None
    reg = None
    for lo in range(0, len(ends), block):
        sl = slice(lo, lo + block)
        reg = regressors(ends[sl])
        p = reg.phi.shape[1]
        if gram is None:
            gram, rhs, colsum = np.zeros((n_cells, p, p)), np.zeros((n_cells, p)), np.zeros((n_cells, p))
        w = np.ones(len(reg.phi)) if weights is None else weights[sl]
        y = target[sl] - reg.fixed
        cell = of_end[sl]
        for c in np.unique(cell):
            m = cell == c
            phi_w = reg.phi[m] * w[m, None]
            gram[c] += phi_w.T @ reg.phi[m]
            rhs[c] += phi_w.T @ y[m]
            colsum[c] += phi_w.sum(axis=0)
    p = gram.shape[1]
    lo_b, hi_b = np.full(p, -np.inf), np.full(p, np.inf)
    for name, sl in reg.blocks.items():
        lo_b[sl], hi_b[sl] = infos[name].bounds()
    # the data term is normalised by the sum of the weights (eq. 41; robust stage 1: sum w_k)
    count = np.bincount(of_end, weights=weights, minlength=n_cells).astype(np.float64)
    return Pieces(gram, rhs, colsum, count, lo_b, hi_b, dict(reg.blocks))


def solve_normal(h: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """argmin theta^T h theta - 2 g^T theta on lo <= theta <= hi (h symmetric positive definite).

    The unbounded entries u are eliminated (theta_u = h_uu^-1 (g_u - h_ub theta_b)), leaving the
    bounded ones b in || L^T theta_b - L^-1 g_s ||^2 with L L^T = h_bb - h_bu h_uu^-1 h_ub.
    """
    bounded = np.isfinite(lo) | np.isfinite(hi)
    u, b = np.flatnonzero(~bounded), np.flatnonzero(bounded)
    theta = np.empty(len(g))
    if b.size == 0:
        return cho_solve(cho_factor(h), g)
    if u.size:
        fac = cho_factor(h[np.ix_(u, u)])
        x = cho_solve(fac, np.column_stack([h[np.ix_(u, b)], g[u]]))
        s = h[np.ix_(b, b)] - h[np.ix_(b, u)] @ x[:, :-1]
        gs = g[b] - h[np.ix_(b, u)] @ x[:, -1]
    else:
        s, gs = h, g
    chol = np.linalg.cholesky(0.5 * (s + s.T))
    a = chol.T
    rhs = solve_triangular(chol, gs, lower=True)
    if np.all(np.isfinite(lo[b])) and not np.any(np.isfinite(hi[b])):
        xb = nnls(a, rhs - a @ lo[b], maxiter=50 * b.size)[0] + lo[b]
    else:
        xb = lsq_linear(a, rhs, bounds=(lo[b], hi[b]), method="bvls").x
    theta[b] = xb
    if u.size:
        theta[u] = x[:, -1] - x[:, :-1] @ xb
    return theta


def replicate_thetas(pieces: Pieces, draws: np.ndarray, lam: float, shifts: np.ndarray | None = None,
                     chunk: int = 25) -> np.ndarray:
    """theta of each replicate (replicates x p). `shifts` (replicates x cells) moves each cell's target
    by -shift: the replicate's b* minus the fitted one, per trip."""
    n_cells = pieces.count.size
    mult = np.stack([np.bincount(row, minlength=n_cells) for row in draws]).astype(np.float64)
    return weighted_thetas(pieces, mult, lam, shifts, chunk)


def trip_multiplicities(cell_trip: np.ndarray, replicates: int, seed: int) -> np.ndarray:
    """Cell multiplicities (replicates x cells) of a bootstrap that resamples whole trips with replacement
    (the pairs cluster bootstrap): every cell of a trip drawn m times counts m times. Cells of trip -1
    take no part (multiplicity 0)."""
    trips = np.unique(cell_trip[cell_trip >= 0])
    picks = np.random.default_rng(seed).integers(0, trips.size, size=(replicates, trips.size))
    per_trip = np.stack([np.bincount(row, minlength=trips.size) for row in picks]).astype(np.float64)
    mult = per_trip[:, np.searchsorted(trips, np.maximum(cell_trip, 0))]
    mult[:, cell_trip < 0] = 0.0
    return mult


def weighted_thetas(pieces: Pieces, mult: np.ndarray, lam: float, shifts: np.ndarray | None = None,
                    chunk: int = 25) -> np.ndarray:
    """theta of each row of cell multiplicities `mult` (replicates x cells): eq. (41) on the cell sums; NaN for a
    replicate that draws no cell (possible for a subset of a short drive, e.g. one speed half)."""
    n_rep, n_cells = mult.shape
    p = pieces.rhs.shape[1]
    gram_flat = pieces.gram.reshape(n_cells, p * p)
    out = np.empty((n_rep, p))
    eye = lam * np.eye(p)
    for lo in range(0, n_rep, chunk):
        m = mult[lo:lo + chunk]
        grams = (m @ gram_flat).reshape(-1, p, p)
        rhs = m @ pieces.rhs
        if shifts is not None:
            rhs -= (m * shifts[lo:lo + chunk]) @ pieces.colsum
        n = m @ pieces.count
        for i in range(len(m)):
            out[lo + i] = (solve_normal(grams[i] / n[i] + eye, rhs[i] / n[i], pieces.lo, pieces.hi) if n[i] > 0
                           else np.nan)
    return out


def full_theta(pieces: Pieces, lam: float) -> np.ndarray:
    """The un-resampled solution (every cell once): stage 1's own minimiser, a consistency check."""
    n = pieces.count.sum()
    return solve_normal(pieces.gram.sum(axis=0) / n + lam * np.eye(pieces.rhs.shape[1]),
                        pieces.rhs.sum(axis=0) / n, pieces.lo, pieces.hi)


def weighted_solution(regressors: Callable[[np.ndarray], Regression], ends: np.ndarray, target: np.ndarray,
                      infos: dict[str, ParamInfo], lam: float, weights: np.ndarray | None) -> dict[str, np.ndarray]:
    """Eq. (41)-(42) on the windows `ends` with per-window weights (one cell): a robust stage's final solve, or a
    subset's (weights 0 outside it), as parameter name -> values."""
    pieces = cell_pieces(regressors, ends, target, np.zeros(len(ends), dtype=np.int64), 1, infos, weights)
    theta = full_theta(pieces, lam)
    return {name: theta[sl] for name, sl in pieces.blocks.items()}


def bias_replicates(a: np.ndarray, v: np.ndarray, dt: float, b_star: float, cells: Cells, draws: np.ndarray,
                    trip: int, keep: np.ndarray, segment: np.ndarray | None = None) -> np.ndarray:
    """b* of eq. (35) of trip `trip` on each replicate's cells of that trip.

    r_k = sum_{j<k} dt a_j - (v_k - v_0) has increments d_j = dt a_j - (v_{j+1} - v_j) = dt b + e_j. The
    residual increments e_j = d_j - dt b* of the drawn cells are laid end to end, integrated, and b* is
    re-estimated by the closed form of eq. (35) over the samples `keep` marks. No increment spans the
    gap between two segments (eq. 35 integrates within segments).
    """
    mine = np.flatnonzero(cells.trip == trip)
    lo, hi = int(cells.first[mine].min()), int(cells.stop[mine].max())
    d = dt * a[lo:hi - 1] - np.diff(v[lo:hi])
    e = np.append(d - dt * b_star, 0.0)  # the last sample has no increment
    if segment is not None:
        e[:-1][np.diff(segment[lo:hi]) != 0] = 0.0
    keep_s = keep[lo:hi]
    idx_of = {int(c): np.arange(cells.first[c] - lo, cells.stop[c] - lo) for c in mine}
    cols = cells.trip[draws[0]] == trip  # every replicate has the same trip layout (`draw_blocks`)
    out = np.empty(draws.shape[0])
    for r, row in enumerate(draws[:, cols]):
        idx = np.concatenate([idx_of[int(c)] for c in row])
        r_k = np.concatenate(([0.0], np.cumsum(e[idx][:-1])))
        t = np.arange(idx.size) * dt
        k = keep_s[idx]
        out[r] = b_star + float(np.sum(r_k[k] * t[k]) / np.sum(t[k] ** 2))
    return out
