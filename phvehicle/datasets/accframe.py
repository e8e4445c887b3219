"""The frame of the acceleration channel: how much gravity it senses (docs/equations.md, eq. 34a).

A longitudinal accelerometer measures specific force: on a slope it reads a_k = dv/dt + kappa g h'(s_k) + b
with kappa = 1, unless the logger compensates gravity (kappa = 0, the kinematic acceleration the paper's
eq. (34) assumes); partial compensation gives 0 < kappa < 1, and no sensor has a kappa outside 0..1. Over windows of W seconds inside one segment,

    e_w = mean_w(a) - (v_end - v_start) / W = b_trip + kappa g mean_w(h') + noise,

so kappa is the slope of the window residual of the acceleration against the gravity term, with one
intercept (bias) per trip. Its standard error comes from a delete-one-block jackknife over contiguous
blocks of windows, which respects the serial correlation of grade and sensor errors.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .schema import DataError

G = 9.81
FRAMES = ("auto", "kinematic", "specific")
WINDOW_S = 5.0  # window length W
MIN_WINDOWS = 40  # fewer windows (200 s of driving): kappa is not identified
JACKKNIFE_BLOCKS = 20
Z = 2.0  # a hypothesis kappa = 0 or 1 is kept when within Z standard errors
# ... or within this much: 0.05 g h' is 0.025 m/s^2 on a 5 % grade, the size of an accelerometer's bias, and a
# 1-2 % speed-scale error or a mounting pitch shifts the estimate by about 0.01-0.03 without any gravity in it
KAPPA_TOLERANCE = 0.05
FLAT_GRADE_RMS = 0.003  # RMS of h'(s) over the training part below which a route is flat: no grade to regress on


@dataclass(frozen=True)
class AccFrame:
    """The estimate, the decision and the kappa used in the target a_bar = a - b* - kappa g h'(s) (eq. 34a)."""

    requested: str  # auto | kinematic | specific
    kappa: float  # used in the target
    decision: str  # kinematic | specific | partial
    reason: str
    kappa_hat: float | None = None
    kappa_se: float | None = None
    windows: int = 0
    bounded: bool = False  # the estimate lay outside 0..1: the nearer bound is used instead

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        est = (f"kappa = {self.kappa_hat:.3f} +- {self.kappa_se:.3f} (1 s.e., {self.windows} windows of "
               f"{WINDOW_S:g} s)" if self.kappa_hat is not None and self.kappa_se is not None else "kappa not estimated")
        return f"{est}; {self.decision} (kappa {self.kappa:g} used, {self.requested}): {self.reason}"


def window_residuals(a: np.ndarray, v: np.ndarray, grade: np.ndarray, segment: np.ndarray, group: np.ndarray,
                     mask: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e_w, g mean_w(h'), group of the window) over non-overlapping windows inside one segment and `mask`."""
    n = max(int(round(WINDOW_S / dt)), 2)
    csa = np.concatenate(([0.0], np.cumsum(a)))
    csg = np.concatenate(([0.0], np.cumsum(grade)))
    starts = []
    k = 0
    size = v.size
    while k + n < size:
        if segment[k] == segment[k + n] and mask[k:k + n].all() and group[k] == group[k + n - 1]:
            starts.append(k)
            k += n
        else:
            k += 1
    k0 = np.asarray(starts, dtype=np.int64)
    if not k0.size:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=np.int64)
    e = (csa[k0 + n] - csa[k0]) / n - (v[k0 + n] - v[k0]) / (n * dt)
    x = G * (csg[k0 + n] - csg[k0]) / n
    return e, x, group[k0]


def _fit(e: np.ndarray, x: np.ndarray, grp: np.ndarray) -> float:
    """Slope of e on x with one intercept per group (within-group regression)."""
    xd, ed = x.copy(), e.copy()
    for g in np.unique(grp):
        sel = grp == g
        xd[sel] -= x[sel].mean()
        ed[sel] -= e[sel].mean()
    sxx = float(xd @ xd)
    return float(xd @ ed) / sxx if sxx > 0 else float("nan")


def estimate_kappa(e: np.ndarray, x: np.ndarray, grp: np.ndarray) -> tuple[float, float]:
    """kappa and its jackknife standard error (NaN when the windows cannot identify it)."""
    if e.size < MIN_WINDOWS:
        return float("nan"), float("nan")
    kappa = _fit(e, x, grp)
    blocks = np.array_split(np.arange(e.size), JACKKNIFE_BLOCKS)
    loo = []
    for b in blocks:
        keep = np.ones(e.size, dtype=bool)
        keep[b] = False
        loo.append(_fit(e[keep], x[keep], grp[keep]))
    loo = np.asarray(loo)
    m = loo.size
    se = float(np.sqrt((m - 1) / m * np.sum((loo - loo.mean()) ** 2)))
    return kappa, se


def decide(requested: str, kappa: float, se: float, windows: int, grade_rms: float | None = None) -> AccFrame:
    """The frame used: as requested, or (auto) from the estimate; kinematic on a flat route (`grade_rms`)."""
    if requested not in FRAMES:
        raise DataError(f"--acc-frame {requested!r}: expected one of {', '.join(FRAMES)}")
    est = dict(kappa_hat=None if np.isnan(kappa) else kappa, kappa_se=None if np.isnan(se) else se, windows=windows)
    if requested == "kinematic":
        return AccFrame(requested, 0.0, "kinematic", "stated with --acc-frame kinematic", **est)
    if requested == "specific":
        return AccFrame(requested, 1.0, "specific", "stated with --acc-frame specific", **est)
    if np.isnan(kappa) or np.isnan(se):
        return AccFrame(requested, 0.0, "kinematic", f"too little driving to estimate kappa (< {MIN_WINDOWS} windows); "
                        "the paper's kinematic acceleration is assumed", **est)
    if grade_rms is not None and grade_rms < FLAT_GRADE_RMS:  # the slope of e on ~0 is noise, its s.e. too
        return AccFrame(requested, 0.0, "kinematic", f"a flat route (grade RMS {grade_rms:.2%} < {FLAT_GRADE_RMS:.1%} "
                        "on the training part): no grade to tell gravity by; the paper's kinematic acceleration is "
                        "assumed", **est)
    near0 = abs(kappa) <= max(Z * se, KAPPA_TOLERANCE)
    near1 = abs(kappa - 1.0) <= max(Z * se, KAPPA_TOLERANCE)
    if near0 and near1:
        return AccFrame(requested, 0.0, "kinematic", "the road's grade varies too little to tell 0 from 1; the paper's "
                        "kinematic acceleration is assumed", **est)
    if near0:
        return AccFrame(requested, 0.0, "kinematic", f"kappa is within {Z:g} s.e. (or {KAPPA_TOLERANCE:g}) of 0 "
                        "(gravity compensated)", **est)
    if near1:
        return AccFrame(requested, 1.0, "specific", f"kappa is within {Z:g} s.e. (or {KAPPA_TOLERANCE:g}) of 1 "
                        "(a raw accelerometer)", **est)
    if not 0.0 < kappa < 1.0:  # a sensitivity to gravity lies in 0..1: the nearest physical frame
        bound, decision = (0.0, "kinematic") if kappa < 0.0 else (1.0, "specific")
        return AccFrame(requested, bound, decision, f"kappa lies outside 0..1, the range of a sensor's gravity "
                        f"sensitivity, by more than {Z:g} s.e. and {KAPPA_TOLERANCE:g}: something other than gravity "
                        "follows the grade (an altitude profile shifted or scaled against the speed, a speed error on "
                        f"slopes); the nearest physical value {bound:g} is used, not the estimate", **est, bounded=True)
    return AccFrame(requested, float(kappa), "partial", f"kappa differs from 0 and 1 by more than {Z:g} s.e. and "
                    f"{KAPPA_TOLERANCE:g}; the estimate is used as a grade gain in the target (eq. 34a)", **est)


def no_altitude(requested: str, source: str) -> AccFrame:
    """Without altitude there is no grade: kinematic, and an explicit frame is refused."""
    if requested not in FRAMES:
        raise DataError(f"--acc-frame {requested!r}: expected one of {', '.join(FRAMES)}")
    if requested != "auto":
        raise DataError(f"{source}: --acc-frame {requested} needs an altitude column ('alt'), and the data has none: "
                        "without a grade the gravity in 'acc' can be neither estimated nor removed; leave --acc-frame "
                        "at auto (a flat road, kinematic acceleration)")
    return AccFrame(requested, 0.0, "kinematic", "no altitude: a flat road, nothing to separate")


def no_accelerometer(requested: str, acc_lag: str, source: str) -> AccFrame:
    """Without an accelerometer the target is dv/dt of the speed: kinematic by construction, and there is no
    accelerometer to give a frame or a delay to (`--acc-frame specific`, `--acc-lag SECONDS` are refused)."""
    if requested not in FRAMES:
        raise DataError(f"--acc-frame {requested!r}: expected one of {', '.join(FRAMES)}")
    why = "the data has no acceleration column (acc is dv/dt of the speed)"
    if requested == "specific":
        raise DataError(f"{source}: --acc-frame specific describes an accelerometer that senses gravity, and {why}, "
                        "which senses none; leave --acc-frame at auto (or kinematic)")
    if str(acc_lag).strip().lower() not in ("auto", "off"):
        raise DataError(f"{source}: --acc-lag {acc_lag} shifts the accelerometer against the speed, and {why}: "
                        "there is nothing to align; leave --acc-lag at auto (or off)")
    return AccFrame(requested, 0.0, "kinematic", "no accelerometer: the target is dv/dt of the speed, which senses "
                    "no gravity (kinematic by construction)")
