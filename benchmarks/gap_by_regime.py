"""Where the proposed model loses to the black box: validation RMSE and squared-error gap by driving regime.

Runs `phvehicle fit`'s protocol (the same options: `fit`'s own argument parser) and splits the moving
validation windows by what their n_h-sample history holds: a gear change (a shift, or neutral in or out),
braking, a slow start, or none of these. For each regime it prints the three models' RMSE and the share
of the proposed model's excess squared error over the black box, then the same by samples since the last
gear change. Nothing is written.

    PYTHONPATH=. python benchmarks/gap_by_regime.py [DATA --mass M --columns MAP ...any fit option]
"""

from __future__ import annotations

import sys

import numpy as np

SINCE_BINS = (0, 4, 8, 13, 25, 40)  # samples since the last gear change (20 Hz): 0.2, 0.4, 0.65, 1.25, 2 s
BRAKING = 0.05  # a brake command above 5 % of its 99th percentile brakes (a race car's held 80 kPa does not)


def gear_change_in_history(gear: np.ndarray, ends: np.ndarray, n_h: int) -> np.ndarray:
    """Per end: does its n_h-sample history hold another gear than the newest sample's?"""
    hist = ends[:, None] - np.arange(n_h)[None, :]
    return (gear[hist] != gear[ends][:, None]).any(axis=1)


def regimes(gear: np.ndarray | None, brake: np.ndarray | None, vel: np.ndarray, ends: np.ndarray,
            n_h: int) -> dict[str, np.ndarray]:
    """Disjoint masks over `ends`, in priority order: gear change in the history, braking, v < 5 m/s, the rest."""
    hist = ends[:, None] - np.arange(n_h)[None, :]
    out: dict[str, np.ndarray] = {}
    left = np.ones(ends.size, dtype=bool)
    if gear is not None:
        out["gear change in the history"] = gear_change_in_history(gear, ends, n_h)
    if brake is not None:
        on = brake > BRAKING * np.percentile(brake[ends], 99)
        out["braking in the history"] = on[hist].any(axis=1)
    out["v < 5 m/s"] = vel[ends] < 5.0
    for name, mask in out.items():
        out[name] = mask & left
        left &= ~mask
    out["steady (none of these)"] = left
    return out


def since_shift(gear: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Samples since the last gear change at or before each end (a large number when there was none)."""
    changes = np.flatnonzero(np.diff(gear) != 0) + 1
    i = np.searchsorted(changes, ends, side="right") - 1
    return np.where(i >= 0, ends - changes[np.clip(i, 0, None)], 10**9)


def table(masks: dict[str, np.ndarray], err: dict[str, np.ndarray]) -> None:
    gap = err["proposed"] - err["blackbox"]
    total = gap.sum()
    print(f"| regime | share | proposed | structured FIR | black box | share of the gap |\n|---|---|---|---|---|---|")
    for name, m in masks.items():
        if not m.any():
            continue
        rm = {k: float(np.sqrt(np.mean(e[m]))) for k, e in err.items()}
        share = f"{gap[m].sum() / total:+.0%}" if total > 0 else "-"
        print(f"| {name} | {m.mean():.1%} | {rm['proposed']:.4f} | {rm['structured_fir']:.4f} | {rm['blackbox']:.4f} | {share} |")


def main() -> None:
    from phvehicle.arguments import build_parser, resolved_options
    from phvehicle.cli import _load
    from phvehicle.datasets.embedded import default_drive
    from phvehicle.report import evaluation as ev
    from phvehicle.training import pipeline

    if any(a in ("-h", "--help") for a in sys.argv[1:]):
        print(__doc__)
        return
    args = build_parser().parse_args(["fit", *sys.argv[1:]])
    resolved = resolved_options(args)
    drive = default_drive() if args.data is None else _load(args)
    result = pipeline.fit(drive, resolved.spec, resolved.config, log=lambda m: print(m, file=sys.stderr))
    prep, e = result.prep, result.ends.val
    out = ev.outputs_at(result.model, prep, e)
    y = prep.acc_bar[e]
    err = {"proposed": (out["a_hat"] - y) ** 2, "structured_fir": (out["a_fir"] - y) ** 2,
           "blackbox": (result.blackbox.outputs["val"] - y) ** 2}
    series = prep.series()
    gear = np.rint(np.ravel(series["gear"])).astype(int) if "gear" in series and len(result.spec.drive.gears) > 1 else None
    brake = np.ravel(series[result.spec.brake.input]) if result.spec.brake.enabled else None
    vel = np.ravel(series["vel"])
    rmse = {k: float(np.sqrt(np.mean(v))) for k, v in err.items()}
    print(f"{args.data or 'embedded default drive'}: validation RMSE proposed {rmse['proposed']:.4f}, structured FIR "
          f"{rmse['structured_fir']:.4f}, black box {rmse['blackbox']:.4f} m/s^2 ({e.size} windows)\n")
    table(regimes(gear, brake, vel, e, result.spec.n_h), err)
    if gear is not None:
        since = since_shift(gear, e)
        bins = {f"{lo}-{hi - 1} samples after a gear change": (since >= lo) & (since < hi)
                for lo, hi in zip(SINCE_BINS[:-1], SINCE_BINS[1:])}
        bins[f"{SINCE_BINS[-1]} or more"] = since >= SINCE_BINS[-1]
        print()
        table(bins, err)


if __name__ == "__main__":
    main()
