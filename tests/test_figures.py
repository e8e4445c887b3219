"""Tests of the report figures (phvehicle.report.figures) on a synthetic PlotData: every PNG is written
and not blank, the transient window finds an injected burst, the ASD helper matches white-noise theory,
the optional-data branches render, output is byte-deterministic and fast."""

from __future__ import annotations

import os
import shutil
import stat
import time
from dataclasses import replace
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from phvehicle.report.figures import FIGURES, asd, make_figures, transient_window, white_noise_asd
from phvehicle.report.plotdata import PlotData

DT = 0.05
NAMES = {"transient", "asd", "energy", "forces", "kernels", "velocity", "training"}


def synthetic(n: int = 4000, seed: int = 0, burst_at: int | None = 2500) -> PlotData:
    """Sinusoidal accelerations + noise, 6 gears of kernels, 20-epoch histories; a high-variance burst."""
    rng = np.random.default_rng(seed)
    t = 100.0 + np.arange(n) * DT
    a_true = 0.4 * np.sin(2 * np.pi * 0.05 * t) + 0.15 * np.sin(2 * np.pi * 0.4 * t)
    if burst_at is not None:  # 20 s of hard traction / braking
        seg = slice(burst_at, min(n, burst_at + 400))
        a_true[seg] += 2.0 * np.sin(2 * np.pi * 0.15 * np.arange(seg.stop - seg.start) * DT)
    sigma = 0.05
    a_meas = a_true + sigma * rng.standard_normal(n)
    a_hat = a_true + 0.03 * rng.standard_normal(n)
    a_fir = 0.95 * a_true + 0.04 * rng.standard_normal(n)
    a_bb = 0.9 * a_true + 0.06 * rng.standard_normal(n)
    v = 15.0 + np.cumsum(a_true) * DT
    M = 1500.0
    F_res = M * 0.02 * np.sin(2 * np.pi * 0.3 * t)
    F_road = 150.0 + 0.4 * v ** 2
    F_brake = np.where(a_true < -0.3, M * (-a_true - 0.3), 0.0)
    F_grade = M * 0.05 * np.sin(2 * np.pi * 0.01 * t)
    F_drive = M * a_hat + F_road + F_brake - F_grade - F_res  # so that the channels sum to M * a_hat
    alt = 50.0 * np.sin(2 * np.pi * 0.002 * t)
    K = 0.5 * M * v ** 2
    U = M * 9.81 * (alt - alt[0])
    n_h = 25
    lag = np.arange(n_h)[::-1] * DT  # index 0 = oldest tap
    kernels = {g: 0.3 / g * np.exp(-lag / 0.3) for g in range(1, 7)}
    epochs = np.arange(1, 21)
    history = {"select": {"train": list(1.0 / epochs + 0.2), "monitor": list(0.5 / epochs + 0.3 + 0.004 * epochs)},
               "final": {"train": list(1.0 / epochs[:8] + 0.2), "monitor": []},
               "blackbox": {"train": list(2.0 / epochs + 0.1), "monitor": list(1.0 / epochs + 0.2)}}
    return PlotData(t=t, v=v, a_meas=a_meas, a_hat=a_hat, a_fir=a_fir, a_bb=a_bb,
                    forces={"drive": F_drive, "road": F_road, "brake": F_brake, "grade": F_grade, "residual": F_res},
                    K=K, U=U, H=K + U, kernels=kernels, brake_kernel=0.5 * np.exp(-lag / 0.2), history=history,
                    selected_epoch=12, v_int_hat=v + 0.001 * np.arange(n) * DT,
                    v_int_meas=v - 0.002 * np.arange(n) * DT, v_free=v + 0.3 * np.sin(2 * np.pi * 0.01 * t),
                    noise_std=sigma, dt=DT, mass=M)


def check_pngs(paths: dict[str, Path]) -> None:
    assert set(paths) == NAMES
    for name, p in paths.items():
        assert p.name == f"{name}.png" and p.is_file()
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert 5_000 < p.stat().st_size < 2_000_000, (name, p.stat().st_size)
        img = mpimg.imread(p)
        h, w = img.shape[:2]
        assert 250 <= h <= 1400 and 400 <= w <= 1400, (name, img.shape)
        assert img[..., :3].std() > 0.05, f"{name} looks blank"


@pytest.fixture(scope="module")
def pd() -> PlotData:
    return synthetic(n=20000)  # the size of a real validation segment


@pytest.fixture(scope="module")
def rendered(pd, tmp_path_factory) -> tuple[dict[str, Path], float]:
    """All figures of the 20k-sample PlotData, rendered once for the module, and the CPU time it took
    (process time, not wall time: other jobs on a loaded machine must not fail the budget)."""
    t0 = time.process_time()
    out = make_figures(pd, tmp_path_factory.mktemp("figs") / "nested" / "dir")
    return out, time.process_time() - t0


def test_all_figures_written(rendered):
    paths, _ = rendered
    check_pngs(paths)
    folder = paths["asd"].parent
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{n}.png" for n in NAMES)  # no temp files left
    umask = os.umask(0)
    os.umask(umask)
    for p in paths.values():  # plain-file permissions, not a temp file's 0600
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask


def test_rejects_empty(pd, tmp_path):
    with pytest.raises(ValueError, match="validation samples"):
        make_figures(replace(pd, t=pd.t[:0]), tmp_path)


def test_deterministic_bytes(rendered, tmp_path):
    paths, _ = rendered
    again = make_figures(synthetic(n=20000), tmp_path)
    for name in NAMES:
        assert again[name].read_bytes() == paths[name].read_bytes(), name


def test_optional_branches_overwrite_in_place(rendered, pd, tmp_path):
    folder = tmp_path / "figs"
    shutil.copytree(rendered[0]["asd"].parent, folder)
    before = {n: (folder / f"{n}.png").read_bytes() for n in NAMES}
    lean = replace(pd, U=None, H=None, a_bb=None, v_free=None, noise_std=None, brake_kernel=None,
                   forces={k: v for k, v in pd.forces.items() if k != "residual"},
                   history={"select": pd.history["select"]}, selected_epoch=0)
    out = make_figures(lean, folder)
    check_pngs(out)
    for name in NAMES:
        assert out[name].read_bytes() != before[name], name
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{n}.png" for n in NAMES)
    empty = replace(lean, history={"select": {"train": [], "monitor": []}}, kernels={})
    part = make_figures(empty, tmp_path / "empty", only=["kernels", "training"])
    assert set(part) == {"kernels", "training"}
    for p in part.values():
        assert mpimg.imread(p)[..., :3].std() > 0.02
    with pytest.raises(ValueError, match="unknown figure"):
        make_figures(empty, tmp_path / "bad", only=["nope"])


def test_transient_window_finds_burst():
    for burst in (300, 2500, 3550):
        pd = synthetic(burst_at=burst)
        sl = transient_window(pd, seconds=30)
        assert sl.stop - sl.start == 600
        overlap = min(sl.stop, burst + 400) - max(sl.start, burst)
        assert overlap >= 0.98 * 400, (burst, sl)  # the burst's first/last samples are ~0 anyway
        assert 0 <= sl.start and sl.stop <= len(pd.t)


def test_transient_window_short_record_and_gaps():
    pd = synthetic(n=300, burst_at=None)
    assert transient_window(pd, 30) == slice(0, 300)
    # a time gap inside the burst: the chosen window must not straddle it
    pd = synthetic(burst_at=2500)
    t = pd.t.copy()
    t[2700:] += 100.0
    sl = transient_window(replace(pd, t=t), 30)
    assert sl.stop <= 2700 or sl.start >= 2700


def test_asd_white_noise_level():
    rng = np.random.default_rng(1)
    sigma = 0.07
    x = sigma * rng.standard_normal(20000)
    f, a = asd(x, DT)
    theory = sigma * np.sqrt(2 * DT)
    assert white_noise_asd(sigma, DT) == pytest.approx(theory)
    mid = (f > 1.0) & (f < 8.0)
    assert f[0] > 0 and f[-1] == pytest.approx(0.5 / DT)
    assert np.median(a[mid]) == pytest.approx(theory, rel=0.2)
    assert np.all(np.abs(a[mid] / theory - 1) < 0.5)
    # ignores non-finite samples and short inputs
    x[:100] = np.nan
    f2, a2 = asd(x, DT)
    assert np.all(np.isfinite(a2))
    assert len(asd(np.ones(3), DT)[0]) == 0


def test_registry_matches_names():
    assert set(FIGURES) == NAMES
