"""The protocol's isolation (section 4): what the fit may not see cannot change what it learns."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from phvehicle.cli import main


def _fit(csv: Path, out: Path, *extra: str) -> tuple[dict, dict]:
    assert main(["fit", str(csv), "--out", str(out), "--quiet", *extra]) == 0
    return (json.loads((out / "metrics.json").read_text()), json.loads((out / "model" / "state.json").read_text()))


def _without(metrics: dict, *keys: str) -> dict:
    out = {k: v for k, v in metrics.items() if k not in ("timings_s", *keys)}
    out["data"] = {k: v for k, v in out["data"].items() if k != "file"}
    return out


@pytest.fixture(scope="module")
def drive_frame(short_drive_dir) -> pd.DataFrame:
    return pd.read_csv(short_drive_dir / "drive.csv")


@pytest.mark.slow
def test_validation_acc_never_reaches_the_fit(short_drive_dir, drive_frame, fitted_run, tmp_path):
    """acc perturbed on the validation samples: parameters, selected epoch, b* and scales bit-identical to
    the shared run of the unchanged drive (the black box, which that run also trains, touches none of them)."""
    from phvehicle.datasets.io import load_drive
    from phvehicle.datasets.preprocessing import prepare

    prep = prepare(load_drive(short_drive_dir / "drive.csv"), 150.0)
    val = np.asarray(prep.splits.val)
    assert 1000 < val.sum() < len(val)
    changed = drive_frame.copy()
    changed.loc[val, "acc"] += np.random.default_rng(0).normal(0.0, 0.5, int(val.sum()))
    changed.to_csv(tmp_path / "changed.csv", index=False)
    m0, s0 = (json.loads((fitted_run / f).read_text()) for f in ("metrics.json", "model/state.json"))
    m1, s1 = _fit(tmp_path / "changed.csv", tmp_path / "b", "--set", "blackbox=false")
    assert s1["parameters"] == s0["parameters"]
    assert s1["scales"] == s0["scales"] and s1["b_star"] == s0["b_star"]
    assert m1["selected_epoch"] == m0["selected_epoch"] and m1["parameters"] == m0["parameters"]
    assert m1["rmse_val"]["proposed"] != m0["rmse_val"]["proposed"]  # the perturbation did reach validation


@pytest.mark.slow
def test_truth_columns_only_change_the_truth_block(short_drive_dir, drive_frame, fitted_run, tmp_path):
    """Every true_* column scrambled: metrics.json identical outside `truth` (the fit never reads them)."""
    truth_cols = [c for c in drive_frame.columns if c.startswith("true_")]
    assert len(truth_cols) >= 5
    rng = np.random.default_rng(1)
    scrambled = drive_frame.copy()
    for c in truth_cols:
        scrambled[c] = rng.permutation(scrambled[c].to_numpy())
    folder = tmp_path / "scrambled"
    folder.mkdir()
    scrambled.to_csv(folder / "drive.csv", index=False)
    (folder / "truth.json").write_text((short_drive_dir / "truth.json").read_text())
    m1, _ = _fit(folder / "drive.csv", tmp_path / "run")
    m0 = json.loads((fitted_run / "metrics.json").read_text())
    assert m1["truth"] != m0["truth"]
    assert _without(m1, "truth") == _without(m0, "truth")


def test_mapping_a_truth_column_in_warns(short_drive_dir, capsys):
    assert main(["inspect", str(short_drive_dir / "drive.csv"), "--columns", "acc=true_acc"]) == 0
    out = capsys.readouterr()
    assert "--columns acc=true_acc: 'true_acc' is the simulator's ground truth, not a measurement" in out.out + out.err
