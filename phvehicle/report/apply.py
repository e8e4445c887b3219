"""Apply a trained run to new data: `evaluate` (metrics, diagnostics) and `predict` (per-sample CSV)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from phvehicle.datasets.alignment import shift_acc
from phvehicle.datasets.preprocessing import prepare
from phvehicle.datasets.schema import DataError, Drive
from phvehicle.datasets.windows import valid_ends
from phvehicle.models.postprocess import forces
from phvehicle.models.resolve import complete_drive
from phvehicle.models.spec import check_drive
from phvehicle.report import evaluation as ev
from phvehicle.report.loadrun import LoadedRun, load_run
from phvehicle.report.run import write_text



def at_declared_mass(run: LoadedRun, drive: Drive) -> LoadedRun:
    """The run whose balance reads the drive's declared trip mass (docs/equations.md, "A declared trip mass"):
    a run fitted at the nominal mass is rebuilt with the same parameters and `[vehicle] trip_mass` on; a run
    fitted with declared masses applied to data without one is at the nominal mass (r = 1)."""
    if not drive.has("mass") or run.spec.vehicle.trip_mass:
        return run
    from dataclasses import replace

    from phvehicle.models.vehicle import build_vehicle

    spec = run.spec.with_trip_mass(True)
    model = build_vehicle(spec, run.model.scales, run.model.parameter_values(),
                          seed=int(run.state.get("seed", 7)), with_losses=False)
    return replace(run, spec=spec, model=model)


def _prepared(run: LoadedRun, drive: Drive):
    if not drive.acc_derived:  # the logger's delay found at fit; a target derived from the speed has none
        drive = shift_acc(drive, int(run.state.get("acc_lag_samples", 0)))
    drive = complete_drive(run.spec, drive)
    check_drive(run.spec, drive)
    prep = prepare(drive, run.spec.grade.smoothing_m, b_star=run.b_star,
                   kappa=float(run.state.get("acc_kappa", 0.0)) if drive.has("alt") else None)
    history = max(run.model.windows.values())
    ends = valid_ends(drive.frame["segment"].to_numpy(), history)
    if ends.size == 0:
        raise DataError(f"{drive.source}: {drive.n} rows (lines 2-{drive.n + 1}) in the longest segment are fewer than "
                        f"the model's history window of {history} samples")
    return prep, ends


def _target_warnings(run: LoadedRun, drive: Drive) -> list[str]:
    """Where the run's target and this data's differ: an accelerometer on one side, dv/dt of the speed on the other."""
    trained = run.state.get("data", {}).get("acc_source", "logged")
    if drive.acc_derived and trained != "speed":
        return [f"this data has no accelerometer: the target is dv/dt of the speed (b* = 0, kinematic), not the run's "
                f"accelerometer corrected by its b* = {run.b_star:.5f} m/s^2 and kappa"]
    if not drive.acc_derived and trained == "speed":
        return ["the run was trained on dv/dt of the speed (no accelerometer): this data's accelerometer is the target "
                "as logged (b* = 0, kinematic), its own bias and any gravity in it are not removed"]
    return []


def _gear_warnings(run: LoadedRun, prep, ends: np.ndarray) -> tuple[list[str], np.ndarray]:
    weak = ev.unfitted_gears(prep, ends, run.gear_windows, int(run.state.get("min_gear_windows", 100)))
    if not weak["gears"]:
        return [], np.zeros(len(ends), dtype=bool)
    g = np.rint(prep.drive.column("gear")[ends]).astype(int)
    flag = np.isin(g, weak["gears"])
    return [f"gear(s) {weak['gears']} were not identified in training; {int(flag.sum())} samples are flagged "
            "(column flag_unfitted_gear) and excluded from the RMSE"], flag


def _outside(run: LoadedRun, prep, ends: np.ndarray) -> np.ndarray:
    """True at the windows that read an input outside the run's training range (extrapolation guard)."""
    flags = ev.outside_range(prep, ends, run.state.get("input_ranges", {}), run.model.windows)
    anyf = np.zeros(len(ends), dtype=bool)
    for f in flags.values():
        anyf |= f
    return anyf


def _outside_warning(flag: np.ndarray) -> list[str]:
    if not flag.any():
        return []
    return [f"{int(flag.sum())} of {flag.size} samples ({100 * flag.mean():.1f} %) read an input outside the run's "
            "training range: the model extrapolates there (column flag_outside_training_range)"]


def _run(root: str | Path | LoadedRun, drive: Drive) -> LoadedRun:
    """The run (a folder or one already loaded) at the drive's declared trip mass, if it declares one."""
    return at_declared_mass(root if isinstance(root, LoadedRun) else load_run(root), drive)


def evaluate_run(root: str | Path | LoadedRun, drive: Drive, *, adapt_mass: bool = False,
                 mass_figure: Path | None = None) -> dict[str, Any]:
    """RMSE (moving samples, v >= the run's min_speed_mps, identified gears) and port diagnostics of a run on a drive.
    With `adapt_mass`, also each trip's mass estimated online and the adapted RMSE (`report.adaptation`), and the
    mass trace written to `mass_figure` when given."""
    run = _run(root, drive)
    prep, ends = _prepared(run, drive)
    warnings, flag = _gear_warnings(run, prep, ends)
    warnings += _target_warnings(run, drive)
    out = ev.outputs_at(run.model, prep, ends)
    moving = (prep.drive.column("vel")[ends] >= run.min_speed_mps) & ~flag
    y = prep.acc_bar[ends]
    values = run.model.parameter_values()
    flags = ev.outside_range(prep, ends[moving], run.state.get("input_ranges", {}), run.model.windows)
    extrapolation = ev.extrapolation_summary(flags, int(moving.sum()))
    warnings += _outside_warning(_outside(run, prep, ends[moving]))
    rmse = {"proposed": ev.rmse(out["a_hat"][moving], y[moving]),
            "structured_fir": ev.rmse(out["a_fir"][moving], y[moving])}
    if run.blackbox is not None:
        rmse["blackbox"] = ev.rmse(ev.outputs_at(run.blackbox, prep, ends)["a_bb"][moving], y[moving])
    stretch = ev.longest_run(ends)  # as fit's free run over val_all: stops included
    free = {"proposed": ev.freerun_metrics(run.model, prep, stretch)[0],
            **ev.freerun_models(run.model, run.blackbox, prep, stretch)}
    adaptation = None
    if adapt_mass:
        from phvehicle.report.adaptation import adaptation_block, adapted, write_mass_figure

        traces = adapted(run, prep, ends, moving)
        adaptation = adaptation_block(run, prep, ends, moving, y, traces)
        if mass_figure is not None:
            truth = (prep.drive.truth or {}).get("mass_kg")  # the simulator's truth.json (of the first trip)
            write_mass_figure(mass_figure, prep, ends, traces["proposed"], run.spec.mass, truth)
    return {
        "run": str(run.paths.root), "data": drive.source, "windows": int(moving.sum()),
        "b_star_from_run": run.b_star,
        "rmse": rmse,
        **({"mass_adaptation": adaptation} if adaptation is not None else {}),
        "free_run": free,
        "diagnostics": ev.port_diagnostics(run.model, prep, ends, out) | {"max_clamp": run.max_clamp},
        "extrapolation": extrapolation,
        "truth": ev.truth_comparison(run.model, prep, ends[moving], {k: v[moving] for k, v in out.items()}, values),
        "warnings": warnings + list(drive.notes),
    }


def predict_run(root: str | Path | LoadedRun, drive: Drive, out_csv: Path, *,
                adapt_mass: bool = False) -> tuple[int, list[str]]:
    """Per sample: time, a_hat, a_fir and every channel force [N]; written atomically. With `adapt_mass` also
    `a_hat_adapted` and `mass_adapted_kg`, the mass estimated from the samples before each one."""
    table, warnings = prediction_table(root, drive, adapt_mass=adapt_mass)
    write_text(out_csv, table.to_csv(index=False, float_format="%.6g", lineterminator="\n"))
    return len(table), warnings


def prediction_table(root: str | Path | LoadedRun, drive: Drive, *, adapt_mass: bool = False,
                     with_index: bool = False) -> tuple:
    """(table, warnings) of `predict`: one row per sample with a full history window; `with_index` adds the
    rows' sample indices in the prepared drive and its length: (table, warnings, ends, n)."""
    run = _run(root, drive)
    prep, ends = _prepared(run, drive)
    warnings, flag = _gear_warnings(run, prep, ends)
    warnings += _target_warnings(run, drive)
    out = ev.outputs_at(run.model, prep, ends)
    F = forces(out, ev.mass_at(run.model, prep, ends))
    gamma = ev.mass_factor_at(run.model, prep, ends)
    outside = _outside(run, prep, ends)
    warnings += _outside_warning(outside)
    extra = {}
    if adapt_mass:
        from phvehicle.report.adaptation import adapted

        use = (prep.drive.column("vel")[ends] >= run.min_speed_mps) & ~flag
        trace = adapted(run, prep, ends, use)["proposed"]
        extra = {"a_hat_adapted": trace.a_hat, "mass_adapted_kg": trace.mass_kg}
    table = pd.DataFrame({
        "time": prep.drive.frame["time"].to_numpy()[ends],
        "vel": prep.drive.column("vel")[ends],
        "acc_corrected": prep.acc_bar[ends],
        "a_hat": out["a_hat"], "a_fir": out["a_fir"], **extra,
        **({"a_bb": ev.outputs_at(run.blackbox, prep, ends)["a_bb"]} if run.blackbox is not None else {}),
        **{f"F_{name}_N": f for name, f in F.channels.items()},
        **({"mass_factor": gamma} if np.any(gamma != 1.0) else {}),
        "flag_unfitted_gear": flag.astype(int),
        "flag_outside_training_range": outside.astype(int),
    })
    return (table, warnings, ends, prep.drive.n) if with_index else (table, warnings)


def free_run_speed(run: LoadedRun, drive: Drive, v0: float | None = None) -> np.ndarray:
    """Closed-loop speed under the drive's commands (models/freerun.py), per contiguous stretch of windows
    from its measured initial speed, the first from `v0` (its history held at v0); NaN outside."""
    from phvehicle.models.freerun import free_run

    run = _run(run, drive)
    prep, ends = _prepared(run, drive)
    series = dict(prep.series())
    if v0 is not None:
        if not (np.isfinite(v0) and v0 >= 0):
            raise ValueError(f"v0 must be a speed >= 0 m/s, got {v0}")
        v = np.array(series["vel"], dtype=np.float64)
        v[: int(ends[0]) + 1] = v0
        series["vel"] = v
    out = np.full(prep.drive.n, np.nan)
    out[ends] = free_run(run.model, series, ends, prep.drive.dt).v
    return out
