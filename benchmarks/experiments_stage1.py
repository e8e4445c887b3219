"""Stage-1 experiment: the formulation `stage1.solve_lsq` used before (a reduced QR of the whole
stacked system) against one R-only QR and the blocked R-only QR that `phvehicle fit` uses now
(`stage1.solve_lsq_blocks`), which never holds the whole regressor matrix.

    OPENBLAS_NUM_THREADS=1 python benchmarks/experiments_stage1.py

Before: the stacked system [Phi/sqrt(N); sqrt(lambda) I] (N + p rows), a *reduced* QR (which builds
the N x p factor Q) and, for the condition numbers, a second QR of Phi. One R-only QR of
[Phi/sqrt(N) | y/sqrt(N)] instead gives Q^T y as its last column, so the ridge rows are stacked on
the p x p factor (a (2p) x p QR) and the condition number of Phi comes from the same R. The blocked
variant builds the regressors for 8192 windows at a time and folds each block into R
(R <- qr([R; block])), so memory stays O(block x p). Same minimiser, same condition numbers; prints
CPU seconds, peak traced memory (tracemalloc sees numpy's allocations) and the differences (JSON).
"""

from __future__ import annotations

import json
import time
import tracemalloc

import numpy as np
from scipy.optimize import lsq_linear


def main() -> None:
    from phvehicle.datasets.embedded import default_drive
    from phvehicle.datasets.preprocessing import prepare
    from phvehicle.models.spec import load_spec
    from phvehicle.models.vehicle import build_vehicle
    from phvehicle.training import pipeline, stage1
    from phvehicle.training.config import TrainConfig
    from phvehicle.training.regressors import backbone_regressors

    spec, cfg = load_spec(None), TrainConfig()
    prep = prepare(default_drive(), spec.grade.smoothing_m)
    template = build_vehicle(spec, prep.scales, seed=cfg.seed)
    ends = pipeline.protocol_ends(prep, max(template.windows.values()), cfg.min_speed_mps)
    series = prep.series()
    infos = {n: i for n, i in template.params.items() if i.channel != "residual"}
    reg = backbone_regressors(spec, prep.scales, series, ends.fit)
    target = prep.acc_bar[ends.fit]

    del reg

    def reference():  # the formulation before: reduced QR of the whole stacked system
        reg = backbone_regressors(spec, prep.scales, series, ends.fit)
        n, p = reg.phi.shape
        s = 1.0 / np.sqrt(n)
        a = np.vstack([reg.phi * s, np.sqrt(cfg.lambda_fir) * np.eye(p)])
        q, r = np.linalg.qr(a, mode="reduced")
        lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
        for name, sl in reg.blocks.items():
            lo[sl], hi[sl] = infos[name].bounds()
        res = lsq_linear(r, q.T @ np.concatenate([(target - reg.fixed) * s, np.zeros(p)]), bounds=(lo, hi),
                         method="bvls")
        sv = np.linalg.svd(np.linalg.qr(reg.phi * s, mode="r"), compute_uv=False)
        svr = np.linalg.svd(r, compute_uv=False)
        return res.x, float(sv[0] / sv[-1]), float(svr[0] / svr[-1]), reg.blocks

    def finish(r_phi, qty, blocks):
        p = r_phi.shape[0]
        q2, r2 = np.linalg.qr(np.vstack([r_phi, np.sqrt(cfg.lambda_fir) * np.eye(p)]), mode="reduced")
        lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
        for name, sl in blocks.items():
            lo[sl], hi[sl] = infos[name].bounds()
        res = lsq_linear(r2, q2.T @ np.concatenate([qty, np.zeros(p)]), bounds=(lo, hi), method="bvls")
        sv, svr = np.linalg.svd(r_phi, compute_uv=False), np.linalg.svd(r2, compute_uv=False)
        return res.x, float(sv[0] / sv[-1]), float(svr[0] / svr[-1]), blocks

    def one_qr():
        reg = backbone_regressors(spec, prep.scales, series, ends.fit)
        n, p = reg.phi.shape
        s = 1.0 / np.sqrt(n)
        r_aug = np.linalg.qr(np.hstack([reg.phi * s, ((target - reg.fixed) * s)[:, None]]), mode="r")
        return finish(r_aug[:p, :p], r_aug[:p, p], reg.blocks)

    def blocked():  # what phvehicle fit runs now
        build = lambda e: backbone_regressors(spec, prep.scales, series, e)  # noqa: E731
        res = stage1.solve_lsq_blocks(build, ends.fit, target, infos, cfg.lambda_fir)
        reg = build(ends.fit[:10])
        return reg.pack(res.values), res.cond, res.cond_ridge, reg.blocks

    out = {"fit_windows": int(len(ends.fit))}
    results = {}
    for name, fn in (("solve_lsq", reference), ("one_qr", one_qr), ("blocked_qr", blocked)):
        tracemalloc.start()
        t = time.process_time()
        results[name] = fn()
        out[f"{name}_cpu_s"] = time.process_time() - t
        out[f"{name}_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2 ** 20
        tracemalloc.stop()
    theta_ref, cond_ref, ridge_ref, _ = results["solve_lsq"]
    out["parameters"] = int(theta_ref.size)
    for name in ("one_qr", "blocked_qr"):
        theta, cond, ridge, _ = results[name]
        out[f"{name}_max_abs_theta_difference"] = float(np.max(np.abs(theta - theta_ref)))
        out[f"{name}_cond"] = [cond_ref, cond, ridge_ref, ridge]
    print(json.dumps(out))


if __name__ == "__main__":
    main()
