"""Which nonlinear basis of a pedal command `[drive] pedal_map` uses: the evidence (docs/model.md, `[drive]`).

Each drive is read and preprocessed exactly as `phvehicle fit` does (its `_setup`: units, rate, lag, splits,
b*); its stage-1 regressors are built with the linear kernel of eq. (29) alone, and candidate columns are
added per gear, each with a full n_h-tap kernel: the quadratic u^2/u_max, a square root, ramps max(T - kappa, 0)
with knots at fixed fractions of the training range, and, on top of the two-knot ramps, the traction hyperbola
T v_k / max(v, v_k) for several knees v_k. A plain ridge least squares (lambda 3e-5, no bounds, no robust
weights: a screening of the bases, not the fit) on the fit windows, RMSE on the validation windows.

    PYTHONPATH=. python benchmarks/pedal_basis.py LOG.csv --columns '...' [--mass 780]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from phvehicle.datasets.io import load_drive, parse_column_map  # noqa: E402
from phvehicle.datasets.windows import make_windows  # noqa: E402
from phvehicle.models.inputmaps import pedal_hyperbola, pedal_ramps  # noqa: E402
from phvehicle.models.spec import spec_from_dict  # noqa: E402
from phvehicle.training import pipeline  # noqa: E402
from phvehicle.training.config import TrainConfig  # noqa: E402
from phvehicle.training.regressors import backbone_regressors  # noqa: E402

LAMBDA = 3e-5
FRACTIONS = {"ramps, 1 knot": (0.5,), "ramps, 2 knots": (1 / 3, 2 / 3), "ramps, 3 knots": (0.25, 0.5, 0.75),
             "ramps, 4 knots": (0.2, 0.4, 0.6, 0.8)}
KNEES = (3.0, 5.0, 8.0, 12.0)


def candidates(series, spec, scales, ends, lo, hi):
    """name -> extra columns [N, k * n_h * gears] for the window ends `ends`."""
    n_h, s = spec.n_h, scales["trq_scale"]
    w = make_windows({"t": series["trq"], "v": series["vel"]}, {"t": n_h, "v": n_h}, ends)
    t, v = w["t"][:, :, 0], w["v"][:, :, 0]
    gear = np.rint(series["gear"][ends]) if "gear" in series else np.ones(len(ends))
    ramps2 = pedal_ramps(t, tuple(lo + f * (hi - lo) for f in FRACTIONS["ramps, 2 knots"]))
    feats = {"linear kernel only": [], "quadratic u^2 / u_max": [t * t / hi],
             "square root": [np.sqrt(np.maximum(t, 0.0) / hi) * hi]}
    for name, fr in FRACTIONS.items():
        feats[name] = pedal_ramps(t, tuple(lo + f * (hi - lo) for f in fr))
    for knee in KNEES:
        feats[f"2 knots + hyperbola, knee {knee:g} m/s"] = ramps2 + [pedal_hyperbola(t, v, knee)]
    return {name: np.hstack([f / s * (gear == g)[:, None] for f in fs for g in spec.drive.gears])
            if fs else np.zeros((len(ends), 0)) for name, fs in feats.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data")
    p.add_argument("--columns", required=True)
    p.add_argument("--mass", type=float, default=780.0)
    args = p.parse_args()
    drive = load_drive(args.data, parse_column_map(args.columns))
    spec = spec_from_dict({"drive": {"pedal_map": False}}).with_mass(args.mass)
    s = pipeline._setup(drive, spec, TrainConfig(bootstrap_replicates=0))
    trq = s.series["trq"][s.prep.splits.train]
    lo, hi = float(trq.min()), float(trq.max())
    fit, val = s.ends.fit, s.ends.val
    base = {e: backbone_regressors(s.spec, s.prep.scales, s.series, ends) for e, ends in (("fit", fit), ("val", val))}
    extra = {e: candidates(s.series, s.spec, s.prep.scales, ends, lo, hi) for e, ends in (("fit", fit), ("val", val))}
    y_fit, y_val = s.series["acc"][fit] - base["fit"].fixed, s.series["acc"][val] - base["val"].fixed
    print(f"{args.data}: gears {list(s.spec.drive.gears)}, command training range {lo:.4g}..{hi:.4g}, "
          f"fit/val windows {len(fit)}/{len(val)}\n")
    print("| basis | parameters | fit RMSE | validation RMSE |\n|---|---|---|---|")
    for name in extra["fit"]:
        x_fit = np.hstack([base["fit"].phi, extra["fit"][name]])
        x_val = np.hstack([base["val"].phi, extra["val"][name]])
        k = x_fit.shape[1]
        a = np.vstack([x_fit / np.sqrt(len(y_fit)), np.sqrt(LAMBDA) * np.eye(k)])
        theta = np.linalg.lstsq(a, np.r_[y_fit / np.sqrt(len(y_fit)), np.zeros(k)], rcond=None)[0]
        rms = lambda r: float(np.sqrt(np.mean(r * r)))  # noqa: E731
        print(f"| {name} | {k} | {rms(x_fit @ theta - y_fit):.4f} | {rms(x_val @ theta - y_val):.4f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
