"""Channels logged at a lower rate than the file's rows (datasets/multirate.py): filled, not refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.datasets.schema import DataError

COLS = "time=time,vel=vel,trq=trq,gear=gear,alt=alt,acc=acc,brk=none"


def dense(n: int = 6000, rate: float = 100.0) -> pd.DataFrame:
    """A 100 Hz drive: speed 8-12 m/s with a 0.1 Hz swing, a gear change, a gentle climb."""
    t = np.arange(n) / rate
    vel = 10.0 + 2.0 * np.sin(2 * np.pi * 0.1 * t)
    acc = 2.0 * 2 * np.pi * 0.1 * np.cos(2 * np.pi * 0.1 * t)
    return pd.DataFrame({"time": t, "vel": vel, "trq": 60.0 + 20.0 * np.cos(2 * np.pi * 0.3 * t),
                         "gear": np.where(t < 30.0, 3, 4), "alt": 50.0 + 0.01 * np.cumsum(vel) / rate, "acc": acc})


def test_slower_channels_are_filled_between_their_samples(tmp_path: Path) -> None:
    """GNSS speed at 10 Hz (first value at row 3), altitude at 1 Hz and the gear at 20 Hz in a 100 Hz file load
    like the dense file, up to the interpolation error and the edge rows before the first speed value."""
    df = dense()
    sparse = df.copy()
    sparse.loc[sparse.index % 10 != 3, "vel"] = np.nan
    sparse.loc[sparse.index % 100 != 0, "alt"] = np.nan
    sparse.loc[sparse.index % 5 != 0, "gear"] = np.nan
    path = tmp_path / "sparse.csv"
    sparse.to_csv(path, index=False)
    drive = load_drive(path, parse_column_map(COLS))
    ref_path = tmp_path / "dense.csv"
    df.iloc[3:5901].to_csv(ref_path, index=False)  # from the first speed value (row 3) to the last altitude (5900)
    ref = load_drive(ref_path, parse_column_map(COLS))
    assert drive.n == ref.n
    # linear interpolation of a 0.1 Hz swing of 2 m/s over 0.1 s: error <= 2 (2 pi 0.1)^2 0.1^2 / 8 ~ 1e-3 m/s
    np.testing.assert_allclose(drive.frame["vel"], ref.frame["vel"], atol=2e-3)
    np.testing.assert_allclose(drive.frame["alt"], ref.frame["alt"], atol=0.02)  # 1 s of a 0.1 m/s climb
    assert np.all(np.diff(drive.frame["gear"].to_numpy()) >= 0) and set(drive.frame["gear"]) == {3.0, 4.0}
    notes = " | ".join(drive.notes)
    assert "column 'vel': a value every 10 rows" in notes and "interpolated linearly in time" in notes
    assert "column 'alt': a value every 100 rows" in notes and "column 'gear': a value every 5 rows" in notes
    assert "dropped 102 edge row(s)" in notes


def test_dropouts_are_not_a_slower_channel(tmp_path: Path) -> None:
    """Irregular empty blocks are missing data: still the NaN error (or --drop-invalid)."""
    df = dense()
    df.loc[1000:1400, "vel"] = np.nan
    df.loc[3000:3003, "vel"] = np.nan
    path = tmp_path / "dropout.csv"
    df.to_csv(path, index=False)
    with pytest.raises(DataError, match=r"column 'vel': NaN/inf or empty value in 405 row\(s\)"):
        load_drive(path, parse_column_map(COLS))
