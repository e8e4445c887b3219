"""'Not identified' flags for the bootstrap intervals, and the drive's excitation beside them (issue 13).

A parameter is not identified when its 95 % interval is wider than WIDTH_FRACTION of its value,
reaches its bound, or does not contain the fit itself (the replicates are skewed away from it). WIDTH_FRACTION = 0.5 (about +-25 %) is wider than the whole typical coast-down range
of C for passenger cars (0.35-0.50 N/(m/s)^2 is +-18 % about its centre): such a C cannot tell one car
from another, nor be compared with a coast-down test. The reason names the excitation the parameter
needs: high speed for C, low speed and stops for A, time in the gear for its gain, braking for the brake.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from phvehicle.datasets.preprocessing import Prepared
from phvehicle.training.uncertainty import Interval

WIDTH_FRACTION = 0.5  # a 95 % interval wider than this fraction of |value| is not identified
HIGH_SPEED_MPS = 20.0  # drag dominates rolling resistance above ~20 m/s (C v^2 > A for C/A ~ 1/400)
LOW_SPEED_MPS = 10.0
SPEED_EDGES_MPS = (0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)


def excitation(prep: Prepared, ends: np.ndarray, gears: tuple[int, ...]) -> dict[str, Any]:
    """Speed histogram (shares of training distance and time), command range per gear, braking share."""
    d, train = prep.drive, prep.splits.train
    v = d.column("vel")[train]
    dist = v * d.dt
    edges = np.append(SPEED_EDGES_MPS, np.inf)
    bins = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(SPEED_EDGES_MPS) - 1)
    total_m, n = max(float(dist.sum()), 1e-9), max(v.size, 1)
    out: dict[str, Any] = {
        "speed_edges_mps": list(SPEED_EDGES_MPS),
        "speed_distance_share": (np.bincount(bins, dist, len(SPEED_EDGES_MPS)) / total_m).tolist(),
        "speed_time_share": (np.bincount(bins, minlength=len(SPEED_EDGES_MPS)) / n).tolist(),
        "distance_share_above_20mps": float(dist[v > HIGH_SPEED_MPS].sum() / total_m),
        "distance_share_below_10mps": float(dist[v < LOW_SPEED_MPS].sum() / total_m),
        "max_speed_mps": float(v.max()) if v.size else 0.0,
        "training_km": total_m / 1000.0,
    }
    if d.has("brk"):
        moving = v >= 1.0
        out["braking_time_share"] = float(np.mean(d.column("brk")[train][moving] > 0)) if moving.any() else 0.0
    if d.has("trq") and d.has("gear"):
        g, t = np.rint(d.column("gear")[ends]).astype(int), d.column("trq")[ends]
        per: dict[str, Any] = {}
        for gear in gears:
            x = t[g == gear]
            per[str(gear)] = {"windows": int(x.size), **({"trq_p5": float(np.percentile(x, 5)),
                                                         "trq_p95": float(np.percentile(x, 95)),
                                                         "trq_min": float(x.min()), "trq_max": float(x.max())}
                                                        if x.size else {})}
        out["command_per_gear"] = per
    return out


def _why(name: str, exc: dict[str, Any]) -> str:
    """What the drive offered the parameter `name`."""
    if name in ("road_load_C_N_per_mps2", "c2"):
        return (f"the drive has {exc['distance_share_above_20mps']:.0%} of its training distance above "
                f"{HIGH_SPEED_MPS:.0f} m/s (max {exc['max_speed_mps']:.1f} m/s)")
    if name in ("road_load_A_N", "c0", "road_load_B_N_per_mps", "c1"):
        return (f"{exc['distance_share_below_10mps']:.0%} of the training distance is below {LOW_SPEED_MPS:.0f} m/s, "
                f"{exc['distance_share_above_20mps']:.0%} above {HIGH_SPEED_MPS:.0f} m/s")
    if name.startswith("drive_gain_g"):
        c = exc.get("command_per_gear", {}).get(name.removeprefix("drive_gain_g"), {})
        if not c.get("windows"):
            return "no training windows in this gear"
        return f"{c['windows']} training windows in this gear, command {c['trq_p5']:.3g} to {c['trq_p95']:.3g} (5-95 %)"
    if name == "brake_gain" and "braking_time_share" in exc:
        return f"braking in {exc['braking_time_share']:.1%} of the moving training time"
    return "see the excitation summary"


def flags(intervals: dict[str, Interval], exc: dict[str, Any],
          width_fraction: float = WIDTH_FRACTION) -> dict[str, str]:
    """name -> reason for every quantity that is not identified."""
    out: dict[str, str] = {}
    for name, iv in intervals.items():
        if name.startswith("b_star"):  # an offset whose true value may be 0: a relative width means nothing
            continue
        label = LABELS.get(name, name)
        span = f"95 % interval {iv.lo:.4g} to {iv.hi:.4g} {iv.unit}"
        if iv.bound is not None and iv.lo <= iv.bound + 1e-12 * max(1.0, abs(iv.value)):
            out[name] = f"{label} not identified: its {span} reaches the bound {iv.bound:g}; {_why(name, exc)}"
        elif not iv.lo <= iv.value <= iv.hi:
            out[name] = (f"{label} not identified: the fit {iv.value:.4g} lies outside its own {span} (the "
                         f"replicates are skewed away from it); {_why(name, exc)}")
        elif iv.hi - iv.lo > width_fraction * abs(iv.value):
            rel = (iv.hi - iv.lo) / abs(iv.value) if iv.value else float("inf")
            out[name] = (f"{label} not identified: its {span} is {rel:.0%} of the value {iv.value:.4g} "
                         f"(limit {width_fraction:.0%}); {_why(name, exc)}")
    return out


LABELS = {"road_load_A_N": "A", "road_load_B_N_per_mps": "B", "road_load_C_N_per_mps2": "C",
          "brake_gain": "brake gain"}
LABELS.update({f"drive_gain_g{g}": f"gear {g} drive gain" for g in range(0, 16)})
