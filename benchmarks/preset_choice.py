"""Choose the `best` preset's protocol on development drives only (benchmarks/seeds.py DEV).

Each candidate (stage-1 solver x stage-2 learning-rate rule) fits every development drive with everything
else at the preset's values; the table is the validation RMSE of the proposed model, the structured FIR
and the black box, and their ratio. Report drives are never read here.

    python benchmarks/preset_choice.py [--minutes 20] [--out runs/preset_choice]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# development drives: seeds of benchmarks/seeds.py's DEV set, one scenario each, and the default drive
DRIVES = (("sedan", 1), ("ev", 2), ("track", 4))
# each scenario read as its real-log twin is (README.md, "Fit a log"): mass and column map
READ = {"sedan": (None, None),
        "ev": (1440.0, "time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],"
                       "acc=Longitudinal Acceleration [m/s^2],brk=none,gear=none"),
        "track": (780.0, "time=time(s),vel=vx(m/s),trq=throttle_ped_cmd(%),brk=brake_ped_cmd(kPa),acc=ax(m/s^2),"
                         "gear=none,alt=none")}
# stage 1 stays the robust Tukey fit: it was chosen for the road load with an unlogged brake (docs/equations.md),
# a physical criterion that the RMSE does not see; the candidates are the stage-2 learning-rate rules
CANDIDATES = {"stage1": ("tukey",), "residual_lr": ("paper", "auto")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=12.0, help="drive length")
    p.add_argument("--out", type=Path, default=Path("runs/preset_choice"))
    args = p.parse_args()

    from phvehicle.api import VehicleModel
    from phvehicle.datasets.io import load_drive, parse_column_map
    from phvehicle.datasets.simulator import simulate, write_simulation

    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for scenario, seed in DRIVES:
        folder = args.out / f"{scenario}-{seed}"
        if not (folder / "drive.csv").exists():
            write_simulation(simulate(seed, args.minutes, scenario), folder)
        mass, columns = READ[scenario]
        drive = load_drive(folder / "drive.csv", parse_column_map(columns))
        for stage1, lr in itertools.product(*CANDIDATES.values()):
            m = VehicleModel(mass_kg=mass, settings={"stage1": stage1, "residual_lr": lr, "bootstrap": 0}).fit(drive)
            r = m.rmse_
            rows.append({"drive": f"{scenario}-{seed}", "stage1": stage1, "residual_lr": lr, **r,
                         "ratio": r["proposed"] / r["blackbox"],
                         "A_N": m.parameters_["road_load_A_N"], "C": m.parameters_["road_load_C_N_per_mps2"]})
            print(json.dumps(rows[-1]), flush=True)
    (args.out / "preset_choice.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("\n| drive | stage1 | residual_lr | proposed | FIR | black box | proposed / bb |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['drive']} | {r['stage1']} | {r['residual_lr']} | {r['proposed']:.4f} | {r['structured_fir']:.4f} "
              f"| {r['blackbox']:.4f} | {r['ratio']:.3f} |")
    for stage1, lr in itertools.product(*CANDIDATES.values()):
        mine = [r["ratio"] for r in rows if r["stage1"] == stage1 and r["residual_lr"] == lr]
        print(f"mean proposed / black box, stage1 {stage1}, residual_lr {lr}: {sum(mine) / len(mine):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
