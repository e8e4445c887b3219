"""What `fit` needs from a drive: refusals (DataError, exit 2) and warnings for weak data (issue: reliability).

Refused: a drive shorter than 2 km, too few moving training samples, a speed that never changes.
Warned: mostly standstill, braking only while standing, a flat route, an ill-conditioned stage 1.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from phvehicle.datasets.accframe import FLAT_GRADE_RMS
from phvehicle.datasets.preprocessing import distance_splits, road_coordinate
from phvehicle.datasets.schema import DataError

# What `fit` needs from a drive (refused below), and when it warns (metrics.json "warnings")
MIN_FIT_KM = 2.0
MIN_MOVING_SAMPLES = 400  # 20 s of driving (v >= min_speed) in the training segment
MIN_SPEED_RANGE_MPS = 1.0  # speed must vary at least this much over the training segment
STANDSTILL_WARN = 0.5  # warn when the vehicle stands still in more than this share of samples
FLAT_WINDOW_RMS_M = 0.1  # the same for the benchmark's local altitude window (alt1..alt21)
ILL_CONDITIONED = 1e6  # stage-1 condition number above which fit warns


def fit_data_checks(drive: Any, cfg: Any, spec: Any = None) -> list[str]:
    """Refuse a drive `fit` cannot identify (DataError, exit 2); return warnings for a weak one."""
    src, v = drive.source, drive.column("vel")
    s = road_coordinate(v, drive.dt)
    km = float(s[-1]) / 1000.0
    if km < MIN_FIT_KM:
        raise DataError(f"{src}: column 'vel': the drive covers {km:.2f} km in all {drive.n} rows; fit needs at least "
                        f"{MIN_FIT_KM:g} km, split by distance into fit, monitor and validation segments; record a longer drive")
    train = distance_splits(s, drive.official_split, getattr(cfg, "split", None), drive.trip_list(), src).train
    moving = v >= cfg.min_speed_mps
    n_train = int(np.sum(moving & train))
    if n_train < MIN_MOVING_SAMPLES:
        raise DataError(f"{src}: column 'vel': only {n_train} samples with v >= {cfg.min_speed_mps:g} m/s in the training "
                        f"segment (the first {int(train.sum())} rows); fit needs at least {MIN_MOVING_SAMPLES} "
                        f"({MIN_MOVING_SAMPLES * drive.dt:g} s of driving)")
    vt = v[moving & train]
    if float(np.ptp(vt)) < MIN_SPEED_RANGE_MPS:
        raise DataError(f"{src}: column 'vel': speed only varies within {vt.min():.3f}-{vt.max():.3f} m/s over the "
                        f"training segment (the first {int(train.sum())} rows): without speed changes the force "
                        "channels cannot be told apart (constant signals)")
    warnings = []
    still = 1.0 - float(np.mean(moving))
    if still > STANDSTILL_WARN:
        warnings.append(f"the vehicle stands still (v < {cfg.min_speed_mps:g} m/s) in {still:.0%} of the samples: only "
                        f"the moving {1 - still:.0%} ({n_train} training samples) are fitted and evaluated")
    if (spec is None or spec.brake.enabled) and drive.has("brk"):
        brk = drive.column("brk")
        if np.any(brk[train] > 0) and not np.any((brk > 0) & moving & train):
            warnings.append(f"the brake is applied only while standing (v < {cfg.min_speed_mps:g} m/s, never fitted) "
                            "in the training segment: the brake kernel is not identified (it stays 0)")
    return warnings


def fit_result_warnings(result: Any) -> list[str]:
    """Warnings only the prepared data and stage 1 can tell: a flat route, an ill-conditioned backbone."""
    prep, spec, out = result.prep, result.spec, []
    train = prep.splits.train
    if spec.grade.enabled and prep.grade is not None:
        rms = float(np.sqrt(np.mean(prep.grade[train] ** 2)))
        if rms < FLAT_GRADE_RMS:
            span = float(np.ptp(prep.drive.column("alt")[train]))
            out.append(f"flat route: the grade h'(s) has RMS {rms:.2%} on the training segment (altitude spans "
                       f"{span:.1f} m): the grade channel is not exercised and the model has not seen slopes")
    if spec.grade.enabled and prep.drive.has_alt_window:
        rms = float(np.sqrt(np.mean(prep.drive.alt_window()[train] ** 2)))
        if rms < FLAT_WINDOW_RMS_M:
            out.append(f"flat route: the altitude window alt1..alt21 has RMS {rms:.3f} m on the training segment: "
                       "the grade weights are set by the ridge term, not by the data")
    s1 = result.stage1_final
    if s1 is not None and not s1.cond <= ILL_CONDITIONED:
        cond = "inf (some parameters have no excitation at all)" if not np.isfinite(s1.cond) else f"{s1.cond:.3g}"
        out.append(f"stage 1 is ill-conditioned: condition number {cond}; the ridge term lambda_fir = "
                   f"{result.config.lambda_fir:g} bounds it to {s1.cond_ridge:.3g} and pulls the poorly excited "
                   "directions to 0, so those parameters come from the ridge, not from the data "
                   "(metrics.json stage1.condition_number, condition_number_with_ridge)")
    out.extend(robust_warnings(s1))
    out.extend(inverted_command(result))
    return out


def inverted_command(result: Any) -> list[str]:
    """A drive gain (kernel sum of eq. 29) below zero in every gear that has training windows, beyond its 95 %
    interval where there is one: more command decelerates the car, so the command's sign is inverted. Not for a
    pedal map, whose kernel below the first knot may legitimately be near zero."""
    spec = result.spec
    if not spec.drive.enabled or spec.drive.pedal_map:
        return []
    gears = [g for g in spec.drive.gears if not result.gear_windows or result.gear_windows.get(g, 0) > 0]
    intervals = result.uncertainty.intervals if result.uncertainty is not None else {}
    upper = {}
    for g in gears:
        iv = intervals.get(f"drive_gain_g{g}")
        upper[g] = iv.hi if iv is not None else float(np.sum(result.values[f"wd_g{g}"]))
    if not upper or max(upper.values()) >= 0.0:
        return []
    shown = ", ".join(f"gear {g}: {v:.3g}" for g, v in upper.items())
    return [f"the drive gain is negative in every gear (upper end of its 95 % interval, m/s^2 per unit normalised "
            f"command: {shown}): more command decelerates the car, so the command's sign looks inverted; negate it "
            f"with --columns {spec.drive.input}=-<file column> (docs/data.md, Column mapping)"]


# A robust stage 1 that rejects more than this share of the windows is not removing outliers any more
ROBUST_MANY = 0.2


def robust_warnings(s1: Any) -> list[str]:
    """The released-command mask, when applied or refused; and when the robust stage 1 rejected a large share
    of the windows, which way their residuals point says why."""
    rob = getattr(s1, "robust", None) if s1 is not None else None
    if not rob or not rob["windows"]:
        return []
    out = []
    mask = rob.get("released_mask") or {}
    if mask.get("applied"):
        out.append(f"no brake channel: stage 1 left out {mask['masked']} of {mask['windows']} training windows whose "
                   f"drive command is at its floor (<= {mask['threshold']:.4g}; accelerator released, where an "
                   "unlogged friction brake can act"
                   + (f", {mask['evidence']['rate_ratio']:.1f} times as many rejected decelerations there as under "
                      "drive" if "evidence" in mask else "") + "); --brake-mask off keeps them")
    elif mask.get("candidate"):  # no brake channel, but the data refused the mask
        out.append(f"no brake channel: the released-command mask is not applied: {mask['reason']}")
    solved = rob["windows"] - rob.get("left_out", 0)  # the windows the robust weights apply to
    if not solved or rob["downweighted"] < ROBUST_MANY * solved:
        return out
    share, mean = rob["downweighted"] / solved, rob["mean_residual_downweighted_mps2"]
    if mean is not None and mean > 0:
        why = ("their measured acceleration lies above the model on average: the channels miss a driving force or "
               "a nonlinearity of the command (a throttle map, gears), which a robust fit cannot fix; compare "
               "--stage1 lsq and read the residual")
    else:
        why = ("their measured acceleration lies below the model on average: braking or drag that no channel "
               "carries (an unlogged brake, cornering), kept out of the road load")
    return out + [f"robust stage 1 downweighted {share:.0%} of the training windows ({rob['downweighted']} of "
                  f"{solved}, mean residual {mean:+.3f} m/s^2): {why}"]
