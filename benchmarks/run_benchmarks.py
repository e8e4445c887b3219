"""Benchmark harness of phvehicle: `make bench` (= `python benchmarks/run_benchmarks.py`).

Measures, one subprocess per measurement, and writes docs/performance.md:

  stages     `phvehicle fit` on the default drive: wall time, CPU time and peak RSS per stage
  compare    side by side on the same drive and split: ours (lsq), ours (--stage1 gradient), and the
             established nnodely structure trained like its public example (benchmarks/established.py)
  scaling    the same fit on drives of N times the default length (protocol split scaled along)
  inference  throughput and single-sample latency of every inference path, with parity checks
  profile    one stage-2 epoch under cProfile; stage 1 with and without a BLAS thread limit;
             the free-run evaluators (benchmarks/experiments_eval.py)

Raw results go to WORKDIR/results.json (merged across invocations, so sections can be rerun alone
with --only) and every measurement's output to WORKDIR/logs/. Timings are medians of --repeats runs.

    python benchmarks/run_benchmarks.py                       # everything (long: see docs/performance.md)
    python benchmarks/run_benchmarks.py --only inference      # one section, the others kept from results.json
    python benchmarks/run_benchmarks.py --smoke --out /tmp/perf.md --workdir /tmp/bench   # tiny, < 1 min
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import (REPO, fit_exponent, fmt, loadavg, machine, median, run_worker, shipped_env, spread,  # noqa: E402
                    table, worker_command)

SECTIONS = ("stages", "compare", "scaling", "inference", "profile")
STAGE_ORDER = ("load", "load_preprocess", "stage1", "stage1_refit", "epoch_selection", "final_wait", "final_residual",
               "blackbox", "blackbox_wait", "evaluation", "figures", "export", "total")
CHILDREN = 2  # child processes of `phvehicle fit` that run at the same time (black box, final residual)
CORE = ("load_preprocess", "stage1", "stage1_refit", "epoch_selection", "final_wait")  # the main process's identification
STAGE_LABEL = {
    "load": "load the drive CSV (measured apart)",
    "load_preprocess": "preprocess (bias, grade, splits, windows)",
    "stage1": "stage 1 (bounded LSQ, 0-30 km)",
    "epoch_selection": "epoch selection (stage 2, <= 180 epochs)",
    "stage1_refit": "stage 1 refit (0-36 km) + start of the final residual's process",
    "final_wait": "waiting for the final residual after the selection",
    "final_residual": "final residual (0-36 km, parallel process)",
    "blackbox": "black-box baseline (parallel process)",
    "blackbox_wait": "waiting for the black-box process",
    "evaluation": "evaluation on validation",
    "figures": "report figures + history",
    "export": "export (nnodely JSON, torch, ONNX, fused TorchScript)",
    "total": "total `phvehicle fit` (from CLI start)",
}
SMOKE_CONFIG = {"max_epochs": 3, "patience": 2, "blackbox_epochs": 2, "gradient_epochs": 3}


class Harness:
    def __init__(self, args: argparse.Namespace) -> None:
        self.a = args
        self.work = Path(args.workdir).resolve()
        self.work.mkdir(parents=True, exist_ok=True)
        self.results_path = self.work / "results.json"
        self.results: dict[str, Any] = {}
        if self.results_path.exists() and not args.fresh:
            self.results = json.loads(self.results_path.read_text())
        self.smoke = args.smoke
        self.memo: dict[str, dict[str, Any]] = {}
        self.touched: set[str] = set()  # the results.json keys this invocation writes

    # ---- helpers ---------------------------------------------------------------------------------

    def say(self, msg: str) -> None:
        print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    def save(self) -> None:
        """Write results.json atomically, merged with what another invocation may have written meanwhile:
        this invocation's sections replace theirs, scaling points merge, everything else is kept."""
        import os
        import tempfile

        current: dict[str, Any] = {}
        if self.results_path.exists() and not self.a.fresh:
            try:
                current = json.loads(self.results_path.read_text())
            except ValueError:
                current = {}
        for key in self.touched:
            if key == "scaling":
                factors = current.setdefault("scaling", {}).setdefault("factors", {})
                factors.update(self.results.get("scaling", {}).get("factors", {}))
                self.results["scaling"] = current["scaling"]
            elif key == "invocations":
                mine = self.results.get("invocations", [])[-1:]
                current["invocations"] = [i for i in current.get("invocations", []) if i not in mine] + mine
            elif key in self.results:
                current[key] = self.results[key]
        self.results = current
        fd, tmp = tempfile.mkstemp(prefix=".results-", suffix=".json", dir=self.work)
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps(current, indent=1))
        os.replace(tmp, self.results_path)

    def worker(self, kind: str, args: dict[str, Any], tag: str, env: dict[str, str] | None = None,
               rep: int = 0) -> dict[str, Any]:
        """One measurement; the same measurement (same arguments but the output folder, same repeat index)
        is run once per invocation (the smoke run's scaling point is its stage run)."""
        key = json.dumps([kind, {k: v for k, v in args.items() if k != "out"}, env is not None, rep], sort_keys=True)
        if key in self.memo:
            return self.memo[key]
        self.say(f"{kind} {tag} ...")
        t = time.perf_counter()
        out = run_worker(kind, args, self.work / "logs" / f"{tag}.log", env=env)
        out["command"] = worker_command(kind, args)
        out["loadavg_after"] = loadavg()
        self.say(f"{kind} {tag} done in {time.perf_counter() - t:.0f} s")
        self.memo[key] = out
        return out

    def drive(self, factor: float | None) -> str | None:
        """None = the embedded default drive; otherwise a scaled drive folder (cached)."""
        if factor is None:
            return None
        from drives import scaled_drive

        return str(scaled_drive(factor, self.work / "drives"))

    def fit_args(self, data: str | None, tag: str, stage1: str = "lsq") -> dict[str, Any]:
        args: dict[str, Any] = {"data": data, "out": str(self.work / "runs" / tag), "stage1": stage1}
        if self.smoke:
            args["config"] = SMOKE_CONFIG
            args["no_blackbox"] = True
        return args

    def base_factor(self) -> float | None:
        return 0.06 if self.smoke else None  # smoke: a 3-minute drive

    # ---- sections --------------------------------------------------------------------------------

    def stages(self) -> None:
        data = self.drive(self.base_factor())
        runs = [self.worker("fit", self.fit_args(data, f"fit-lsq-{i}"), f"fit-lsq-{i}", rep=i)
                for i in range(self.a.repeats)]
        self.touched.add("stages")
        self.results["stages"] = {"runs": runs, "repeats": self.a.repeats, "data": data or "embedded default drive",
                                  "at": time.strftime("%Y-%m-%d %H:%M")}
        self.save()

    def compare(self) -> None:
        data = self.drive(self.base_factor())
        n = self.a.compare_repeats or self.a.repeats
        grad = [] if self.smoke else [
            self.worker("fit", self.fit_args(data, f"fit-gradient-{i}", "gradient"), f"fit-gradient-{i}", rep=i)
            for i in range(n)]
        nobb = []
        for i in range(n):
            args = self.fit_args(data, f"fit-no-blackbox-{i}")
            args["no_blackbox"] = True
            nobb.append(self.worker("fit", args, f"fit-no-blackbox-{i}", rep=i))
        est_args: dict[str, Any] = {"data": data}
        if self.smoke:
            est_args["epochs"] = 2
        est = [self.worker("established", dict(est_args), f"established-{i}", rep=i) for i in range(n)]
        self.touched.add("compare")
        self.results["compare"] = {"gradient": grad, "no_blackbox": nobb, "established": est,
                                   "at": time.strftime("%Y-%m-%d %H:%M")}
        self.save()

    def scaling(self) -> None:
        """Fits on N-times drives; N = 1 is the stage runs (added at rendering). Merged into earlier results."""
        from drives import simulator_digest

        factors = [float(x) for x in self.a.scales.split(",")] if not self.smoke else [0.06]
        self.touched.add("scaling")
        store = self.results.setdefault("scaling", {}).setdefault("factors", {})
        if self.smoke:
            store.clear()
        for f in factors:
            if f == 1.0 and not self.smoke:
                continue  # the stage runs of section 1
            data = self.drive(f)
            runs = [self.worker("fit", self.fit_args(data, f"scale-{f:g}x-{i}"), f"scale-{f:g}x-{i}", rep=i)
                    for i in range(self.a.scaling_repeats)]
            # `save` replaces self.results with the merged file, so the store is looked up again each time
            self.results.setdefault("scaling", {}).setdefault("factors", {})[f"{f:g}"] = {
                "runs": runs, "data": data, "at": time.strftime("%Y-%m-%d %H:%M"), "simulator": simulator_digest()}
            self.save()

    def inference(self) -> None:
        stages = self.results.get("stages")
        if not stages:
            raise SystemExit("inference needs a fitted run: run the stages section first")
        run = stages["runs"][0]["argv"][stages["runs"][0]["argv"].index("--out") + 1]
        args: dict[str, Any] = {"run": run, "data": stages["runs"][0]["argv"][1] if self.smoke else None}
        if self.smoke:
            args.update({"repeats": 1, "calls": 50, "batches": [1, 64], "modely_batches": [1], "min_s": 0.02})
        else:
            args.update({"repeats": self.a.inference_repeats, "calls": 3000})
        self.touched.add("inference")
        self.results["inference"] = self.worker("inference", args, "inference")
        self.results["inference"]["at"] = time.strftime("%Y-%m-%d %H:%M")
        self.save()

    def profile(self) -> None:
        out: dict[str, Any] = {"at": time.strftime("%Y-%m-%d %H:%M")}
        out["stage2_epoch"] = self.worker("profile", {"epochs": 5}, "profile-stage2")
        out["stage1_blas_1thread"] = self.worker("stage1", {"repeats": 3}, "stage1-blas-1thread")
        out["stage1_blas_default"] = self.worker("stage1", {"repeats": 3}, "stage1-blas-default", env=shipped_env())
        import subprocess

        from common import worker_env

        self.say("stage-1 experiment ...")
        proc = subprocess.run([sys.executable, str(HERE / "experiments_stage1.py")], cwd=REPO, env=worker_env(),
                              capture_output=True, text=True)
        if proc.returncode == 0:
            out["stage1_one_qr"] = json.loads(proc.stdout.strip().splitlines()[-1])
        stages = self.results.get("stages")
        if stages:
            run = stages["runs"][0]["argv"][stages["runs"][0]["argv"].index("--out") + 1]
            self.say("evaluation experiment ...")
            proc = subprocess.run([sys.executable, str(HERE / "experiments_eval.py"), run], cwd=REPO, env=worker_env(),
                                  capture_output=True, text=True)
            if proc.returncode == 0:
                out["freerun"] = json.loads(proc.stdout.strip().splitlines()[-1])
                out["freerun"]["command"] = f"python benchmarks/experiments_eval.py {Path(run).relative_to(REPO) if Path(run).is_relative_to(REPO) else run}"
        self.touched.add("profile")
        self.results["profile"] = out
        self.save()


# --------------------------------------------------------------------------------------------------
# rendering


def _stage_stats(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for key in STAGE_ORDER:
        entries = [r["load"] if key == "load" else r["stages"].get(key) for r in runs]
        entries = [e for e in entries if e]
        if not entries:
            continue
        out[key] = {"wall": median(e["wall_s"] for e in entries), "range": spread(e["wall_s"] for e in entries),
                    "cpu": median(e.get("cpu_s") for e in entries), "rss": median(e.get("peak_rss_mb") for e in entries)}
    return out


def _core(run: dict[str, Any]) -> float:
    s = run["stages"]
    return run["load"]["wall_s"] + sum(s[k]["wall_s"] for k in CORE if k in s)


def _core_cpu(run: dict[str, Any]) -> float | None:
    s = run["stages"]
    vals = [run["load"].get("cpu_s")] + [s[k].get("cpu_s") for k in CORE if k in s]
    return None if any(v is None for v in vals) else sum(vals)


def render(h: Harness, command: str) -> str:
    R = h.results
    L: list[str] = []
    L.append("# Performance")
    L.append("")
    L.append("Generated by `make bench` (`python benchmarks/run_benchmarks.py`); do not edit by hand, rerun it. "
             "Every number is measured on the machine below, in a fresh subprocess per measurement, with torch, "
             "OpenBLAS and MKL limited to **1 thread** (`PHVEHICLE_THREADS=1`, `OMP_NUM_THREADS=1`, "
             "`OPENBLAS_NUM_THREADS=1`); timings are medians of repeated runs, ranges are min-max. Each table "
             "names the command that reproduces it; `runs/bench/results.json` holds every raw number and "
             "`runs/bench/logs/` every measurement's output.")
    if h.smoke:
        L.append("")
        L.append("**Smoke run** (`--smoke`): a 3-minute drive, 3 epochs, 1 repeat. These numbers only show that the "
                 "harness works; they say nothing about performance.")
    L.append("")
    invs = R.get("invocations") or [{"command": command, "sections": list(SECTIONS), "at": R.get("started"),
                                      "finished": "-"}]
    # only invocations whose numbers are still shown: the latest one for each section / scaling factor
    latest: dict[str, int] = {}
    for i, inv in enumerate(invs):
        for sec in inv["sections"]:
            keys = [f"scaling {x}" for x in str(inv.get("scales", "")).split(",") if x] if sec == "scaling" else [sec]
            for key in keys:
                latest[key] = i
    invs = [inv for i, inv in enumerate(invs) if i in set(latest.values())]
    L.append("Measured by (the invocations whose numbers are shown):")
    L.append("")
    for inv in invs:
        what = ", ".join(inv["sections"]) + (f" {inv['scales']}" if inv.get("scales") else "")
        L.append(f"- `{inv['command']}` ({what}; {inv['at']} to {inv.get('finished', '-')})")
    L.append("")
    m = R.get("machine", {})
    L.append("## Machine")
    L.append("")
    L.append(table(["item", "value"], [
        ["CPU", m.get("cpu")], ["SIMD", ", ".join(m.get("simd", []))],
        ["logical CPUs (usable)", f"{m.get('logical_cpus')} ({m.get('affinity_cpus')})"],
        ["memory", f"{m.get('mem_total_gb')} GB"], ["torch threads", m.get("torch_threads")],
        ["python / platform", f"{m.get('python')} / {m.get('platform')}"],
        ["torch / nnodely / onnxruntime", f"{m.get('torch')} / {m.get('nnodely')} / {m.get('onnxruntime')}"],
        ["numpy / scipy / phvehicle", f"{m.get('numpy')} / {m.get('scipy')} / {m.get('phvehicle')}"],
        ["torch CPU capability", m.get("torch_cpu_capability")], ["git", m.get("git")],
        ["run at", R.get("started")], ["load average (1/5/15 min) before / after",
                                         f"{m.get('loadavg_before')} / {R.get('loadavg_after')}"],
    ]))
    L.append("")
    L.append("The 2 cores are shared with other work: the load average above is what the measurements ran "
             "alongside. Where wall time and CPU time differ, the process was waiting for a core; CPU time is "
             "the better measure of the code itself.")
    L.append("")
    targets: list[list[Any]] = []

    # ---- stages
    st = R.get("stages")
    stats = _stage_stats(st["runs"]) if st else {}
    if st:
        runs = st["runs"]
        L.append("## 1. Pipeline stages (`phvehicle fit`, default drive)")
        L.append("")
        r0 = runs[0]
        L.append(f"Drive: {st['data']}, {r0['samples']} samples; windows fit/monitor/train/val = "
                 f"{r0['windows']['fit']}/{r0['windows']['monitor']}/{r0['windows']['train']}/{r0['windows']['val']}. "
                 f"{len(runs)} run(s). Epochs run: selection {', '.join(str(r['epochs_run_selection']) for r in runs)}, "
                 f"final (= selected epoch) {', '.join(str(r['selected_epoch']) for r in runs)}, "
                 f"black box {', '.join(str(r['epochs'].get('blackbox', '-')) for r in runs)}.")
        L.append("")
        rows = []
        for key, s in stats.items():
            lo, hi = s["range"]
            rows.append([STAGE_LABEL.get(key, key), s["wall"], f"{fmt(lo)}-{fmt(hi)}", s["cpu"], s["rss"]])
        L.append(table(["stage", "wall s (median)", "wall range", "CPU s", "peak RSS MB (in stage)"], rows))
        L.append("")
        bb = [r["children_maxrss_mb"] for r in runs]
        L.append(f"Whole process: peak RSS {fmt(median(r['peak_rss_mb'] for r in runs))} MB (main), "
                 f"{fmt(median(bb))} MB (the largest child process: black box or final residual, trained alongside); "
                 "process wall incl. imports "
                 f"{fmt(median(r['process']['wall_s'] for r in runs))} s, CPU of main + children "
                 f"{fmt(median(r['process']['cpu_s'] for r in runs))} s.")
        L.append("")
        ep = [(r["stages"]["epoch_selection"]["cpu_s"] or 0) / max(1, r["epochs_run_selection"]) for r in runs]
        L.append(f"Stage 2 costs {fmt(median(ep))} CPU s per epoch in epoch selection "
                 f"({r0['windows']['fit']} windows, batch 4096, plus the monitor pass). Peak RSS per stage is the "
                 "peak between the stage's start and end (the kernel's peak mark is reset at each boundary).")
        L.append("")
        L.append(f"Reproduce one run: `{runs[0]['command']}` (or `phvehicle fit --out DIR` for the plain CLI).")
        L.append("")
        total = stats.get("total", {}).get("wall")
        proc = median(r["process"]["wall_s"] for r in runs)
        targets.append(["end-to-end `phvehicle fit` (default drive) <= 60 s", f"{fmt(proc)} s process wall incl. "
                        f"imports ({fmt(total)} s inside the command; {fmt(median(r['process']['cpu_s'] for r in runs))} "
                        "CPU s in all processes)", _met(proc is not None and proc <= 60)])
        s1 = stats.get("stage1", {}).get("wall")
        targets.append(["stage 1 <= 5 s", f"{fmt(s1)} s wall ({fmt(stats.get('stage1', {}).get('cpu'))} CPU s)",
                        _met(s1 is not None and s1 <= 5)])

    # ---- compare
    cp = R.get("compare")
    if cp and st:
        L.append("## 2. Side by side: two-stage pipeline vs the established nnodely training")
        L.append("")
        L.append("Same drive, same preprocessing (`prepare`), same targets a_bar and the same window ends "
                 "(`protocol_ends`): the established model trains on our moving 0-36 km training windows and is "
                 "evaluated on our moving validation windows. Its graph and settings are in "
                 "`benchmarks/established.py` (drag Linear(v^2)+bias, brake -Relu(Fir(brk.sw(25))), grade Linear on "
                 "h'(s), per-gear LocalModel of Fir(trq.sw(25)) with a Rectangular Fuzzify of gear; RMSE loss, "
                 "150 epochs, batch 128, lr 3e-5, weight decay 1e-5, v >= 1 m/s). Its headline RMSE is its last "
                 "epoch; the best-validation epoch (what the example's `select_best_model` on the validation set "
                 "would keep) is shown apart because it selects on the evaluation data.")
        L.append("")
        ours = st["runs"]
        grad, est = cp.get("gradient", []), cp.get("established", [])
        o_rmse = median(r["rmse_val"]["proposed"] for r in ours)
        o_tot = median(r["stages"]["total"]["wall_s"] for r in ours)
        o_core = median(_core(r) for r in ours)
        o_cpu = median(r["process"]["cpu_s"] for r in ours)
        o_core_cpu = median(_core_cpu(r) for r in ours)
        rows = [["ours: `phvehicle fit` (lsq), proposed model", o_rmse, o_tot, o_core, o_cpu, o_core_cpu, len(ours)],
                ["ours: same run, structured FIR backbone alone", median(r["rmse_val"]["structured_fir"] for r in ours),
                 "-", "-", "-", "-", len(ours)]]
        if "blackbox" in ours[0]["rmse_val"]:
            rows.append(["ours: same run, black-box MLP baseline", median(r["rmse_val"]["blackbox"] for r in ours),
                         "-", "-", "-", "-", len(ours)])
        nobb = cp.get("no_blackbox", [])
        if nobb:
            rows.append(["ours: `phvehicle fit --no-blackbox` (the identification without the comparison baseline)",
                         median(r["rmse_val"]["proposed"] for r in nobb), median(r["stages"]["total"]["wall_s"] for r in nobb),
                         median(_core(r) for r in nobb), median(r["process"]["cpu_s"] for r in nobb),
                         median(_core_cpu(r) for r in nobb), len(nobb)])
        if grad:
            rows.append(["ours: `phvehicle fit --stage1 gradient`", median(r["rmse_val"]["proposed"] for r in grad),
                         median(r["stages"]["total"]["wall_s"] for r in grad), median(_core(r) for r in grad),
                         median(r["process"]["cpu_s"] for r in grad), median(_core_cpu(r) for r in grad), len(grad)])
        if est:
            e_rmse = median(r["rmse_val_final"] for r in est)
            e_tot = median(r["timings_s"]["total"] for r in est)
            e_train = median(r["timings_s"]["build_load"] + r["timings_s"]["train"] for r in est)
            e_cpu = median(r["process"]["cpu_s"] for r in est)
            rows.append([f"established nnodely ({est[0]['epochs']} epochs), last epoch", e_rmse, e_tot, e_train, e_cpu,
                         median(r["cpu_s"]["total"] for r in est), len(est)])
            rows.append(["established, best validation epoch (optimistic: selects on validation)",
                         median(r["rmse_val_best_epoch"] for r in est), "-", "-", "-", "-", len(est)])
        L.append(table(["pipeline", "validation RMSE m/s^2", "wall s (total)", "wall s (identification only)",
                        "CPU s (process)", "CPU s (identification only)", "runs"], rows))
        L.append("")
        L.append("*Total*: ours is the whole `phvehicle fit` (identification, the final residual and the black-box "
                 "baseline in parallel processes, evaluation, figures, report, four exports); the established one is "
                 "everything its worker does after imports (data preparation, graph, loading, training with a "
                 "validation pass per epoch, evaluation). *Identification only*: ours = load + preprocess + stage 1 + "
                 "stage-1 refit + epoch selection + the wait for the final residual; established = graph + data "
                 "loading + training. CPU s (process) includes imports and, for ours, the child processes; CPU s "
                 "(identification only) is the main process's.")
        L.append("")
        if est:
            ratio_tot = o_tot / e_tot if e_tot else None
            ratio_core = o_core / e_train if e_train else None
            ratio_rmse = o_rmse / e_rmse if e_rmse else None
            L.append(table(["ratio ours / established", "value"], [
                ["wall time, totals", ratio_tot], ["wall time, identification only", ratio_core],
                ["CPU time, process", o_cpu / e_cpu if e_cpu else None],
                *([["wall time, totals, `--no-blackbox`", median(r["stages"]["total"]["wall_s"] for r in nobb) / e_tot],
                   ["wall time, identification only, `--no-blackbox`", median(_core(r) for r in nobb) / e_train]]
                  if nobb and e_tot and e_train else []),
                ["validation RMSE (last epoch)", ratio_rmse],
                ["validation RMSE (vs its optimistic best epoch)",
                 o_rmse / median(r["rmse_val_best_epoch"] for r in est)],
            ]))
            L.append("")
            L.append(f"Established per epoch: {fmt(median(r['timings_s']['train'] / r['epochs'] for r in est))} s wall "
                     f"({est[0]['windows']['train']} windows at batch 128). Reproduce: `{est[0]['command']}`"
                     + (f"; gradient: `{grad[0]['command']}`" if grad else "") + ".")
            L.append("")
            nb_tot = median(r["stages"]["total"]["wall_s"] for r in nobb) / e_tot if nobb and e_tot else None
            nb_core = median(_core(r) for r in nobb) / e_train if nobb and e_train else None
            targets.append([">= 5x less wall time than the established nnodely training",
                            f"ours/theirs = {fmt(ratio_tot)} (totals), {fmt(ratio_core)} (identification only); "
                            f"`--no-blackbox`: {fmt(nb_tot)} (totals), {fmt(nb_core)} (identification only)",
                            f"default fit: {_met(ratio_tot is not None and ratio_tot <= 0.2)}"
                            + ("" if nb_tot is None else f"; `--no-blackbox`: {_met(nb_tot <= 0.2)}")])
            targets.append(["validation RMSE no worse than the established", f"{fmt(o_rmse)} vs {fmt(e_rmse)} m/s^2",
                            _met(o_rmse is not None and e_rmse is not None and o_rmse <= e_rmse)])

    # ---- scaling
    sc = dict(R.get("scaling") or {})
    if sc.get("factors") and st and "1" not in sc["factors"] and not h.smoke:
        sc["factors"] = {"1": {"runs": st["runs"], "reused": "stages"}, **sc["factors"]}
    if sc.get("factors"):
        L.append("## 3. Scaling with drive length")
        L.append("")
        L.append("Drives of N times the default length: `simulate(7, 50 N min)` written in the benchmark's two-file "
                 "layout with the official split at 36 N km (`benchmarks/drives.py`), so every protocol set (fit, "
                 "monitor, train, validation) grows N times. N = 1 reuses the stage runs of section 1 (the embedded "
                 "default drive, split by distance at 36 km: the same sets up to one window). Epoch counts are set by "
                 "the data (early stopping, selected epoch), so the per-epoch times are shown too.")
        L.append("")
        pts = []
        rows = []
        for f, entry in sorted(sc["factors"].items(), key=lambda kv: float(kv[0])):
            runs = entry["runs"]
            n = median(r["samples"] for r in runs)
            tot = median(r["stages"]["total"]["wall_s"] for r in runs)
            cpu = median(r["process"]["cpu_s"] for r in runs)
            core = median(_core(r) for r in runs)
            core_cpu = median(_core_cpu(r) for r in runs)
            sel = median(r["stages"]["epoch_selection"]["cpu_s"] / max(1, r["epochs_run_selection"]) for r in runs)
            fin = median((r["stages"].get("final_residual") or r["stages"].get("refit_final") or {}).get("wall_s", 0.0)
                         / max(1, r["selected_epoch"]) for r in runs)  # refit_final: runs before the parallel final
            rss = median(r["peak_rss_mb"] for r in runs)
            child = median(r["children_maxrss_mb"] for r in runs)
            tree = median(r.get("tree_peak_rss_mb") for r in runs)
            pts.append((float(f), n, tot, cpu, core, core_cpu, sel, rss, child, tree))
            when = entry.get("at") or (st or {}).get("at", "-")
            rows.append([f"{float(f):g}x", n, runs[0]["windows"]["train"], tot, core, core_cpu,
                         f"{runs[0]['epochs_run_selection']}/{runs[0]['selected_epoch']}", sel, fin, rss, child,
                         tree if tree is not None else "-", len(runs), when])
        L.append(table(["drive", "samples", "train windows", "total wall s", "identification wall s",
                        "identification CPU s", "epochs sel/final", "CPU s/epoch (selection)",
                        "wall s/epoch (final, child process)", "peak RSS MB main", "peak RSS MB largest child",
                        "peak RSS MB, whole process tree (sampled)", "runs",
                        "measured"], rows))
        L.append("")
        if len(pts) >= 2:
            ns = [p[1] for p in pts]
            b_tot, b_cpu = fit_exponent(ns, [p[2] for p in pts]), fit_exponent(ns, [p[3] for p in pts])
            b_core, b_core_cpu = fit_exponent(ns, [p[4] for p in pts]), fit_exponent(ns, [p[5] for p in pts])
            b_ep = fit_exponent(ns, [p[6] for p in pts])
            b_rss = fit_exponent(ns, [p[7] for p in pts])
            L.append(table(["fitted exponent b (time ~ samples^b, least squares in log-log)", "b"], [
                ["total wall", b_tot], ["process CPU", b_cpu], ["identification wall", b_core],
                ["identification CPU", b_core_cpu], ["CPU per selection epoch", b_ep], ["peak RSS (main)", b_rss]]))
            L.append("")
            n1 = [p for p in pts if p[0] == 1.0]
            base = n1[0] if n1 else pts[0]
            measured16 = [p for p in pts if p[0] == 16.0]
            if measured16:
                p16 = measured16[0]
                ratio = p16[3] / base[3]
                if p16[9] is not None:
                    rss16 = p16[9]
                    how = "measured; memory = the whole process tree (main + children), sampled every 0.2 s"
                else:
                    rss16 = p16[7] + CHILDREN * p16[8]
                    how = (f"measured; memory = main + {CHILDREN} x the largest child process (the black box and the "
                           "final residual train concurrently), an upper bound")
            else:
                ratio = (16.0 * base[1] / base[1]) ** b_cpu if b_cpu is not None else None
                # memory: linear fit of peak RSS (main + black box) in samples, extrapolated
                xs, ys = [p[1] for p in pts], [p[7] + CHILDREN * p[8] for p in pts]
                k = (ys[-1] - ys[0]) / (xs[-1] - xs[0]) if xs[-1] != xs[0] else 0.0
                rss16 = ys[0] + k * (16 * base[1] - xs[0])
                how = f"extrapolated from {', '.join(f'{p[0]:g}x' for p in pts)} (16x not measured)"
            L.append(f"16x the default drive ({how}): CPU time x{fmt(ratio)} of 1x (exponent {fmt(b_cpu)}), peak RSS "
                     f"main + children ~{fmt(rss16)} MB. A time ratio of 20 at 16x samples is an exponent of "
                     f"{math.log(20) / math.log(16):.3f}.")
            L.append("")
            targets.append(["scaling: 16x the samples <= 20x the time", f"x{fmt(ratio)} CPU time ({how})",
                            _met(ratio is not None and ratio <= 20)])
            targets.append(["peak memory at 16x <= 8 GB", f"~{fmt(rss16 / 1024)} GB ({how})",
                            _met(rss16 is not None and rss16 <= 8192)])
        cmd_ex = next(iter(e["runs"][0]["command"] for e in sc["factors"].values() if "command" in e["runs"][0]))
        L.append(f"Reproduce: `python benchmarks/run_benchmarks.py --only scaling --scales {','.join(sorted(sc['factors'], key=float))}`; "
                 f"one point: `{cmd_ex}`.")
        L.append("")

    # ---- inference
    inf = R.get("inference")
    if inf:
        L.append("## 4. Inference")
        L.append("")
        L.append(f"The fitted run of section 1, on every window of the default drive ({inf['windows_available']}), "
                 f"inputs {', '.join(f'{k} [{v}]' for k, v in inf['input_samples'].items())} samples; float32 "
                 "unless noted; 1 thread. Samples/s is batch size / median call time (median of repeated timed "
                 "loops); the CPU-time rate in parentheses.")
        L.append("")
        thr = inf["throughput"]
        batches = sorted({int(b) for d in thr.values() for b in d})
        rows = []
        for path, d in thr.items():
            rows.append([path] + [(f"{fmt(d[str(b)]['samples_per_s'])} ({fmt(d[str(b)]['samples_per_cpu_s'])})"
                                   if str(b) in d else "-") for b in batches])
        L.append(table(["path", *[f"batch {b}: samples/s" for b in batches]], rows))
        L.append("")
        lat = inf["latency"]
        L.append("Single-sample latency (one MPC call at 20 Hz: numpy windows in, a float out, conversions included):")
        L.append("")
        L.append(table(["path", "p50 ms", "p99 ms", "max ms", "calls"],
                       [[k, v["p50_ms"], v["p99_ms"], v["max_ms"], v["calls"]] for k, v in lat.items()]))
        L.append("")
        L.append("Parity (max |difference| in m/s^2 over every output and window):")
        L.append("")
        L.append(table(["comparison", "max abs difference"], [[k, v] for k, v in inf["parity_max_abs_mps2"].items()]))
        L.append("")
        L.append("Before / after: the nnodely export (`vehicle.py`, dict call) is the *before*. Two are the *after*. "
                 "`tracing.trace_standalone` (benchmarks/tracing.py) traces, freezes and runs optimize_for_inference on the same module. "
                 "`fused.fused_model` folds the graph into one input matrix, a per-gear row gather, the residual's "
                 "dense layers and the road-load polynomial, with tanh written as 2 sigmoid(2x) - 1 in float32. "
                 "`fused.export_fused` saves it as `export/vehicle_fused.pt`, measured here after "
                 "`torch.jit.load`. Its `a_hat` path does the residual's first layer and every gear's backbone in "
                 "one float32 matrix product; `forward` (all outputs) keeps the backbone in float64. The fused "
                 "evaluator is tested against nnodely on every window (table above), in "
                 "`tests/test_benchmarks.py` and in `tests/test_export.py` (<= 1e-6).")
        L.append("")
        L.append(f"Reproduce: `{inf['command']}`.")
        L.append("")
        sa = thr.get("standalone torch module (nnodely export), dict call", {}).get("4096", {}).get("samples_per_s")
        fu = thr.get("fused float32, a_hat only (TorchScript)", {}).get("4096", {}).get("samples_per_s")
        fa = thr.get("fused float32, all outputs (TorchScript)", {}).get("4096", {}).get("samples_per_s")
        ff = thr.get("exported vehicle_fused.pt (torch.jit.load), a_hat", {}).get("4096", {}).get("samples_per_s")
        if sa is not None:
            targets.append([">= 1e6 samples/s at batch 4096 (exported torch module)",
                            f"nnodely export `vehicle.py` {fmt(sa)}; exported `vehicle_fused.pt` a_hat {fmt(ff)} "
                            f"(in-process fused a_hat {fmt(fu)}, all outputs {fmt(fa)})",
                            f"vehicle.py: {_met(sa >= 1e6)}; vehicle_fused.pt: {_met(ff is not None and ff >= 1e6)}"])
        p_sa = lat.get("standalone torch module, dict call", {}).get("p99_ms")
        p_tr = lat.get("standalone traced + frozen", {}).get("p99_ms")
        p_fu = lat.get("fused float32 a_hat (TorchScript, incl. packing)", {}).get("p99_ms")
        p_np = lat.get("fused float64 numpy step", {}).get("p99_ms")
        p_ff = lat.get("exported vehicle_fused.pt a_hat (incl. packing)", {}).get("p99_ms")
        if p_sa is not None:
            targets.append(["p99 single-sample latency <= 1 ms",
                            f"`vehicle.py` {fmt(p_sa)} ms, traced {fmt(p_tr)} ms, `vehicle_fused.pt` {fmt(p_ff)} ms, "
                            f"in-process fused TorchScript {fmt(p_fu)} ms, fused numpy {fmt(p_np)} ms",
                            f"vehicle.py: {_met(p_sa <= 1)}; traced: {_met(p_tr is not None and p_tr <= 1)}; "
                            f"vehicle_fused.pt: {_met(p_ff is not None and p_ff <= 1)}"])

    # ---- profile
    pr = R.get("profile")
    if pr:
        L.append("## 5. Where the time goes")
        L.append("")
        p = pr.get("stage2_epoch")
        if p:
            L.append(f"One stage-2 epoch (epoch selection: {p['fit_windows']} fit windows, batch {p['batch']}, plus "
                     f"the monitor pass) under cProfile: {fmt(p['wall_per_epoch_s'])} s wall, "
                     f"{fmt(p['cpu_per_epoch_s'])} CPU s per epoch; the first `trainModel` call costs "
                     f"{fmt(p['first_epoch_s'])} s (setup: nnodely copies the model definition and stacks the datasets).")
            L.append("")
            L.append(table(["group (cumulative over the profiled epochs)", "s"],
                           [[k, v] for k, v in p["groups_cumulative_s"].items()]
                           + [["all profiled own time", p["profiled_total_own_s"]]]))
            L.append("")
            L.append(table(["function (largest own time)", "calls", "own s", "cumulative s"],
                           [[f"`{r['function']}`", r["calls"], r["own_s"], r["cumulative_s"]] for r in p["top_own"][:15]]))
            L.append("")
            L.append(f"Reproduce: `{p['command']}` or `python benchmarks/profile_stage2.py --pyinstrument`.")
            L.append("")
        b1, bd = pr.get("stage1_blas_1thread"), pr.get("stage1_blas_default")
        if b1 and bd:
            L.append("Stage 1 alone (`pipeline._stage1`, bounded LSQ on the fit windows, median of 3) with numpy's "
                     "OpenBLAS limited to 1 thread vs its default (one thread per core). `phvehicle fit` now sets "
                     "the BLAS variables from `PHVEHICLE_THREADS` in `cli.main` before numpy loads; a program that "
                     "calls `phvehicle.training.pipeline.fit` itself still gets the default unless it sets them:")
            L.append("")
            L.append(table(["BLAS threads", "wall s", "CPU s"], [["1 (OPENBLAS_NUM_THREADS=1)", b1["wall_s"], b1["cpu_s"]],
                                                                  ["OpenBLAS default", bd["wall_s"], bd["cpu_s"]]]))
            L.append("")
        q = pr.get("stage1_one_qr")
        if q and "blocked_qr_cpu_s" in q:
            L.append(f"Stage 1 formulations (`python benchmarks/experiments_stage1.py`, 1 BLAS thread, "
                     f"{q['fit_windows']} fit windows x {q['parameters']} parameters, regressors included; peak is "
                     "tracemalloc's, numpy arrays only):")
            L.append("")
            L.append(table(["formulation", "CPU s", "peak MB", "max |theta - theta_ref|", "cond(Phi)"], [
                ["before: reduced QR of the stacked system + a second QR for cond", q["solve_lsq_cpu_s"],
                 q["solve_lsq_peak_mb"], 0, q["one_qr_cond"][0]],
                ["one R-only QR of [Phi | y], ridge rows stacked on R", q["one_qr_cpu_s"], q["one_qr_peak_mb"],
                 q["one_qr_max_abs_theta_difference"], q["one_qr_cond"][1]],
                ["now (`solve_lsq_blocks`): blocked R-only QR, 8192 windows per block (memory independent of N)", q["blocked_qr_cpu_s"],
                 q["blocked_qr_peak_mb"], q["blocked_qr_max_abs_theta_difference"], q["blocked_qr_cond"][1]],
            ]))
            L.append("")
        fr = pr.get("freerun")
        if fr:
            L.append(f"Free-run metrics of the evaluation stage (`{fr['command']}`; the longest validation stretch, "
                     f"{fr['stretch_samples']} samples, whole stretch + 10 s horizons, Picard sweeps):")
            L.append("")
            L.append(table(["evaluator inside `models.freerun`", "CPU s", "max metric difference"], [
                ["nnodely graph (`run_graph`, before)", fr["graph_cpu_s"], 0],
                ["fused float64 (`phvehicle fit` now)", fr["fused_f64_cpu_s"], fr["fused_f64_max_metric_difference"]],
                ["fused float32", fr["fused_f32_cpu_s"], fr["fused_f32_max_metric_difference"]]]))
            L.append("")

    findings = HERE / "findings.md"
    if findings.exists() and not h.smoke:
        L.append(findings.read_text(encoding="utf-8").rstrip())
        L.append("")

    # ---- targets
    if targets:
        L.append("## Targets")
        L.append("")
        L.append(table(["target", "measured", "met?"], targets))
        L.append("")
    head, rest = L[:L.index("## Machine")], L[L.index("## Machine"):]
    if targets:  # targets first, after the header
        ti = rest.index("## Targets")
        rest = rest[ti:] + rest[:ti]
    return "\n".join(head + rest).rstrip() + "\n"


def _met(ok: bool) -> str:
    return "**met**" if ok else "**missed**"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="phvehicle benchmark harness (writes docs/performance.md)")
    p.add_argument("--out", default=str(REPO / "docs" / "performance.md"), help="markdown file to write")
    p.add_argument("--workdir", default=str(REPO / "runs" / "bench"), help="raw results, runs, logs, drives")
    p.add_argument("--only", help=f"comma-separated sections: {','.join(SECTIONS)} (others kept from results.json)")
    p.add_argument("--repeats", type=int, default=3, help="runs per default-drive measurement (default 3)")
    p.add_argument("--compare-repeats", type=int, help="runs of the gradient and established pipelines "
                   "(default: --repeats)")
    p.add_argument("--scales", default="1,2,4,8", help="drive length factors for scaling (default 1,2,4,8)")
    p.add_argument("--scaling-repeats", type=int, default=1, help="runs per scaling factor (default 1)")
    p.add_argument("--inference-repeats", type=int, default=7, help="timed loops per inference point (default 7)")
    p.add_argument("--fresh", action="store_true", help="ignore an existing results.json")
    p.add_argument("--render-only", action="store_true", help="only rewrite the markdown from results.json")
    p.add_argument("--smoke", action="store_true", help="tiny inputs, 1 repeat: checks that the harness runs")
    a = p.parse_args(argv)
    if a.smoke:
        a.repeats = 1
        a.scaling_repeats = 1
    h = Harness(a)
    command = "python benchmarks/run_benchmarks.py" + ("" if argv is None and len(sys.argv) == 1 else
                                                      " " + " ".join(argv if argv is not None else sys.argv[1:]))
    if not a.render_only:
        sections = a.only.split(",") if a.only else list(SECTIONS)
        if a.smoke:
            sections = [s for s in sections if s != "profile"]
        unknown = set(sections) - set(SECTIONS)
        if unknown:
            p.error(f"unknown section(s) {sorted(unknown)}; choose from {', '.join(SECTIONS)}")
        h.touched |= {"started", "machine", "loadavg_after", "command", "invocations"}
        h.results["started"] = time.strftime("%Y-%m-%d %H:%M")
        h.results["machine"] = machine()
        h.results["machine"]["loadavg_before"] = loadavg()
        actions: dict[str, Callable[[], None]] = {"stages": h.stages, "compare": h.compare, "scaling": h.scaling,
                                                  "inference": h.inference, "profile": h.profile}
        for s in SECTIONS:
            if s in sections:
                actions[s]()
        h.results["loadavg_after"] = loadavg()
        h.results["command"] = command
        # a log of what measured the numbers in results.json (scaling points merge across invocations)
        h.results["invocations"] = h.results.get("invocations", []) + [
            {"at": h.results["started"], "finished": time.strftime("%Y-%m-%d %H:%M"), "command": command,
             "sections": sections, "scales": a.scales if "scaling" in sections else None}]
        h.save()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(h, h.results.get("command", command)), encoding="utf-8")
    h.say(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
