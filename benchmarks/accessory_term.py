"""Would an accessory-power term in the road load fix the sedan's A and C? A measured experiment, not a channel.

The fair simulator's largest road-load bias on the sedan is its accessory load (docs/simulator.md, "Where the
sedan's road-load bias comes from"): a mechanical power P taken from the crankshaft and absent from `trq`, a
force P / v at the wheels while a gear is engaged. This script fits the fit's stage-1 regressors (default
spec and protocol, the bounded least squares of eq. 40-42 by scipy's BVLS) as they are, and again with one
more column, -1 / max(v, 5 m/s) in gear (0 in neutral), whose weight P / M >= 0 is the mean accessory power.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/accessory_term.py --seeds 3 7 11
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from scipy.optimize import lsq_linear

KNEE_MPS = 5.0  # below it the term stops growing (the traction hyperbola's knee, docs/model.md)


def fit_rows(folder: Path) -> list[str]:
    """Stage 1 without and with the P / v column on one simulated drive: A, C and P against the truth."""
    from benchmarks.roadload_attribution import final_stage1
    from phvehicle.models.vehicle import build_vehicle
    from phvehicle.training.config import TrainConfig
    from phvehicle.training.regressors import backbone_regressors

    s, _, _ = final_stage1(folder, None, TrainConfig(bootstrap_replicates=0, stage1="lsq"))
    series, ends = s.prep.series(), s.ends.train
    reg = backbone_regressors(s.spec, s.prep.scales, series, ends)
    infos = build_vehicle(s.spec, s.prep.scales).params
    lo, hi = np.full(reg.phi.shape[1], -np.inf), np.full(reg.phi.shape[1], np.inf)
    for name, sl in reg.blocks.items():
        lo[sl], hi[sl] = infos[name].bounds()
    free = hi > lo  # the neutral kernel is fixed at 0
    y = s.prep.acc_bar[ends] - reg.fixed
    v, gear = series["vel"][ends], series["gear"][ends]
    truth = json.loads((folder / "truth.json").read_text())
    A0, C0, M, vs = truth["road_load_A_N"], truth["road_load_C_N_per_mps2"], s.spec.mass, s.prep.scales["v_scale"]
    rows = []
    for label, extra in (("eq. (30) as it is", None), ("+ P / v in gear", -(gear >= 1).astype(float) / np.maximum(v, KNEE_MPS))):
        X, lo_x, hi_x = reg.phi[:, free], lo[free], hi[free]
        if extra is not None:
            X, lo_x, hi_x = np.hstack([X, extra[:, None]]), np.r_[lo_x, 0.0], np.r_[hi_x, np.inf]
        x = lsq_linear(X, y, bounds=(lo_x, hi_x), method="bvls").x
        theta = np.zeros(reg.phi.shape[1])
        theta[free] = x[:free.sum()]
        values = reg.unpack(theta, infos)
        A, C = M * float(values["c0"][0]), M * float(values["c2"][0]) / vs ** 2
        p = f"{M * x[-1] / 1000:.2f} kW" if extra is not None else ""
        rows.append(f"| {truth['seed']} | {label} | {A:.0f} ({100 * (A / A0 - 1):+.0f} %) | "
                    f"{C:.3f} ({100 * (C / C0 - 1):+.0f} %) | {p} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", nargs="+", type=int, default=[3, 7, 11])
    ap.add_argument("--minutes", type=float, default=50.0)
    args = ap.parse_args()
    from phvehicle.datasets.simulator import simulate, write_simulation

    print("| seed | road load | A [N] (vs truth) | C [N/(m/s)²] (vs truth) | fitted P |\n|---|---|---|---|---|")
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            write_simulation(simulate(seed, args.minutes, "sedan"), Path(tmp))
            for row in fit_rows(Path(tmp)):
                print(row, flush=True)


if __name__ == "__main__":
    main()
