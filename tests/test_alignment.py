"""The delay of the acceleration behind dv/dt is estimated and removed (and reused on new data)."""

from __future__ import annotations

import numpy as np
import pytest

from phvehicle.datasets.alignment import align_acc, estimate_acc_lag, shift_acc
from phvehicle.datasets.io import load_drive
from phvehicle.datasets.schema import DataError


def test_a_delayed_accelerometer_is_found_and_realigned(short_drive_dir):
    drive = load_drive(short_drive_dir / "drive.csv")
    same, lag0 = align_acc(drive)
    assert not lag0.applied and same is drive  # the simulator's channels are aligned: nothing is shifted
    delayed = shift_acc(drive, -14)  # acc_k <- acc_{k-14}: 0.7 s late
    assert delayed.n == drive.n - 14
    est = estimate_acc_lag(delayed)
    assert abs(est.samples - 14 - lag0.samples) <= 1 and est.corr_at_lag > est.corr_at_zero + 0.03
    fixed, lag = align_acc(delayed)
    assert lag.applied and lag.samples == est.samples and fixed.n == delayed.n - abs(est.samples)
    np.testing.assert_array_equal(fixed.column("acc"), shift_acc(delayed, est.samples).column("acc"))
    kept, off = align_acc(delayed, "off")
    assert not off.applied and kept is delayed
    given, g = align_acc(delayed, "0.7")
    assert g.applied and g.samples == 14 and g.how == "given"
    np.testing.assert_array_equal(given.column("acc"), drive.column("acc")[14:-14])
    with pytest.raises(DataError, match="--acc-lag must be"):
        align_acc(delayed, "soon")
