"""Profile stage-2 epochs (the residual training of `phvehicle fit`) with cProfile.

    python benchmarks/profile_stage2.py [--epochs 3] [--batch 4096] [--pyinstrument]

Sets up exactly what `pipeline.fit` does before epoch selection (prepare, stage 1 by bounded least
squares, the vehicle graph with the stage-1 backbone, z_k and a_FIR of the fit/monitor windows), then runs
`stage2.train_residual` for a few epochs under the profiler. Prints one JSON object (last line):
time per epoch and the functions with the largest own time, plus grouped totals (forward,
backward, optimizer, data handling). The harness calls `run()` in a worker.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

GROUPS = {  # substring of "file:function" -> group
    "forward": ("nnodely/basic/model.py:forward", "torch/nn/modules/module.py:_call_impl"),
    "backward": ("torch/_tensor.py:backward", "torch/autograd/__init__.py:backward"),
    "optimizer step": ("torch/optim/adam.py:", "phvehicle/models/projected.py:step", "clip_grad"),
    "data shuffle + batch slicing": ("nnodely/operators/network.py:<dictcomp>",),
}


def setup(data: str | None = None, batch: int | None = None) -> tuple[Any, Any, list[str], list[str]]:
    import numpy as np  # noqa: F401

    from phvehicle.datasets.embedded import default_drive
    from phvehicle.datasets.io import load_drive
    from phvehicle.datasets.preprocessing import prepare
    from phvehicle.models.postprocess import clamp_parameters
    from phvehicle.models.spec import load_spec
    from phvehicle.models.vehicle import build_vehicle
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig
    from phvehicle.models.features import FeatureMap
    from phvehicle.training import stage2

    spec, cfg = load_spec(None), TrainConfig()
    if batch:
        cfg = replace(cfg, batch=batch)
    drive = default_drive() if data is None else load_drive(data)
    prep = prepare(drive, spec.grade.smoothing_m)
    template = build_vehicle(spec, prep.scales, seed=cfg.seed)
    ends = pipeline.protocol_ends(prep, max(template.windows.values()), cfg.min_speed_mps)
    values, _ = pipeline._stage1(spec, prep, ends.fit, cfg, template, None)
    values, _ = clamp_parameters(values, template.params)
    vm = build_vehicle(spec, prep.scales, values, seed=cfg.seed)
    z = FeatureMap(spec, prep.scales)
    series = prep.series()
    fit_set = stage2.residual_set(vm, z(series, ends.fit), series, ends.fit)
    mon_set = stage2.residual_set(vm, z(series, ends.monitor), series, ends.monitor)
    return vm, cfg, fit_set, mon_set


def run(epochs: int = 3, batch: int | None = None, data: str | None = None, top: int = 25) -> dict[str, Any]:
    import torch

    from phvehicle.training import stage2

    torch.set_num_threads(int(os.environ.get("PHVEHICLE_THREADS", "1")))
    vm, cfg, fit_names, mon_names = setup(data, batch)
    n_fit = len(fit_names.z)
    t0 = time.perf_counter()
    stage2.train_residual(vm, fit_names, mon_names, 1, cfg, "warmup")  # first-epoch setup costs apart
    warm = time.perf_counter() - t0
    prof = cProfile.Profile()
    t0, c0 = time.perf_counter(), time.process_time()
    prof.enable()
    stage2.train_residual(vm, fit_names, mon_names, epochs, cfg, "profile")
    prof.disable()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = pstats.Stats(prof)
    rows = []
    total_tt = 0.0
    for (file, line, func), (cc, nc, tt, ct, _) in stats.stats.items():  # type: ignore[attr-defined]
        total_tt += tt
        rows.append({"function": f"{_short(file)}:{func}", "line": line, "calls": nc, "own_s": tt, "cumulative_s": ct})
    rows.sort(key=lambda r: -r["own_s"])
    groups = {}
    for g, keys in GROUPS.items():
        cands = [r for r in rows if any(k in r["function"] for k in keys)]
        groups[g] = max((r["cumulative_s"] for r in cands), default=0.0)
    s = io.StringIO()
    stats.sort_stats("cumulative").print_stats(30)
    return {
        "epochs": epochs, "batch": cfg.batch, "fit_windows": n_fit, "first_epoch_s": warm,
        "wall_per_epoch_s": wall / epochs, "cpu_per_epoch_s": cpu / epochs,
        "profiled_total_own_s": total_tt, "groups_cumulative_s": groups, "top_own": rows[:top],
    }


def _short(path: str) -> str:
    for marker in ("site-packages/", "/work/main/"):
        if marker in path:
            return path.split(marker, 1)[1]
    return path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--batch", type=int)
    p.add_argument("--data")
    p.add_argument("--pyinstrument", action="store_true", help="print a pyinstrument call tree instead")
    a = p.parse_args()
    if a.pyinstrument:
        import torch
        from pyinstrument import Profiler

        from phvehicle.training import stage2

        torch.set_num_threads(int(os.environ.get("PHVEHICLE_THREADS", "1")))
        vm, cfg, fit_names, mon_names = setup(a.data, a.batch)
        stage2.train_residual(vm, fit_names, mon_names, 1, cfg, "warmup")
        prof = Profiler(interval=0.001)
        prof.start()
        stage2.train_residual(vm, fit_names, mon_names, a.epochs, cfg, "profile")
        prof.stop()
        print(prof.output_text(unicode=False, color=False, show_all=False))
        return
    print(json.dumps(run(a.epochs, a.batch, a.data)))


if __name__ == "__main__":
    main()
