"""`VehicleModel`: the Python API, in scikit-learn's estimator conventions.

    from phvehicle import VehicleModel, load_drive
    drive = load_drive("trip.csv", columns={"vel": "Speed:kmh"})
    m = VehicleModel(mass_kg=1500).fit(drive)
    m.predict(drive)            # a_hat per sample [m/s^2]
    m.forces(drive)             # a_hat, a_fir and every channel force [N] per sample
    m.simulate(drive, v0=12.0)  # free-run speed under the drive's commands
    m.parameters_, m.intervals_, m.diagnostics_, m.report_
    m.save("run/"); VehicleModel.load("run/").export("out/", format="torch")

Hyperparameters are stored unchanged by `__init__`; `fit` does the work (the two-stage protocol of
section 4, eq. 34-46) and returns self; what it learns ends in `_`. The command line and the fleet run
this same code.
"""

from __future__ import annotations

import inspect
import shutil
import tempfile
import weakref
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import pandas as pd

from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import Drive
from phvehicle.report.run import RunError, RunPaths, read_json, staged_run

DriveLike = Drive | pd.DataFrame | str | Path
EXPORT_FORMATS = ("torch", "onnx", "json", "fused")


class NotFittedError(ValueError, AttributeError):
    """A fitted attribute or method used before `fit` or `load` (scikit-learn's name)."""


def as_drive(data: DriveLike | Iterable[DriveLike], columns: Mapping[str, str] | str | None = None) -> Drive:
    """A Drive from a Drive, a DataFrame (contract columns, docs/data.md), a log file or folder, a manifest CSV (columns vehicle,path), or a list of them
    (pooled in order, one trip each, as `fit FOLDER` pools a folder)."""
    if isinstance(data, Drive):
        return data
    if isinstance(data, pd.DataFrame):  # through the loader, so a frame is validated exactly as a file is
        with tempfile.TemporaryDirectory(prefix="phvehicle-frame-") as tmp:
            path = Path(tmp) / "dataframe.csv"
            data.to_csv(path, index=False)
            return as_drive(path, columns)
    cmap = parse_column_map(columns) if isinstance(columns, str) else (dict(columns) if columns else None)
    if isinstance(data, (str, Path)):
        path = Path(data)
        from phvehicle.fleet.manifest_data import is_manifest, load_manifest_drive

        if is_manifest(path):  # one vehicle's trips, with their trip_mass_kg
            col_text = columns if isinstance(columns, str) else (
                ",".join(f"{k}={v}" for k, v in columns.items()) if columns else None)
            return load_manifest_drive(path, col_text)
        return load_drive(path, cmap)
    items = list(data)
    if items and all(isinstance(d, (str, Path)) for d in items):
        from phvehicle.fleet.inputs import Trip, Vehicle
        from phvehicle.fleet.loading import load_vehicle

        col_text = columns if isinstance(columns, str) else (
            ",".join(f"{k}={v}" for k, v in columns.items()) if columns else None)
        return load_vehicle(Vehicle("data", tuple(Trip(Path(p)) for p in items)), col_text)[0]
    raise TypeError("expected a Drive (phvehicle.load_drive), a DataFrame, a log path, a manifest CSV, or a list of log paths")


class VehicleModel:
    """The port-Hamiltonian-inspired vehicle (eq. 18), identified with the paper's protocol.

    Parameters
    ----------
    mass_kg : the vehicle's nominal mass M [kg] (eq. 7); None keeps the spec's.
    preset : "best" (the best measured configuration) or "paper" (the paper's model and protocol exactly).
    model : a model TOML (docs/model.md), e.g. a run's model/resolved.toml; None: the preset on default.toml.
    seed : the random seed of every stochastic step.
    settings : overrides as in `phvehicle fit --set`: {"stage1": "lsq", "residual.bound_mps2": "auto"}.
    verbose : protocol messages and per-epoch progress on stderr.
    """

    def __init__(self, mass_kg: float | None = None, preset: str = "best", model: str | Path | None = None,
                 seed: int | None = None, settings: Mapping[str, Any] | None = None, verbose: bool = False) -> None:
        self.mass_kg = mass_kg
        self.preset = preset
        self.model = model
        self.seed = seed
        self.settings = settings
        self.verbose = verbose

    # -- scikit-learn's parameter protocol ----------------------------------------------------------

    @classmethod
    def _param_names(cls) -> list[str]:
        return [p for p in inspect.signature(cls.__init__).parameters if p != "self"]

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._param_names()}

    def set_params(self, **params: Any) -> "VehicleModel":
        for name, value in params.items():
            if name not in self._param_names():
                raise ValueError(f"invalid parameter {name!r} for VehicleModel; valid: {', '.join(self._param_names())}")
            setattr(self, name, value)
        return self

    def __repr__(self) -> str:
        given = {k: v for k, v in self.get_params().items() if v != inspect.signature(type(self).__init__).parameters[k].default}
        return f"VehicleModel({', '.join(f'{k}={v!r}' for k, v in given.items())})"

    # -- fitting ------------------------------------------------------------------------------------

    def resolve(self) -> Any:
        """The spec and protocol `fit` will run (training.presets.resolve), without fitting."""
        from phvehicle.training.presets import parse_settings, resolve

        overlay = parse_settings([f"{k}={_literal(v)}" for k, v in (self.settings or {}).items()])
        return resolve(self.preset, self.model, mass_kg=self.mass_kg, seed=self.seed, settings=overlay)

    def fit(self, data: DriveLike | Iterable[DriveLike], columns: Mapping[str, str] | str | None = None, *,
            out: str | Path | None = None, force: bool = False, log: Callable[[str], None] | None = None,
            progress: Any = None, label: str | None = None, parallel: bool = True, t_start: float | None = None,
            before_publish: Callable[[Any, dict[str, Any]], None] | None = None) -> "VehicleModel":
        """Identify the vehicle from `data` (section 4): stage 1 (eq. 40-42), epoch selection and the final
        residual (eq. 43-46), the black box, evaluation on the validation segment; returns self.

        The run folder is staged and published atomically at `out` (refused before any work if it exists and
        not `force`), or in a private folder that `save` publishes later."""
        from phvehicle.report.fitrun import fit_into_run

        resolved = self.resolve()
        drive = as_drive(data, columns)
        say = log if log is not None else (_stderr if self.verbose else None)
        if out is None:
            work = tempfile.mkdtemp(prefix="phvehicle-fit-")
            self._cleanup = weakref.finalize(self, shutil.rmtree, work, True)
        folder = Path(out) if out is not None else Path(work) / "run"
        result, metrics = fit_into_run(drive, resolved.spec, resolved.spec_path, resolved.config, folder, force=force,
                                       file_label=label, blackbox=resolved.protocol.blackbox, parallel=parallel,
                                       log=say, progress=progress, t_start=t_start, preset=resolved.preset,
                                       protocol=resolved.protocol, before_publish=before_publish)
        self._set_fitted(folder, metrics)
        self.result_ = result
        return self

    def _set_fitted(self, folder: Path, metrics: dict[str, Any]) -> None:
        from phvehicle.report.loadrun import load_run

        self.run_ = load_run(folder)
        self.metrics_ = metrics
        self.spec_ = self.run_.spec
        self.parameters_ = metrics["parameters"]
        self.intervals_ = (metrics.get("uncertainty") or {}).get("intervals", {})
        self.not_identified_ = (metrics.get("uncertainty") or {}).get("not_identified", {})
        self.diagnostics_ = metrics["diagnostics"]
        self.rmse_ = metrics["rmse_val"]
        self.warnings_ = metrics["warnings"]
        self.report_ = RunPaths(folder).report.read_text(encoding="utf-8")

    def _fitted(self) -> Any:
        run = getattr(self, "run_", None)
        if run is None:
            raise NotFittedError("this VehicleModel is not fitted yet: call fit(data) or VehicleModel.load(run)")
        return run

    # -- using the model ----------------------------------------------------------------------------

    def forces(self, data: DriveLike, columns: Mapping[str, str] | str | None = None) -> pd.DataFrame:
        """Per sample with a full history window: time, vel, the corrected target, a_hat, a_fir and every
        channel force [N] (eq. 15), and the extrapolation flags; the table `phvehicle predict` writes."""
        from phvehicle.report.apply import prediction_table

        run = self._fitted()
        return prediction_table(run, as_drive(data, columns))[0]

    def predict(self, data: DriveLike, columns: Mapping[str, str] | str | None = None) -> np.ndarray:
        """a_hat [m/s^2] (eq. 18 with the residual, eq. 43) at each sample of `data` on the 20 Hz grid; NaN
        where the model's history window is not yet full (the first n_h - 1 samples of each segment)."""
        from phvehicle.report.apply import prediction_table

        run = self._fitted()
        table, _, ends, n = prediction_table(run, as_drive(data, columns), with_index=True)
        out = np.full(n, np.nan)
        out[ends] = table["a_hat"].to_numpy()
        return out

    def simulate(self, data: DriveLike, v0: float | None = None,
                 columns: Mapping[str, str] | str | None = None) -> np.ndarray:
        """Free-run speed [m/s] under the commands of `data` (closed loop, v_{k+1} = v_k + dt a_hat_k, v >= 0),
        each contiguous stretch from its measured initial speed, or the first from `v0`; NaN outside."""
        from phvehicle.report.apply import free_run_speed

        run = self._fitted()
        return free_run_speed(run, as_drive(data, columns), v0)

    def evaluate(self, data: DriveLike, columns: Mapping[str, str] | str | None = None, *, adapt_mass: bool = False,
                 mass_figure: str | Path | None = None) -> dict[str, Any]:
        """RMSE of the proposed model, the structured FIR and the black box, and the port diagnostics, on new data
        (the `phvehicle evaluate --json` object); `adapt_mass` adds each trip's mass estimated online, strictly
        causally (models/massadapt.py), and the RMSE at it; `mass_figure` writes the mass trace."""
        from phvehicle.report.apply import evaluate_run

        run = self._fitted()
        return evaluate_run(run, as_drive(data, columns), adapt_mass=adapt_mass,
                            mass_figure=Path(mass_figure) if mass_figure is not None else None)

    # -- files --------------------------------------------------------------------------------------

    def save(self, path: str | Path, force: bool = False) -> Path:
        """Publish the run folder (metrics.json, report.md, figures/, model/, export/) at `path`, atomically;
        an existing run is replaced only with `force`."""
        src = self._fitted().paths.root
        with staged_run(Path(path), force) as paths:
            shutil.copytree(src, paths.root, dirs_exist_ok=True)
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> "VehicleModel":
        """A fitted VehicleModel from a run folder written by `save` or `phvehicle fit`."""
        from phvehicle.report.loadrun import load_run

        run = load_run(path)
        metrics = read_json(run.paths.metrics)
        protocol = metrics.get("config", {})
        model = cls(mass_kg=run.spec.mass, preset=metrics.get("preset") or "best", model=run.paths.spec,
                    seed=protocol.get("seed"))
        model._set_fitted(run.paths.root, metrics)
        model.result_ = None
        return model

    def export(self, out: str | Path, format: str = "torch") -> list[Path]:
        """The inference model as a standalone torch module, ONNX, nnodely JSON or the fused TorchScript
        evaluator (docs/export.md), and for torch and ONNX the run's black box beside it; returns the written
        paths, the model's first."""
        from phvehicle.models import export, fused
        from phvehicle.report.run import check_out_dir

        if format not in EXPORT_FORMATS:
            raise ValueError(f"export format {format!r}: expected one of {', '.join(EXPORT_FORMATS)}")
        run = self._fitted()
        out = check_out_dir(Path(out))
        root = run.paths.root.resolve()
        if out == root or root in out.parents:
            raise RunError(f"{out}: points inside the run folder {root}; runs are never modified, choose a path outside it")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RunError(f"{out}: cannot create the output folder ({exc.strerror or exc})") from None
        writer = {"torch": export.export_torch, "onnx": export.export_onnx, "json": export.save_model_json,
                  "fused": fused.export_fused}[format]
        paths = [Path(writer(export.inference_model(run.model, workspace=out), out))]
        if run.blackbox is not None and format in ("torch", "onnx"):
            paths.append(Path(writer(run.blackbox, out, "blackbox")))
        return paths


def inspect_drive(data: DriveLike, columns: Mapping[str, str] | str | None = None, *, split: str = "auto",
                  acc_frame: str = "auto", smoothing_m: float | None = None) -> dict[str, Any]:
    """What `phvehicle inspect --json` prints: format, channels, trips, splits, bias b* (eq. 35), grade, the
    1.25 s window inconsistency; `smoothing_m` defaults to the spec's `[grade] smoothing_m`."""
    from phvehicle.datasets.preprocessing import prepare, summary
    from phvehicle.models.spec import load_spec

    drive = as_drive(data, columns)
    smoothing_m = load_spec().grade.smoothing_m if smoothing_m is None else smoothing_m

    v = drive.column("vel")
    if not np.any(v > 0):
        from phvehicle.datasets.schema import DataError

        raise DataError(f"{drive.source}: column 'vel': the vehicle never moves (speed 0 in all {drive.n} rows); "
                        "there is no distance to split and no dynamics to identify")
    prep = prepare(drive, smoothing_m, require_splits=False, split=split, acc_frame=acc_frame)
    out: dict[str, Any] = {
        "source": drive.source,
        "format": drive.format,
        "n_samples": drive.n,
        "sample_rate_hz": 1.0 / drive.dt,
        "duration_s": drive.n * drive.dt,
        "segments": int(drive.frame["segment"].nunique()),
        "gears": sorted(int(g) for g in np.unique(drive.column("gear"))) if drive.has("gear") else [],
        "channels": sorted(drive.present),
        "gear_source": drive.gear_source,
        "acc_source": drive.acc_source,
        "gear_ratios_rpm_per_mps": {str(g): r for g, r in drive.gear_ratios.items()},
        "engine_steps": 0 if prep.engine_step is None else int(np.count_nonzero(prep.engine_step)),
        "conversions": sorted({c.describe() for c in drive.conversions}),
        "trips": [{"file": t.source, "samples": t.stop - t.start,
                   "segments": int(drive.frame["segment"].iloc[t.start:t.stop].nunique())} for t in drive.trip_list()],
        "speed_range_mps": [float(v.min()), float(v.max())],
        "absent_columns": sorted(drive.absent),
        "has_truth": drive.has_truth,
        "official_split": drive.official_split,
    }
    out.update(summary(prep))
    out["notes"] = list(drive.notes) + list(prep.warnings)
    return out


def _literal(value: Any) -> str:
    """A Python value as the text `--set` reads (TOML literal)."""
    from phvehicle.models.spec import toml_value

    if isinstance(value, str):
        return value
    return toml_value(value)


def _stderr(msg: str) -> None:
    import sys

    print(msg, file=sys.stderr, flush=True)


__all__ = ["VehicleModel", "NotFittedError", "as_drive", "inspect_drive", "load_drive"]
