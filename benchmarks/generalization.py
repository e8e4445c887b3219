"""Generalization of one simulated vehicle to held-out trips (issue 27, item 5): the control and a payload shift.

One sedan of the fair simulator (docs/simulator.md, every effect at its documented size, nothing tuned) drives
`--train` trips at its nominal mass (payload 0 kg) and is fitted on them with the default command. Held out:
- `control`: `--held` more trips of the same car at the same load;
- `payload`: `--held` trips with `--payload` kg more (the issue's +300..450 kg), scored three ways:
  `unknown` (the run at the nominal mass, as today), `declared` (a manifest with each trip's true
  `trip_mass_kg`: eq. (18) at the trip's mass, docs/equations.md) and `adapted` (`evaluate --adapt-mass`: the
  mass estimated online by RLS with forgetting, strictly causal).
Reported per case: one-step RMSE [m/s^2] and the 10-s free-run speed RMSE [m/s] of the proposed model, the
structured FIR and the black box (which is not given the mass in any case), and the mass trace of the adapted
case as a figure. Not covered yet: the grade, speed-range and driver-style shifts of the issue.

    PHVEHICLE_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/generalization.py --out /tmp/gen
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from pathlib import Path
from typing import Any

import numpy as np


def simulate_trips(out: Path, seed: int, minutes: float, n_train: int, n_held: int, payload: float) -> dict[str, Any]:
    """Write every trip (drive.csv + truth.json) and the manifests: train, control, payload (with and without
    trip_mass_kg). Trip j of the vehicle uses the seed sequence [seed, 0, j + 1]."""
    from phvehicle.datasets.simulator import draw_vehicle, simulate_trip, write_simulation

    vehicle = draw_vehicle("sedan", np.random.default_rng([seed, 0]))
    groups = {"train": (n_train, 0.0), "control": (n_held, 0.0), "payload": (n_held, payload)}
    rows: dict[str, list[tuple[Path, float]]] = {}
    j = 0
    nominal = None
    for group, (n, extra) in groups.items():
        for _ in range(n):
            sim = simulate_trip(vehicle, np.random.default_rng([seed, 0, j + 1]), minutes, payload_kg=extra,
                                meta={"seed": seed, "trip": j})
            folder = out / "trips" / f"trip-{j:02d}"
            write_simulation(sim, folder)
            rows.setdefault(group, []).append((folder / "drive.csv", float(sim.truth["mass_kg"])))
            nominal = float(sim.truth["nominal_mass_kg"])
            j += 1
    manifests = {}
    for group, trips in rows.items():
        for declared in (False, True):
            if declared and group != "payload":
                continue
            path = out / f"{group}{'_declared' if declared else ''}.csv"
            lines = ["vehicle,path" + (",trip_mass_kg" if declared else "")]
            lines += [f"sedan,{p}" + (f",{m:.1f}" if declared else "") for p, m in trips]
            path.write_text("\n".join(lines) + "\n")
            manifests[path.stem] = path
    return {"manifests": manifests, "nominal_kg": nominal, "true_mass_kg": {g: [m for _, m in t] for g, t in rows.items()}}


def scores(info: dict[str, Any]) -> dict[str, Any]:
    """One-step RMSE and 10-s free-run speed RMSE per model from an `evaluate` object."""
    out = {f"rmse_{k}": v for k, v in info["rmse"].items()}
    out |= {f"freerun10s_{k}": v["vel_rmse_horizon_mps"] for k, v in info["free_run"].items()}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--minutes", type=float, default=10.0, help="per trip")
    ap.add_argument("--train", type=int, default=3)
    ap.add_argument("--held", type=int, default=2)
    ap.add_argument("--payload", type=float, default=375.0, help="kg on the held-out payload trips")
    ap.add_argument("--epochs", type=int, default=180)
    args = ap.parse_args()
    from phvehicle.cli import main as cli
    from phvehicle.fleet.manifest_data import load_manifest_drive
    from phvehicle.report.apply import evaluate_run

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    sims = simulate_trips(out, args.seed, args.minutes, args.train, args.held, args.payload)
    m = sims["manifests"]
    run = out / "run"
    with contextlib.redirect_stdout(io.StringIO()):
        code = cli(["fit", str(m["train"]), "--mass", f"{sims['nominal_kg']:g}", "--out", str(run), "--force",
                    "--quiet", "--seed", str(args.seed), "--set", f"epochs={args.epochs}"])
    if code != 0:
        raise SystemExit(f"fit failed with exit code {code}")
    fit_metrics = json.loads((run / "metrics.json").read_text())
    cases: dict[str, Any] = {}
    cases["control"] = scores(evaluate_run(run, load_manifest_drive(m["control"], None)))
    cases["payload_unknown"] = scores(evaluate_run(run, load_manifest_drive(m["payload"], None)))
    cases["payload_declared"] = scores(evaluate_run(run, load_manifest_drive(m["payload_declared"], None)))
    adapted = evaluate_run(run, load_manifest_drive(m["payload"], None), adapt_mass=True,
                           mass_figure=out / "mass_trace.png")
    a = adapted["mass_adaptation"]
    cases["payload_adapted"] = {**scores(adapted), **{f"rmse_{k}": v for k, v in a["rmse_adapted"].items()},
                                "freerun10s_proposed": a["free_run_adapted"]["vel_rmse_horizon_mps"],
                                "final_mass_kg": a["final_mass_kg"]}
    for c in cases.values():  # the ratios the acceptance is written in
        if c.get("rmse_blackbox"):
            c["proposed_over_blackbox"] = c["rmse_proposed"] / c["rmse_blackbox"]
            c["freerun_proposed_over_blackbox"] = c["freerun10s_proposed"] / c["freerun10s_blackbox"]
    result = {"seed": args.seed, "minutes_per_trip": args.minutes, "train_trips": args.train,
              "held_trips": args.held, "payload_kg": args.payload, "nominal_kg": sims["nominal_kg"],
              "true_mass_kg": sims["true_mass_kg"], "fit_rmse_val": fit_metrics["rmse_val"], "cases": cases,
              "note": "adapted case: the FIR's and the black box's free runs are at the nominal mass (not adapted)"}
    (out / "generalization.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
