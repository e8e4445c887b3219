"""Stage-1 experiment: the drive kernel chosen by the newest gear (eq. 29) against per-tap gear gating.

Eq. (29) selects one kernel by the gear of the newest sample, F_drive = M (w_d^(G_k))^T T~_k^[n_h], so for
n_h samples after a shift the previous gear's torque history is weighted by the new gear's kernel. Gating
each tap by its own gear, F_drive = M sum_j sum_G w_d,j^(G) [G_(k-j) = G] T~_(k-j), passes every torque
sample through the ratio it was transmitted with (and a shift's neutral samples through the zero kernel).
Both are linear in the same parameters; this script fits the default robust stage 1 both ways on the
training windows and prints the backbone's RMSE on the training and validation windows, with A and C.

    PYTHONPATH=. python benchmarks/gear_schedule.py DRIVE.csv --mass 1500 [--columns MAP]
"""

from __future__ import annotations

import dataclasses

import numpy as np


def per_tap_windows(spec):
    from phvehicle.models import registry

    return {**registry._drive_windows(spec), "gear": spec.n_h}


def per_tap_regressors(spec, w, scales):
    """`registry._drive_regressors` with the gear of every tap instead of the newest."""
    from phvehicle.models import registry

    gear = np.rint(w["gear"][:, :, 0])
    pieces = [("wd", w[spec.drive.input][:, :, 0])] + registry._drive_extensions(spec, w)
    return [(f"{prefix}_g{g}", x / scales["trq_scale"] * (gear == g)) for prefix, x in pieces for g in spec.drive.gears], None


def main() -> None:
    from common import log_setup

    from phvehicle.models import registry
    from phvehicle.training import pipeline
    from phvehicle.training.regressors import backbone_regressors

    args, s, cfg = log_setup(__doc__)
    if len(s.spec.drive.gears) < 2:
        raise SystemExit(f"{args.data}: one gear, nothing to compare")
    newest = registry.kind("drive")
    per_tap = dataclasses.replace(newest, regressor_windows=per_tap_windows, regressors=per_tap_regressors)
    series = s.prep.series()
    try:
        for label, k in (("newest gear (eq. 29)", newest), ("per-tap gear", per_tap)):
            registry._KINDS["drive"] = k
            values, _ = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
            rmse = {}
            for name, e in (("train", s.ends.train), ("val", s.ends.val)):
                reg = backbone_regressors(s.spec, s.prep.scales, series, e)
                rmse[name] = float(np.sqrt(np.mean((reg.phi @ reg.pack(values) + reg.fixed - s.prep.acc_bar[e]) ** 2)))
            a = args.mass * float(values["c0"][0])
            c = args.mass * float(values["c2"][0]) / s.prep.scales["v_scale"] ** 2
            print(f"{args.data}: {label}: structured FIR RMSE train {rmse['train']:.4f}, validation {rmse['val']:.4f} m/s^2; "
                  f"A {a:.1f} N, C {c:.3f} N/(m/s)^2", flush=True)
    finally:
        registry._KINDS["drive"] = newest


if __name__ == "__main__":
    main()
