"""The coast-down-equivalent road load: one road load for every window, drive-side losses only in gear (issue 28).

A coast-down test measures F_road = A + C v^2 with the driveline open. In gear the wheels also carry losses
that the logged command does not contain: the accessory power P taken from the crankshaft (a wheel force
P / v) and the gearbox drag (a torque at the gearbox input times the gear's lever, about constant within
a gear). Stage 1 (eq. 41-42) is solved again with them as non-negative columns that act only in gear:

    a_k = Phi_k theta - 1[G_k != 0] ( p v_scale / max(v_k, V_MIN) + sum_g d_g 1[G_k = g] ),   p, d_g >= 0

A = M c0 and C = M c2 / v_scale^2 are then the road load that all windows share (eq. 30), the coast-down
equivalent; the plain stage 1's A and C are the effective in-gear road load, which absorbs the losses and
is what the model predicts with. In gear, c0 + d_g is one constant per gear, so c0 is pinned only by the
open-driveline windows (neutral for the whole window, no braking, moving): without MIN_OPEN_WINDOWS of them
A is not identified, nor is C, because p / v then trades against c0 over a drive's speeds (the
identifiability argument is in docs/equations.md, "Coast-down-equivalent road load").
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np

from phvehicle.datasets.preprocessing import Prepared
from phvehicle.models.channels import NONNEG, ParamInfo
from phvehicle.models.spec import ModelSpec
from phvehicle.training import bootstrap as bs
from phvehicle.training import identifiability
from phvehicle.training.regressors import Regression
from phvehicle.training.uncertainty import interval, stage1_uncertainty

V_MIN_MPS = 3.0  # below it the accessory term stays at P / V_MIN: the engine idles and its speed stops falling with v
MIN_OPEN_WINDOWS = 100  # open-driveline windows that must pin c0 (the count road_load_identifiability asks of neutral)
POWER = "dl_p"  # accessory-power coefficient: P = M p v_scale [W]
ROAD_KEYS = ("road_load_A_N", "road_load_C_N_per_mps2")


def loss_name(gear: int) -> str:
    return f"dl_g{gear}"


def loss_infos(gears: tuple[int, ...]) -> dict[str, ParamInfo]:
    """The drive-side loss parameters: p and one d_g per gear, all >= 0."""
    return {POWER: ParamInfo((1,), NONNEG, "road"), **{loss_name(g): ParamInfo((1,), NONNEG, "road") for g in gears}}


def with_losses(regressors: Callable[[np.ndarray], Regression], series: Mapping[str, np.ndarray],
                gears: tuple[int, ...], v_scale: float) -> Callable[[np.ndarray], Regression]:
    """Stage 1's regressors with the loss columns appended (entering with -, as the road load does)."""
    def build(ends: np.ndarray) -> Regression:
        reg = regressors(ends)
        g = np.rint(series["gear"][ends]).astype(int)
        in_gear = (g != 0).astype(np.float64)
        cols = [-in_gear * v_scale / np.maximum(series["vel"][ends], V_MIN_MPS)] + [-(g == x).astype(np.float64) for x in gears]
        p = reg.phi.shape[1]
        blocks = dict(reg.blocks)
        for i, name in enumerate([POWER, *map(loss_name, gears)]):
            blocks[name] = slice(p + i, p + i + 1)
        return Regression(np.hstack([reg.phi, np.column_stack(cols)]), reg.fixed, blocks)
    return build


def open_driveline(series: Mapping[str, np.ndarray], ends: np.ndarray, n_h: int) -> np.ndarray:
    """True at the window ends whose whole window (n_h samples) is in neutral and unbraked: road load alone."""
    neutral = np.rint(series["gear"]) == 0
    if "brk" in series:
        neutral &= series["brk"] <= 0
    csum = np.concatenate(([0], np.cumsum(neutral)))
    first = np.maximum(ends - n_h + 1, 0)
    return (csum[ends + 1] - csum[first]) == ends - first + 1


def coastdown(spec: ModelSpec, prep: Prepared, ends: np.ndarray, infos: dict[str, ParamInfo], lam: float,
              regressors: Callable[[np.ndarray], Regression], weights: np.ndarray | None, replicates: int,
              block_m: float, seed: int) -> dict[str, Any]:
    """The coast-down-equivalent road load with its block-bootstrap intervals (the same cells and draws as the
    effective one), the drive-side losses, the open-driveline windows and the flags. Needs a gear column."""
    series = prep.series()
    if not spec.road.drive_losses:
        return {"computed": False, "reason": "[road] drive_losses = false"}
    if "gear" not in series or not spec.drive.enabled or not {"c0", "c2"} <= set(spec.road.terms):
        return {"computed": False, "reason": "no gear column (or no drive channel, or no c0 and c2): no window is "
                                             "known to have its driveline open, so road load and drive-side losses "
                                             "enter only as their sum"}
    gears = spec.drive.gears
    aug = {**infos, **loss_infos(gears)}
    reg = with_losses(regressors, series, gears, prep.scales["v_scale"])
    point = bs.weighted_solution(reg, ends, prep.acc_bar[ends], aug, lam, weights)
    u = stage1_uncertainty(spec, prep, ends, aug, lam, point, reg, replicates, block_m, seed, weights)
    is_open = open_driveline(series, ends, spec.n_h)
    n_open = int(is_open.sum())
    v_open = series["vel"][ends][is_open]
    intervals = {k: u.intervals[k] for k in ROAD_KEYS}
    exc = identifiability.excitation(prep, ends, gears)
    flags = {f"coastdown_{k}": f"coast-down {why}" for k, why in identifiability.flags(intervals, exc).items()}
    if n_open < MIN_OPEN_WINDOWS:
        reason = (f"{n_open} open-driveline windows (neutral for the whole {spec.n_h}-sample window, unbraked, moving), "
                  f"fewer than {MIN_OPEN_WINDOWS}: in gear the road load and the drive-side losses (accessory power, "
                  "gearbox drag) enter only as their sum, so a coast-down test cannot be compared with either number")
        for k in ROAD_KEYS:
            flags[f"coastdown_{k}"] = f"coast-down {identifiability.LABELS[k]} not identified: {reason}"
    m, blocks = spec.mass, reg(ends[:1]).blocks
    loss = lambda name, factor, unit: interval(  # noqa: E731
        float(point[name][0]) * factor, u.thetas[:, blocks[name].start] * factor, unit, 0.0).to_dict()
    losses = {"accessory_power_W": loss(POWER, m * prep.scales["v_scale"], "W"),
              **{f"gear_{g}_N": loss(loss_name(g), m, "N") for g in gears}}
    return {"computed": True, "intervals": {k: iv.to_dict() for k, iv in intervals.items()},
            "drive_side_losses": losses, "open_driveline_windows": n_open,
            "open_driveline_speed_mps": [float(v_open.min()), float(v_open.max())] if n_open else None,
            "flags": flags, "v_min_mps": V_MIN_MPS}



def effective_flags(cd: dict[str, Any]) -> dict[str, str]:
    """Flags of the effective A and C when no coast-down-equivalent one is identified: they are then in-gear values
    that include the drive-side losses, right for prediction and not for a comparison with a coast-down test."""
    if cd.get("computed") is False and cd.get("reason", "").startswith("[road]"):
        return {}  # not asked for: the plain model's flags only
    why = cd.get("reason") if not cd.get("computed") else next(
        (f.split(": ", 1)[1] for k, f in cd.get("flags", {}).items() if "open-driveline windows" in f), None)
    if why is None:
        return {}
    return {k: (f"{identifiability.LABELS[k]} not identified as a coast-down value: it is the effective in-gear road "
                f"load (right for prediction); {why}") for k in ROAD_KEYS}
