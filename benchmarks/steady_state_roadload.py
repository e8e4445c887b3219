"""A model-free road-load check: A + C v^2 from quasi-steady driving, with a stated drive gain.

On samples where the car neither accelerates nor brakes much (|dv/dt| < 0.1 m/s^2, a positive command,
v > 3 m/s), the momentum balance (eq. 18) without the FIR, the brake or the residual reads

    F_road(v) = k u - M dv/dt - M g h'(s),

with k the drive gain in N per command unit taken from the car's data sheet (for the BMW i3,
9.67 / 0.34 m x 0.95 = 27.0 N per N m). A least-squares fit of A + C v^2 on those samples, per trip and
pooled, tells whether a log's road load can reach a physics range at all, independently of phvehicle's
identification. It reads the log with phvehicle's loader (units, rates and absent channels as `fit`).

    PYTHONPATH=. python benchmarks/steady_state_roadload.py ../shared/data/real/bmw_i3 --mass 1440 \
        --gain 27.0 --physics 90:170,0.35:0.45 --out /tmp/steady_i3.png --columns 'time=Time [s],...'
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

G = 9.81
STEADY_ACCEL = 0.1  # m/s^2: |dv/dt| below this is quasi-steady
MIN_SPEED = 3.0  # m/s
SMOOTH_S = 1.5  # Savitzky-Golay window for v and dv/dt
GRADE_SMOOTH_M = 200.0  # altitude smoothed over this distance before differentiating (GNSS altitude noise)


def trip_samples(frame, dt: float, mass: float, gain: float) -> tuple[np.ndarray, np.ndarray]:
    """(v, F_road) on the quasi-steady samples of one trip."""
    v = frame["vel"].to_numpy(float)
    u = frame["trq"].to_numpy(float)
    n = max(5, int(round(SMOOTH_S / dt)) | 1)
    if v.size <= n:
        return np.zeros(0), np.zeros(0)
    vs = savgol_filter(v, n, 2)
    a = savgol_filter(v, n, 2, deriv=1, delta=dt)
    grade = np.zeros_like(v)
    if "alt" in frame.columns:
        s = np.cumsum(np.maximum(vs, 0.0) * dt)
        grid = np.arange(s[0], s[-1], 1.0)
        if grid.size > 2 * GRADE_SMOOTH_M:
            h = np.interp(grid, s, frame["alt"].to_numpy(float))
            w = int(GRADE_SMOOTH_M) | 1
            grade = np.interp(s, grid, savgol_filter(h, w, 1, deriv=1))
    force = gain * u - mass * a - mass * G * grade
    keep = (np.abs(a) < STEADY_ACCEL) & (u > 0) & (vs > MIN_SPEED)
    return vs[keep], force[keep]


def fit_ac(v: np.ndarray, f: np.ndarray) -> tuple[float, float]:
    """A [N] and C [N/(m/s)^2] of F = A + C v^2 by least squares."""
    (a, c), *_ = np.linalg.lstsq(np.c_[np.ones_like(v), v ** 2], f, rcond=None)
    return float(a), float(c)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--columns", default=None)
    ap.add_argument("--mass", type=float, required=True)
    ap.add_argument("--gain", type=float, required=True, help="drive gain in N per command unit (data sheet)")
    ap.add_argument("--physics", default=None, help="A_lo:A_hi,C_lo:C_hi drawn on the figure")
    ap.add_argument("--out", default=None, help="figure path (PNG)")
    args = ap.parse_args()

    from phvehicle.datasets.columns import parse_column_map
    from phvehicle.datasets.io import load_drive

    drive = load_drive(args.data, parse_column_map(args.columns))
    rows, vs, fs = [], [], []
    for trip in drive.trips:
        v, f = trip_samples(drive.frame.iloc[trip.start:trip.stop], drive.dt, args.mass, args.gain)
        if v.size < 50:
            continue
        rows.append((trip.name, v.size, float(v.max()), *fit_ac(v, f)))
        vs.append(v)
        fs.append(f)
    v, f = np.concatenate(vs), np.concatenate(fs)
    rows.append(("pooled", v.size, float(v.max()), *fit_ac(v, f)))
    print("| trip | steady samples | v max [m/s] | A [N] | C [N/(m/s)^2] |\n|---|---|---|---|---|")
    for name, n, vmax, a, c in rows:
        print(f"| {name} | {n} | {vmax:.1f} | {a:.0f} | {c:.3f} |")
    edges = np.arange(0.0, v.max() + 4.0, 4.0)
    print("\n| speed bin [m/s] | samples | median F_road [N] |\n|---|---|---|")
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (v > lo) & (v <= hi)
        if m.sum() >= 20:
            print(f"| {lo:.0f}-{hi:.0f} | {int(m.sum())} | {np.median(f[m]):.0f} |")
    if args.out:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 4.5))
        ax.plot(v, f, ".", ms=1, alpha=0.2, color="0.5", label="quasi-steady samples")
        mid = 0.5 * (edges[:-1] + edges[1:])
        med = [np.median(f[(v > lo) & (v <= hi)]) if np.sum((v > lo) & (v <= hi)) >= 20 else np.nan
               for lo, hi in zip(edges[:-1], edges[1:])]
        ax.plot(mid, med, "o", color="k", label="median per 4 m/s")
        x = np.linspace(0, v.max(), 100)
        a, c = rows[-1][3], rows[-1][4]
        ax.plot(x, a + c * x ** 2, "C0", label=f"fit: A {a:.0f} N, C {c:.3f}")
        if args.physics:
            (a0, a1), (c0, c1) = [tuple(map(float, p.split(":"))) for p in args.physics.split(",")]
            ax.fill_between(x, a0 + c0 * x ** 2, a1 + c1 * x ** 2, color="C1", alpha=0.25, label="physics range")
        ax.set(xlabel="speed [m/s]", ylabel="k u - M dv/dt - M g h' [N]", ylim=(np.percentile(f, 1), np.percentile(f, 99)),
               title=f"{Path(args.data).name}: steady-state road load, k = {args.gain:g} N per unit")
        ax.legend(loc="upper left", fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out, dpi=120)
        print(f"\nfigure: {args.out}")


if __name__ == "__main__":
    main()
