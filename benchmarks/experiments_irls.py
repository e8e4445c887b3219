"""Robust stage-1 experiment: the Tukey IRLS (`robust.solve_irls_blocks`, the default `--stage1 tukey`) on
both stage-1 window sets of a fit (fit 0-30 km, refit 0-36 km), by the fast path `phvehicle fit` uses
(row-grouped normal equations, Cholesky + BVLS, the reported solve by the blocked QR) and by the QR
reference (every iteration a blocked QR of the weighted rows, `gram=False`).

    OPENBLAS_NUM_THREADS=1 python benchmarks/experiments_irls.py [--data DIR --columns MAP --mass KG]

Each path runs twice: with the stop rule (MASS::rlm, `robust.ACC`) and with `acc=0`, which runs
MAX_ITER iterations per weight function; the per-iteration cost is the difference of CPU time over
the difference of iterations. Prints JSON: CPU s, iterations per weight function, per-iteration CPU s,
c0, c2, downweighted windows, and the largest parameter difference between the two paths.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _setup(args: argparse.Namespace):
    from phvehicle.models.spec import DEFAULT_SPEC, load_spec
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    spec = load_spec(DEFAULT_SPEC)
    if args.data is None:
        from phvehicle.datasets.embedded import default_drive

        drive = default_drive()
    else:
        from phvehicle.datasets.io import load_drive, parse_column_map

        drive = load_drive(args.data, parse_column_map(args.columns))
    if args.mass is not None:
        spec = spec.with_mass(args.mass)
    cfg = TrainConfig()
    return pipeline._setup(drive, spec, cfg), cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="drive file or folder (default: the embedded default drive)")
    ap.add_argument("--columns", default=None, help="column map, as for phvehicle fit --columns")
    ap.add_argument("--mass", type=float, default=None, help="vehicle mass [kg], as for phvehicle fit --mass")
    args = ap.parse_args()

    from phvehicle.models.registry import kind
    from phvehicle.training import robust
    from phvehicle.training.regressors import backbone_regressors

    s, cfg = _setup(args)
    prep, series = s.prep, s.prep.series()
    infos = {n: i for n, i in s.template.params.items() if kind(i.channel).backbone}
    margin = int(round(robust.EVENT_MARGIN_S / prep.drive.dt))
    out: dict[str, dict] = {}
    for name, ends in (("fit", s.ends.fit), ("refit", s.ends.train)):
        gear = series["gear"][ends] if "gear" in series else None
        regs = lambda e: backbone_regressors(s.spec, prep.scales, series, e)  # noqa: E731
        runs = {}
        for path, gram in (("fast", True), ("qr", False)):
            for acc in (robust.ACC, 0.0):
                t0 = time.process_time()
                res = robust.solve_irls_blocks(regs, ends, prep.acc_bar[ends], infos, cfg.lambda_fir, "tukey", gear,
                                               s.spec.drive.gears, margin=margin, acc=acc, gram=gram)
                runs[path, acc] = (time.process_time() - t0, res)
        row = {"windows": int(len(ends))}
        for path in ("fast", "qr"):
            (t, res), (t0, res0) = runs[path, robust.ACC], runs[path, 0.0]
            di = res0.robust["iterations"] - res.robust["iterations"]
            row[path] = {"cpu_s": t, "iterations_per_stage": res.robust["iterations_per_stage"],
                         "converged": res.robust["converged"],
                         "cpu_s_per_iteration": (t0 - t) / di if di > 0 else None,
                         "cpu_s_at_max_iter": t0, "c0": float(res.values["c0"][0]), "c2": float(res.values["c2"][0]),
                         "downweighted": res.robust["downweighted"]}
        theta = {k: np.concatenate([np.ravel(r.values[n]) for n in sorted(r.values)]) for k, (_, r) in runs.items()}
        row["max_abs_parameter_difference_fast_vs_qr"] = float(np.max(np.abs(theta["fast", robust.ACC] - theta["qr", robust.ACC])))
        row["max_abs_parameter_difference_acc_vs_max_iter"] = float(np.max(np.abs(theta["fast", robust.ACC] - theta["fast", 0.0])))
        out[name] = row
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
