"""Real `phvehicle fit` processes: two runs of the same data are identical, a messy copy of the file fits
exactly like the clean one, and SIGINT/SIGTERM mid-fit leave nothing partial and no orphan worker."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from clitools import ENV, MINUTES, REPO, SEED, leftovers, tree_digest
from corruptions import everything_at_once

@pytest.fixture(scope="module")
def clean_drive(tmp_path_factory) -> Path:
    """The 4-minute simulated drive as the simulator writes it (drive.csv + truth.json)."""
    from phvehicle.datasets.simulator import simulate, write_simulation

    folder = tmp_path_factory.mktemp("clean4")
    write_simulation(simulate(SEED, MINUTES), folder)
    return folder / "drive.csv"


@pytest.fixture(scope="module")
def cli_runs(clean_drive, tmp_path_factory) -> dict[str, Path]:
    """Two `phvehicle fit --no-blackbox` processes, started together: the clean drive ("clean") and the
    combined format corruption of the same drive ("messy", with --columns), which loads to exactly the
    clean file's frame (`test_bad_input.py`, "all of the above at once")."""
    root = tmp_path_factory.mktemp("cli_runs")
    content, args = everything_at_once(pd.read_csv(clean_drive))
    messy = root / "messy_data" / "drive.csv"
    messy.parent.mkdir()
    messy.write_bytes(content)
    shutil.copy(clean_drive.parent / "truth.json", messy.parent / "truth.json")
    jobs = {"clean": [clean_drive], "messy": [messy, *args]}
    procs = {name: subprocess.Popen([sys.executable, "-m", "phvehicle.cli", "fit", *map(str, argv), "--out",
                                     str(root / name), "--set", "blackbox=false", "--quiet"], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
             for name, argv in jobs.items()}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=600)
        assert proc.returncode == 0 and "Traceback" not in err, (name, err)
        assert out.strip() == str(root / name)
    return {name: root / name for name in jobs}


def _without_source(metrics_or_state: dict) -> dict:
    """Everything but the timings and the names of the input (file, column map)."""
    out = {k: v for k, v in metrics_or_state.items() if k != "timings_s"}
    if "file" in out.get("data", {}):  # metrics.json
        out["data"] = {k: v for k, v in out["data"].items() if k != "file"}
    else:  # model/state.json: how to read the input again
        out.pop("data", None)
    return out


def _read(run: Path, name: str) -> dict:
    return json.loads((run / name).read_text())


def test_two_processes_identify_the_same_drive_identically(cli_runs):
    """Two processes at once, one reading the clean file and one its messy copy (`;`, decimal comma, BOM,
    odd and unicode names, CRLF, extra columns, blank lines) that loads to the same frame: metrics.json and
    model/state.json are equal exactly (timings and input names aside), every parameter float by float, and
    the nnodely model, the standalone export and the training history byte for byte. This is the
    cross-process reproducibility check and the accepted-corruption check in one pair of fits."""
    clean, messy = cli_runs["clean"], cli_runs["messy"]
    assert _without_source(_read(clean, "metrics.json")) == _without_source(_read(messy, "metrics.json"))
    sa, sb = _read(clean, "model/state.json"), _read(messy, "model/state.json")
    assert sa["parameters"].keys() == sb["parameters"].keys()
    for name in sa["parameters"]:
        assert sa["parameters"][name] == sb["parameters"][name], name  # exact, float by float
    assert _without_source(sa) == _without_source(sb)
    for f in ("model/vehicle.json", "export/vehicle.py", "training_history.csv"):
        assert (clean / f).read_bytes() == (messy / f).read_bytes(), f


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "\nState:\tZ" not in status


def _interrupt_fit(data: Path, out: Path, sig: int, extra: list[str]) -> tuple[subprocess.CompletedProcess, float, list[int]]:
    """Start `fit` in a subprocess, wait for its staging folder, let it train a moment, send `sig`."""
    proc = subprocess.Popen([sys.executable, "-m", "phvehicle.cli", "fit", str(data), "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if any(p.name.startswith(f".{out.name}.staging-") for p in out.parent.iterdir()):
            break
        time.sleep(0.05)
    time.sleep(1.5)  # inside the identification
    assert proc.poll() is None, proc.communicate()
    children = _children(proc.pid)
    sent = time.monotonic()
    proc.send_signal(sig)
    try:
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    elapsed = time.monotonic() - sent
    return subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr), elapsed, children


def test_sigint_mid_fit_leaves_no_partial_files(cli_runs, clean_drive, tmp_path):
    """SIGINT while `fit --force` would replace an earlier run: exit 130 within seconds, one line, the
    earlier run byte-for-byte intact, no staging folder, no metrics.json anywhere new."""
    earlier = tmp_path / "earlier"
    shutil.copytree(cli_runs["clean"], earlier)
    sibling = tmp_path / "sibling"
    shutil.copytree(cli_runs["clean"], sibling)
    before = tree_digest(earlier)
    p, elapsed, _ = _interrupt_fit(clean_drive, earlier, signal.SIGINT, ["--force", "--set", "blackbox=false"])
    print(f"\nSIGINT: exit {p.returncode} {elapsed:.1f} s after the signal")
    assert p.returncode == 130, p.stderr
    assert "Traceback" not in p.stderr and p.stderr.strip().splitlines()[-1] == (
        "phvehicle: interrupted (SIGINT); nothing partial was left behind")
    assert tree_digest(earlier) == before and tree_digest(sibling) == before
    assert leftovers(tmp_path) == [] and sorted(x.name for x in tmp_path.iterdir()) == ["earlier", "sibling"]


def test_sigterm_mid_fit_with_the_parallel_baseline(clean_drive, tmp_path):
    """SIGTERM during the default fit (black box training in a second process): exit 130 promptly,
    no traceback from either process, no run folder, and the worker process is gone."""
    out = tmp_path / "run"
    p, elapsed, children = _interrupt_fit(clean_drive, out, signal.SIGTERM, [])
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(_alive(c) for c in children):
            time.sleep(0.1)
        orphans = [c for c in children if _alive(c)]
    finally:
        for c in children:  # processes this test started (via fit): never leave them running
            if _alive(c):
                os.kill(c, signal.SIGKILL)
    assert p.returncode == 130, p.stderr
    assert "Traceback" not in p.stderr, p.stderr
    assert not orphans
    assert not out.exists() and leftovers(tmp_path) == []
