"""How far each simulator scenario lies outside the paper's linear backbone, and which effect puts it there.

For each scenario (same seed), the paper's linear backbone (per-gear 25-tap FIR of the command, a 25-tap
FIR of the brake, -c0 - c2 v^2, and the grade from the logged altitude with a free coefficient, so that a
specific-force accelerometer is in the class) is fitted by least squares on the training distance and
evaluated on validation, against the noise-free accelerometer output (`hidden["acc_clean"]`: the sensor
without its random errors). Its RMS residual is the structural error. Then every effect is switched off in
turn (same seed: the same draws, one effect at zero) and the variance the backbone leaves is measured
again; the drop is that effect's share of the variance outside the class. The truth floor of each
scenario is quoted beside it.

    python benchmarks/simulator_benchmark.py [--minutes 50] [--seed 7] [--scenarios sedan,ev,track] [--json out.json]

Prints markdown tables (the ones in docs/simulator.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phvehicle.datasets.preprocessing import distance_splits, grade_profile, road_coordinate  # noqa: E402
from phvehicle.datasets.simulator import EFFECTS, simulate  # noqa: E402

TAPS = 25
SMOOTHING_M = 150.0


def _lags(x: np.ndarray, taps: int) -> np.ndarray:
    n = x.size
    out = np.zeros((n, taps))
    for j in range(taps):
        out[j:, j] = x[: n - j]
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def backbone_residual(sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residual of the linear backbone fitted on training to the noise-free accelerometer output.

    Returns (residual, training mask, validation mask) over all samples (masks: moving, after the taps)."""
    f = sim.frame
    dt = float(f["time"].iloc[1] - f["time"].iloc[0])
    v = f["vel"].to_numpy(dtype=float)
    cmd = f["trq"].to_numpy(dtype=float) if "trq" in f else f["throttle"].to_numpy(dtype=float)
    gear = f["gear"].to_numpy() if "gear" in f else np.ones(len(f), dtype=int)
    n = len(f)
    blocks = [_lags(cmd / _rms(cmd), TAPS) * (gear == g)[:, None] for g in np.unique(gear)]
    cols = [*blocks, -np.ones((n, 1)), -(v**2)[:, None]]
    if "brk" in f:
        brk = f["brk"].to_numpy(dtype=float)
        cols.append(-_lags(brk / max(_rms(brk), 1e-9), TAPS))
    s = road_coordinate(v, dt)
    if "alt" in f:
        grade, _ = grade_profile(s, f["alt"].to_numpy(dtype=float), v, SMOOTHING_M)
        cols.append(-9.81 * grade[:, None])
    x = np.hstack(cols)
    y = sim.hidden["acc_clean"]
    splits = distance_splits(s)
    ok = v > 0.5
    ok[: TAPS + 1] = False
    train, val = splits.train & ok, splits.val & ok
    gram = x[train].T @ x[train]
    w = np.linalg.solve(gram + 1e-8 * np.trace(gram) / gram.shape[0] * np.eye(gram.shape[0]), x[train].T @ y[train])
    return y - x @ w, train, val


def measure(scenario: str, seed: int, minutes: float) -> dict:
    t0 = time.process_time()
    full = simulate(seed, minutes, scenario)
    cpu = time.process_time() - t0
    res, train, val = backbone_residual(full)
    var_full = float(np.var(res[val]))
    effects = {}
    for name in EFFECTS:
        off = simulate(seed, minutes, scenario, off=[name])
        r, _, v_off = backbone_residual(off)
        effects[name] = var_full - float(np.var(r[v_off]))
    fl = full.truth["floor"]
    return {
        "scenario": scenario, "seed": seed, "minutes": minutes, "simulate_cpu_s": cpu,
        "structural_rms_train_mps2": _rms(res[train]), "structural_rms_val_mps2": _rms(res[val]),
        "var_val": var_full, "effect_var_drop": effects,
        "floor_mps2": fl["floor_mps2"], "noise_rms_mps2": fl["noise_rms_mps2"],
        "unobservable_rms_mps2": fl["unobservable_rms_mps2"], "unlogged_brake_rms_mps2": fl["unlogged_brake_rms_mps2"],
        "A_N": full.truth["road_load_A_N"], "C": full.truth["road_load_C_N_per_mps2"], "mass_kg": full.truth["mass_kg"],
    }


def tables(rows: list[dict]) -> str:
    out = ["| scenario | structural error, train | structural error, validation | noise | unobservable | floor | "
           "unlogged brake (ev) | simulate CPU |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['scenario']} | {r['structural_rms_train_mps2']:.4f} | {r['structural_rms_val_mps2']:.4f} | "
                   f"{r['noise_rms_mps2']:.4f} | {r['unobservable_rms_mps2']:.4f} | {r['floor_mps2']:.4f} | "
                   f"{r['unlogged_brake_rms_mps2']:.4f} | {r['simulate_cpu_s']:.1f} s |")
    out += ["", "Variance outside the backbone's class removed by switching each effect off alone "
            "(validation, in (m/s^2)^2 x 1e-4; share of the full variance in brackets; negative: the effect "
            "happens to cancel another):", "",
            "| effect | " + " | ".join(r["scenario"] for r in rows) + " |", "|---|" + "---|" * len(rows)]
    for name in EFFECTS:
        cells = [f"{1e4 * r['effect_var_drop'][name]:+.2f} ({100 * r['effect_var_drop'][name] / r['var_val']:+.0f} %)"
                 for r in rows]
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=50.0)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--scenarios", default="sedan,ev,track")
    p.add_argument("--json", type=Path, help="also write the numbers as JSON")
    args = p.parse_args()
    rows = [measure(sc, args.seed, args.minutes) for sc in args.scenarios.split(",")]
    print(tables(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
