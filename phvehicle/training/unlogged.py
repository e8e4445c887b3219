"""Where an unlogged friction brake can act: the windows whose drive command sits at its floor
(docs/equations.md, "Robust stage 1", the released-command mask).

A driver brakes with the accelerator released, so a friction brake that no channel logs acts only while
the drive command is at its lowest level: 0 % throttle, the engine's drag torque, or an EV's regeneration
limit (where a blended brake adds friction). A window is "at the floor" when its command (at the window's
last sample, whose acceleration is the target) lies within RELEASED_BAND of the command's 1-99 % training
range above its 1st percentile. Without a brake channel the robust stage 1 leaves those windows out when
the data show braking there (`braking_evidence`): road load and drive gains then come from the windows under
drive, where nothing unlogged can brake. Without such braking the floor windows are coasting, the most
direct view of the road load, and are kept.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from phvehicle.training.robust import DOWNWEIGHTED

MODES = ("auto", "on", "off")  # auto: on the evidence of braking at the floor; on: always; off: never
# A released pedal, a drag torque or a saturated regeneration reads a few % of the command's range
# above its floor (sensor offset, idle-speed control, the drag's rpm dependence). Fixed before measuring;
# on the fair sedan 0 instead (the torque at or below 0) moves A by at most 1.1 N (docs/equations.md).
RELEASED_BAND = 0.05
FLOOR_PERCENTILE = 1.0
MIN_KEPT_SHARE = 0.25  # below this share of windows under drive the mask would leave too little: not applied


def released_mask(command: np.ndarray) -> tuple[np.ndarray | None, dict[str, Any]]:
    """(1 for a window under drive, 0 for one at the command's floor; None when not applied) and its summary."""
    if command.size == 0:
        return None, {"applied": False, "candidate": True, "reason": "no training windows"}
    lo, hi = np.percentile(command, [FLOOR_PERCENTILE, 100.0 - FLOOR_PERCENTILE])
    threshold = float(lo + RELEASED_BAND * (hi - lo))
    keep = command > threshold
    info: dict[str, Any] = {"candidate": True, "floor": float(lo), "threshold": threshold, "band": RELEASED_BAND,
                            "masked": int(np.sum(~keep)), "windows": int(command.size)}
    if not hi > lo or keep.mean() < MIN_KEPT_SHARE:
        info.update(applied=False, masked=0,
                    reason=f"the command is at its floor in {np.mean(~keep):.0%} of the windows: too few under drive")
        return None, info
    info["applied"] = True
    return keep.astype(np.float64), info


# Evidence of braking at the floor, from the unmasked robust fit: the floor windows' rate of rejected
# decelerations (w < 0.5, r < 0) is more than EXCESS times the rate under drive, where only noise and model
# error produce them, i.e. most of the floor's are braking, at a one-sided binomial level of SIGNIFICANCE.
# (Set after the ratios of docs/equations.md were seen: 1.4-1.8 without braking, 7.7-13.4 with it.)
EXCESS = 2.0
SIGNIFICANCE = 1e-3
NO_EVIDENCE = ("no braking at the command's floor: its rejected decelerations are not significantly more than "
               f"{EXCESS:g} times as frequent as under drive, so the floor windows are coasting and are kept")


def braking_evidence(weights: np.ndarray, residuals: np.ndarray, floor: np.ndarray) -> dict[str, Any]:
    """Whether the floor windows hold decelerations no channel explains (see EXCESS), with the counts."""
    from scipy.stats import binomtest

    rejected = (weights < DOWNWEIGHTED) & (residuals < 0)
    n_floor, n_drive = int(floor.sum()), int((~floor).sum())
    k_floor, k_drive = int(rejected[floor].sum()), int(rejected[~floor].sum())
    rate_drive = k_drive / max(n_drive, 1)
    p_null = min(EXCESS * rate_drive, 1.0)
    pvalue = float(binomtest(k_floor, n_floor, p_null, alternative="greater").pvalue) if n_floor and p_null < 1 else 1.0
    return {"braking": bool(pvalue < SIGNIFICANCE), "decelerations_at_floor": k_floor, "floor_windows": n_floor,
            "decelerations_under_drive": k_drive, "drive_windows": n_drive,
            "rate_ratio": (k_floor / max(n_floor, 1)) / max(rate_drive, 1e-12), "excess": EXCESS, "p_value": pvalue}
