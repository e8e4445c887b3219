"""Model outcomes that tests used to pin on simulated drives, measured here instead (issue 31, item 4).

- inertia: on a simulated race car with rpm logged, the structured backbone's validation RMSE with the
  engine-inertia channel and without it, and the fitted net impulse coefficient wi_net (was
  tests/test_inertia.py: wi_net > 0 and a drop of more than 3 %);
- regen: on a simulated EV, the regen kernel's static gain ratio (wd + wr) / wd against the simulator's 1 / eta^2
  (was tests/test_regen.py: within 2 %).

Whether the default drive's C is identified and the truth's coverage of the intervals: benchmarks/
uncertainty_coverage.py. Seeds default to development seeds (benchmarks/seeds.py); pass REPORT seeds only
to report, never to choose.

    PHVEHICLE_THREADS=1 PYTHONPATH=. python benchmarks/pinned_outcomes.py [--minutes 8] [--track-seeds 11] [--ev-seeds 3]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phvehicle.datasets.io import load_drive, parse_column_map  # noqa: E402
from phvehicle.datasets.simulator import simulate, write_simulation  # noqa: E402
from phvehicle.models.spec import load_spec, spec_from_dict  # noqa: E402
from phvehicle.training import pipeline  # noqa: E402
from phvehicle.training.config import TrainConfig  # noqa: E402

TRACK = ("time=time(s),vel=vx(m/s),trq=throttle_ped_cmd(%),brk=brake_ped_cmd(kPa),acc=ax(m/s^2),alt=none,"
         "rpm=engine_speed(rpm)")
EV = ("time=Time [s],vel=Velocity [km/h],trq=Motor Torque [Nm],alt=Elevation [m],"
      "acc=Longitudinal Acceleration [m/s^2],brk=none,gear=none")


def _drive(scenario: str, seed: int, minutes: float, columns: str):
    folder = Path(tempfile.mkdtemp(prefix=f"pinned-{scenario}-{seed}-"))
    sim = simulate(seed, minutes, scenario)
    csv, _ = write_simulation(sim, folder)
    return (lambda: load_drive(Path(csv), parse_column_map(columns))), sim.truth


def _stage1(drive, spec):
    from phvehicle.models.evaluate import graph_windows, run_graph
    from phvehicle.models.vehicle import build_vehicle

    cfg = TrainConfig(bootstrap_replicates=0)
    s = pipeline._setup(drive, spec, cfg)
    values, _ = pipeline._stage1(s.spec, s.prep, s.ends.train, cfg, s.template, None)
    vm = build_vehicle(s.spec, s.prep.scales, values, with_losses=False)
    a_fir = run_graph(vm, graph_windows(vm, s.series, s.ends.val))["a_fir"]
    return values, float(np.sqrt(np.mean((a_fir - s.series["acc"][s.ends.val]) ** 2)))


def inertia(seed: int, minutes: float) -> str:
    drive, truth = _drive("track", seed, minutes, TRACK)
    mass = truth["nominal_mass_kg"]
    values, with_it = _stage1(drive(), spec_from_dict({}).with_mass(mass))
    _, without = _stage1(drive(), spec_from_dict({"inertia": {"enabled": False}}).with_mass(mass))
    return (f"| inertia | track {seed} | wi_net {float(values['wi_net'][0]):+.4f} | backbone RMSE {with_it:.4f} with, "
            f"{without:.4f} without ({100 * (with_it / without - 1):+.1f} %) |")


def regen(seed: int, minutes: float) -> str:
    drive, truth = _drive("ev", seed, minutes, EV)
    values, _ = _stage1(drive(), load_spec().with_mass(truth["nominal_mass_kg"]))
    ratio = (values["wd_g1"].sum() + values["wr_g1"].sum()) / values["wd_g1"].sum()
    want = truth["effects"]["engine_braking_to_driving_gain_ratio"]
    return f"| regen | ev {seed} | ratio {ratio:.4f} | truth 1/eta^2 {want:.4f} ({100 * (ratio / want - 1):+.1f} %) |"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=8.0)
    ap.add_argument("--track-seeds", nargs="*", type=int, default=[11])
    ap.add_argument("--ev-seeds", nargs="*", type=int, default=[3])
    args = ap.parse_args()
    print("| outcome | drive | value | against |\n|---|---|---|---|")
    for seed in args.track_seeds:
        print(inertia(seed, args.minutes), flush=True)
    for seed in args.ev_seeds:
        print(regen(seed, 10.0 if args.minutes == 8.0 else args.minutes), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
