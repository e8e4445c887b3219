"""Coverage of the stage-1 block-bootstrap intervals on simulated drives (issue 13).

For each seed (one car, its sensors) the scenario is simulated on --routes different routes (drives of
50, 51, ... minutes: the same car on another road), each is preprocessed and fitted by stage 1 on its
official training segment (0-36 km) exactly as `phvehicle fit` does (stage 2 does not change A or C),
and the bootstrap intervals (1 km blocks) are checked against two targets:

- `truth`: the simulator's true A and C (what the issue asks);
- `route mean`: the mean of the same car's estimates over its other routes (leave one out), the
  estimator's own limit for that car at this drive length. Covering it but not the truth means model
  bias (the structured backbone's A and C are effective values); missing it as well means the
  intervals are too narrow (blocks too short). The leave-one-out mean has its own error, so perfectly
  calibrated intervals cover it in P(|Z| < 1.96 / sqrt(1 + 1/(R-1))) of the cases: 92 % for R = 5.

Also printed: the spread of the estimates over one car's routes against the mean bootstrap SE (the
calibration of the SE itself), the SE for other block lengths (--blocks, first route of each seed),
the residual's autocorrelation over road distance, and the wall time of stage 1 and the bootstrap.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/uncertainty_coverage.py \\
        --seeds 1-20 --routes 5 --blocks 250,500,1000,2000,4000

The last table (issue 28) is the honesty check per scenario: how often the effective interval, the interval
with model bias (training/modelbias.py) and the coast-down-equivalent interval (training/coastdown.py) cover
the truth, how wide they are, how many cases are flagged "not identified", and how many intervals miss the
truth without a flag (the count that must be 0). Each case is `phvehicle fit --bootstrap`'s stage 1 and
intervals, called directly (stage 2 does not change A or C), so a case costs seconds:

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 python benchmarks/uncertainty_coverage.py \\
        --seeds 1-6 --routes 2 --scenario ev

Prints markdown tables; --json FILE writes one JSON object per seed.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

KEYS = (("A", "road_load_A_N", "N"), ("C", "road_load_C_N_per_mps2", "N/(m/s)^2"), ("b_star", "b_star", "m/s^2"))
ACF_LAGS_M = (10, 20, 50, 100, 200, 500, 1000, 2000)
FIELDS = ("value", "se", "lo", "hi")


def seeds_arg(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def simulated_drive(seed: int, minutes: float, scenario: str | None):
    from phvehicle.datasets.schema import DT, Drive
    from phvehicle.datasets.simulator import simulate

    sim = simulate(seed, minutes) if scenario is None else simulate(seed, minutes, scenario=scenario)
    frame = sim.frame.copy()
    frame["segment"] = 0
    return Drive(frame, f"simulated seed {seed}, {minutes:g} min", "generic", DT, truth=sim.truth)


def stage1_fit(drive, replicates: int = 200):
    """(setup, infos, regressors, stage-1 result, seconds, uncertainty) as `phvehicle fit --bootstrap` computes the
    final stage 1 and its intervals (robust stage 1, coast-down-equivalent road load, model bias), stage 2 aside."""
    from phvehicle.models.spec import load_spec
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig
    from phvehicle.training.regressors import backbone_regressors

    cfg = TrainConfig(bootstrap_replicates=replicates)
    spec = load_spec(None).with_mass(float(drive.truth["mass_kg"]))  # the user states the mass (--mass)
    s = pipeline._setup(drive, spec, cfg)
    ends = s.ends.train
    infos = {n: i for n, i in s.template.params.items() if i.channel != "residual"}
    regf = lambda e: backbone_regressors(s.spec, s.prep.scales, s.series, e)  # noqa: E731
    t0 = time.perf_counter()
    values, res = pipeline._stage1(s.spec, s.prep, ends, cfg, s.template, None)
    t_fit = time.perf_counter() - t0
    return s, infos, regf, res, t_fit, pipeline._uncertainty(s.spec, s.prep, ends, cfg, s.template, values, res)


def residual_acf(prep, ends, regf, values, cell_m: float = 10.0) -> list[float]:
    """Autocorrelation of the stage-1 residual (means over `cell_m` of road) at ACF_LAGS_M."""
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


def one_route(seed: int, minutes: float, args, blocks: list[float]) -> dict:
    from phvehicle.training import identifiability, uncertainty

    drive = simulated_drive(seed, minutes, args.scenario)
    s, infos, regf, res, t_fit, u = stage1_fit(drive, args.replicates)
    ends = s.ends.train
    out: dict = {"minutes": minutes, "stage1_s": t_fit, "blocks": {}, "flags": sorted(u.flags),
                 "with_bias": u.model_bias.get("with_bias", {}), "bias_flags": sorted(u.model_bias.get("flags", {})),
                 "coastdown": {k: u.coastdown.get(k) for k in ("computed", "intervals", "open_driveline_windows", "flags")}}
    out["blocks"]["1000.0"] = {"bootstrap_s": u.seconds, **{k: {f: getattr(u.intervals[n], f) for f in FIELDS}
                                                            for k, n, _ in KEYS if n in u.intervals}}
    for block_m in [b for b in blocks if b != 1000.0]:
        w = uncertainty.stage1_uncertainty(s.spec, s.prep, ends, infos, 3e-5, res.values, regf,
                                           replicates=args.replicates, block_m=block_m, seed=7, weights=res.weights)
        exc = identifiability.excitation(s.prep, ends, s.spec.drive.gears)
        out["blocks"][str(block_m)] = {"bootstrap_s": w.seconds, "flags": sorted(identifiability.flags(w.intervals, exc)),
                                       **{k: {f: getattr(w.intervals[n], f) for f in FIELDS} for k, n, _ in KEYS}}
    if len(blocks) > 1:
        out["acf"] = residual_acf(s.prep, ends, regf, res.values)
    return out


def one_seed(seed: int, args) -> dict:
    routes = [one_route(seed, 50.0 + r, args, args.blocks if r == 0 else [1000.0]) for r in range(args.routes)]
    truth = simulated_drive(seed, 1.0, args.scenario).truth
    return {"seed": seed, "scenario": args.scenario, "truth": {"A": truth["road_load_A_N"], "C": truth["road_load_C_N_per_mps2"],
                                    "b_star": truth.get("accel_bias_mps2")}, "routes": routes}


def _row(ivs: list[dict], targets: list[float]) -> tuple[float, int, float, float, float, float]:
    err = np.array([iv["value"] - t for iv, t in zip(ivs, targets)])
    se = np.array([iv["se"] for iv in ivs])
    hit = [iv["lo"] <= t <= iv["hi"] for iv, t in zip(ivs, targets)]
    return float(np.mean(hit)), int(sum(hit)), float(err.mean()), float(err.std(ddof=1)), float(se.mean()), \
        float(np.mean(np.abs(err) / se))


def tables(rows: list[dict]) -> str:
    lines = ["| quantity | target | intervals | coverage of the 95 % interval | mean error | SD of error | mean bootstrap SE | mean abs(error)/SE |",
             "|---|---|---|---|---|---|---|---|"]
    for key, _, unit in KEYS:
        ivs, truth, mean = [], [], []
        for r in rows:
            if r["truth"].get(key) is None:
                continue
            one = [x["blocks"]["1000.0"][key] for x in r["routes"]]
            ivs += one
            truth += [r["truth"][key]] * len(one)
            values = np.array([iv["value"] for iv in one])
            if len(one) > 1:  # leave-one-out: the route's own estimate is not part of its target
                mean += ((values.sum() - values) / (len(one) - 1)).tolist()
        if not ivs:
            continue
        for name, tgt in (("truth", truth), ("route mean", mean)):
            if name == "route mean" and len(rows[0]["routes"]) < 2:
                continue
            cov, hits, e, sd, se, z = _row(ivs, tgt)
            lines.append(f"| {key} [{unit}] | {name} | {len(ivs)} | {cov:.0%} ({hits}/{len(ivs)}) | {e:+.4g} | {sd:.4g} | {se:.4g} | {z:.2f} |")
    if len(rows[0]["routes"]) > 1:
        lines += ["", "| quantity | SD of one car's estimates over its routes (RMS over cars) | mean bootstrap SE | ratio |",
                  "|---|---|---|---|"]
        for key, _, unit in KEYS[:2]:
            sd = np.sqrt(np.mean([np.var([x["blocks"]["1000.0"][key]["value"] for x in r["routes"]], ddof=1) for r in rows]))
            se = np.mean([x["blocks"]["1000.0"][key]["se"] for r in rows for x in r["routes"]])
            lines.append(f"| {key} [{unit}] | {sd:.4g} | {se:.4g} | {se / sd:.2f} |")
    first = [r["routes"][0] for r in rows]
    if len(first[0]["blocks"]) > 1:
        blocks = list(first[0]["blocks"])
        lines += ["", "| block length | " + " | ".join(f"{float(b) / 1000:g} km" for b in blocks) + " |",
                  "|---|" + "---|" * len(blocks)]
        for key, _, unit in KEYS:
            se = [np.mean([x["blocks"][b][key]["se"] for x in first]) for b in blocks]
            lines.append(f"| mean SE of {key} [{unit}] | " + " | ".join(f"{v:.4g}" for v in se) + " |")
        acf = np.array([x["acf"] for x in first])
        lines += ["", "| lag [m] | " + " | ".join(str(x) for x in ACF_LAGS_M) + " |", "|---|" + "---|" * len(ACF_LAGS_M),
                  "| residual ACF, mean over seeds | " + " | ".join(f"{x:.3f}" for x in acf.mean(axis=0)) + " |",
                  "| max over seeds | " + " | ".join(f"{x:.3f}" for x in acf.max(axis=0)) + " |"]
    flags = [(r["seed"], x["minutes"], x["flags"]) for r in rows for x in r["routes"] if x["flags"]]
    lines += ["", f"not-identified flags at 1 km (seed, minutes, names): {flags or 'none'}"]
    t1 = np.mean([x["stage1_s"] for r in rows for x in r["routes"]])
    tb = np.mean([x["blocks"]["1000.0"]["bootstrap_s"] for r in rows for x in r["routes"]])
    lines.append(f"mean wall time: stage 1 {t1:.2f} s, bootstrap (200 replicates, 1 km) {tb:.2f} s")
    return "\n".join(lines)


def honesty_table(rows: list[dict]) -> str:
    """Per quantity: coverage of the truth by the effective interval, by the interval with model bias and by the
    coast-down-equivalent one, their mean widths, the flags, and the intervals that miss the truth unflagged."""
    lines = [f"scenario {rows[0].get('scenario') or 'sedan'}: {len(rows)} vehicles x {len(rows[0]['routes'])} routes", "",
             "| quantity | cases | effective: coverage, mean width | with model bias: coverage, mean width | "
             "coast-down: computed, coverage | flagged | speed halves disagree | miss the truth unflagged |",
             "|---|---|---|---|---|---|---|---|"]
    for key, name, unit in KEYS[:2]:
        eff, wb, cdv, flagged, split, miss = [], [], [], 0, 0, 0
        for r in rows:
            t = r["truth"][key]
            for x in r["routes"]:
                iv = x["blocks"]["1000.0"][key]
                eff.append((iv["lo"] <= t <= iv["hi"], iv["hi"] - iv["lo"]))
                lo, hi = x["with_bias"].get(name, (iv["lo"], iv["hi"]))
                wb.append((lo <= t <= hi, hi - lo))
                c = (x["coastdown"].get("intervals") or {}).get(name)
                if c is not None:
                    cdv.append(c["lo"] <= t <= c["hi"])
                is_flagged = name in x["flags"]
                flagged += is_flagged
                split += name in x["bias_flags"]
                miss += (not lo <= t <= hi) and not is_flagged
        n = len(eff)
        cov = lambda z: f"{np.mean([a for a, _ in z]):.0%}, {np.mean([b for _, b in z]):.4g}"  # noqa: E731
        lines.append(f"| {key} [{unit}] | {n} | {cov(eff)} | {cov(wb)} | {len(cdv)}, "
                     f"{f'{np.mean(cdv):.0%}' if cdv else '-'} | {flagged} | {split} | {miss} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=seeds_arg, default=seeds_arg("1-20"), help="e.g. 1-20 or 3,5,7 (default 1-20)")
    ap.add_argument("--routes", type=int, default=5, help="routes per car: drives of 50, 51, ... minutes (default 5)")
    ap.add_argument("--blocks", type=lambda t: sorted({float(x) for x in t.split(",")} | {1000.0}), default=[1000.0],
                    help="block lengths in m for the SE-vs-block table, on each seed's first route (1000 always)")
    ap.add_argument("--replicates", type=int, default=200, help="bootstrap replicates (default 200)")
    ap.add_argument("--scenario", default=None, help="simulator scenario (default: the default drive's)")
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
    print()
    print(honesty_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
