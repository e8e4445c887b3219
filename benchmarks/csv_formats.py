"""Time `load_drive` on one long log written in the layouts of docs/data.md, "File format".

    PYTHONPATH=. python benchmarks/csv_formats.py [--rows 1000000] [--dir /tmp/csvformats]

Writes the same 20 Hz drive as plain numeric seconds, ISO 8601 stamps with a UTC offset, time of day across
midnight, and a MoTeC-like export (preamble, units row, quoted fields), loads each once and prints the wall
time of the load and of the time-stamp parsing alone. Speed is measured here, never asserted in a test.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from phvehicle.datasets.clock import parse_stamps
from phvehicle.datasets.io import load_drive, parse_column_map


def drive(rows: int) -> pd.DataFrame:
    t = np.arange(rows) / 20.0
    rng = np.random.default_rng(0)
    vel = 15.0 + 5.0 * np.sin(2 * np.pi * t / 60.0)
    acc = 5.0 * 2 * np.pi / 60.0 * np.cos(2 * np.pi * t / 60.0) + 0.01 * rng.standard_normal(rows)
    return pd.DataFrame({"time": t, "vel": vel, "trq": 80 + 30 * rng.standard_normal(rows), "gear": 4, "acc": acc})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=1_000_000)
    parser.add_argument("--dir", type=Path, default=Path("/tmp/csvformats"))
    args = parser.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    df = drive(args.rows)
    start = pd.Timestamp("2023-08-15T18:00:00+02:00") + pd.to_timedelta(df.time, unit="s")
    files = {"numeric seconds": (df, None),
             "ISO 8601 +02:00": (df.assign(time=start.dt.strftime("%Y-%m-%dT%H:%M:%S.%f%z")), None),
             "time of day": (df.assign(time=start.dt.strftime("%H:%M:%S.%f")), None)}
    for name, (frame, _) in files.items():
        path = args.dir / (name.replace(" ", "_").replace("+", "").replace(":", "") + ".csv")
        frame.to_csv(path, index=False, float_format="%.6f")
        files[name] = (frame, path)
    motec = args.dir / "motec.csv"
    with open(motec, "w") as fh:
        fh.write('"Format","MoTeC CSV File",,,"Workbook","bench"\n"Venue","Putnam"\n"Sample Rate","20.000","Hz"\n\n\n')
        fh.write('"Time","Speed","Torque","Gear","Accel"\n"s","km/h","Nm","","G"\n\n\n')
        body = df.assign(vel=df.vel * 3.6, acc=df.acc / 9.80665)
        body.to_csv(fh, index=False, header=False, float_format="%.6f", quoting=1)
    files["MoTeC export"] = (df, motec)
    for name, (frame, path) in files.items():
        columns = parse_column_map("vel=Speed,trq=Torque,acc=Accel") if name == "MoTeC export" else None
        t0 = time.perf_counter()
        drive_ = load_drive(path, columns)
        wall = time.perf_counter() - t0
        extra = ""
        if not pd.api.types.is_numeric_dtype(frame.time):
            text = frame.time.astype("string")
            t0 = time.perf_counter()
            parse_stamps(text, np.ones(len(text), dtype=bool), "bench", 2, [])
            extra = f", of which parsing the stamps {time.perf_counter() - t0:.2f} s"
        print(f"{name:16s} {args.rows} rows ({path.stat().st_size / 1e6:.0f} MB): load_drive {wall:.2f} s{extra}; "
              f"{drive_.n} samples")


if __name__ == "__main__":
    main()
