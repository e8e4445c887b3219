"""Shared fixtures: quiet single-threaded torch, a short simulated drive, and one fitted run."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# BLAS threads as `phvehicle fit` and the fleet's Dask workers run them (PHVEHICLE_THREADS, default 1):
# a multi-threaded BLAS changes stage 1's sums in the last digits, and tests compare runs bit for bit
assert "numpy" not in sys.modules, "conftest must set the BLAS thread count before numpy loads"
for _key in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_key] = "1"

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

# powers of two: exact in float32, so the float64 graph and numpy use identical constants
SCALES = dict(v_scale=16.0, trq_scale=64.0, brk_scale=4.0, grade_scale=0.03125, alt_scale=1.0, s_a=0.5)
REPO = Path(__file__).resolve().parents[1]
SHARED_SAMPLE = REPO.parent / "shared" / "data" / "lancia_delta_sample.csv"
# the shared real logs next to the project (../shared), also seen from a git worktree further down
REAL = next((p / "shared" / "data" / "real" for p in REPO.parents if (p / "shared" / "data" / "real").is_dir()),
            Path("/nonexistent"))


def random_series(n: int, seed: int = 0, alt_window: bool = False) -> dict[str, np.ndarray]:
    """Plausible raw signals for graph-level tests."""
    rng = np.random.default_rng(seed)
    out = {
        "vel": rng.uniform(5, 30, n),
        "trq": rng.normal(0, 60, n),
        "brk": np.abs(rng.normal(0, 3, n)),
        "gear": rng.integers(0, 7, n).astype(float),
        "grade": rng.normal(0, 0.03, n),
        "acc": rng.normal(0, 0.5, n),
    }
    if alt_window:
        out["alt"] = np.cumsum(rng.normal(0, 0.05, (n, 21)), axis=1) - 0.5
    return out


def with_border_gears(series: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The gear series with values on the membership borders, below the first and above the last center."""
    gear = series["gear"].copy()
    gear[::17] += 0.5
    gear[::29] = -1.0
    gear[::31] = 9.0
    gear[::37] = 2.49
    return {**series, "gear": gear}


def random_params(vm, seed: int = 1) -> dict[str, np.ndarray]:
    """Non-trivial parameter values respecting the sign constraints; the residual is active."""
    rng = np.random.default_rng(seed)
    vals = vm.parameter_values()
    for name, info in vm.params.items():
        if info.constraint == "zero":
            continue
        if info.channel == "residual":
            vals[name] = vals[name] if name != "res_W3" else rng.normal(0, 0.3, info.shape)
        elif info.constraint == "nonneg":
            vals[name] = np.abs(rng.normal(0, 0.05, info.shape))
        else:
            vals[name] = rng.normal(0, 0.05, info.shape)
    return vals


@pytest.fixture(autouse=True)
def _fresh_nnodely_names():
    """nnodely's object names are process-global: every test starts (and leaves) without any."""
    from phvehicle.models.nnadapter import nn

    nn.clearNames()
    yield
    nn.clearNames()


@pytest.fixture(scope="session")
def short_drive_dir(tmp_path_factory) -> Path:
    """An 8-minute simulated drive (drive.csv + truth.json)."""
    from phvehicle.datasets.simulator import simulate, write_simulation

    folder = tmp_path_factory.mktemp("short_drive")
    write_simulation(simulate(11, 8.0), folder)
    return folder


@pytest.fixture(scope="session")
def fitted_run(short_drive_dir, tmp_path_factory) -> Path:
    """`phvehicle fit` on the short drive, with the full protocol and the black box."""
    from phvehicle.cli import main

    out = tmp_path_factory.mktemp("runs") / "short"
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--out", str(out), "--quiet"]) == 0
    return out
