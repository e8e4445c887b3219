"""One row per trip: distance, b*, payload Delta m, validation RMSE, share outside the training range."""

from __future__ import annotations

from typing import Any

import numpy as np

from phvehicle.datasets.preprocessing import estimate_bias
from phvehicle.datasets.windows import valid_ends
from phvehicle.fleet.loading import TripRange
from phvehicle.fleet.payload import TripGain, payloads, trip_gain
from phvehicle.report import evaluation as ev
from phvehicle.training.bootstrap import DEFAULT_REPLICATES
from phvehicle.training.pipeline import FitResult


def trip_rows(result: FitResult, trips: list[TripRange], vehicle: str) -> list[dict[str, Any]]:
    """Per-trip rows of `trips.csv` for a fitted vehicle (pooled model, each trip on its own)."""
    prep, vm = result.prep, result.model
    drive = prep.drive
    v, a = drive.column("vel"), drive.column("acc")
    seg = drive.frame["segment"].to_numpy()
    moving = v >= result.config.min_speed_mps
    ends = valid_ends(seg, result.ends.history, moving)
    out = ev.outputs_at(vm, prep, ends)
    c0 = float(np.ravel(result.values.get("c0", [0.0]))[0])
    ranges = ev.input_ranges(prep, prep.splits.train, vm.input_names)  # as metrics.json's extrapolation guard
    flags = ev.outside_range(prep, ends, ranges, vm.windows)
    outside = np.any(np.array(list(flags.values())), axis=0) if flags else None
    gains: list[TripGain] = []
    rows = []
    for t in trips:
        pick = (ends >= t.start) & (ends < t.stop)
        sub = {k: np.asarray(x)[pick] for k, x in out.items()}
        e = ends[pick]
        cfg = result.config
        gains.append(trip_gain(sub, prep.acc_bar[e], e, prep.s, c0, cfg.bootstrap_block_m,
                               cfg.bootstrap_replicates or DEFAULT_REPLICATES, cfg.seed))
        val = prep.splits.val[e]
        rows.append({
            "vehicle": vehicle,
            "file": t.file,
            "km": float(prep.s[t.stop - 1] - prep.s[t.start]) / 1000.0,
            "samples": t.stop - t.start,
            "b_star": estimate_bias(a[t.start:t.stop], v[t.start:t.stop], drive.dt, np.ones(t.stop - t.start, bool)),
            "reference": t.reference,
            "rmse_val": ev.rmse(sub["a_hat"][val], prep.acc_bar[e][val]) if val.any() else None,
            "val_windows": int(val.sum()),
            "rmse_all": ev.rmse(sub["a_hat"], prep.acc_bar[e]),
            "outside_training_range": float(outside[pick].mean()) if outside is not None and pick.any() else None,
        })
    dm, label = payloads(gains, [t.reference for t in trips], result.spec.mass, [r["km"] for r in rows])
    for row, g, d in zip(rows, gains, dm):
        row.update({"drive_gain_ratio": g.gain, "drive_gain_ratio_se": _se(g.replicates), **d,
                    "payload_reference": label})
    return rows


def _se(replicates: np.ndarray) -> float | None:
    r = replicates[np.isfinite(replicates)]
    return float(np.std(r, ddof=1)) if r.size > 1 else None
