"""The report figures (paper section 5, Figs. 2-4, plus diagnostics) drawn from a `PlotData`.

Every figure is a PNG written atomically into one folder. Colours are fixed across figures:
measured = grey/black, proposed model = red, structured FIR baseline = blue, black box = green dashed.

The figures are rendered with matplotlib's Agg renderer through `matplotlib.figure.Figure` objects (no
pyplot state, nothing to close globally, no display needed) under matplotlib's default style, and the
PNG metadata carries no software/version string, so two runs on the same data give identical bytes.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable, Iterable

import matplotlib

if "matplotlib.pyplot" not in sys.modules:  # never switch the backend of a caller who already uses pyplot
    matplotlib.use("Agg")

import matplotlib.style
import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator
from scipy.signal import welch

from phvehicle.atomic import atomic_open
from phvehicle.report.plotdata import PlotData

__all__ = ["make_figures", "transient_window", "asd", "white_noise_asd", "FIGURES", "COLORS"]

DPI = 110
MAX_POINTS = 6000  # full-segment traces are decimated to at most this many points
NPERSEG = 1024

COLORS = {
    "meas": "0.35",
    "meas_dark": "black",
    "proposed": "tab:red",
    "fir": "tab:blue",
    "bb": "tab:green",
    "free": "tab:purple",
    "noise": "0.55",
    "K": "tab:blue",
    "U": "tab:orange",
    "H": "black",
}
def stage_titles(pd: PlotData) -> dict[str, str]:
    """Training-curve titles with the run's own split distances."""
    if pd.fit_end_km is None or pd.train_end_km is None:
        return {"select": "epoch selection (fit, monitor)", "final": "final residual (official training segment)",
                "blackbox": "black-box baseline"}
    fit, train = pd.fit_end_km, pd.train_end_km
    return {"select": f"epoch selection (fit 0-{fit:.1f} km, monitor {fit:.1f}-{train:.1f} km)",
            "final": f"final residual (0-{train:.1f} km)", "blackbox": "black-box baseline"}

_RC = {
    "figure.dpi": DPI,
    "savefig.dpi": DPI,
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.titley": 1.0,  # fixed title position: skips the costly automatic title placement
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.6,
    "legend.framealpha": 0.85,
    "path.simplify": True,
    "agg.path.chunksize": 10000,
}


# ----------------------------------------------------------------------------------------- helpers


def asd(x: np.ndarray, dt: float, nperseg: int = NPERSEG) -> tuple[np.ndarray, np.ndarray]:
    """One-sided amplitude spectral density sqrt(PSD) by Welch's method at fs = 1/dt.

    Returns (f [Hz], ASD [units/sqrt(Hz)]) without the DC bin. Non-finite samples are dropped.
    White noise of std sigma has ASD sigma * sqrt(2 * dt) (see `white_noise_asd`).
    """
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) < 8:
        return np.empty(0), np.empty(0)
    nper = int(min(nperseg, len(x)))
    f, pxx = welch(x, fs=1.0 / dt, nperseg=nper, detrend="constant", scaling="density")
    return f[1:], np.sqrt(pxx[1:])


def white_noise_asd(sigma: float, dt: float) -> float:
    """ASD of white noise of std sigma sampled at fs = 1/dt, one-sided: sigma * sqrt(2 / fs)."""
    return float(sigma) * math.sqrt(2.0 * dt)


def transient_window(pd: PlotData, seconds: float = 30.0) -> slice:
    """The `seconds`-long validation window with the largest variance of the measured acceleration.

    Windows that straddle a time gap (> 1.5 dt), or that contain standstill (v < `min_speed`, where the
    model is not fitted and static friction holds the car), are avoided when another window exists;
    ties go to the earliest window. The whole record is returned when it is shorter than `seconds`.
    """
    a = np.nan_to_num(np.asarray(pd.a_meas, dtype=float))
    n = len(a)
    w = max(2, int(round(seconds / pd.dt)))
    if n <= w:
        return slice(0, n)
    x = a - a.mean()
    c1 = np.concatenate(([0.0], np.cumsum(x)))
    c2 = np.concatenate(([0.0], np.cumsum(x * x)))
    s1 = c1[w:] - c1[:-w]
    s2 = c2[w:] - c2[:-w]
    var = s2 / w - (s1 / w) ** 2  # variance of window starting at i, i = 0 .. n - w
    t = np.asarray(pd.t, dtype=float)
    if len(t) == n and n > 1:
        gap = np.concatenate(([0], (np.diff(t) > 1.5 * pd.dt).astype(int)))  # gap[j]: jump between j-1 and j
        cg = np.cumsum(gap)
        gaps_in = cg[w - 1:] - cg[:n - w + 1]  # jumps strictly inside window [i, i + w)
        if np.any(gaps_in == 0):
            var = np.where(gaps_in == 0, var, -np.inf)
    v = np.asarray(pd.v, dtype=float)
    if len(v) == n:
        cs = np.concatenate(([0], np.cumsum(v < pd.min_speed)))
        stopped = cs[w:] - cs[:-w]  # standstill samples inside window [i, i + w)
        if np.any((stopped == 0) & np.isfinite(var)):
            var = np.where(stopped == 0, var, -np.inf)
    i = int(np.argmax(var))
    return slice(i, i + w)


def _stride(n: int, max_points: int = MAX_POINTS) -> slice:
    return slice(None, None, max(1, int(math.ceil(n / max_points))))


def _rmse(pred: np.ndarray | None, target: np.ndarray) -> float:
    if pred is None:
        return float("nan")
    e = np.asarray(pred, dtype=float) - np.asarray(target, dtype=float)
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")


def _rmse_label(name: str, pred: np.ndarray | None, target: np.ndarray, v: np.ndarray, min_speed: float) -> str:
    """Legend label with the RMSE over the moving samples (v >= the run's min_speed_mps), as in metrics.json."""
    if pred is not None and len(v) == len(target):
        moving = np.asarray(v) >= min_speed
        pred, target = np.asarray(pred)[moving], np.asarray(target)[moving]
    r = _rmse(pred, target)
    return f"{name}: RMSE {r:.4f}" if np.isfinite(r) else name


def _figure(w: float, h: float, *, left: float = 0.75, right: float = 0.2, top: float = 0.4, bottom: float = 0.5,
            hspace: float = 0.35, wspace: float = 0.3) -> Figure:
    """A figure of w x h inches with fixed margins [inches]; no layout engine (it would cost a second draw)."""
    fig = Figure(figsize=(w, h), dpi=DPI)
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        hspace=hspace, wspace=wspace)
    return fig


def _save(fig: Figure, path: Path) -> Path:
    """Write `fig` to `path` atomically (temp file in the same folder, then os.replace)."""
    try:
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format="png", dpi=DPI, metadata={"Software": None})
    finally:
        fig.clear()
    return path


def _note(ax, text: str, loc: str = "upper left", **kw) -> None:
    xy = {"upper left": (0.01, 0.97, "left", "top"), "upper right": (0.99, 0.97, "right", "top"),
          "lower left": (0.01, 0.03, "left", "bottom"), "lower right": (0.99, 0.03, "right", "bottom"),
          "center": (0.5, 0.5, "center", "center")}[loc]
    ax.text(xy[0], xy[1], text, transform=ax.transAxes, ha=xy[2], va=xy[3], fontsize=8,
            bbox=dict(boxstyle="round,pad=0.3", fc="white", ec="0.7", alpha=0.9), **kw)


# ----------------------------------------------------------------------------------------- figures


def fig_transient(pd: PlotData) -> Figure:
    """Fig. 3: measured vs predicted acceleration over the most dynamic ~30 s, and the speed."""
    sl = transient_window(pd)
    t = np.asarray(pd.t)[sl]
    fig = _figure(9.6, 4.6, right=2.45, hspace=0.08)
    ax, axv = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    if pd.noise_std is not None and np.isfinite(pd.noise_std):
        s = float(pd.noise_std)
        ax.axhspan(-s, s, color=COLORS["noise"], alpha=0.3, lw=0, label=f"noise ±σ: σ = {s:.3f}")
    ax.plot(t, pd.a_meas[sl], color=COLORS["meas_dark"], lw=1.6, alpha=0.55, label="measured $\\bar a$")
    ax.plot(t, pd.a_fir[sl], color=COLORS["fir"], lw=1.0, label=_rmse_label("structured FIR", pd.a_fir, pd.a_meas, pd.v, pd.min_speed))
    if pd.a_bb is not None:
        ax.plot(t, pd.a_bb[sl], color=COLORS["bb"], lw=1.0, ls="--",
                label=_rmse_label("black box", pd.a_bb, pd.a_meas, pd.v, pd.min_speed))
    ax.plot(t, pd.a_hat[sl], color=COLORS["proposed"], lw=1.3, label=_rmse_label("proposed", pd.a_hat, pd.a_meas, pd.v, pd.min_speed))
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel("acceleration [m/s²]")
    ax.set_title(f"Validation transient {t[0]:.0f}–{t[-1]:.0f} s (max. acceleration variance): "
                 "proposed (red) vs measured (black)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), title=f"validation RMSE, v ≥ {pd.min_speed:g} m/s [m/s²]", title_fontsize=8,
              borderaxespad=0.0)
    if pd.noise_std is None:
        ax.text(1.02, 0.02, "noise level unknown", transform=ax.transAxes, fontsize=8, va="bottom")
    axv.plot(t, pd.v[sl], color=COLORS["meas_dark"], lw=1.2)
    axv.set_ylabel("speed [m/s]")
    axv.set_xlabel("time [s]")
    axv.set_xlim(t[0], t[-1])
    return fig


def fig_asd(pd: PlotData) -> Figure:
    """Fig. 4: amplitude spectral density of measured, predicted and noise level."""
    fig = _figure(6.4, 4.4, left=0.8, top=0.55)
    ax = fig.subplots()
    series = [("measured $\\bar a$", pd.a_meas, dict(color=COLORS["meas_dark"], lw=1.6, alpha=0.6)),
              ("structured FIR", pd.a_fir, dict(color=COLORS["fir"], lw=1.0))]
    if pd.a_bb is not None:
        series.append(("black box", pd.a_bb, dict(color=COLORS["bb"], lw=1.0, ls="--")))
    series.append(("proposed", pd.a_hat, dict(color=COLORS["proposed"], lw=1.2)))
    for label, x, style in series:
        f, a = asd(x, pd.dt)
        if len(f):
            ax.loglog(f, a, label=label, **style)
    if pd.noise_std is not None and np.isfinite(pd.noise_std) and pd.noise_std > 0:
        lvl = white_noise_asd(pd.noise_std, pd.dt)
        ax.axhline(lvl, color="0.25", lw=1.3, ls=(0, (4, 2)), zorder=1,
                   label=f"white noise σ = {pd.noise_std:.3f} m/s²\n(σ·√(2Δt) = {lvl:.2g} m/s²/√Hz)")
    else:
        _note(ax, "noise level unknown", "lower left")
    ax.set_xlim(right=0.5 / pd.dt)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("ASD [m/s²/√Hz]")
    ax.set_title(f"Acceleration ASD over validation (Welch, fs = {1 / pd.dt:.0f} Hz):\n"
                 "models should track measured until it meets the noise floor", fontsize=9.5)
    ax.legend(loc="upper right")
    return fig


def fig_energy(pd: PlotData) -> Figure:
    """Fig. 2: mechanical storage K, U and H = K + U over validation [kJ]."""
    fig = _figure(8.4, 3.8, right=1.6)
    ax = fig.subplots()
    st = _stride(len(pd.t))
    t = np.asarray(pd.t)[st]
    ax.plot(t, np.asarray(pd.K)[st] / 1e3, color=COLORS["K"], lw=1.1, label="kinetic $K$")
    if pd.U is not None:
        U = np.asarray(pd.U)
        H = np.asarray(pd.H) if pd.H is not None else np.asarray(pd.K) + U
        ax.plot(t, U[st] / 1e3, color=COLORS["U"], lw=1.1, label="potential $U$")
        ax.plot(t, H[st] / 1e3, color=COLORS["H"], lw=1.3, label="total $H = K + U$")
        ax.set_title("Mechanical storage over validation: how H splits between K and U")
    else:
        if pd.H is not None:
            ax.plot(t, np.asarray(pd.H)[st] / 1e3, color=COLORS["H"], lw=1.3, label="total $H$")
        ax.set_title("Kinetic energy over validation")
        ax.text(1.02, 0.0, "no absolute altitude:\nU not available\n(local_window grade)", transform=ax.transAxes,
                fontsize=8, va="bottom", ha="left", color="0.2")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("energy [kJ]")
    ax.set_xlim(t[0], t[-1])
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    return fig


def fig_forces(pd: PlotData) -> Figure:
    """Force-channel decomposition over the transient window and the momentum balance [N]."""
    sl = transient_window(pd)
    t = np.asarray(pd.t)[sl]
    M = float(pd.mass)
    fig = _figure(8.0, 5.4, hspace=0.3)
    ax, axs = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    from phvehicle.models.registry import kinds  # the channels' signs and styles

    total = np.zeros(len(t))
    present = []
    for k in kinds():
        F = pd.forces.get(k.name)
        if F is None:
            continue
        y = k.sign * np.asarray(F, dtype=float)[sl]
        total += np.nan_to_num(y)
        present.append(k.name)
        ax.plot(t, y, color=k.color, ls=k.linestyle, lw=1.1, label=k.plot_label())
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_ylabel("force [N]")
    ax.set_title("Force channels (signed as they enter $M\\hat a$): drive supplies, road and brake dissipate")
    ax.legend(loc="best", ncol=3)
    missing = [k.name for k in kinds() if k.name not in present]
    if missing:
        _note(ax, "channel(s) not in the model: " + ", ".join(missing), "lower right")

    ma_hat = M * np.asarray(pd.a_hat, dtype=float)[sl]
    axs.plot(t, M * np.asarray(pd.a_meas)[sl], color=COLORS["meas_dark"], lw=2.4, alpha=0.4,
             label="$M\\bar a$ measured")
    gap = float(np.nanmax(np.abs(total - ma_hat))) if len(t) else float("nan")
    differs = np.isfinite(gap) and gap > 1e-3 * max(1.0, float(np.nanmax(np.abs(ma_hat))))
    axs.plot(t, total, color=COLORS["proposed"], lw=1.3, label="Σ channels" + ("" if differs else " $= M\\hat a$"))
    if differs:
        axs.plot(t, ma_hat, color="darkred", lw=1.0, ls=":", label="$M\\hat a$ (model output)")
    _note(axs, f"max |Σ − $M\\hat a$| = {gap:.3g} N", "lower right")
    axs.axhline(0.0, color="0.5", lw=0.6)
    axs.set_ylabel("force [N]")
    axs.set_xlabel("time [s]")
    axs.set_title(f"Momentum balance (M = {M:.0f} kg): sum of channels vs measured", fontsize=9.5)
    axs.legend(loc="best")
    axs.set_xlim(t[0], t[-1])
    return fig


def fig_kernels(pd: PlotData) -> Figure:
    """Driveline FIR kernel per gear and brake kernel vs lag (0 = newest sample)."""
    fig = _figure(8.0, 3.6, wspace=0.35)
    ax, axb = fig.subplots(1, 2, gridspec_kw={"width_ratios": [3, 2]})
    gears = sorted(pd.kernels)
    cmap = matplotlib.colormaps["viridis"]
    for j, g in enumerate(gears):
        h = np.asarray(pd.kernels[g], dtype=float)
        lag = (len(h) - 1 - np.arange(len(h))) * pd.dt
        c = cmap(j / max(1, len(gears) - 1) * 0.9)
        ax.plot(lag, h, color=c, lw=1.3, marker="o", ms=2.5, label=f"gear {g} (Σ {h.sum():.3g})")
    if not gears:
        _note(ax, "no driveline kernels", "center")
    ax.axhline(0.0, color="0.5", lw=0.6)
    ax.set_xlabel("lag [s] (0 = newest sample)")
    ax.set_ylabel("tap [m/s² per unit command]")
    ax.set_title("Driveline FIR kernel per gear (Σ = static gain)", fontsize=9.5)
    if gears:
        ax.legend(loc="best", ncol=2 if len(gears) > 4 else 1, fontsize=7)
    if pd.brake_kernel is not None:
        hb = np.asarray(pd.brake_kernel, dtype=float)
        lag = (len(hb) - 1 - np.arange(len(hb))) * pd.dt
        axb.plot(lag, hb, color="tab:orange", lw=1.3, marker="o", ms=2.5, label=f"brake (Σ {hb.sum():.3g})")
        axb.legend(loc="best", fontsize=7)
    else:
        _note(axb, "no brake kernel", "center")
        axb.set_xticks([])
        axb.set_yticks([])
    axb.axhline(0.0, color="0.5", lw=0.6)
    axb.set_xlabel("lag [s] (0 = newest sample)")
    axb.set_ylabel("tap [m/s² per unit command]")
    axb.set_title("Brake FIR kernel (enters as $-F_\\mathrm{brake}$)", fontsize=9.5)
    return fig


def fig_velocity(pd: PlotData) -> Figure:
    """Speed from integrating predicted and measured acceleration vs the measured speed."""
    fig = _figure(7.6, 4.3, bottom=0.85)
    ax = fig.subplots()
    st = _stride(len(pd.t))
    t = np.asarray(pd.t)[st]
    ax.plot(t, np.asarray(pd.v)[st], color=COLORS["meas_dark"], lw=1.4, label="measured $v$")
    ax.plot(t, np.asarray(pd.v_int_meas)[st], color=COLORS["meas"], lw=1.0, ls="--", label="∫ measured $\\bar a$")
    ax.plot(t, np.asarray(pd.v_int_hat)[st], color=COLORS["proposed"], lw=1.1, label="∫ proposed $\\hat a$")
    if pd.v_free is not None:
        ax.plot(t, np.asarray(pd.v_free)[st], color=COLORS["free"], lw=1.0, ls="-.", label="free-run model")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_xlim(t[0], t[-1])
    ax.set_title("Speed from integrated acceleration over validation: drift, not shape, is the caveat")
    ax.legend(loc="best")
    v = np.asarray(pd.v, dtype=float)
    runs = (("∫ā", pd.v_int_meas), ("∫â", pd.v_int_hat), ("free run", pd.v_free))
    drift = [f"{name} {(np.asarray(x, dtype=float)[-1] - v[-1]):+.2f} m/s" for name, x in runs if x is not None]
    fig.text(0.01, 0.005, "Open-loop integration accumulates any low-frequency acceleration bias, so the full-horizon "
             "speed is treated with caution (paper §6).\nFinal error vs measured v: " + ", ".join(drift),
             fontsize=7.5, color="0.25", ha="left", va="bottom")
    return fig


def fig_training(pd: PlotData) -> Figure:
    """Train and monitor loss per epoch for each training stage (log scale)."""
    order = ["select", "final", "blackbox"]
    stages = [s for s in order if s in pd.history] + sorted(s for s in pd.history if s not in order)
    stages = [s for s in stages if any(len(pd.history[s].get(k, []) or []) for k in ("train", "monitor"))]
    ncol = max(1, len(stages))
    fig = _figure(min(max(6.0, 3.7 * ncol), 11.0), 3.4, top=0.6, wspace=0.38)
    axes = np.atleast_1d(fig.subplots(1, ncol, squeeze=False)[0])
    if not stages:
        _note(axes[0], "no training history", "center")
        axes[0].set_xlabel("epoch")
        axes[0].set_ylabel("normalised loss [-]")
        return fig
    for ax, s in zip(axes, stages):
        h = pd.history[s]
        for key, color, label in (("train", COLORS["meas_dark"], "train"), ("monitor", COLORS["proposed"], "monitor")):
            y = np.asarray(h.get(key, []) or [], dtype=float)
            if len(y) == 0:
                continue
            y = np.where(y > 0, y, np.nan)
            ax.plot(np.arange(1, len(y) + 1), y, color=color, lw=1.2, label=label)
        if s == "select" and pd.selected_epoch > 0:
            ax.axvline(pd.selected_epoch, color="0.3", ls="--", lw=1.0, label=f"selected epoch {pd.selected_epoch}")
        if np.any(np.isfinite(ax.get_lines()[0].get_ydata())):
            ax.set_yscale("log")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("epoch")
        ax.set_ylabel("normalised loss [-]")
        ax.set_title(stage_titles(pd).get(s, s), fontsize=9)
        ax.legend(loc="upper right")
    fig.suptitle("Training curves: the monitor-loss minimum sets the final epoch count", fontsize=10)
    return fig


FIGURES: dict[str, Callable[[PlotData], Figure]] = {
    "transient": fig_transient,
    "asd": fig_asd,
    "energy": fig_energy,
    "forces": fig_forces,
    "kernels": fig_kernels,
    "velocity": fig_velocity,
    "training": fig_training,
}


def make_figures(pd: PlotData, folder: Path, only: Iterable[str] | None = None) -> dict[str, Path]:
    """Write every figure as PNG into folder (created if needed); returns name -> path.

    `only` restricts the output to some of the names of `FIGURES` (default: all of them).
    """
    if len(pd.t) < 2:
        raise ValueError(f"PlotData has {len(pd.t)} validation samples; at least 2 are needed for the figures")
    names = list(FIGURES) if only is None else list(only)
    unknown = [n for n in names if n not in FIGURES]
    if unknown:
        raise ValueError(f"unknown figure(s) {unknown}; known: {list(FIGURES)}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    with matplotlib.style.context("default"), matplotlib.rc_context(_RC):
        for name in names:
            out[name] = _save(FIGURES[name](pd), folder / f"{name}.png")
    return out
