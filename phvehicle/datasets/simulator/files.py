"""Writing simulations as their loggers would: the benchmark CSV (sedan), the EV logger's `;`-separated
Latin-1 file with units in the headers, and the race car's comma file with a comment header and epoch
time. The per-sample truth of the ev and track files goes to a separate truth.csv beside them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from phvehicle.atomic import atomic_open, write_text_atomic
from phvehicle.datasets.simulator.sensors import COLUMNS, CSV_DECIMALS, TRUTH_COLUMNS

# file header -> (frame column, scale, decimals), in file order
EV_HEADER: tuple[tuple[str, str, float, int], ...] = (
    ("Time [s]", "time", 1.0, 1),
    ("Velocity [km/h]", "vel", 3.6, 2),
    ("Elevation [m]", "alt", 1.0, 1),
    ("Throttle [%]", "throttle", 1.0, 1),
    ("Motor Torque [Nm]", "trq", 1.0, 1),
    ("Longitudinal Acceleration [m/s^2]", "acc", 1.0, 3),
    ("Ambient Temperature [°C]", "ambient", 1.0, 1),
)
TRACK_HEADER: tuple[tuple[str, str, float, int], ...] = (
    ("time(s)", "epoch", 1.0, 8),
    ("vx(m/s)", "vel", 1.0, 8),
    ("ax(m/s^2)", "acc", 1.0, 8),
    ("throttle_ped_cmd(%)", "throttle", 1.0, 8),
    ("brake_ped_cmd(kPa)", "brk", 100.0, 8),
    ("engine_speed(rpm)", "rpm", 1.0, 3),
)


def _fmt(x: np.ndarray, decimals: int) -> np.ndarray:
    if np.issubdtype(x.dtype, np.integer):
        return x.astype(np.int64).astype(str)
    return np.char.mod(f"%.{decimals}f", np.round(x.astype(np.float64), decimals) + 0.0)  # + 0.0: no -0.0


def csv_text(cols: list[tuple[str, np.ndarray]], sep: str = ",", newline: str = "\n", header_prefix: str = "") -> str:
    """Columns (name, formatted strings) as CSV text with a fixed format per column."""
    body = [sep.join(row) for row in zip(*(c for _, c in cols))]
    head = header_prefix + sep.join(name for name, _ in cols)
    return newline.join([head, *body]) + newline


def _benchmark_text(frame: pd.DataFrame) -> str:
    """The benchmark CSV: COLUMNS, and with a logged engine speed (`log_rpm`) `rpm` after `gear`."""
    order = [*COLUMNS[:COLUMNS.index("gear") + 1], "rpm", *COLUMNS[COLUMNS.index("gear") + 1:]]
    names = [c for c in order if c in frame]
    return csv_text([(c, _fmt(frame[c].to_numpy(), CSV_DECIMALS.get(c, 6))) for c in names])


def _truth_text(frame: pd.DataFrame) -> str:
    names = ["time", *[c for c in TRUTH_COLUMNS if c in frame]]
    return csv_text([(c, _fmt(frame[c].to_numpy(), CSV_DECIMALS.get(c, 6))) for c in names])


def _logger_cols(frame: pd.DataFrame, header: tuple[tuple[str, str, float, int], ...]) -> list[tuple[str, np.ndarray]]:
    return [(name, _fmt(frame[col].to_numpy() * scale if scale != 1.0 else frame[col].to_numpy(), dec))
            for name, col, scale, dec in header]


def write_simulation(sim, out_dir: str | Path) -> tuple[Path, Path]:
    """Write out_dir/drive.csv (in the scenario's logger format) and out_dir/truth.json atomically (temp
    file in out_dir, then os.replace); ev and track also get out_dir/truth.csv. Returns (drive, truth.json)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "drive.csv", out / "truth.json"
    scenario = sim.truth.get("scenario", "sedan")
    frame = sim.frame
    if scenario == "sedan":
        write_text_atomic(csv_path, _benchmark_text(frame))
    else:
        if scenario == "ev":
            f = frame.assign(ambient=sim.truth["environment"]["ambient_C"])
            header = EV_HEADER + ((("Motor Speed [rpm]", "rpm", 1.0, 0),) if "rpm" in frame else ())
            text = csv_text(_logger_cols(f, header), sep=";", newline="\r\n")
            with atomic_open(csv_path, "wb") as fh:
                fh.write(text.encode("latin-1"))
        else:
            f = frame.assign(epoch=frame["time"] + sim.truth["time_origin_epoch_s"])
            write_text_atomic(csv_path, csv_text(_logger_cols(f, TRACK_HEADER), header_prefix="# "))
        write_text_atomic(out / "truth.csv", _truth_text(frame))
    write_text_atomic(json_path, json.dumps(sim.truth, indent=2, sort_keys=True) + "\n")
    return csv_path, json_path
