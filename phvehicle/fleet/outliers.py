"""Vehicles that stand out: road load or accuracy far from the fleet median, road load outside the
typical coast-down range (report/markdown.py's compact-car ranges)."""

from __future__ import annotations

from typing import Any

import numpy as np

from phvehicle.report.markdown import COASTDOWN_A, COASTDOWN_C

RELATIVE = 0.30  # a flag, not a test: 30 % from the fleet median (the example); docs/fleet.md
MIN_FLEET = 3  # a median of fewer vehicles says little
RMSE_FACTOR = 1.5


def outlier_reasons(rows: list[dict[str, Any]]) -> dict[str, list[str]]:
    """vehicle -> reasons (empty when nothing stands out); only vehicles with status ok are compared."""
    ok = [r for r in rows if r.get("status") == "ok"]
    out: dict[str, list[str]] = {r["vehicle"]: [] for r in ok}
    for key, label, unit in (("A_N", "road load A", "N"), ("C_N_per_mps2", "road load C", "N/(m/s)^2")):
        vals = [r[key] for r in ok if r.get(key) is not None]
        med = float(np.median(vals)) if len(vals) >= MIN_FLEET else None
        for r in ok:
            x = r.get(key)
            if x is None:
                continue
            if med and med > 0 and abs(x - med) > RELATIVE * med:
                word = "above" if x > med else "below"
                out[r["vehicle"]].append(f"{label} {abs(x - med) / med:.0%} {word} the fleet median "
                                         f"({x:.3g} vs {med:.3g} {unit})")
    for r in ok:
        A, C = r.get("A_N"), r.get("C_N_per_mps2")
        if A is not None and not COASTDOWN_A[0] <= A <= COASTDOWN_A[1]:
            out[r["vehicle"]].append(f"A = {A:.0f} N outside the typical coast-down range "
                                     f"{COASTDOWN_A[0]:.0f}-{COASTDOWN_A[1]:.0f} N")
        if C is not None and not COASTDOWN_C[0] <= C <= COASTDOWN_C[1]:
            out[r["vehicle"]].append(f"C = {C:.3f} N/(m/s)^2 outside the typical coast-down range "
                                     f"{COASTDOWN_C[0]:.2f}-{COASTDOWN_C[1]:.2f}")
    rm = [r["rmse_proposed"] for r in ok if r.get("rmse_proposed") is not None]
    if len(rm) >= MIN_FLEET:
        med = float(np.median(rm))
        for r in ok:
            if r.get("rmse_proposed") is not None and r["rmse_proposed"] > RMSE_FACTOR * med:
                out[r["vehicle"]].append(f"validation RMSE {r['rmse_proposed']:.3f} m/s^2 is "
                                         f"{r['rmse_proposed'] / med:.1f}x the fleet median {med:.3f}")
    return out
