"""`phvehicle fleet`: inputs -> one Dask task per vehicle -> fleet tables, outliers, figures, fleet.md."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from phvehicle.fleet import engine
from phvehicle.fleet.inputs import read_inputs
from phvehicle.fleet.progress import FleetProgress
from phvehicle.fleet.rows import error_row
from phvehicle.fleet.task import ROWS_DIR, VehicleJob, completed, fingerprint, job_options, run_folder
from phvehicle.api import VehicleModel
from phvehicle.report.run import RunError, check_out_dir
from phvehicle.training.presets import DEFAULT_PRESET

Log = Callable[[str], None]


@dataclass
class FleetSummary:
    out: Path
    rows: list[dict[str, Any]]
    trips: list[dict[str, Any]]
    skipped: list[str] = field(default_factory=list)
    workers: int | None = None
    seconds: float = 0.0

    @property
    def failed(self) -> list[str]:
        return [r["vehicle"] for r in self.rows if r["status"] != "ok"]


def run_fleet(source: Path, out: Path, *, workers: int | None = None, scheduler: str | None = None,
              model: Path | None = None, mass_kg: float | None = None, columns: str | None = None,
              preset: str = DEFAULT_PRESET, settings: dict[str, Any] | None = None, seed: int | None = None,
              drop_invalid: bool = False, force: bool = False, quiet: bool = False, children: bool = False,
              log: Log | None = None) -> FleetSummary:
    """Identify every vehicle of `source` into `out`; complete vehicles are skipped unless `force`.

    `children`: whether a LocalCluster's workers may start the in-fit child processes (docs/fleet.md,
    "In-fit child processes": measured, off by default). On an external cluster a task starts them only
    where its worker process is not daemonic.
    """
    say = log or (lambda m: None)
    t0 = time.perf_counter()
    if workers is not None and scheduler:
        raise RunError("--workers sizes the embedded LocalCluster; with --scheduler the cluster's own workers run")
    if workers is not None and workers < 1:
        raise RunError(f"--workers must be >= 1, got {workers}")
    # a bad preset, model or setting is refused before anything is read or written
    VehicleModel(mass_kg=mass_kg, preset=preset, model=model, seed=seed, settings=settings).resolve()
    vehicles = read_inputs(source)
    out = check_out_dir(out)
    _check_fleet_dir(out)
    options = {"columns": columns, "model": str(model) if model else None, "mass_kg": mass_kg, "preset": preset,
               "settings": dict(settings or {}), "seed": seed, "drop_invalid": drop_invalid}
    with _locked(out):
        _remove_stale_staging(out)
        stored: dict[str, dict[str, Any]] = {}
        changed: dict[str, dict[str, Any]] = {}
        jobs: list[VehicleJob] = []
        threads = int(os.environ.get("PHVEHICLE_THREADS", "1"))
        for v in vehicles:
            fp = fingerprint(job_options(options), v)
            done = None if force else completed(out, v.name, fp)
            if done is not None:
                stored[v.name] = done
                continue
            if not force and run_folder(out, v.name).exists():
                reason = (f"{run_folder(out, v.name)}: a run folder of other inputs (or an unfinished fleet) "
                          "exists; use --force to refit the vehicle")
                changed[v.name] = {"row": error_row(v.name, len(v.trips), reason), "trips": []}
                continue
            jobs.append(VehicleJob(vehicle=v, out=str(out), force=force, threads=threads,
                                   children=children if not scheduler else None, fingerprint=fp, **options))
        results: dict[str, dict[str, Any]] = {**stored, **changed}
        n_workers = None if scheduler else (workers or engine.default_workers(len(jobs)))
        if stored:
            say(f"{len(stored)} vehicle(s) complete in {out / 'vehicles'}: skipped (use --force to refit them)")
        if jobs:
            where = scheduler or f"LocalCluster, {n_workers} process worker(s) x 1 thread"
            say(f"identifying {len(jobs)} vehicle(s) on {where}")
            progress = FleetProgress(len(jobs), len(stored), quiet)

            def on_result(res: dict[str, Any]) -> None:
                results[res["row"]["vehicle"]] = res
                progress.result(res["row"]["status"] == "ok")

            try:
                with engine.fleet_client(n_workers or 1, scheduler, children) as client:
                    engine.run_tasks(client, jobs, progress, on_result)
            finally:
                progress.close()
                if not scheduler:  # the workers are gone: what a killed or interrupted task staged is stale
                    _remove_stale_staging(out)
        rows = [results[v.name]["row"] for v in vehicles]
        trips = [t for v in vehicles for t in results[v.name]["trips"]]
        summary = FleetSummary(out, rows, trips, sorted(stored), n_workers)
        summary.seconds = time.perf_counter() - t0
        from phvehicle.fleet.report import write_fleet_report

        write_fleet_report(summary, {"source": str(source), "engine": scheduler or f"LocalCluster x {n_workers}",
                                     "seconds": summary.seconds})
    return summary


def _check_fleet_dir(out: Path) -> None:
    """A fleet folder is new, empty, or one this command wrote (it holds .fleet/)."""
    if out.exists() and not out.is_dir():
        raise RunError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / ROWS_DIR).is_dir():
        raise RunError(f"{out}: exists and is not a phvehicle fleet folder (no {ROWS_DIR}/); choose another --out")
    try:
        (out / ROWS_DIR).mkdir(parents=True, exist_ok=True)
        (out / "vehicles").mkdir(exist_ok=True)
    except OSError as exc:
        raise RunError(f"{out}: cannot create the fleet folder ({exc.strerror or exc})") from None


@contextlib.contextmanager
def _locked(out: Path) -> Iterator[None]:
    """One fleet command per folder at a time (a second one would see the first one's staging as stale)."""
    with open(out / ROWS_DIR / "lock", "w") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise RunError(f"{out}: another phvehicle fleet command is running on this folder") from None
        yield


def _remove_stale_staging(out: Path) -> None:
    """Staging folders left by a worker that was killed mid-vehicle (never a published run)."""
    for p in (out / "vehicles").glob(".*.staging-*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in (out / "vehicles").glob(".*.replaced-*"):
        shutil.rmtree(p, ignore_errors=True)
    for p in (out / ROWS_DIR).glob(".*.tmp"):
        p.unlink(missing_ok=True)

