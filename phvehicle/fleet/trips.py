"""One row per trip: distance, b*, payload Delta m, validation RMSE, share outside the training range."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from phvehicle.datasets.preprocessing import TripBias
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
    v = drive.column("vel")
    seg = drive.frame["segment"].to_numpy()
    moving = v >= result.config.min_speed_mps
    ends = valid_ends(seg, result.ends.history, moving)
    out = ev.outputs_at(vm, prep, ends)
    gamma = ev.mass_factor_at(vm, prep, ends)
    c0 = float(np.ravel(result.values.get("c0", [0.0]))[0])
    ranges = ev.input_ranges(prep, prep.splits.train, vm.input_names)  # as metrics.json's extrapolation guard
    flags = ev.outside_range(prep, ends, ranges, vm.windows)
    outside = np.any(np.array(list(flags.values())), axis=0) if flags else None
    # the rows each trip holds in the fitted drive: the preprocessing may drop rows (the acc lag shift)
    spans = [(t.start, t.stop) for t in drive.trip_list()]
    if len(spans) != len(trips):
        raise ValueError(f"{vehicle}: the fitted drive has {len(spans)} trips, the vehicle {len(trips)}")
    trips = [replace(t, start=a, stop=b) for t, (a, b) in zip(trips, spans)]
    gains: list[TripGain] = []
    rows = []
    # eq. (35) per trip as the fit used it (metrics.json bias.per_trip), in the trips' order
    bias = list(prep.trip_bias) if len(prep.trip_bias) == len(trips) else [None] * len(trips)
    for t, b in zip(trips, bias):
        pick = (ends >= t.start) & (ends < t.stop)
        sub = {k: np.asarray(x)[pick] for k, x in out.items()}
        e = ends[pick]
        cfg = result.config
        gains.append(trip_gain(sub, prep.acc_bar[e], e, prep.s, c0, cfg.bootstrap_block_m,
                               cfg.bootstrap_replicates or DEFAULT_REPLICATES, cfg.seed, 1.0 / gamma[pick]))
        val = prep.splits.val[e]
        rows.append({
            "vehicle": vehicle,
            "file": t.file,
            "km": float(prep.s[t.stop - 1] - prep.s[t.start]) / 1000.0,
            "samples": t.stop - t.start,
            **_b_star(result, b, len(trips)),
            "reference": t.reference,
            "rmse_val": ev.rmse(sub["a_hat"][val], prep.acc_bar[e][val]) if val.any() else None,
            "val_windows": int(val.sum()),
            "rmse_all": ev.rmse(sub["a_hat"], prep.acc_bar[e]),
            "outside_training_range": float(outside[pick].mean()) if outside is not None and pick.any() else None,
            **trip_truth(t.file),
        })
    dm, label = payloads(gains, [t.reference for t in trips], result.spec.mass, [r["km"] for r in rows],
                         float(np.mean(gamma)) if gamma.size else 1.0)
    for row, g, d in zip(rows, gains, dm):
        row.update({"drive_gain_ratio": g.gain, "drive_gain_ratio_se": _se(g.replicates), **d,
                    "payload_reference": label})
    return rows


TRUTH_KEYS = {"payload_kg": "payload_kg_true", "road_load_A_N": "A_N_true",
              "road_load_C_N_per_mps2": "C_N_per_mps2_true"}


def trip_truth(file: str) -> dict[str, Any]:
    """The simulator's truth of a trip (payload, road load) where its truth.json describes it alone: the
    trip is the only log of its folder (the layout `simulate --vehicles --trips` writes); else nothing."""
    from pathlib import Path

    from phvehicle.datasets.compressed import log_files
    from phvehicle.datasets.io import read_truth

    folder = Path(file).parent
    truth = read_truth(folder) if len(log_files(folder)) == 1 else None
    return {name: truth[key] for key, name in TRUTH_KEYS.items() if truth and key in truth}


def _b_star(result: FitResult, b: TripBias | None, n_trips: int) -> dict[str, Any]:
    """The trip's b* from the fit (the given b* when the user set one) with its bootstrap interval where it has one."""
    unc = result.uncertainty
    key = "b_star" if n_trips == 1 or b is None else f"b_star[{b.trip}]"
    iv = unc.intervals.get(key) if unc is not None else None
    return {"b_star": b.b_star if b is not None else result.prep.bias.b_star, "b_star_basis": b.basis if b else "given",
            "b_star_se": iv.se if iv else None, "b_star_lo": iv.lo if iv else None, "b_star_hi": iv.hi if iv else None}


def _se(replicates: np.ndarray) -> float | None:
    r = replicates[np.isfinite(replicates)]
    return float(np.std(r, ddof=1)) if r.size > 1 else None
