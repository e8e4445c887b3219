"""A model-bias component of the road load's intervals: the disagreement of independent subsets (issue 28).

The block bootstrap measures sampling variance, not the bias of a misspecified road load. If A + C v^2 were the
whole story, stage 1 on the slow half of the training windows and on the fast half would estimate the same A
and C, within their intervals. A drive-side loss that eq. (30) lacks (an accessory power P / v, a gear-dependent
drag) bends the curve differently over each half, so the halves disagree. Both halves are re-solved on the
same bootstrap draws as the whole, so the replicates of their difference are paired. The bias component of a
quantity is delta = |x_slow - x_fast| / 2 (the least half-disagreement one road load must absorb), and its
interval with model bias is [lo - delta, hi + delta]. When the difference's 95 % interval excludes 0 the
subsets disagree beyond their intervals, and the quantity is flagged "not identified" with both estimates.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from phvehicle.datasets.preprocessing import Prepared
from phvehicle.models.channels import ParamInfo
from phvehicle.models.spec import ModelSpec
from phvehicle.training import bootstrap as bs
from phvehicle.training.identifiability import LABELS
from phvehicle.training.regressors import Regression
from phvehicle.training.uncertainty import LEVEL, Interval, interval, quantities, stage1_uncertainty

KEYS = ("road_load_A_N", "road_load_C_N_per_mps2")


def speed_halves(spec: ModelSpec, prep: Prepared, ends: np.ndarray, infos: dict[str, ParamInfo], lam: float,
                 regressors: Callable[[np.ndarray], Regression], weights: np.ndarray | None,
                 whole: dict[str, Interval], replicates: int, block_m: float, seed: int) -> dict[str, Any]:
    """Stage 1 on the windows below and above the median training speed, their paired difference, the bias
    component and the widened interval of each of A and C (`whole`: the whole fit's intervals), and the flags."""
    keys = [k for k in KEYS if k in whole]
    if not keys:
        return {}
    v = prep.series()["vel"][ends]
    split = float(np.median(v))
    w = np.ones(len(ends)) if weights is None else weights
    blocks = regressors(ends[:1]).blocks
    est, reps = {}, {}
    for half, mask in (("slow", v < split), ("fast", v >= split)):
        wh = w * mask
        point = bs.weighted_solution(regressors, ends, prep.acc_bar[ends], infos, lam, wh)
        u = stage1_uncertainty(spec, prep, ends, infos, lam, point, regressors, replicates, block_m, seed, wh)
        q = quantities(u.thetas, blocks, spec, prep.scales)
        est[half] = {k: u.intervals[k] for k in keys}
        reps[half] = {k: q[k][0] for k in keys}
    out: dict[str, Any] = {"split_mps": split, "level": LEVEL, "subsets": {}, "difference": {}, "bias": {},
                           "with_bias": {}, "flags": {}}
    for half in est:
        out["subsets"][half] = {k: iv.to_dict() for k, iv in est[half].items()}
    for k in keys:
        a, b = est["slow"][k], est["fast"][k]
        diff = interval(a.value - b.value, reps["slow"][k] - reps["fast"][k], a.unit)
        delta = abs(a.value - b.value) / 2.0
        iv = whole[k]
        out["difference"][k] = diff.to_dict()
        out["bias"][k] = delta
        out["with_bias"][k] = [max(iv.lo - delta, iv.bound) if iv.bound is not None else iv.lo - delta, iv.hi + delta]
        if not diff.lo <= 0.0 <= diff.hi:
            out["flags"][k] = (f"{LABELS.get(k, k)} not identified: stage 1 below and above {split:.1f} m/s gives "
                               f"{a.value:.4g} ({a.lo:.4g}-{a.hi:.4g}) and {b.value:.4g} ({b.lo:.4g}-{b.hi:.4g}) {a.unit}, "
                               f"a difference whose 95 % interval ({diff.lo:.4g} to {diff.hi:.4g}) excludes 0: A + C v^2 "
                               "does not fit both halves (a drive-side loss, such as an accessory load, bends the curve)")
    return out
