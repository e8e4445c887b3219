"""The paper's preprocessing: road coordinate (eq. 32), distance splits, target bias b* (eq. 34-35),
grade h'(s) (Remark 2, eq. 33), window consistency (section 3.1) and training-only normalisation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from phvehicle.datasets.schema import DataError, Drive

OFFICIAL_TRAIN_KM, FIT_KM, BENCHMARK_KM = 36.0, 30.0, 55.7
SHORT_DRIVE_KM = 50.0  # below this the split points scale with the distance
GRID_STEP_M = 2.0  # distance grid of the altitude profile
MOVING_MPS = 0.5  # samples slower than this do not shape the altitude profile
WINDOW_SAMPLES = 25


@dataclass(frozen=True)
class Splits:
    """Boolean masks over samples: fit (0-30 km), monitor (30-36 km), train (0-36 km), validation."""

    fit: np.ndarray
    monitor: np.ndarray
    train: np.ndarray
    val: np.ndarray
    fit_end_km: float
    train_end_km: float
    total_km: float


@dataclass(frozen=True)
class BiasReport:
    """b* of eq. (35) and what integrating the raw / corrected acceleration does to velocity."""

    b_star: float
    vel_rmse_raw: float
    vel_drift_raw: float
    vel_rmse_corrected: float
    vel_drift_corrected: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class Prepared:
    """A drive after preprocessing: everything the model layer reads, per sample."""

    drive: Drive
    s: np.ndarray  # road coordinate [m], eq. (32)
    grade: np.ndarray | None  # h'(s_k) [-], None without absolute altitude
    altitude: np.ndarray | None  # smoothed profile h(s_k) [m]
    acc_bar: np.ndarray  # corrected target a_k - b*, eq. (34)
    splits: Splits
    bias: BiasReport
    window_inconsistency: float  # RMS [m/s^2] over 1.25 s windows
    scales: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def series(self) -> dict[str, np.ndarray]:
        """The per-sample signals by graph input name (raw physical units; the graph normalises)."""
        d = self.drive
        out: dict[str, np.ndarray] = {"vel": d.column("vel"), "acc": self.acc_bar}
        for name in ("trq", "brk"):
            if d.has(name):
                out[name] = d.column(name)
        if d.has("gear"):
            out["gear"] = d.column("gear")
        if self.grade is not None:
            out["grade"] = self.grade
        if d.has_alt_window:
            out["alt"] = d.alt_window()
        return out


def road_coordinate(v: np.ndarray, dt: float) -> np.ndarray:
    """Eq. (32): s_{k+1} = s_k + dt v_k, s_0 = 0."""
    return np.concatenate(([0.0], np.cumsum(np.asarray(v, dtype=np.float64)[:-1] * dt)))


def distance_splits(s: np.ndarray, official_split: int | None = None) -> Splits:
    """Split by road distance: official training is the first 36.0 km (scaled by distance/55.7 for
    drives shorter than 50 km), validation the rest; fitting is 0-30 km of it, monitoring 30-36 km."""
    total_km = float(s[-1]) / 1000.0
    if official_split is not None:
        train = np.arange(s.size) < official_split
        train_end = float(s[official_split - 1]) / 1000.0 if official_split > 0 else 0.0
    else:
        train_end = OFFICIAL_TRAIN_KM if total_km >= SHORT_DRIVE_KM else total_km * OFFICIAL_TRAIN_KM / BENCHMARK_KM
        train = s / 1000.0 < train_end
    fit_end = train_end * FIT_KM / OFFICIAL_TRAIN_KM
    fit = train & (s / 1000.0 < fit_end)
    return Splits(fit, train & ~fit, train, ~train, fit_end, train_end, total_km)


def integrate(a: np.ndarray, v0: float, dt: float) -> np.ndarray:
    """v0 + sum_{j<k} dt a_j, the left Riemann sum used by eq. (35)."""
    return v0 + np.concatenate(([0.0], np.cumsum(a[:-1]) * dt))


def estimate_bias(a: np.ndarray, v: np.ndarray, dt: float, train: np.ndarray) -> float:
    """Eq. (35): b* = argmin_b sum_{k in I_tr} [v_0 + sum_{j<k} dt (a_j - b) - v_k]^2 (closed form).

    With r_k = v_0 + sum_{j<k} dt a_j - v_k and t_k = k dt the residual is r_k - b t_k, so
    b* = sum r_k t_k / sum t_k^2 over the training indices.
    """
    idx = np.flatnonzero(train)
    if idx.size < 2:
        raise DataError("the official training segment has fewer than 2 samples; the drive is too short")
    start = idx[0]
    a_tr, v_tr = a[start: idx[-1] + 1], v[start: idx[-1] + 1]
    r = integrate(a_tr, v_tr[0], dt) - v_tr
    t = np.arange(r.size) * dt
    keep = train[start: idx[-1] + 1]
    return float(np.sum(r[keep] * t[keep]) / np.sum(t[keep] ** 2))


def bias_report(a: np.ndarray, v: np.ndarray, dt: float, b_star: float) -> BiasReport:
    """Velocity RMSE and final drift of the integrated raw and corrected acceleration (whole record)."""
    raw = integrate(a, v[0], dt) - v
    cor = integrate(a - b_star, v[0], dt) - v
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    return BiasReport(b_star, rms(raw), float(raw[-1]), rms(cor), float(cor[-1]))


def window_inconsistency(a_bar: np.ndarray, v: np.ndarray, segment: np.ndarray, dt: float,
                         n: int = WINDOW_SAMPLES) -> float:
    """RMS over k of [(v_k - v_{k-n}) - dt sum_{j=k-n}^{k-1} a_bar_j] / (n dt): the acceleration-
    equivalent mismatch between the corrected target and the speed over a 1.25 s window."""
    if v.size <= n:
        return float("nan")
    csum = np.concatenate(([0.0], np.cumsum(a_bar)))
    k = np.arange(n, v.size)
    same = segment[k] == segment[k - n]
    err = ((v[k] - v[k - n]) - dt * (csum[k] - csum[k - n])) / (n * dt)
    return float(np.sqrt(np.mean(err[same] ** 2))) if same.any() else float("nan")


def grade_profile(s: np.ndarray, h: np.ndarray, v: np.ndarray, smoothing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """h'(s_k) and the smoothed h(s_k) from time-indexed altitude, treating (s_k, h_k) as samples of a
    spatial profile (Remark 2).

    The moving samples are averaged into 2 m bins of road distance (so a stop, many samples at one s,
    counts once), empty bins are interpolated, and a local quadratic regression (Savitzky-Golay) over
    `smoothing_m` metres gives the profile and its slope, which are read back at every s_k.
    """
    moving = v > MOVING_MPS
    if moving.sum() < 2 or s[-1] < 4 * GRID_STEP_M:
        return np.zeros_like(s), np.full_like(s, float(np.mean(h)))
    nbins = int(np.ceil(s[-1] / GRID_STEP_M)) + 1
    b = np.minimum((s[moving] / GRID_STEP_M).astype(np.int64), nbins - 1)
    count = np.bincount(b, minlength=nbins)
    total = np.bincount(b, weights=h[moving], minlength=nbins)
    grid = np.arange(nbins) * GRID_STEP_M
    filled = count > 0
    hg = np.interp(grid, grid[filled], total[filled] / count[filled])
    win = max(5, int(round(smoothing_m / GRID_STEP_M)) | 1)
    win = min(win, nbins if nbins % 2 else nbins - 1)
    poly = min(2, win - 1)
    # imported here: scipy.signal takes ~1 s to import, and the parallel training jobs, which only
    # unpickle a `Prepared`, never reconstruct a grade
    from scipy.signal import savgol_filter

    smooth = savgol_filter(hg, win, poly, mode="interp")
    slope = savgol_filter(hg, win, poly, deriv=1, delta=GRID_STEP_M, mode="interp")
    centre = grid + 0.5 * GRID_STEP_M
    return np.interp(s, centre, slope), np.interp(s, centre, smooth)


def grade_by_segment(s: np.ndarray, h: np.ndarray, v: np.ndarray, segment: np.ndarray,
                     smoothing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """`grade_profile` within each contiguous segment: the altitude of two files (trips on other
    roads) or the two sides of dropped rows never meet in one smoothing window."""
    grade, altitude = np.empty_like(s), np.empty_like(s)
    bounds = np.flatnonzero(np.diff(segment)) + 1
    for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, s.size]):
        grade[lo:hi], altitude[lo:hi] = grade_profile(s[lo:hi] - s[lo], h[lo:hi], v[lo:hi], smoothing_m)
    return grade, altitude


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def normalisation(drive: Drive, grade: np.ndarray | None, acc_bar: np.ndarray, train: np.ndarray,
                  warnings: list[str]) -> dict[str, float]:
    """Scale-only normalisation from the official training segment: x~ = x / RMS_train(x).

    Scaling without centring keeps zero meaning zero (no brake, no torque, standstill), which the
    sign constraints and the road-load form c0 + c2 v~^2 rely on. s_a is the std of a_bar (eq. 46).
    """
    if not np.any(train):  # a trained run applied to other data: its own scales are used
        return dict.fromkeys(("v_scale", "trq_scale", "brk_scale", "grade_scale", "alt_scale", "s_a"), 1.0)

    def scale(name: str, x: np.ndarray) -> float:
        value = _rms(x[train])
        if not value > 1e-12:
            warnings.append(f"column '{name}' is constantly zero on the training segment; its scale is set to 1")
            return 1.0
        return value

    out = {"v_scale": scale("vel", drive.column("vel"))}
    out["trq_scale"] = scale("trq", drive.column("trq")) if drive.has("trq") else 1.0
    out["brk_scale"] = scale("brk", drive.column("brk")) if drive.has("brk") else 1.0
    out["grade_scale"] = max(_rms(grade[train]), 1e-3) if grade is not None else 1.0
    out["alt_scale"] = max(_rms(drive.alt_window()[train]), 1e-3) if drive.has_alt_window else 1.0
    s_a = float(np.std(acc_bar[train]))
    out["s_a"] = s_a if s_a > 1e-9 else 1.0
    return out


def prepare(drive: Drive, smoothing_m: float = 150.0, b_star: float | None = None,
            require_splits: bool = True) -> Prepared:
    """Run the preprocessing of paper sections 3 and 3.1 on a validated drive.

    With `b_star` given (a trained run applied to new data), the target is corrected with it instead
    of a bias estimated here. `require_splits=False` (inspect) accepts drives too short to split.
    """
    v, a, dt = drive.column("vel"), drive.column("acc"), drive.dt
    s = road_coordinate(v, dt)
    splits = distance_splits(s, drive.official_split)
    warnings: list[str] = []
    if require_splits and b_star is None and (not splits.val.any() or not splits.fit.any() or not splits.monitor.any()):
        raise DataError(
            f"{drive.source}: the drive ({splits.total_km:.2f} km) is too short to split into fit, monitor "
            "and validation segments by distance"
        )
    if b_star is None:
        b_star = estimate_bias(a, v, dt, splits.train)
    acc_bar = a - b_star
    grade = altitude = None
    seg = drive.frame["segment"].to_numpy()
    if drive.has("alt"):
        grade, altitude = grade_by_segment(s, drive.column("alt"), v, seg, smoothing_m)
    prepared = Prepared(
        drive=drive, s=s, grade=grade, altitude=altitude, acc_bar=acc_bar, splits=splits,
        bias=bias_report(a, v, dt, b_star),
        window_inconsistency=window_inconsistency(acc_bar, v, seg, dt), warnings=warnings,
    )
    prepared.scales = normalisation(drive, grade, acc_bar, splits.train, warnings)
    return prepared


def summary(prep: Prepared) -> dict[str, Any]:
    """The preprocessing numbers that `inspect --json` and metrics.json report."""
    d = prep.drive
    v = d.column("vel")
    out: dict[str, Any] = {
        "train_end_km": round(prep.splits.train_end_km, 4),
        "fit_end_km": round(prep.splits.fit_end_km, 4),
        "distance_km": round(prep.splits.total_km, 4),
        "bias_b_star": prep.bias.b_star,
        **{k: v_ for k, v_ in prep.bias.to_dict().items() if k != "b_star"},
        "window_inconsistency_mps2": prep.window_inconsistency,
    }
    if "true_grade" in d.frame.columns and prep.grade is not None:
        moving = v > MOVING_MPS
        err = prep.grade[moving] - d.frame["true_grade"].to_numpy()[moving]
        out["grade_rmse_vs_truth"] = _rms(err)
    if d.truth and "accel_bias_mps2" in d.truth:
        out["bias_true"] = float(d.truth["accel_bias_mps2"])
    return out
