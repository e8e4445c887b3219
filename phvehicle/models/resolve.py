"""Resolve a model spec's "auto" keys from the channels a drive actually has.

A key left at "auto" (the default of `[drive|inertia|road|brake|grade] enabled`, `[drive] gears`,
`[grade] mode` and `[residual] features`) is decided here, once, before the graph is built:

- no gear column: one drive kernel (`gears = [1]`, single speed), the gear taken as 1 throughout;
  a gear column: one kernel per gear the drive uses;
- `[drive] regen`: a regeneration kernel on min(T, 0) for a single-speed drive whose command is negative
  on at least 5 % of the moving samples (`regen_auto`);
- `[drive] pedal_map`: ramp kernels on max(T - kappa_j, 0) for a pedal-position command (unit %,
  `pedal_auto`); their knots kappa_j are placed on the training range once the splits exist (`resolve_knots`);
- `[drive] pedal_power`: with the pedal map on a single drive kernel, a kernel on T v_k / max(v, v_k);
- `[inertia] enabled`: the engine-inertia channel with an engine-speed column and at least two gears
  (`inertia_auto`);
- no brake column: no brake channel (a warning: braking then has no dissipative channel);
- no altitude: a flat road (a warning: the mean grade of the drive goes into the road load);
- the residual reads only the features whose columns are present (`gear_onehot` only with gears).

The run stores the resolved spec, so `evaluate`, `predict` and `export` rebuild exactly that model.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from phvehicle.datasets.gears import engine_ratios
from phvehicle.datasets.schema import DataError, Drive
from phvehicle.models.spec import PAPER_BOUND_MPS2, RESIDUAL_FEATURES, ModelSpec, auto_bound, mass_factors

SINGLE_SPEED = (1,)


@dataclass(frozen=True)
class Resolution:
    """The resolved spec and what was decided: `notes` inform, `warnings` cost meaning or accuracy."""

    spec: ModelSpec
    notes: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def gears_in(drive: Drive) -> tuple[int, ...]:
    """The gears >= 1 a drive uses (0 is neutral)."""
    g = np.rint(drive.column("gear")).astype(int)
    return tuple(int(x) for x in np.unique(g) if x >= 1)


def resolve_spec(spec: ModelSpec, drive: Drive) -> Resolution:
    """Fill every "auto" key of `spec` from the columns of `drive` (explicit keys are kept as given)."""
    auto, notes, warnings = spec.auto, [], []
    drive_t, brake_t, grade_t, road_t, res_t = spec.drive, spec.brake, spec.grade, spec.road, spec.residual
    inertia_t = spec.inertia
    has_gear = drive.has("gear")
    if "drive.enabled" in auto:
        drive_t = replace(drive_t, enabled=drive.has(spec.drive.input))
    if "drive.gears" in auto and drive_t.enabled:
        if has_gear:
            used = gears_in(drive)
            if not used:
                raise DataError(f"{drive.source}: column 'gear' holds no gear >= 1 (0 is neutral): the drive "
                                "channel has no engaged gear to learn; declare --columns gear=none for a single-speed car")
            drive_t = replace(drive_t, gears=used)
            notes.append(f"gears {list(used)} from the data's gear column: one drive kernel per gear")
        else:
            drive_t = replace(drive_t, gears=SINGLE_SPEED)
            notes.append("no gear column: single-speed drive, one drive kernel (wd_g1), the gear taken as 1 throughout")
    if "drive.regen" in auto:
        on, why = regen_auto(drive, drive_t)
        drive_t = replace(drive_t, regen=on)
        if why:
            notes.append(why)
    if "drive.pedal_map" in auto:
        on, why = pedal_auto(drive, drive_t)
        drive_t = replace(drive_t, pedal_map=on)
        if why:
            notes.append(why)
    if "drive.pedal_knots" in auto and not drive_t.pedal_map:
        drive_t = replace(drive_t, pedal_knots=())
        auto = auto - {"drive.pedal_knots"}
    if "drive.pedal_power" in auto:
        drive_t = replace(drive_t, pedal_power=drive_t.pedal_map and drive_t.gears == SINGLE_SPEED)
        if drive_t.pedal_power:
            notes.append(f"a pedal command on a single drive kernel: one more kernel on T v_k / max(v, v_k), v_k = "
                         f"{drive_t.pedal_knee_mps:g} m/s (the traction hyperbola of a power-limited drive or of gears "
                         "the log does not show; docs/model.md, [drive] pedal_power)")
    if "inertia.enabled" in auto:
        on, why = inertia_auto(drive, drive_t)
        inertia_t = replace(inertia_t, enabled=on)
        if why:
            notes.append(why)
    if "road.enabled" in auto:
        road_t = replace(road_t, enabled=True)
    if "brake.enabled" in auto:
        brake_t = replace(brake_t, enabled=drive.has(spec.brake.input))
        if not brake_t.enabled:
            warnings.append("no brake column: the brake channel is off; braking the commands do not explain goes to "
                            "the road load, the drive kernel and the bounded residual, so road load A and C may be biased")
    if "grade.mode" in auto:
        mode = "local_window" if not drive.has("alt") and drive.has_alt_window else "profile"
        grade_t = replace(grade_t, mode=mode)
    has_alt = drive.has("alt") if grade_t.mode == "profile" else drive.has_alt_window
    if "grade.enabled" in auto:
        grade_t = replace(grade_t, enabled=has_alt)
        if not has_alt:
            warnings.append("no altitude: a flat road is assumed (no grade term); the drive's mean grade goes into "
                            "the road load A, and climbs and descents into the residual")
    if "residual.features" in auto:
        present = {"drive_history": drive.has(spec.drive.input), "drive_increments": drive.has(spec.drive.input),
                   "brake_history": drive.has(spec.brake.input), "altitude": has_alt,
                   "velocity_history": True, "velocity": True,
                   "gear_onehot": has_gear and drive_t.enabled and len(drive_t.gears) > 1}
        features = tuple(f for f in RESIDUAL_FEATURES if present[f])
        res_t = replace(res_t, features=features)
        dropped = [f for f in RESIDUAL_FEATURES if f not in features]
        if dropped and spec.residual.enabled:
            notes.append(f"residual features follow the data: {', '.join(features)} (no {', '.join(dropped)})")
    # the bound needs the stage-1 error (`resolve_bound`), the knots the training split (`resolve_knots`)
    left = frozenset({"residual.bound_mps2", "drive.pedal_knots"}) & auto
    out = spec.replace(drive=drive_t, inertia=inertia_t, road=road_t, brake=brake_t, grade=grade_t, residual=res_t, auto=left)
    factors = mass_factors(out)  # a per-gear list must fit the gears just resolved
    if any(f != 1.0 for f in factors):
        each = f"{factors[0]:g}" if len(set(factors)) == 1 else ", ".join(
            f"{f:g} ({'neutral' if g == 0 else f'gear {g}'})" for g, f in zip((0, *out.drive.gears), factors))
        notes.append(f"mass factor gamma_m = {each}"
                     + ": eq. (18) divides by M_eff = gamma_m M (docs/equations.md)")
    if len(spec.vehicle.mass_factor) > 1 and out.drive.enabled and not has_gear:
        warnings.append(f"a mass factor per gear, but the data have no gear column: gear 1's gamma_m = "
                        f"{factors[-1]:g} is used throughout (give one value for a single-speed car)")
    return Resolution(out, notes, warnings)


def inertia_auto(drive: Drive, drive_t: Any) -> tuple[bool, str | None]:
    """`[inertia] enabled = "auto"`: on when the drive has an engine-speed column and at least two gears whose
    rpm / v ratios are known (derived or logged gears), so that a gear change steps the engine's speed."""
    ratios = engine_ratios(drive)
    if not (drive_t.enabled and drive.has("rpm") and len(ratios) >= 2):
        return False, None
    return True, (f"engine speed and {len(ratios)} gears: the engine-inertia channel takes the engine's speed step at "
                  "each gear change as an input (engine_step, net impulse >= 0; docs/model.md, [inertia])")


REGEN_MIN_SHARE = 0.05  # moving samples with a negative command that make regeneration a regime of its own
REGEN_DEADBAND = 0.05  # of the 99th percentile of |command|: smaller negative values are filter ringing, not braking
REGEN_MOVING_MPS = 1.0


def regen_auto(drive: Drive, drive_t: Any) -> tuple[bool, str | None]:
    """`[drive] regen = "auto"`: a regeneration kernel for a single-speed drive whose command is negative
    (below -5 % of its 99th-percentile magnitude) on at least 5 % of the moving samples."""
    if not (drive_t.enabled and drive_t.gears == SINGLE_SPEED and drive.has(drive_t.input)):
        return False, None
    t = drive.column(drive_t.input)[drive.column("vel") > REGEN_MOVING_MPS]
    if t.size == 0:
        return False, None
    share = float(np.mean(t < -REGEN_DEADBAND * np.percentile(np.abs(t), 99)))
    if share < REGEN_MIN_SHARE:
        return False, None
    return True, (f"the command is negative on {share:.0%} of the moving samples (regeneration): a second drive kernel "
                  "on min(T, 0) (wr_g1), so braking by the motor has its own gain (docs/model.md, [drive] regen)")


PEDAL_UNITS = frozenset({"%", "pct", "percent"})  # a pedal or throttle position, not a force or a torque
# Words of a command column's name that mean a pedal position when the log gives no unit (OBD-II PIDs
# 0x11 "throttle position" and 0x49-0x4B "accelerator pedal position", TPS/APP in ECU channel lists).
PEDAL_NAME_WORDS = frozenset({"throttle", "pedal", "accelerator", "tps", "app", "gas"})
PEDAL_KNOT_FRACTIONS = (1 / 3, 2 / 3)  # knots of the linear spline, as fractions of the training range


def command_unit(drive: Drive, column: str) -> str:
    """The unit the log gives `column` (header or --columns), '' when none was found."""
    units = {c.unit for c in drive.conversions if c.column == column}
    return next(iter(units)) if len(units) == 1 else ""


def _names_a_pedal(drive: Drive, column: str) -> str | None:
    """The file column name of `column` when one of its words is in PEDAL_NAME_WORDS, else None."""
    for c in drive.conversions:
        if c.column == column and PEDAL_NAME_WORDS & set(re.split(r"[^a-z]+", c.file_column.casefold())):
            return c.file_column
    return None


def pedal_auto(drive: Drive, drive_t: Any) -> tuple[bool, str | None]:
    """`[drive] pedal_map = "auto"`: a nonlinear static map (ramp kernels) when the driveline command is a
    pedal position: its unit is % (`throttle_ped_cmd(%)`, `--columns trq=Throttle:%`), or it has no unit and
    its name says so (`Throttle Position`, `APP`: PEDAL_NAME_WORDS). An engine's wheel force is a nonlinear
    function of the pedal (part-load map, torque curve); a torque command (N m, or no unit and no pedal
    name: the data contract's torque) is a force up to the gear ratio and stays linear."""
    if not (drive_t.enabled and drive.has(drive_t.input)):
        return False, None
    unit = command_unit(drive, drive_t.input)
    if unit.strip().casefold() in PEDAL_UNITS:
        what = unit
    elif not unit.strip() and (name := _names_a_pedal(drive, drive_t.input)) is not None:
        what = f"no unit, and the column name {name!r} names a pedal"
    else:
        return False, None
    return True, (f"the driveline command is a pedal position ({what}): the drive adds ramp kernels on max(T - kappa_j, 0) "
                  f"per gear, a linear spline of the pedal-to-force map (docs/model.md, [drive] pedal_map)")


def resolve_knots(spec: ModelSpec, command: np.ndarray, train: np.ndarray) -> tuple[ModelSpec, str | None]:
    """Fill `[drive] pedal_knots = "auto"`: kappa_j = lo + f_j (hi - lo) over the command's training range
    [lo, hi], f_j = PEDAL_KNOT_FRACTIONS, rounded to float32 (as the graph holds constants)."""
    if "drive.pedal_knots" not in spec.auto:
        return spec, None
    x = np.asarray(command, dtype=np.float64)[np.asarray(train, dtype=bool)]
    lo, hi = (float(np.min(x)), float(np.max(x))) if x.size else (0.0, 0.0)
    if not hi > lo:
        raise DataError(f"command '{spec.drive.input}' is constant on the training segment: the pedal map has no range "
                        "to place its knots on; set [drive] pedal_map = false")
    knots = tuple(float(np.float32(lo + f * (hi - lo))) for f in PEDAL_KNOT_FRACTIONS)
    drive_t = replace(spec.drive, pedal_knots=knots)
    note = (f"pedal map knots {', '.join(f'{k:.4g}' for k in knots)} (at {', '.join(f'{f:.2f}' for f in PEDAL_KNOT_FRACTIONS)} "
            f"of the command's training range {lo:.4g}..{hi:.4g})")
    return spec.replace(drive=drive_t, auto=spec.auto - {"drive.pedal_knots"}), note


def complete_drive(spec: ModelSpec, drive: Drive) -> Drive:
    """The drive as a resolved single-speed spec reads it: without a gear column the gear is 1 throughout."""
    if not (spec.drive.enabled and spec.drive.gears == SINGLE_SPEED) or drive.has("gear"):
        return drive
    frame = drive.frame.copy()
    frame["gear"] = 1.0
    return replace(drive, frame=frame, absent=drive.absent - {"gear"})


def resolve_bound(spec: ModelSpec, rmse_backbone: float) -> tuple[ModelSpec, str | None]:
    """Fill `[residual] bound_mps2 = "auto"` from the stage-1 backbone's RMSE on the fit windows (`spec.auto_bound`)."""
    if "residual.bound_mps2" not in spec.auto:
        return spec, None
    b = auto_bound(rmse_backbone)
    res = replace(spec.residual, bound_mps2=b)
    note = (f"residual bound B = {b:.3f} m/s^2 (\"auto\": the paper's 0.45 scaled by this backbone's fit RMSE "
            f"{rmse_backbone:.4f} / the paper's 0.1087, never below 0.45)")
    return spec.replace(residual=res, auto=spec.auto - {"residual.bound_mps2"}), note


AUTO_BOUND_MIN_RATIO = 1.1  # a ratio bound within 10 % of the paper's is not worth a second epoch selection


def bound_candidates(spec: ModelSpec, rmse_backbone: float) -> tuple[float, ...]:
    """The residual bounds `bound_mps2 = "auto"` chooses between on the monitor segment: the paper's 0.45 and
    the ratio bound `spec.auto_bound` when it is at least AUTO_BOUND_MIN_RATIO times larger; an explicit bound
    is the only candidate."""
    if "residual.bound_mps2" not in spec.auto:
        return (spec.residual.bound_mps2,)
    b = auto_bound(rmse_backbone)
    return (PAPER_BOUND_MPS2, b) if b >= AUTO_BOUND_MIN_RATIO * PAPER_BOUND_MPS2 else (PAPER_BOUND_MPS2,)


def bound_spec(spec: ModelSpec, bound: float) -> ModelSpec:
    """`spec` with the residual bound resolved to `bound`."""
    return spec.replace(residual=replace(spec.residual, bound_mps2=float(bound)), auto=spec.auto - {"residual.bound_mps2"})
