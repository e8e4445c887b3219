"""Shared helpers of the benchmark harness: the machine, one subprocess per measurement, statistics.

Every measurement runs in a fresh subprocess (`python benchmarks/workers.py KIND ...`) so that its
peak RSS, its imports and its torch state are its own. Workers print one JSON object as their last
stdout line; `run_worker` adds the parent's view (wall time of the whole process and the
children's rusage).
"""

from __future__ import annotations

import json
import os
import platform
import re
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
THREADS = "1"  # the 2 cores are shared: torch's default of 2 threads oversubscribes them


def worker_env() -> dict[str, str]:
    env = dict(os.environ)
    # torch (PHVEHICLE_THREADS) and the BLAS behind numpy/scipy (OpenBLAS, MKL): one thread each
    env.update({"PHVEHICLE_THREADS": THREADS, "OMP_NUM_THREADS": THREADS, "MKL_NUM_THREADS": THREADS,
                "OPENBLAS_NUM_THREADS": THREADS, "PYTHONHASHSEED": "0"})
    return env


def shipped_env() -> dict[str, str]:
    """What a user's `phvehicle fit` sees: PHVEHICLE_THREADS=1 (the CLI default) and no BLAS limit."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    env.update({"PHVEHICLE_THREADS": THREADS, "PYTHONHASHSEED": "0"})
    return env


def worker_command(kind: str, args: dict[str, Any]) -> str:
    """The shell command that reproduces one measurement (relative to the repository)."""
    import shlex

    return f"python benchmarks/workers.py {kind} {shlex.quote(json.dumps(args, sort_keys=True))}"


def run_worker(kind: str, args: dict[str, Any], log_path: Path | None = None, timeout: float | None = None,
               env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run one worker in a subprocess; returns its JSON result plus 'process' (wall, rusage)."""
    cmd = [sys.executable, str(HERE / "workers.py"), kind, json.dumps(args, sort_keys=True)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env or worker_env(), capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        log_path.write_text(f"$ {' '.join(cmd)}\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}", encoding="utf-8")
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-15:])
        raise RuntimeError(f"worker {kind} failed (exit {proc.returncode}):\n{tail}")
    lines = [ln for ln in proc.stdout.strip().splitlines() if ln.startswith("{")]
    if not lines:
        raise RuntimeError(f"worker {kind} printed no JSON result")
    out = json.loads(lines[-1])
    out["process"] = {
        "wall_s": wall,
        "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
        # ru_maxrss of children is the largest single descendant, in KiB on Linux
        "children_maxrss_mb": after.ru_maxrss / 1024.0,
    }
    return out


def median(xs: Iterable[float | None]) -> float | None:
    vals = [float(x) for x in xs if x is not None]
    return statistics.median(vals) if vals else None


def spread(xs: Iterable[float | None]) -> tuple[float | None, float | None]:
    vals = [float(x) for x in xs if x is not None]
    return (min(vals), max(vals)) if vals else (None, None)


def loadavg() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def machine() -> dict[str, Any]:
    """CPU, cores, memory, thread setting and versions of everything measured."""
    info: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform()}
    try:
        text = Path("/proc/cpuinfo").read_text()
        names = re.findall(r"model name\s*:\s*(.+)", text)
        info["cpu"] = names[0].strip() if names else platform.processor()
        flags = re.search(r"flags\s*:\s*(.+)", text)
        info["simd"] = [f for f in ("avx512f", "avx2", "fma", "sse4_2") if flags and f in flags.group(1).split()]
    except OSError:
        info["cpu"] = platform.processor()
    info["logical_cpus"] = os.cpu_count()
    try:
        info["affinity_cpus"] = len(os.sched_getaffinity(0))
    except AttributeError:
        pass
    try:
        mem = Path("/proc/meminfo").read_text()
        info["mem_total_gb"] = round(int(re.search(r"MemTotal:\s+(\d+)", mem).group(1)) / 2 ** 20, 1)
    except (OSError, AttributeError):
        pass
    code = ("import json, numpy, torch, nnodely, onnxruntime, scipy, phvehicle;"
            "torch.set_num_threads(int(__import__('os').environ['PHVEHICLE_THREADS']));"
            "print(json.dumps({'torch': torch.__version__, 'nnodely': nnodely.__version__, "
            "'onnxruntime': onnxruntime.__version__, 'numpy': numpy.__version__, 'scipy': scipy.__version__, "
            "'phvehicle': phvehicle.__version__, 'torch_threads': torch.get_num_threads(), "
            "'torch_cpu_capability': torch.backends.cpu.get_cpu_capability()}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=worker_env(), capture_output=True, text=True)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
    if lines:
        info.update(json.loads(lines[-1]))
    info["git"] = _git()
    return info


def _git() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True,
                               text=True).stdout.strip()
        return f"{head}{' + uncommitted changes' if dirty else ''}" if head else "unknown"
    except OSError:
        return "unknown"


def fit_exponent(n: Sequence[float], t: Sequence[float]) -> float | None:
    """Least-squares slope of log t against log n (t ~ n^b)."""
    import math

    pts = [(math.log(a), math.log(b)) for a, b in zip(n, t) if a and b and a > 0 and b > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx if sxx > 0 else None


def fmt(x: Any, digits: int = 3) -> str:
    """A number for a markdown table: 3 significant digits, '-' for missing."""
    if x is None:
        return "-"
    if isinstance(x, str):
        return x
    if isinstance(x, (bool, int)):
        return f"{x:,}" if not isinstance(x, bool) else str(x)
    x = float(x)
    if x != x:
        return "nan"
    if x == 0:
        return "0"
    a = abs(x)
    if a >= 1e6 or a < 1e-3:
        return f"{x:.{digits - 1}e}"
    decimals = max(0, digits - 1 - int(__import__("math").floor(__import__("math").log10(a))))
    return f"{x:,.{decimals}f}"


def table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(fmt(c) for c in r) + " |")
    return "\n".join(lines)


def log_setup(doc: str) -> tuple[Any, Any, Any]:
    """The command line `DATA --mass M [--columns MAP]` of the single-log experiments and `phvehicle fit`'s
    step 1 on it (resolved spec, prepared drive, protocol windows): (args, setup, TrainConfig)."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--mass", type=float, required=True)
    ap.add_argument("--columns", default=None)
    args = ap.parse_args()

    from phvehicle.datasets.io import load_drive, parse_column_map
    from phvehicle.models.spec import DEFAULT_SPEC, load_spec
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    cfg = TrainConfig()
    drive = load_drive(args.data, parse_column_map(args.columns))
    return args, pipeline._setup(drive, load_spec(DEFAULT_SPEC).with_mass(args.mass), cfg), cfg

