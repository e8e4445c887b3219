"""Gears derived from an engine-speed column: clusters of the ratio rpm / v (docs/data.md, "Derived gears").

In an engaged gear with a closed clutch, engine speed is proportional to road speed,
rpm = v x 60 i_G / (2 pi r), so the ratio rpm / v takes one value per gear (whatever the unit of rpm).
The ratios of the moving samples are histogrammed on a logarithmic axis; each well-populated peak is a
gear, numbered 1, 2, ... from the largest ratio (the lowest gear that occurs; a log that never uses
first gear numbers its lowest gear 1, which only names a drive kernel). Every sample is then assigned:

- the gear whose ratio lies within `MATCH_TOLERANCE` of its own;
- gear 1 when its ratio lies above first gear's while the car accelerates (the clutch slips: the engine
  turns faster than the wheels allow in first gear, and drives the car; a launch lasts until rpm / v has
  fallen to first gear's ratio, at whatever speed the launch rpm puts it); a decelerating car with the
  engine faster than that is coasting to a stop in neutral (idle speed);
- 0 (neutral, clutch open or a shift in progress) otherwise, and at standstill.

A log resampled onto the 20 Hz grid keeps the ratio of its own samples (`held_ratio`): a filtered rpm
would pass between two gears' values at every shift and read as neutral there.
"""

from __future__ import annotations

import numpy as np

from .schema import DataError, Drive

STANDSTILL_MPS = 0.5  # at or below this speed rpm / v means nothing: no gear (0)
MIN_SPEED_MPS = 2.0  # slower samples do not shape the ratio histogram (clutch slip at launch)
BIN_LOG = 0.005  # histogram bin on ln(rpm / v): 0.5 %
SMOOTH_BINS = 2.0  # Gaussian smoothing of the histogram, in bins (1 % of ratio)
MIN_SHARE = 0.01  # a peak holds at least this share of the clustered samples
MIN_SEPARATION_LOG = 0.08  # two gears differ by at least 8 % in ratio (real gearboxes: 15-60 %)
MATCH_TOLERANCE = 0.05  # |ln(ratio / gear ratio)| accepted for a sample to be in that gear (5 %)
MIN_CLUSTER_SAMPLES = 200  # fewer moving samples: too little to cluster


RATIO_COLUMN = "rpm_per_vel"  # rpm / v of the log's own samples, carried through resampling by hold


def native_ratio(v: np.ndarray, rpm: np.ndarray) -> np.ndarray:
    """rpm / v per logged sample; 0 where the car stands (v <= STANDSTILL_MPS) or the engine is off."""
    ok = (v > STANDSTILL_MPS) & (rpm > 0)
    return np.where(ok, rpm / np.where(ok, v, 1.0), 0.0)


def held_ratio(v: np.ndarray, rpm: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """rpm on the resampled grid from the last logged ratio: v x ratio where the car moved, else rpm itself.

    In an engaged gear this is the engine speed; across a shift it steps from one gear's ratio to the next
    in one sample, as the logged samples did, instead of the anti-aliasing filter's blend of the two.
    """
    return np.where(ratio > 0, v * ratio, rpm)


def gear_ratios(ratio: np.ndarray) -> np.ndarray:
    """The cluster centres of rpm / v (descending: gear 1 first) from the moving samples' ratios."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks

    x = np.log(ratio)
    pad = int(np.ceil(4 * SMOOTH_BINS)) + 1  # empty bins on both sides: a peak in an edge bin is still a peak
    lo, hi = float(np.min(x)) - pad * BIN_LOG, float(np.max(x)) + pad * BIN_LOG
    nbins = int(np.ceil((hi - lo) / BIN_LOG)) + 1
    counts = np.bincount(((x - lo) / BIN_LOG).astype(np.int64), minlength=nbins).astype(np.float64)
    dens = gaussian_filter1d(counts, SMOOTH_BINS, mode="constant")
    window = int(round(MATCH_TOLERANCE / BIN_LOG))
    peaks, _ = find_peaks(dens, distance=max(int(MIN_SEPARATION_LOG / BIN_LOG), 1))
    keep = []
    for p in peaks:
        mass = counts[max(p - window, 0): p + window + 1].sum()
        if mass >= MIN_SHARE * x.size:
            keep.append(p)
    centres = []
    for p in keep:  # refine each centre: the median of the samples within tolerance of the peak
        near = np.abs(x - (lo + (p + 0.5) * BIN_LOG)) <= MATCH_TOLERANCE
        centres.append(float(np.median(x[near])))
    return np.exp(np.sort(np.asarray(centres))[::-1])


def assign_gears(v: np.ndarray, rpm: np.ndarray, ratios: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Per sample: the gear 1..len(ratios) whose ratio matches rpm / v, else 0 (see the module docstring)."""
    gear = np.zeros(v.size, dtype=np.int64)
    moving = (v > STANDSTILL_MPS) & (rpm > 0)
    if not ratios.size or not moving.any():
        return gear
    x = np.log(rpm[moving] / v[moving])
    dist = np.abs(x[:, None] - np.log(ratios)[None, :])
    best = np.argmin(dist, axis=1)
    g = np.where(dist[np.arange(x.size), best] <= MATCH_TOLERANCE, best + 1, 0)
    slipping = (x > np.log(ratios[0]) + MATCH_TOLERANCE) & (acc[moving] > 0.0)
    g[slipping] = 1
    gear[moving] = g
    return gear


def derive_gears(drive: Drive) -> None:
    """Add a derived `gear` column to a drive that has `rpm` but no gear (in place, with a note)."""
    v, rpm = drive.column("vel"), drive.column("rpm")
    use = (v > MIN_SPEED_MPS) & (rpm > 0)
    if int(use.sum()) < MIN_CLUSTER_SAMPLES:
        raise DataError(f"{drive.source}: column 'rpm': only {int(use.sum())} samples with v > {MIN_SPEED_MPS:g} m/s "
                        f"and rpm > 0, fewer than {MIN_CLUSTER_SAMPLES} needed to derive gears; declare rpm=none")
    ratios = gear_ratios(rpm[use] / v[use])
    gear = assign_gears(v, rpm, ratios, drive.column("acc"))
    frame = drive.frame
    position = frame.columns.get_loc("acc")
    frame.insert(position, "gear", gear)
    drive.absent = drive.absent - {"gear"}
    drive.gear_source = "rpm"
    drive.gear_ratios = {i + 1: float(r) for i, r in enumerate(ratios)}
    moving = v > 1.0
    matched = float(np.mean(gear[moving] > 0)) if moving.any() else 0.0
    drive.notes.append(
        f"{drive.source}: no gear column: {ratios.size} gear(s) derived from rpm / vel (ratios "
        f"{', '.join(f'{r:.4g}' for r in ratios)} per m/s); {matched:.1%} of moving samples matched a gear, "
        "the rest are neutral (shifts, open clutch)"
    )


def engine_ratios(drive: Drive) -> dict[int, float]:
    """rpm / v of each gear >= 1: the derived gears' cluster centres, or, for a logged gear column, the
    median ratio of the gear's moving samples; {} without an rpm and a gear column."""
    if drive.gear_ratios:
        return dict(drive.gear_ratios)
    if not (drive.has("rpm") and drive.has("gear")):
        return {}
    v, rpm, gear = drive.column("vel"), drive.column("rpm"), np.rint(drive.column("gear")).astype(np.int64)
    use = (v > MIN_SPEED_MPS) & (rpm > 0)
    return {int(g): float(np.median(rpm[use & (gear == g)] / v[use & (gear == g)]))
            for g in np.unique(gear[use]) if g >= 1}


def engine_step(v: np.ndarray, rpm: np.ndarray, gear: np.ndarray, segment: np.ndarray,
                ratios: dict[int, float], dt: float) -> np.ndarray:
    """u_k of the engine-inertia channel (docs/equations.md, eq. 29b), in m/s^2.

    At a sample k where gear G_k = g >= 1 engages, coming from another gear or from neutral while the car
    moves, with the clutch already closed (rpm_k within `MATCH_TOLERANCE` of v_k rho_g, so not a slipping
    launch): the engine's speed step expressed as road speed through gear g, rpm_{k-1} / rho_g - v_k,
    times (rho_g / rho_1)^2 / dt (rho_1 the largest ratio); 0 elsewhere. rpm_{k-1} is the engine speed
    logged just before the clutch closes, after any run-down or blip in neutral, so a misread sample
    inside one gear (g -> 0 -> g) gives a step near 0.
    """
    g = np.rint(np.asarray(gear, dtype=np.float64)).astype(np.int64)
    rho = np.zeros(max(int(g.max(initial=0)), max(ratios, default=0)) + 1)
    for gi, r in ratios.items():
        rho[gi] = r
    u = np.zeros(len(v))
    k = np.flatnonzero((g[1:] >= 1) & (g[1:] != g[:-1]) & (segment[1:] == segment[:-1])) + 1
    rho_k = rho[g[k]]
    k, rho_k = k[rho_k > 0], rho_k[rho_k > 0]
    moving = (v[k - 1] > STANDSTILL_MPS) & (v[k] > STANDSTILL_MPS) & (rpm[k] > 0)
    k, rho_k = k[moving], rho_k[moving]
    closed = np.abs(np.log(rpm[k] / (rho_k * v[k]))) <= MATCH_TOLERANCE
    k, rho_k = k[closed], rho_k[closed]
    u[k] = (rpm[k - 1] / rho_k - v[k]) * (rho_k / rho.max()) ** 2 / dt
    return u
