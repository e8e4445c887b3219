"""Rebuild a fitted vehicle from a run folder (for evaluate, predict and export)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from phvehicle.models.postprocess import clamp_parameters
from phvehicle.models.spec import ModelSpec, load_spec
from phvehicle.models.vehicle import VehicleModel, build_vehicle
from phvehicle.report.run import RunError, RunPaths, read_json


@dataclass
class LoadedRun:
    paths: RunPaths
    spec: ModelSpec
    model: VehicleModel
    state: dict[str, Any]
    max_clamp: float
    blackbox: VehicleModel | None = None  # the baseline on raw windows (`models.blackbox`); None: fitted without it

    @property
    def b_star(self) -> float:
        return float(self.state["b_star"])

    @property
    def min_speed_mps(self) -> float:
        """The protocol's moving-sample threshold the run was fitted with (RMSE counts v >= it)."""
        return float(self.state.get("min_speed_mps", self.state.get("data", {}).get("min_speed_mps", 1.0)))

    @property
    def gear_windows(self) -> dict[int, int]:
        return {int(k): int(v) for k, v in self.state.get("gear_windows", {}).items()}


def load_run(root: str | Path) -> LoadedRun:
    """Spec, normalisation and parameters of a run, passed again through the clamping layer."""
    paths = RunPaths(Path(root))
    if not paths.root.is_dir():
        raise RunError(f"{paths.root}: run folder not found")
    if not paths.metrics.exists():
        raise RunError(f"{paths.root}: no metrics.json; not a complete phvehicle run")
    state = read_json(paths.state)
    if state.get("format") != "phvehicle-run-1":
        raise RunError(f"{paths.state}: unknown run format {state.get('format')!r}")
    spec_file = paths.spec if paths.spec.exists() else paths.model / "spec.toml"  # spec.toml: runs before 0.2
    spec = load_spec(spec_file).with_mass(float(state["mass_kg"]))
    if not spec.resolved:
        raise RunError(f"{paths.spec}: keys {sorted(spec.auto)} are \"auto\"; a run stores its resolved spec "
                       "(written by an older phvehicle? fit again)")
    template = build_vehicle(spec, state["scales"], seed=int(state.get("seed", 7)), with_losses=False)
    values = {k: np.asarray(v, dtype=np.float64) for k, v in state["parameters"].items()}
    unknown = set(values) - set(template.params)
    if unknown:
        raise RunError(f"{paths.state}: parameters {sorted(unknown)} do not belong to the run's model spec")
    values, worst = clamp_parameters(values, template.params)
    model = build_vehicle(spec, state["scales"], values, seed=int(state.get("seed", 7)), with_losses=False)
    from phvehicle.report.blackbox_files import read_blackbox

    return LoadedRun(paths, spec, model, state, worst, read_blackbox(paths, spec, state["scales"]))
