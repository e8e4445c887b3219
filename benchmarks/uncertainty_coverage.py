"""Coverage of the stage-1 block-bootstrap intervals on simulated drives (issue 13).

For each seed a drive of the scenario is simulated, preprocessed and fitted by stage 1 on the
official training segment (0-36 km) exactly as `phvehicle fit` does (stage 2 does not change A or C),
the bootstrap intervals are computed for each block length, and two targets are checked:

- the simulator's true A and C (what the issue asks);
- with --long-minutes, the *limit* of the same estimator for the same car: stage 1 on a drive of that
  length (same seed, so the same car and sensors, on a longer route), fitted on all of it. Covering the
  limit but not the truth means model bias (the structured backbone's A, C are effective values);
  missing the limit as well means the intervals are too narrow (blocks too short).

Also printed: the mean error, its spread over seeds against the mean bootstrap standard error, the
residual's autocorrelation over road distance (--acf) and the wall time of stage 1 and the bootstrap.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/uncertainty_coverage.py \\
        --seeds 1-20 --blocks 250,1000,4000 --long-minutes 300 --acf

Prints markdown tables; --json FILE writes one JSON object per seed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

KEYS = (("A", "road_load_A_N", "N"), ("C", "road_load_C_N_per_mps2", "N/(m/s)^2"), ("b_star", "b_star", "m/s^2"))
ACF_LAGS_M = (10, 20, 50, 100, 200, 500, 1000, 2000)


def seeds_arg(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def _simulate(seed: int, minutes: float, scenario: str | None):
    from phvehicle.datasets.simulator import simulate

    return simulate(seed, minutes) if scenario is None else simulate(seed, minutes, scenario=scenario)


def _drive(sim, train_all: bool = False):
    from phvehicle.datasets.schema import DT, Drive

    frame = sim.frame.copy()
    frame["segment"] = 0
    split = len(frame) - 200 if train_all else None  # train on (nearly) all of it; 200 samples validate
    return Drive(frame, f"simulated seed {sim.truth['seed']}", "generic", DT, official_split=split, truth=sim.truth)


def _stage1(drive, spec):
    """(prep, train ends, infos, regressors, stage-1 result) as `phvehicle fit` computes them."""
    from phvehicle.datasets.preprocessing import prepare
    from phvehicle.models.vehicle import build_vehicle
    from phvehicle.training import pipeline, stage1
    from phvehicle.training.config import TrainConfig
    from phvehicle.training.regressors import backbone_regressors

    cfg = TrainConfig()
    prep = prepare(drive, spec.grade.smoothing_m)
    tpl = build_vehicle(spec, prep.scales, seed=cfg.seed)
    ends = pipeline.protocol_ends(prep, max(tpl.windows.values()), cfg.min_speed_mps).train
    series = prep.series()
    infos = {n: i for n, i in tpl.params.items() if i.channel != "residual"}
    regf = lambda e: backbone_regressors(spec, prep.scales, series, e)  # noqa: E731
    t0 = time.perf_counter()
    res = stage1.solve_lsq_blocks(regf, ends, prep.acc_bar[ends], infos, cfg.lambda_fir)
    return prep, ends, infos, regf, res, time.perf_counter() - t0


def residual_acf(prep, ends, regf, values, cell_m: float = 10.0) -> list[float]:
    """Autocorrelation of the stage-1 residual (cell means over `cell_m` of road) at ACF_LAGS_M."""
    reg = regf(ends)
    r = prep.acc_bar[ends] - reg.fixed - reg.phi @ reg.pack(values)
    idx = ((prep.s[ends] - prep.s[ends[0]]) // cell_m).astype(int)
    cnt = np.bincount(idx)
    m = np.bincount(idx, r) / np.maximum(cnt, 1)
    ok = cnt > 0
    out = []
    for lag_m in ACF_LAGS_M:
        k = int(round(lag_m / cell_m))
        both = ok[:-k] & ok[k:]
        out.append(float(np.corrcoef(m[:-k][both], m[k:][both])[0, 1]))
    return out


def one_seed(seed: int, args) -> dict:
    from phvehicle.models.spec import load_spec
    from phvehicle.training import identifiability, uncertainty

    sim = _simulate(seed, args.minutes, args.scenario)
    spec = load_spec(None).with_mass(float(sim.truth["mass_kg"]))  # the user states the mass (--mass)
    prep, ends, infos, regf, res, t_fit = _stage1(_drive(sim), spec)
    out: dict = {"seed": seed, "mass_kg": spec.mass, "stage1_s": t_fit, "blocks": {},
                 "truth": {"A": sim.truth["road_load_A_N"], "C": sim.truth["road_load_C_N_per_mps2"],
                           "b_star": sim.truth.get("accel_bias_mps2")}}
    for block_m in args.blocks:
        u = uncertainty.stage1_uncertainty(spec, prep, ends, infos, 3e-5, res.values, regf,
                                           replicates=args.replicates, block_m=block_m, seed=7)
        exc = identifiability.excitation(prep, ends, spec.drive.gears)
        out["blocks"][str(block_m)] = {
            "bootstrap_s": u.seconds, "flags": sorted(identifiability.flags(u.intervals, exc)),
            **{k: {f: getattr(u.intervals[name], f) for f in ("value", "se", "lo", "hi")} for k, name, _ in KEYS}}
    if args.acf:
        out["acf"] = residual_acf(prep, ends, regf, res.values)
    if args.long_minutes:
        from phvehicle.report.evaluation import road_load_coefficients

        lp, *_, lres, _ = _stage1(_drive(_simulate(seed, args.long_minutes, args.scenario), train_all=True), spec)
        A, C = road_load_coefficients(lres.values, lp.scales, spec.mass)
        out["limit"] = {"A": A, "C": C, "b_star": lp.bias.b_star, "km": float(lp.splits.train_end_km)}
    return out


def tables(rows: list[dict]) -> str:
    lines = ["| block | quantity | target | coverage of the 95 % interval | mean error | SD of error over seeds | "
             "mean bootstrap SE | mean abs(error)/SE |", "|---|---|---|---|---|---|---|---|"]
    for block in rows[0]["blocks"]:
        for key, _, unit in KEYS:
            for target in ("truth", "limit"):
                pairs = [(r["blocks"][block][key], r[target][key]) for r in rows
                         if target in r and r[target].get(key) is not None]
                if not pairs:
                    continue
                err = np.array([iv["value"] - t for iv, t in pairs])
                se = np.array([iv["se"] for iv, _ in pairs])
                hit = [iv["lo"] <= t <= iv["hi"] for iv, t in pairs]
                lines.append(f"| {float(block) / 1000:g} km | {key} [{unit}] | {target} | {np.mean(hit):.0%} "
                             f"({sum(hit)}/{len(hit)}) | {err.mean():+.4g} | {err.std(ddof=1):.4g} | {se.mean():.4g} | "
                             f"{np.mean(np.abs(err) / se):.2f} |")
    if "acf" in rows[0]:
        acf = np.array([r["acf"] for r in rows])
        lines += ["", "| lag [m] | " + " | ".join(str(x) for x in ACF_LAGS_M) + " |", "|---|" + "---|" * len(ACF_LAGS_M),
                  "| residual ACF, mean over seeds | " + " | ".join(f"{x:.3f}" for x in acf.mean(axis=0)) + " |",
                  "| max over seeds | " + " | ".join(f"{x:.3f}" for x in acf.max(axis=0)) + " |"]
    flags = [(r["seed"], b, v["flags"]) for r in rows for b, v in r["blocks"].items() if v["flags"]]
    lines += ["", f"not-identified flags (seed, block, names): {flags or 'none'}"]
    t1 = np.mean([r["stage1_s"] for r in rows])
    tb = {b: np.mean([r["blocks"][b]["bootstrap_s"] for r in rows]) for b in rows[0]["blocks"]}
    lines.append(f"mean wall time: stage 1 {t1:.2f} s; bootstrap " + ", ".join(f"{float(b) / 1000:g} km {t:.2f} s" for b, t in tb.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-20"), help="e.g. 1-20 or 3,5,7 (default 1-20)")
    ap.add_argument("--minutes", type=float, default=50.0, help="drive length (default 50, the default drive)")
    ap.add_argument("--blocks", type=lambda t: [float(x) for x in t.split(",")], default=[1000.0],
                    help="bootstrap block lengths in m, comma-separated (default 1000)")
    ap.add_argument("--replicates", type=int, default=200, help="bootstrap replicates (default 200)")
    ap.add_argument("--scenario", default=None, help="simulator scenario (default: the default drive's)")
    ap.add_argument("--long-minutes", type=float, default=0.0, help="also fit the same car on a drive this long (the limit)")
    ap.add_argument("--acf", action="store_true", help="also measure the residual's autocorrelation over distance")
    ap.add_argument("--json", default=None, help="write one JSON object per seed to this file")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    rows = []
    for seed in tqdm(args.seeds, desc="seeds", unit="seed"):
        rows.append(one_seed(seed, args))
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                fh.write("\n".join(json.dumps(r) for r in rows) + "\n")
    print(tables(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
