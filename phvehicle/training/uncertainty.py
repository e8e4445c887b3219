"""Bootstrap intervals for the identified physical parameters (issue 13).

Every replicate of `bootstrap` gives a stage-1 parameter vector and a b*; this module maps them to
the quantities an engineer compares (coast-down A, C, c0, c2, the static drive gain of each gear,
the brake gain, b*) and summarises each by its 95 % percentile interval and standard error.
The stage-2 residual gets no interval: it is a bounded correction trained by stochastic gradient
descent, not a physical parameter, and re-training it per replicate would cost 200 fits.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from phvehicle.datasets.preprocessing import Prepared
from phvehicle.models.channels import ParamInfo
from phvehicle.models.registry import present
from phvehicle.models.spec import ModelSpec
from phvehicle.training import bootstrap as bs
from phvehicle.training.regressors import Regression

LEVEL = 0.95
# Resampling whole trips needs enough of them: with few clusters the pairs cluster bootstrap under-covers
# (Cameron, Gelbach & Miller 2008, Rev. Econ. Stat. 90(3), simulations with 5-30 clusters); below this
# many training trips no between-trip interval is given.
MIN_TRIPS = 10


@dataclass(frozen=True)
class Interval:
    """A point estimate, its bootstrap standard error and percentile interval, and its bound."""

    value: float
    se: float
    lo: float
    hi: float
    unit: str
    bound: float | None = None  # the lower bound the parameter may not cross (0 for c0, c2, brake)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def interval(value: float, samples: np.ndarray, unit: str, bound: float | None = None,
             level: float = LEVEL) -> Interval:
    """Percentile interval and standard error of `value` from bootstrap `samples` (the fleet reuses it); replicates
    without an estimate (NaN: they drew none of a subset's cells) are left out, and fewer than 2 give NaN."""
    x = np.asarray(samples, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return Interval(float(value), float("nan"), float("nan"), float("nan"), unit, bound)
    q = 50.0 * (1.0 - level)
    lo, hi = np.percentile(x, [q, 100.0 - q])
    return Interval(float(value), float(np.std(x, ddof=1)), float(lo), float(hi), unit, bound)


def payload_samples(gain_ratio: np.ndarray, mass: float) -> np.ndarray:
    """Delta m = M (1 / ratio - 1) per sample: the acceleration gain of a force scales as 1/M, so a
    trip whose gain is `ratio` times the vehicle's carries M (1/ratio - 1) extra (issue 12)."""
    return mass * (1.0 / np.asarray(gain_ratio, dtype=np.float64) - 1.0)


def slope_replicates(x: np.ndarray, y: np.ndarray, ends: np.ndarray, s: np.ndarray,
                     block_m: float = bs.DEFAULT_BLOCK_M, replicates: int = bs.DEFAULT_REPLICATES,
                     seed: int = 7) -> tuple[float, np.ndarray]:
    """The least-squares slope gamma of y = gamma x + beta over windows ending at `ends` (road
    coordinate `s`), and its block-bootstrap replicates over road distance: e.g. a trip's drive gain,
    whose payload is then `payload_samples(replicates / gamma_ref, M)` (issue 12)."""
    cells = bs.make_cells(s, [np.arange(ends[0], ends[-1] + 1)], ends, block_m)
    c = cells.of_end
    sums = np.stack([np.bincount(c, w, cells.n) for w in (np.ones_like(x), x, y, x * x, x * y)], axis=1)
    draws = bs.draw_blocks(cells, replicates, seed)
    mult = np.stack([np.bincount(row, minlength=cells.n) for row in draws])

    def slope(t: np.ndarray) -> np.ndarray:
        n, sx, sy, sxx, sxy = t.T
        return (sxy - sx * sy / n) / (sxx - sx * sx / n)

    return float(slope(sums.sum(axis=0)[None])[0]), slope(mult @ sums)


def quantities(theta: np.ndarray, blocks: dict[str, slice], spec: ModelSpec,
               scales: dict[str, float]) -> dict[str, tuple[np.ndarray, str, float | None]]:
    """Physical quantities of parameter vectors `theta` (rows), as each channel kind of the registry
    declares them: name -> (values, unit, lower bound)."""
    t = np.atleast_2d(theta)
    col = lambda name: t[:, blocks[name]]  # noqa: E731
    out: dict[str, tuple[np.ndarray, str, float | None]] = {}
    for k in present(spec):
        if k.backbone and k.quantities is not None:
            out.update({name: (x, unit, bound) for name, x, unit, bound in k.quantities(spec, col, scales)})
    return out


@dataclass
class Stage1Uncertainty:
    """Intervals of the final stage-1 fit, the replicates behind them and how they were drawn."""

    intervals: dict[str, Interval]
    thetas: np.ndarray  # replicates x p
    b_stars: np.ndarray  # replicates x trips
    method: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    excitation: dict[str, Any] = field(default_factory=dict)  # filled by the pipeline (identifiability)
    flags: dict[str, str] = field(default_factory=dict)  # name -> why it is not identified
    # whole trips resampled: how much the estimate moves from trip to trip (empty below MIN_TRIPS trips)
    between_trips: dict[str, Interval] = field(default_factory=dict)
    # the coast-down-equivalent road load and the drive-side losses (training/coastdown.py; empty: not asked)
    coastdown: dict[str, Any] = field(default_factory=dict)
    # slow against fast windows: the model-bias component and the widened intervals (training/modelbias.py)
    model_bias: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Trip:
    """One stratum of the bootstrap: a trip's samples, its b* and the samples eq. (35) used for it."""

    name: str
    start: int
    stop: int
    b_star: float
    mask: np.ndarray  # samples of eq. (35) for this trip


def trips_of(prep: Prepared) -> list[Trip]:
    """The trips of a prepared drive with their b* (per trip when the preprocessing gives one)."""
    train = prep.splits.train
    per_trip = list(getattr(prep, "trip_bias", None) or [])
    trip_list = getattr(prep.drive, "trip_list", None)
    if per_trip and trip_list is not None:
        out = []
        for t, b in zip(trip_list(), per_trip):
            inside = np.zeros(train.size, bool)
            inside[t.start:t.stop] = True
            mask = inside & train if b.basis == "training" else inside
            out.append(Trip(b.trip, t.start, t.stop, b.b_star, mask))
        return out
    return [Trip("drive", 0, train.size, prep.bias.b_star, train)]


def stage1_uncertainty(spec: ModelSpec, prep: Prepared, ends: np.ndarray, infos: dict[str, ParamInfo],
                       lam: float, values: dict[str, np.ndarray], regressors: Callable[[np.ndarray], Regression],
                       replicates: int = bs.DEFAULT_REPLICATES, block_m: float = bs.DEFAULT_BLOCK_M,
                       seed: int = 7, weights: np.ndarray | None = None) -> Stage1Uncertainty:
    """Block-bootstrap intervals for the stage-1 fit on the windows `ends` whose solution is `values`.

    Trips are strata: each replicate resamples blocks within every trip. Each trip's b* is re-estimated
    on its replicate cells (eq. 35) and the shift carried into its target, so the interval of A (which
    absorbs any offset) includes the bias's uncertainty. `weights` are per-window weights of a
    reweighted (robust) stage 1, kept fixed across replicates. With MIN_TRIPS or more training trips, the
    same cell sums also give intervals between trips (`_between_trips`).
    """
    import time

    t0 = time.perf_counter()
    trips = [t for t in trips_of(prep) if np.count_nonzero(t.mask) >= 2]
    stretches = []
    for t in trips:
        idx = np.flatnonzero(t.mask)
        stretches.append(np.arange(idx[0], idx[-1] + 1))
    cells = bs.make_cells(prep.s, stretches, ends, block_m)
    draws = bs.draw_blocks(cells, replicates, seed)
    drive = prep.drive
    per_sample_b = np.zeros(prep.acc_bar.size)
    for t in trips:
        per_sample_b[t.start:t.stop] = t.b_star
    a = prep.acc_bar + per_sample_b  # the acceleration b* was estimated from
    seg = drive.frame["segment"].to_numpy()
    if drive.acc_derived:  # a = dv/dt: b* = 0 by construction in every replicate, no bias uncertainty to carry
        b_reps = np.zeros((int(replicates), len(trips)))
    else:
        b_reps = np.column_stack([bs.bias_replicates(a, drive.column("vel"), drive.dt, t.b_star, cells, draws, i, t.mask,
                                                     seg) for i, t in enumerate(trips)])
    shifts = (b_reps - np.array([t.b_star for t in trips]))[:, cells.trip]
    pieces = bs.cell_pieces(regressors, ends, prep.acc_bar[ends], cells.of_end, cells.n, infos, weights)
    thetas = bs.replicate_thetas(pieces, draws, lam, shifts)
    point = np.zeros(pieces.rhs.shape[1])
    for name, sl in pieces.blocks.items():
        point[sl] = np.ravel(values[name])
    reps = quantities(thetas, pieces.blocks, spec, prep.scales)
    est = quantities(point, pieces.blocks, spec, prep.scales)
    out = _intervals(est, reps)
    if len(trips) == 1:
        out["b_star"] = interval(trips[0].b_star, b_reps[:, 0], "m/s^2")
    else:
        for i, t in enumerate(trips):
            out[f"b_star[{t.name}]"] = interval(t.b_star, b_reps[:, i], "m/s^2")
    between, note = _between_trips(pieces, cells, est, spec, prep.scales, lam, replicates, seed)
    method = {"method": "circular block bootstrap over road distance, stratified by trip",
              "replicates": int(replicates), "block_m": float(block_m), "cell_m": float(cells.cell_m),
              "cells": cells.n, "trips": len(trips), "seed": int(seed), "level": LEVEL, "interval": "percentile",
              "weights": "robust stage-1 weights" if weights is not None else "none",
              "stage2_residual": "no interval: a bounded correction, not a physical parameter",
              "between_trips": note}
    return Stage1Uncertainty(out, thetas, b_reps, method, time.perf_counter() - t0, between_trips=between)


def _between_trips(pieces: bs.Pieces, cells: bs.Cells, est: dict, spec: ModelSpec, scales: dict[str, float],
                   lam: float, replicates: int, seed: int) -> tuple[dict[str, Interval], str]:
    """Intervals from resampling whole training trips (each b* and robust weight kept): the spread a
    different set of trips of the same vehicle would give (payload, wind, tyres, routes), which the block
    bootstrap within each trip does not see."""
    windows = np.bincount(cells.trip, weights=pieces.count)
    n = int(np.count_nonzero(windows > 0))  # a trip that only validates has cells but no training windows
    if n < MIN_TRIPS:
        return {}, f"not computed: {n} training trip(s), fewer than {MIN_TRIPS}"
    mult = bs.trip_multiplicities(np.where(windows[cells.trip] > 0, cells.trip, -1), replicates, seed)
    reps = quantities(bs.weighted_thetas(pieces, mult, lam), pieces.blocks, spec, scales)
    return _intervals(est, reps), f"{n} training trips resampled with replacement, {replicates} replicates, seed {seed}"


def _intervals(est: dict, reps: dict) -> dict[str, Interval]:
    """Each quantity's interval: its point estimate (`est`, from `quantities`) and its replicates (`reps`)."""
    return {name: interval(est[name][0][0], x, unit, bound) for name, (x, unit, bound) in reps.items()}
