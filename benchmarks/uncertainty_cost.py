"""Cost of the stage-1 block bootstrap on the default drive against the fit (issue 13).

Times, on the default drive's official training segment (0-36 km, 38113 windows): the final stage-1
solve (`stage1.solve_lsq_blocks`) and the whole bootstrap (`uncertainty.stage1_uncertainty`, 200
replicates), split into its parts: b* replicates, the cell sums of the normal equations, and the
replicate solves. Wall and CPU seconds (process CPU time is robust to a loaded machine), median of
--repeats runs.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/uncertainty_cost.py [--repeats 5]

The fit's own total comes from a run: `phvehicle fit --out RUN` writes `timings_s.total` and
`timings_s.bootstrap`; `--bootstrap 0` gives the total without it.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _timed(fn, repeats: int) -> tuple[float, float]:
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - w)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5, help="runs per measurement, median reported (default 5)")
    ap.add_argument("--replicates", type=int, default=200, help="bootstrap replicates (default 200)")
    args = ap.parse_args(argv)
    from phvehicle.datasets.embedded import default_drive
    from phvehicle.datasets.preprocessing import prepare
    from phvehicle.models.spec import load_spec
    from phvehicle.models.vehicle import build_vehicle
    from phvehicle.training import bootstrap as bs
    from phvehicle.training import pipeline, stage1
    from phvehicle.training.config import TrainConfig
    from phvehicle.training.regressors import backbone_regressors
    from phvehicle.training.uncertainty import stage1_uncertainty, trips_of

    spec, cfg = load_spec(None), TrainConfig()
    prep = prepare(default_drive(), spec.grade.smoothing_m)
    tpl = build_vehicle(spec, prep.scales, seed=cfg.seed)
    ends = pipeline.protocol_ends(prep, max(tpl.windows.values()), cfg.min_speed_mps).train
    series = prep.series()
    infos = {n: i for n, i in tpl.params.items() if i.channel != "residual"}
    regf = lambda e: backbone_regressors(spec, prep.scales, series, e)  # noqa: E731
    res = stage1.solve_lsq_blocks(regf, ends, prep.acc_bar[ends], infos, cfg.lambda_fir)
    t = trips_of(prep)[0]
    idx = np.flatnonzero(t.mask)
    cells = bs.make_cells(prep.s, [np.arange(idx[0], idx[-1] + 1)], ends, cfg.bootstrap_block_m)
    draws = bs.draw_blocks(cells, args.replicates, cfg.seed)
    pieces = bs.cell_pieces(regf, ends, prep.acc_bar[ends], cells.of_end, cells.n, infos)
    a = prep.acc_bar + t.b_star
    rows = {
        "stage 1 (final, 0-36 km)": _timed(lambda: stage1.solve_lsq_blocks(regf, ends, prep.acc_bar[ends], infos,
                                                                            cfg.lambda_fir), args.repeats),
        f"bootstrap, {args.replicates} replicates (all of it)": _timed(
            lambda: stage1_uncertainty(spec, prep, ends, infos, cfg.lambda_fir, res.values, regf,
                                       args.replicates, cfg.bootstrap_block_m, cfg.seed), args.repeats),
        "  b* replicates": _timed(lambda: bs.bias_replicates(a, prep.drive.column("vel"), prep.drive.dt, t.b_star,
                                                             cells, draws, 0, t.mask), args.repeats),
        "  cell sums of the normal equations (builds Phi)": _timed(
            lambda: bs.cell_pieces(regf, ends, prep.acc_bar[ends], cells.of_end, cells.n, infos), args.repeats),
        "  replicate solves": _timed(lambda: bs.replicate_thetas(pieces, draws, cfg.lambda_fir), args.repeats),
    }
    print(f"| step ({len(ends)} windows, {cells.n} cells, p = {pieces.rhs.shape[1]}) | wall s | CPU s |")
    print("|---|---|---|")
    for name, (w, c) in rows.items():
        print(f"| {name} | {w:.3f} | {c:.3f} |")
    print(json.dumps({k: {"wall_s": w, "cpu_s": c} for k, (w, c) in rows.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
