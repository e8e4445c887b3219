"""Time alignment of the measured acceleration with the speed it should be the derivative of.

A logger that stamps the accelerometer and the speed on different buses, or filters one of them, delays
`acc` against `vel`. The FIR channels see 1.25 s of history: a target delayed by more than that is out of
their reach, and the window inconsistency of section 3.1 grows (docs/diagnostics.md). The delay is the
lag that maximises the correlation of acc_{k+L} with dv/dt_k (a Savitzky-Golay derivative of the speed
over 0.5 s), pooled over the moving samples of every segment; the correction shifts acc by it inside each
segment and drops the samples left without a target.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from phvehicle.datasets.schema import DataError, Drive

MAX_LAG_S = 3.0  # lags searched: +-3 s
MIN_LAG_SAMPLES = 2  # a shorter estimated lag is within the estimate's resolution and is not applied
# and a lag must explain at least this share of the mismatch left at lag 0, (1 - r_0^2) - (1 - r_L^2),
# relative to 1 - r_0^2: a flat correlation peak (a few samples either way within noise) is no delay
MIN_GAIN = 0.10
DERIVATIVE_S = 0.5  # length of the local quadratic that differentiates the speed
MOVING_MPS = 0.5


@dataclass(frozen=True)
class AccLag:
    """The estimated delay of acc behind dv/dt (> 0: acc lags) and whether it was removed."""

    samples: int
    seconds: float
    corr_at_lag: float
    corr_at_zero: float
    applied: bool
    how: str  # "auto" | "off" | "given" | "none: ..." (no accelerometer)

    def to_dict(self) -> dict:
        return asdict(self)


def derivative_window(window_s: float, dt: float, polyorder: int = 2) -> int:
    """The odd number of samples of a Savitzky-Golay window of about `window_s` (at least polyorder + 2, and 5)."""
    return max(5, polyorder + 2, int(round(window_s / dt)) | 1)


def speed_derivative(v: np.ndarray, segment: np.ndarray, dt: float, window_s: float = DERIVATIVE_S,
                     polyorder: int = 2) -> np.ndarray:
    """dv/dt per segment by a centred Savitzky-Golay derivative (a local polynomial of `polyorder` over
    `window_s`; plain gradient on pieces shorter than the window)."""
    from scipy.signal import savgol_filter

    out = np.zeros_like(v)
    win = derivative_window(window_s, dt, polyorder)
    for s in np.unique(segment):
        idx = np.flatnonzero(segment == s)
        x = v[idx]
        out[idx] = savgol_filter(x, win, polyorder, deriv=1, delta=dt) if x.size >= win else (
            np.gradient(x, dt) if x.size > 1 else 0.0)
    return out


def lag_correlations(acc: np.ndarray, dvdt: np.ndarray, segment: np.ndarray, moving: np.ndarray,
                     max_lag: int) -> dict[int, float]:
    """Pearson correlation of acc_{k+L} with dv/dt_k over pairs inside one segment with moving k, per lag L."""
    out: dict[int, float] = {}
    n = acc.size
    for lag in range(-max_lag, max_lag + 1):
        k = np.arange(max(0, -lag), min(n, n - lag))
        k = k[(segment[k] == segment[k + lag]) & moving[k]]
        if k.size < 10:
            continue
        c = np.corrcoef(acc[k + lag], dvdt[k])[0, 1]
        if np.isfinite(c):
            out[lag] = float(c)
    return out


def estimate_acc_lag(drive: Drive, max_lag_s: float = MAX_LAG_S) -> AccLag:
    """The lag L (samples) maximising corr(acc_{k+L}, dv/dt_k); not yet applied."""
    v, a, seg, dt = drive.column("vel"), drive.column("acc"), drive.frame["segment"].to_numpy(), drive.dt
    corr = lag_correlations(a, speed_derivative(v, seg, dt), seg, v > MOVING_MPS, int(round(max_lag_s / dt)))
    if not corr:
        return AccLag(0, 0.0, float("nan"), float("nan"), False, "auto")
    best = max(corr, key=lambda L: corr[L])
    return AccLag(int(best), best * dt, corr[best], corr.get(0, float("nan")), False, "auto")


def shift_acc(drive: Drive, lag: int) -> Drive:
    """acc_k <- acc_{k+lag} inside each segment; the |lag| samples per segment left without a target are dropped."""
    if lag == 0:
        return drive
    frame = drive.frame
    seg = frame["segment"].to_numpy()
    n = len(frame)
    src = np.arange(n) + lag
    ok = (src >= 0) & (src < n)
    ok[ok] = seg[src[ok]] == seg[ok]
    acc = frame["acc"].to_numpy()
    out = frame.loc[ok].copy()
    out["acc"] = acc[src[ok]]
    out = out.reset_index(drop=True)
    if len(out) == 0:
        raise DataError(f"{drive.source}: shifting 'acc' by {lag} samples leaves no sample")
    note = (f"column 'acc': shifted {lag * drive.dt:+.2f} s ({lag:+d} samples) to align it with dv/dt; "
            f"{n - len(out)} samples at segment ends dropped")
    split = int(ok[:drive.official_split].sum()) if drive.official_split is not None else None
    changes = {"frame": out, "notes": [*drive.notes, note], "official_split": split}
    if getattr(drive, "trips", None):  # per-file row ranges follow the dropped rows
        changes["trips"] = [replace(t, start=int(ok[:t.start].sum()), stop=int(ok[:t.stop].sum())) for t in drive.trips]
    return replace(drive, **changes)


def align_acc(drive: Drive, how: str = "auto") -> tuple[Drive, AccLag]:
    """Estimate the lag of acc behind dv/dt and, per `how`, remove it: "auto" when at least
    MIN_LAG_SAMPLES and it removes at least MIN_GAIN of the mismatch 1 - r^2, "off" never, or a number of
    seconds given by the user."""
    if drive.acc_derived:  # acc is dv/dt of the speed itself: no delay (check_options refuses a given one)
        return drive, AccLag(0, 0.0, float("nan"), float("nan"), False, "none: acc derived from the speed")
    est = estimate_acc_lag(drive)
    if how == "off":
        return drive, replace(est, how="off")
    if how == "auto":
        gain = ((1 - est.corr_at_zero ** 2) - (1 - est.corr_at_lag ** 2)) / max(1 - est.corr_at_zero ** 2, 1e-12)
        lag = est.samples if abs(est.samples) >= MIN_LAG_SAMPLES and gain >= MIN_GAIN else 0
        return shift_acc(drive, lag), replace(est, applied=lag != 0, how="auto")
    try:
        seconds = float(how)
    except ValueError:
        raise DataError(f"--acc-lag must be 'auto', 'off' or seconds, got {how!r}") from None
    lag = int(round(seconds / drive.dt))
    return shift_acc(drive, lag), replace(est, samples=lag, seconds=lag * drive.dt, applied=lag != 0, how="given")
