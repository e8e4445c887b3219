"""Stage-1 experiment: how much of the backbone's error at gear changes an engine-inertia term would explain.

In gear the engine turns at omega_e = v i_G / r and takes J_e d(omega_e)/dt of its own torque to change
speed; at a shift omega_e jumps from one gear's value to the next within the clutch's engagement, and the
engine's rotating storage (1/2 J_e omega_e^2) pours into the car or draws from it. The wheel force of that
exchange is F = -J_e (i_G / r) d(omega_e)/dt, which the torque command does not carry. With a logged rpm
the term is observable. This script fits the default robust stage 1, then a non-negative kernel of
`--taps` samples per gear on -d(omega_e)/dt (backward difference of the rpm on the grid, the tap's own
gear) to the backbone's training error by scipy's NNLS, and prints the structured FIR's RMSE without and
with it, overall and on the windows whose history spans a gear change, and the J_e each gear's kernel sum
implies (kernel sum x M / (i_G / r), i_G / r from the derived ratios). A two-step fit: a lower bound on
what a channel fitted jointly with the backbone would give.

    PYTHONPATH=. python benchmarks/engine_inertia.py DRIVE.csv --mass M --columns '...,rpm=<engine speed>' [--taps 10]
"""

from __future__ import annotations

import math

import numpy as np


def inertia_columns(rpm: np.ndarray, gear: np.ndarray, ends: np.ndarray, gears: list[int], taps: int,
                    dt: float) -> np.ndarray:
    """[len(ends), len(gears) x taps]: -d(omega_e)/dt at ends - j, in the gear of that sample."""
    rate = np.zeros_like(rpm)
    rate[1:] = np.diff(rpm) * 2.0 * math.pi / 60.0 / dt
    return np.stack([-rate[ends - j] * (gear[ends - j] == g) for g in gears for j in range(taps)], axis=1)


def main() -> None:
    from scipy.optimize import nnls

    from common import log_setup
    from gap_by_regime import gear_change_in_history

    from phvehicle.training import pipeline
    from phvehicle.training.regressors import backbone_regressors

    args, s, cfg = log_setup(__doc__, lambda ap: ap.add_argument("--taps", type=int, default=10))
    drive = s.prep.drive
    if drive.gear_source != "rpm":
        raise SystemExit(f"{args.data}: needs gears derived from an rpm column (--columns rpm=...)")
    values, _ = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
    series = s.prep.series()
    rpm = drive.frame["rpm"].to_numpy()
    gear = np.rint(np.ravel(series["gear"])).astype(int)
    gears = sorted(drive.gear_ratios)
    sets = {}
    for name in ("train", "val"):
        e = getattr(s.ends, name)
        reg = backbone_regressors(s.spec, s.prep.scales, series, e)
        shift = gear_change_in_history(gear, e, s.spec.n_h)
        sets[name] = (reg.phi @ reg.pack(values) + reg.fixed, s.prep.acc_bar[e],
                      inertia_columns(rpm, gear, e, gears, args.taps, drive.dt), shift)
    a_fir, y, x, _ = sets["train"]
    kernel, _ = nnls(x, y - a_fir)
    rms = lambda r: float(np.sqrt(np.mean(r ** 2)))  # noqa: E731
    for name, (a_fir, y, x, shift) in sets.items():
        print(f"{args.data}: {name}: structured FIR {rms(a_fir - y):.4f} -> {rms(a_fir + x @ kernel - y):.4f} m/s^2; "
              f"windows with a gear change ({shift.mean():.1%}) {rms((a_fir - y)[shift]):.3f} -> "
              f"{rms((a_fir + x @ kernel - y)[shift]):.3f}")
    for g, k in zip(gears, kernel.reshape(len(gears), args.taps).sum(axis=1)):
        per = drive.gear_ratios[g] * 2.0 * math.pi / 60.0  # i_G / r in rad/s per m/s
        print(f"  gear {g}: kernel sum {k:.5f} (m/s^2 per rad/s^2), J_e = {k * args.mass / per:.4f} kg m^2")


if __name__ == "__main__":
    main()
