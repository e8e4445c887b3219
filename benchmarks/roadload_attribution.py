"""Where the fair simulator's road-load bias comes from: the fit's stage 1 (default protocol, its
bootstrap intervals) on one scenario with groups of effects switched off (`simulate(off=...)`).

Each row simulates the same seed with the named effects off, so the difference between rows is what
those effects do to A and C. The effects keep their documented sizes; nothing is tuned here.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/roadload_attribution.py --seed 7 --minutes 50

With `--kappa K` the accelerometer also senses K x g x the true grade (the sedan's logger removes gravity:
K = 1 makes it a raw, specific-force sensor) and the fit decides the frame itself (`--acc-frame auto`); the
rows then say whether the frame costs road-load accuracy (issue 10: A and C within 10 % with a
specific-force accelerometer), and each prints the kappa estimate and decision. `--true-altitude` gives the
fit the simulator's true altitude instead of the GNSS one (`--columns alt=true_alt`): no grade-profile error.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

G = 9.81  # the simulator's g (truth.json g_mps2)
CASES: dict[str, tuple[str, ...]] = {
    "all effects": (),
    "no accessory load": ("accessory",),
    "no accessory load, no gearbox drag": ("accessory", "gearbox_drag"),
    "no unobservable disturbance": ("accessory", "gearbox_drag", "wind", "cornering", "tyre_warmup"),
}


def final_stage1(folder: Path, columns: dict[str, str] | None, cfg, spec=None) -> tuple:
    """`phvehicle fit`'s step 1 and final stage 1 on folder/drive.csv with `spec` (default: the packaged
    model): (setup, backbone values, stage-1 result)."""
    from phvehicle.datasets.io import load_drive
    from phvehicle.models.spec import load_spec
    from phvehicle.training import pipeline

    s = pipeline._setup(load_drive(folder / "drive.csv", columns), spec or load_spec(None), cfg)
    values, res = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
    return s, values, res


def stage1_road_load(folder: Path, replicates: int, true_altitude: bool = False) -> tuple[dict, dict, str]:
    """A and C of the fit's final stage 1 on a simulated folder, the truth, and the accelerometer frame used."""
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    cfg = TrainConfig(bootstrap_replicates=replicates)
    s, values, res = final_stage1(folder, {"alt": "true_alt"} if true_altitude else None, cfg)
    u = pipeline._uncertainty(s.spec, s.prep, s.ends.train, cfg, s.template, values, res)
    f = s.prep.acc_frame
    frame = f"kappa {f.kappa_hat:.3f} +- {f.kappa_se:.3f}: {f.decision} (kappa {f.kappa:g} used)"
    return u.intervals, json.loads((folder / "truth.json").read_text()), frame


def sense_gravity(folder: Path, kappa: float) -> None:
    """Add kappa x g x the true grade to the accelerometer column of a simulated drive.csv (at its resolution,
    every other column as written)."""
    import pandas as pd

    path = folder / "drive.csv"
    frame = pd.read_csv(path, dtype=str, keep_default_na=False)
    decimals = len(frame["acc"].iloc[0].partition(".")[2])
    acc = frame["acc"].astype(float) + kappa * G * frame["true_grade"].astype(float)
    frame["acc"] = acc.map(lambda x: f"{x:.{decimals}f}")
    frame.to_csv(path, index=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="sedan", choices=["sedan", "ev", "track"])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--minutes", type=float, default=50.0)
    ap.add_argument("--replicates", type=int, default=200)
    ap.add_argument("--kappa", type=float, default=0.0, help="the accelerometer's gravity sensitivity (sedan: 0)")
    ap.add_argument("--true-altitude", action="store_true", help="fit on the true altitude (no GNSS error)")
    args = ap.parse_args()
    from phvehicle.datasets.simulator import simulate, write_simulation

    print("| effects switched off | A [N] (95 % interval) | C [N/(m/s)²] (95 % interval) | accelerometer frame |\n|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, off in CASES.items():
            folder = Path(tmp) / str(len(off))
            write_simulation(simulate(args.seed, args.minutes, args.scenario, off=off), folder)
            if args.kappa:
                sense_gravity(folder, args.kappa)
            iv, truth, frame = stage1_road_load(folder, args.replicates, args.true_altitude)
            a, c = iv["road_load_A_N"], iv["road_load_C_N_per_mps2"]
            print(f"| {name} | {a.value:.0f} ({a.lo:.0f}-{a.hi:.0f}) | {c.value:.3f} ({c.lo:.3f}-{c.hi:.3f}) | {frame} |", flush=True)
    print(f"| truth | {truth['road_load_A_N']:.0f} | {truth['road_load_C_N_per_mps2']:.3f} | |")


if __name__ == "__main__":
    main()
