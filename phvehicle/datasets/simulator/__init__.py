"""The built-in synthetic benchmark: a forward simulation of a compact car close to the Lancia Delta
of the on-road benchmark, with ground truth.

A human-like driver follows an extra-urban route (hills, speed limits, curves, yields and full stops)
with a 6-speed manual car. The car is integrated at 100 Hz (semi-implicit Euler); every signal is then
low-pass filtered with one non-negative Gaussian kernel and decimated to 20 Hz, and the sensor models
(accelerometer bias and noise, speed noise, GPS-like altitude, CAN quantisation) are applied at 20 Hz.

The car is deliberately not linear in its CAN-like signals: turbo lag, the ECU's drivability rate
limits, a direction-dependent driveline efficiency, a small gearbox drag and brake-pad friction fade make
`true_F_drive` / `true_F_brake` modest nonlinear functions of `trq` / `brk`, speed and gear.

The truth closes the momentum balance of the paper's eq. (17) per 20 Hz sample,

    M_eff(G_k) a_k = F_drive,k - F_road,k - F_brake,k + F_grade,k,   F_grade = -M g sin(theta),

where M_eff(G) = M + J_w / r^2 + J_e i_G^2 / r^2 is the effective mass of the engaged gear. The physics
and every parameter are documented in docs/simulator.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from phvehicle.atomic import write_text_atomic
from phvehicle.datasets.simulator.dynamics import _shift_durations, integrate
from phvehicle.datasets.simulator.parameters import (
    BENCHMARK_KM, BENCHMARK_MIN, INTERNAL_RATE_HZ, Car, Driver, Sensors, make_car, make_sensors,
)
from phvehicle.datasets.simulator.route import Route, calibrate_speed_factor, make_route, speed_plan
from phvehicle.datasets.simulator.sensors import COLUMNS, CSV_DECIMALS, build_frame
from phvehicle.datasets.simulator.truth import effect_stats, make_truth


@dataclass(frozen=True)
class Simulation:
    """A simulated drive: the 20 Hz `frame` (measured + `true_*` columns) and the JSON-able `truth`."""

    frame: pd.DataFrame  # 20 Hz samples
    truth: dict  # JSON-serialisable



def simulate(seed: int = 7, minutes: float = 50.0) -> Simulation:
    """Simulate the benchmark-like drive (seed 7, 50 minutes is the package's default dataset)."""
    if not minutes > 0.0:
        raise ValueError("minutes must be positive")
    rng = np.random.default_rng(seed)
    car, driver, sens = make_car(rng), Driver(), make_sensors(rng)
    seconds = minutes * 60.0
    target_m = BENCHMARK_KM * 1000.0 * minutes / BENCHMARK_MIN
    route = make_route(rng, 1.5 * target_m + 3000.0, driver)
    route.speed_factor = calibrate_speed_factor(route, driver, seconds, target_m)
    plan = speed_plan(route, driver, route.speed_factor)
    n_steps = int(round(seconds * INTERNAL_RATE_HZ))
    hist = integrate(car, driver, route, plan, n_steps, _shift_durations(rng, 4096))
    frame, corr = build_frame(rng, car, route, hist, sens)
    truth = make_truth(seed, minutes, car, driver, route, sens, frame, corr, effect_stats(car, hist))
    return Simulation(frame=frame, truth=truth)


def _csv_text(frame: pd.DataFrame) -> str:
    """The frame as CSV text with a fixed number of decimals per column."""
    cols = []
    for name in frame.columns:
        x = frame[name].to_numpy()
        if name == "gear" or np.issubdtype(x.dtype, np.integer):
            cols.append(x.astype(np.int64).astype(str))
        else:
            d = CSV_DECIMALS.get(name, 6)
            x = np.round(x.astype(np.float64), d) + 0.0  # + 0.0 turns -0.0 into 0.0
            cols.append(np.char.mod(f"%.{d}f", x))
    body = [",".join(row) for row in zip(*cols)]
    return ",".join(frame.columns) + "\n" + "\n".join(body) + ("\n" if body else "")


def write_simulation(sim: Simulation, out_dir: str | Path) -> tuple[Path, Path]:
    """Write out_dir/drive.csv and out_dir/truth.json atomically (write temp file in out_dir, then os.replace). Returns the two paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "drive.csv", out / "truth.json"
    write_text_atomic(csv_path, _csv_text(sim.frame))
    write_text_atomic(json_path, json.dumps(sim.truth, indent=2, sort_keys=True) + "\n")
    return csv_path, json_path
