"""Fleet scaling on this machine: an N-vehicle simulated fleet (2 trips each) on a LocalCluster with 1
and 2 workers, with and without the in-fit child processes, against plain sequential `phvehicle fit`.

Reports wall time, speedup, per-vehicle overhead against a plain fit, and the peak memory of each
worker process tree (the worker plus any in-fit children), sampled every 0.25 s with psutil.

    PYTHONPATH=. PHVEHICLE_THREADS=1 .venv/bin/python benchmarks/fleet_scaling.py --vehicles 8 \
        --configs 1:off 2:off --plain-fit 4 --out /tmp/fleet_bench
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from fleetsim import write_fleet  # noqa: E402

from phvehicle.fleet.run import run_fleet  # noqa: E402


class TreeMemory(threading.Thread):
    """Peak RSS of every direct child process tree of this process (the LocalCluster's workers)."""

    def __init__(self) -> None:
        super().__init__(daemon=True)
        self.peak: dict[int, int] = {}
        self.stop = threading.Event()

    def run(self) -> None:
        me = psutil.Process()
        while not self.stop.is_set():
            for child in me.children():
                try:
                    if "resource_tracker" in " ".join(child.cmdline()):
                        continue
                    rss = child.memory_info().rss + sum(c.memory_info().rss for c in child.children(recursive=True))
                except psutil.Error:
                    continue
                self.peak[child.pid] = max(self.peak.get(child.pid, 0), rss)
            time.sleep(0.25)


def plain_fits(folder: Path, out: Path, n: int) -> list[float]:
    walls = []
    for v in sorted(p for p in folder.iterdir() if p.is_dir())[:n]:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "phvehicle.cli", "fit", str(v), "--out", str(out / v.name), "--quiet",
                        "--force"], check=True, stdout=subprocess.DEVNULL)
        walls.append(time.perf_counter() - t0)
    return walls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=3.0, help="minutes per trip (2 trips per vehicle)")
    ap.add_argument("--configs", nargs="+", default=["1:off", "2:off"], help="WORKERS:on|off (in-fit children)")
    ap.add_argument("--plain-fit", type=int, default=0, metavar="N",
                    help="also time sequential `phvehicle fit` on the first N vehicles")
    ap.add_argument("--out", type=Path, default=Path("/tmp/fleet_bench"))
    args = ap.parse_args()
    data = args.out / f"data-{args.vehicles}x2x{args.minutes:g}min"
    if not data.is_dir():
        payloads = {f"v{i:02d}": [0.0, [60.0, 120.0, 160.0, 80.0][i % 4]] for i in range(args.vehicles)}
        write_fleet(data, payloads, minutes=args.minutes)
        (data / "payloads.json").write_text(json.dumps(payloads))
    results: dict = {"load_before": os.getloadavg(), "runs": {}}
    for conf in args.configs:
        w, ch = conf.split(":")
        out = args.out / f"fleet-{w}w-{ch}"
        mem = TreeMemory()
        mem.start()
        t0 = time.perf_counter()
        s = run_fleet(data, out, workers=int(w), children=ch == "on", force=True, quiet=True)
        wall = time.perf_counter() - t0
        mem.stop.set()
        mem.join()
        ok = [r for r in s.rows if r["status"] == "ok"]
        results["runs"][conf] = {
            "wall_s": wall, "ok": len(ok), "failed": len(s.rows) - len(ok),
            "mean_fit_s": sum(r["fit_seconds"] for r in ok) / max(1, len(ok)),
            "mean_task_s": sum(r["task_seconds"] for r in ok) / max(1, len(ok)),
            "mean_task_cpu_s": sum(r.get("task_cpu_seconds", 0.0) for r in ok) / max(1, len(ok)),
            "peak_worker_rss_MB": sorted(round(v / 2**20) for v in mem.peak.values()),
            "load_after": os.getloadavg(),
        }
        print(conf, json.dumps(results["runs"][conf]), flush=True)
    if args.plain_fit:
        walls = plain_fits(data, args.out / "plain", args.plain_fit)
        results["plain_fit_s"] = walls
        print("plain fit", sum(walls), walls, flush=True)
    runs, n = results["runs"], args.vehicles
    if "1:off" in runs:
        base = runs["1:off"]["wall_s"]
        for conf, r in runs.items():
            r["speedup_vs_1:off"] = base / r["wall_s"]
    if args.plain_fit:
        per = sum(results["plain_fit_s"]) / len(results["plain_fit_s"])  # mean plain `fit` wall per vehicle
        results["plain_fit_mean_s"] = per
        for conf, r in runs.items():
            w = int(conf.split(":")[0])
            r["overhead_per_vehicle_s"] = r["wall_s"] * w / n - per  # worker-seconds per vehicle beyond a plain fit
            r["speedup_vs_plain_fit"] = per * n / r["wall_s"]
    (args.out / "fleet_scaling.json").write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
