"""Anti-alias filtering, decimation to 20 Hz and the sensor models."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.ndimage import convolve1d
from scipy.signal import lfilter

from phvehicle.datasets.schema import SAMPLE_RATE_HZ
from phvehicle.datasets.simulator.parameters import DECIMATION, GRID_M, INTERNAL_RATE_HZ, Car, Sensors
from phvehicle.datasets.simulator.route import Route

COLUMNS: tuple[str, ...] = (
    "time", "vel", "trq", "brk", "gear", "alt", "acc",
    "true_vel", "true_acc", "true_F_drive", "true_F_road", "true_F_brake", "true_F_grade",
    "true_grade", "true_alt", "true_s",
)
# Fixed decimals per column of drive.csv (two runs with the same seed are byte-identical).
CSV_DECIMALS: dict[str, int] = {
    "time": 2, "vel": 4, "trq": 1, "brk": 1, "alt": 3, "acc": 4,
    "true_vel": 5, "true_acc": 5, "true_F_drive": 3, "true_F_road": 3, "true_F_brake": 3,
    "true_F_grade": 3, "true_grade": 6, "true_alt": 4, "true_s": 3,
}



def antialias_kernel(sigma_s: float) -> np.ndarray:
    """Normalised non-negative Gaussian FIR at 100 Hz (keeps F_road, F_brake >= 0 after filtering)."""
    sig = sigma_s * INTERNAL_RATE_HZ
    half = int(math.ceil(4.0 * sig))
    x = np.arange(-half, half + 1, dtype=np.float64)
    w = np.exp(-0.5 * (x / sig) ** 2)
    return w / w.sum()


def _decimate(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Zero-phase FIR filtering followed by keeping every 5th sample (100 Hz -> 20 Hz)."""
    return convolve1d(x, kernel, mode="nearest")[::DECIMATION]


def _gps_drift(rng: np.random.Generator, n: int, sens: Sensors) -> np.ndarray:
    """Slow GPS altitude error: OU process (time constant tau) smoothed by a first-order filter."""
    dt = 1.0 / SAMPLE_RATE_HZ
    phi = math.exp(-dt / sens.alt_drift_time_constant_s)
    psi = math.exp(-dt / sens.alt_drift_smoothing_s)
    # OU variance chosen so that the smoothed error has std alt_drift_std_m.
    tau, tf = sens.alt_drift_time_constant_s, sens.alt_drift_smoothing_s
    sigma_ou = sens.alt_drift_std_m * math.sqrt((tau + tf) / tau)
    x0 = float(rng.normal(0.0, sigma_ou))
    e = rng.standard_normal(n) * sigma_ou * math.sqrt(1.0 - phi * phi)
    ou, _ = lfilter([1.0], [1.0, -phi], e, zi=[phi * x0])
    y, _ = lfilter([1.0 - psi], [1.0, -psi], ou, zi=[psi * x0])
    return y


def _quantise(x: np.ndarray, step: float) -> np.ndarray:
    return np.round(x / step) * step


def build_frame(rng: np.random.Generator, car: Car, route: Route, hist: dict[str, np.ndarray],
                sens: Sensors) -> tuple[pd.DataFrame, tuple[float, float]]:
    """Filter + decimate the 100 Hz histories into the 20 Hz frame and apply the sensor models.

    Returns the frame and the (max, RMS) of the consistency correction added to true_F_drive [N].
    """
    kern = antialias_kernel(sens.filter_sigma_s)
    lo = {k: _decimate(hist[k], kern) for k in ("v", "a", "F_drive", "F_road", "F_brake", "F_grade", "trq", "brk")}
    s100 = hist["s"]
    grade100 = route.grade[s100.astype(np.int64)]
    alt100 = np.interp(s100, np.arange(route.alt.size) * GRID_M, route.alt)
    grade, alt, s = _decimate(grade100, kern), _decimate(alt100, kern), _decimate(s100, kern)
    gear = hist["gear"][::DECIMATION]
    n = gear.size
    m_eff = np.asarray(car.effective_mass())[gear]
    # Gear changes inside the filter support make filt(M_eff a) differ from M_eff(G_k) filt(a); the
    # difference is booked on the driveline channel so that the 20 Hz balance closes exactly.
    inertial = _decimate(np.asarray(car.effective_mass())[hist["gear"]] * hist["a"], kern)
    correction = m_eff * lo["a"] - inertial
    f_drive = lo["F_drive"] + correction
    v_true = np.maximum(lo["v"], 0.0)
    vel = np.maximum(v_true + rng.normal(0.0, sens.speed_noise_std_mps, n), 0.0)
    vel[v_true <= 0.0] = 0.0  # a wheel-speed sensor reads exactly zero at standstill
    acc = lo["a"] + sens.accel_bias_mps2 + rng.normal(0.0, sens.accel_noise_std_mps2, n)
    alt_meas = alt + _gps_drift(rng, n, sens) + rng.normal(0.0, sens.alt_noise_std_m, n)
    frame = pd.DataFrame({
        "time": np.arange(n) / SAMPLE_RATE_HZ,
        "vel": vel,
        "trq": _quantise(lo["trq"], sens.torque_quantum_Nm),
        "brk": np.maximum(_quantise(lo["brk"], sens.brake_quantum_bar), 0.0),
        "gear": gear.astype(np.int64),
        "alt": alt_meas,
        "acc": acc,
        "true_vel": v_true,
        "true_acc": lo["a"],
        "true_F_drive": f_drive,
        "true_F_road": np.maximum(lo["F_road"], 0.0),
        "true_F_brake": np.maximum(lo["F_brake"], 0.0),
        "true_F_grade": lo["F_grade"],
        "true_grade": grade,
        "true_alt": alt,
        "true_s": s,
    })
    stats = (float(np.max(np.abs(correction))), float(np.sqrt(np.mean(correction**2)))) if n else (0.0, 0.0)
    return frame[list(COLUMNS)], stats
