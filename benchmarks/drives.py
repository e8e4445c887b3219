"""Benchmark drives: the default drive at N times its length, with the protocol split scaled along.

The default drive is 50 min / ~55 km, split by distance at 36 km (fit 0-30, monitor 30-36). A
longer drive split the same way would keep the training set at 36 km and only grow the validation
set, so an N-times drive is written as the benchmark's two-file layout
(`trainingset/TrainingData.csv`, `validationset/ValidationData.csv`) with the official split at
36*N km: every protocol set (fit, monitor, train, validation) then grows N times. The loader reads
such a folder as the official split (windows never cross the two files).

Drives are cached by seed, length and the simulator's source digest (a re-tuned simulator never
serves a stale drive).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np

DEFAULT_MINUTES = 50.0
TRAIN_KM_PER_DEFAULT = 36.0


def simulator_digest() -> str:
    from phvehicle.datasets.embedded import simulator_digest as digest

    return digest()


def scaled_drive(factor: float, cache: Path, seed: int = 7) -> Path:
    """Folder holding simulate(seed, 50*factor min) with the official split at 36*factor km."""
    from phvehicle.datasets.preprocessing import road_coordinate
    from phvehicle.datasets.schema import DT
    from phvehicle.datasets.simulator import simulate, write_simulation

    minutes = DEFAULT_MINUTES * factor
    folder = Path(cache) / f"drive-seed{seed}-{minutes:g}min-{simulator_digest()}"
    train_csv = folder / "trainingset" / "TrainingData.csv"
    val_csv = folder / "validationset" / "ValidationData.csv"
    if train_csv.exists() and val_csv.exists() and (folder / "split.json").exists():
        return folder
    tmp = folder.with_name(folder.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    sim = simulate(seed, minutes)
    csv_path, truth_path = write_simulation(sim, tmp)
    s = road_coordinate(sim.frame["vel"].to_numpy(dtype=np.float64), DT)
    split_km = TRAIN_KM_PER_DEFAULT * factor
    k = int(np.searchsorted(s / 1000.0, split_km))
    lines = csv_path.read_text(encoding="utf-8").splitlines(keepends=True)
    header, rows = lines[0], lines[1:]
    (tmp / "trainingset").mkdir()
    (tmp / "validationset").mkdir()
    (tmp / "trainingset" / "TrainingData.csv").write_text(header + "".join(rows[:k]), encoding="utf-8")
    (tmp / "validationset" / "ValidationData.csv").write_text(header + "".join(rows[k:]), encoding="utf-8")
    csv_path.unlink()
    (tmp / "split.json").write_text(json.dumps({"seed": seed, "minutes": minutes, "samples": len(rows),
                                                "split_index": k, "split_km": split_km,
                                                "distance_km": float(s[-1] / 1000.0)}, indent=2), encoding="utf-8")
    shutil.rmtree(folder, ignore_errors=True)
    tmp.rename(folder)
    return folder
