"""Evaluation-stage experiment: the free-run metrics with nnodely's graph vs the fused evaluator.

    python benchmarks/experiments_eval.py RUN [DATA]

`report.evaluation.freerun_metrics` solves the closed-loop speed by Picard sweeps, each a batched
a_hat evaluation. `phvehicle fit` uses the fused evaluator of `phvehicle.models.export` in float64
(exact to ~1e-15 against the graph in float64); this compares it with nnodely's graph (`run_graph`,
float32, what the evaluation used before) and with the fused evaluator in float32. Prints CPU
seconds and the largest metric differences (JSON). RUN is a run folder; DATA its drive (default:
the embedded drive).
"""

from __future__ import annotations

import json
import os
import sys
import time


def main() -> None:
    import torch

    torch.set_num_threads(int(os.environ.get("PHVEHICLE_THREADS", "1")))
    import phvehicle.models.freerun as freerun
    from phvehicle.datasets.embedded import default_drive
    from phvehicle.datasets.io import load_drive
    from phvehicle.datasets.preprocessing import prepare
    from phvehicle.models import fused
    from phvehicle.report import evaluation as ev
    from phvehicle.report.loadrun import load_run
    from phvehicle.training.pipeline import protocol_ends
    from phvehicle.training.config import TrainConfig

    run = load_run(sys.argv[1])
    drive = default_drive() if len(sys.argv) < 3 else load_drive(sys.argv[2])
    prep = prepare(drive, run.spec.grade.smoothing_m)
    vm = run.model
    ends = protocol_ends(prep, max(vm.windows.values()), TrainConfig().min_speed_mps)
    stretch = ev.longest_run(ends.val_all)
    original = ev._fast_predict

    def timed(predict) -> tuple[dict, float]:
        ev._fast_predict = lambda _vm: predict  # noqa: E731
        try:
            t = time.process_time()
            metrics, _ = ev.freerun_metrics(vm, prep, stretch)
            return metrics, time.process_time() - t
        finally:
            ev._fast_predict = original

    out: dict = {"stretch_samples": int(len(stretch))}
    base, out["graph_cpu_s"] = timed(freerun.graph_predict(vm))
    for dtype, name in ((torch.float64, "fused_f64"), (torch.float32, "fused_f32")):
        metrics, out[f"{name}_cpu_s"] = timed(fused.fused_model(vm, dtype).predict_a_hat)
        out[f"{name}_max_metric_difference"] = max(
            abs(metrics[k] - base[k]) for k in base if isinstance(base[k], float) and isinstance(metrics.get(k), float))
    out["metrics_graph"] = base
    print(json.dumps(out))


if __name__ == "__main__":
    main()
