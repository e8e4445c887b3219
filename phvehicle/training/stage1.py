"""Stage 1: the structured backbone by bounded ridge least squares (eq. 40-42), or by projected gradient.

theta* = argmin (1/|I_fit|) sum_k (Phi_k theta + fixed_k - a_bar_k)^2 + lambda_FIR ||theta||^2
subject to c0, c1, c2 >= 0 and w_b >= 0 (eq. 42), solved with `scipy.optimize.lsq_linear` (BVLS) on
the stacked system [Phi / sqrt(N); sqrt(lambda) I] theta = [(a_bar - fixed) / sqrt(N); 0], reduced
first to p x p: Phi is folded block by block into the R factor of [Phi | a_bar - fixed] / sqrt(N),
so memory does not grow with the drive.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from scipy.optimize import lsq_linear

from phvehicle.models.channels import ParamInfo
from phvehicle.training.regressors import Regression

MIN_GEAR_WINDOWS = 100  # fewer fit windows than this leave a gear kernel flagged as unidentified


@dataclass
class Stage1Result:
    """The backbone parameters and how well-posed their fit was."""

    values: dict[str, np.ndarray]
    rmse_fit: float
    n_windows: int
    cond: float  # condition number of Phi / sqrt(N)
    cond_ridge: float  # of the stacked ridge system
    active_bounds: list[str] = field(default_factory=list)
    gear_windows: dict[int, int] = field(default_factory=dict)
    unidentified_gears: list[int] = field(default_factory=list)
    solver: dict[str, Any] = field(default_factory=dict)
    weights: np.ndarray | None = None  # robust stage 1: the final IRLS weight of every window (None: plain LSQ)
    robust: dict[str, Any] | None = None  # robust stage 1: scale, iterations, downweighted counts
    left_out: np.ndarray | None = None  # robust stage 1: True for a window a prior mask left out (unlogged.py)
    residuals: np.ndarray | None = None  # robust stage 1: a_bar - a_FIR of every window at the final solve


def gear_windows(gear: np.ndarray, gears: tuple[int, ...]) -> dict[int, int]:
    """Fit windows per gear; a gear with too few leaves its kernel at the ridge's zero."""
    g = np.rint(gear).astype(int)
    return {int(x): int(np.sum(g == x)) for x in gears}


BLOCK = 8192  # windows per block of regressors: memory O(BLOCK x p), independent of the drive length


def _fold(r_aug: np.ndarray | None, phi: np.ndarray, y: np.ndarray, scale: float | np.ndarray) -> np.ndarray:
    """R of [R_aug; [Phi | y] * scale]: the R-only QR that accumulates [Phi | y] block by block.
    `scale` is one number or one per row (sqrt of the IRLS weights / sum of weights)."""
    scale = np.asarray(scale, dtype=np.float64)
    col = scale[:, None] if scale.ndim else scale
    block = np.hstack([phi * col, (y * scale)[:, None]])
    return np.linalg.qr(block if r_aug is None else np.vstack([r_aug, block]), mode="r")


def solve_lsq(reg: Regression, target: np.ndarray, infos: dict[str, ParamInfo], lam: float,
              gear_at_ends: np.ndarray | None = None, gears: tuple[int, ...] = ()) -> Stage1Result:
    """Eq. (41)-(42) by bounded least squares on regressors held whole (see `solve_lsq_blocks`)."""
    r_aug = _fold(None, reg.phi, target - reg.fixed, 1.0 / np.sqrt(max(len(target), 1)))
    return _solve_reduced(r_aug, reg, len(target), infos, lam, gear_at_ends, gears)


def solve_lsq_blocks(regressors: Callable[[np.ndarray], Regression], ends: np.ndarray, target: np.ndarray,
                     infos: dict[str, ParamInfo], lam: float, gear_at_ends: np.ndarray | None = None,
                     gears: tuple[int, ...] = (), block: int = BLOCK) -> Stage1Result:
    """Eq. (41)-(42) with Phi built and folded `block` windows at a time, never held whole.

    `regressors(ends_chunk)` builds Phi for those window ends; `target` is a_bar at `ends`.
    """
    n = len(ends)
    scale = 1.0 / np.sqrt(max(n, 1))
    r_aug, reg = None, None
    for lo in range(0, max(n, 1), block):
        reg = regressors(ends[lo:lo + block])
        r_aug = _fold(r_aug, reg.phi, target[lo:lo + block] - reg.fixed, scale)
    return _solve_reduced(r_aug, reg, n, infos, lam, gear_at_ends, gears)


def _bounds(reg: Regression, infos: dict[str, ParamInfo]) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of theta (eq. 42), column by column."""
    p = reg.phi.shape[1]
    lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
    for name, sl in reg.blocks.items():
        lo[sl], hi[sl] = infos[name].bounds()
    return lo, hi


def _solve_reduced(r_aug: np.ndarray, reg: Regression, n: int, infos: dict[str, ParamInfo], lam: float,
                   gear_at_ends: np.ndarray | None, gears: tuple[int, ...]) -> Stage1Result:
    """The bounded ridge solve on the (p+1) x (p+1) factor R of [Phi | y] / sqrt(N).

    [Phi | y] / sqrt(N) = Q R, so for every theta the mean squared residual is ||R [theta; -1]||^2 and
    the ridge objective of eq. (41) is ||R_phi theta - q||^2 + lambda ||theta||^2 + const: BVLS runs on
    the QR of [R_phi; sqrt(lambda) I] (2p x p), and cond(Phi / sqrt(N)) is that of R_phi.
    """
    p = r_aug.shape[1] - 1
    r_aug = np.vstack([r_aug, np.zeros((p + 1 - r_aug.shape[0], p + 1))]) if r_aug.shape[0] < p + 1 else r_aug
    r_phi, q = r_aug[:p, :p], r_aug[:p, p]
    lo, hi = _bounds(reg, infos)
    if p == 0:
        theta, cond, cond_ridge, solver = np.zeros(0), 1.0, 1.0, {"status": 1, "message": "no parameters", "iterations": 0}
    else:
        q2, r2 = np.linalg.qr(np.vstack([r_phi, np.sqrt(lam) * np.eye(p)]), mode="reduced")
        res = lsq_linear(r2, q2.T @ np.concatenate([q, np.zeros(p)]), bounds=(lo, hi), method="bvls")
        theta = res.x
        sv, svr = np.linalg.svd(r_phi, compute_uv=False), np.linalg.svd(r2, compute_uv=False)
        cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
        cond_ridge = float(svr[0] / svr[-1])
        solver = {"status": int(res.status), "message": str(res.message), "iterations": int(res.nit)}
    rmse = float(np.linalg.norm(r_aug @ np.append(theta, -1.0)))
    values = reg.unpack(theta, infos)
    active = sorted({name for name, sl in reg.blocks.items() if np.any(np.isfinite(lo[sl]) & (theta[sl] <= lo[sl] + 1e-12))})
    counts = gear_windows(gear_at_ends, gears) if gear_at_ends is not None else {}
    weak = sorted(g for g, c in counts.items() if c < MIN_GEAR_WINDOWS)
    return Stage1Result(values, rmse, n, cond, cond_ridge, active, counts, weak, solver)


def solve_gradient(vm: Any, train_names: list[str], cfg: Any, progress: Any = None) -> Any:
    """The alternative path: the same backbone and objective (eq. 41) trained by nnodely's loop with
    the projected, clipped Adam, so c0, c2, w_b stay >= 0 after every step. Adam's coupled L2 weight
    decay 2 lambda_FIR is the gradient of the ridge term lambda_FIR ||theta||^2."""
    from phvehicle.models.projected import ProjectedAdam
    from phvehicle.training.nnfit import train

    opt = ProjectedAdam(vm.params, clip_norm=cfg.clip_norm)
    return train(
        vm.modely, models="backbone", train_names=train_names, val_names=None, epochs=cfg.gradient_epochs,
        gains={"fit_fir": 1.0}, optimizer=opt, lr=cfg.gradient_lr,
        weight_decay=2.0 * cfg.lambda_fir, batch=cfg.gradient_batch, watch="fit_fir", stage="stage1-gradient",
        progress=progress,
    )
