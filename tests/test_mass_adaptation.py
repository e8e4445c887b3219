"""Online mass adaptation (`models.massadapt`, `evaluate/predict --adapt-mass`): recursive least squares with
forgetting on r = M / m (Vahidi, Stefanopoulou & Peng 2005). Strictly causal: the prediction of window k reads
the targets of windows before k only, checked by perturbing the future."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from phvehicle.models import massadapt


def _synthetic(n: int = 6000, r_true=(0.8, 1.15), excess: float = 0.04, seed: int = 0):
    """Two trips obeying a (1 + e r) = w + r f with noise 0.05 m/s^2."""
    rng = np.random.default_rng(seed)
    w = rng.normal(0, 0.3, n)
    f = rng.normal(0, 1.0, n)
    trips = (np.arange(n) >= n // 2).astype(int)
    r = np.where(trips == 0, r_true[0], r_true[1])
    target = (w + r * f) / (1 + excess * r) + rng.normal(0, 0.05, n)
    return target, w, f, trips


def test_rls_converges_to_each_trips_ratio_and_restarts_per_trip():
    target, w, f, trips = _synthetic()
    tr = massadapt.adapt(target, w, f, 0.04, trips, np.ones(len(target), bool), 0.05, 1500.0)
    final = tr.final_mass(trips)
    assert final[0] == pytest.approx(1500 / 0.8, rel=0.01) and final[1] == pytest.approx(1500 / 1.15, rel=0.01)
    assert tr.ratio[len(target) // 2] == 1.0  # the second trip starts from the prior
    assert tr.ratio[0] == 1.0


def test_the_prediction_of_window_k_never_reads_the_target_of_k_or_later():
    target, w, f, trips = _synthetic()
    use = np.ones(len(target), bool)
    base = massadapt.adapt(target, w, f, 0.04, trips, use, 0.05, 1500.0)
    for k in (1, 700, 2999, 4100):
        changed = target.copy()
        changed[k:] += np.random.default_rng(k).normal(0, 3.0, len(target) - k)  # the future, its target included
        got = massadapt.adapt(changed, w, f, 0.04, trips, use, 0.05, 1500.0)
        np.testing.assert_array_equal(got.a_hat[:k + 1], base.a_hat[:k + 1])
        np.testing.assert_array_equal(got.mass_kg[:k + 1], base.mass_kg[:k + 1])
        assert not np.array_equal(got.a_hat[k + 1:], base.a_hat[k + 1:])


def test_split_at_ratio_inverts_the_balance_at_two_masses():
    rng = np.random.default_rng(3)
    w, f, e = rng.normal(size=50), rng.normal(size=50), rng.uniform(0, 0.3, 50)
    a = lambda r: (w + r * f) / (1 + e * r)  # noqa: E731
    w2, f2 = massadapt.split_at_ratio(a(1.0), a(2.0), e)
    np.testing.assert_allclose(w2, w, atol=1e-12)
    np.testing.assert_allclose(f2, f, atol=1e-12)


def test_predict_adapt_mass_is_causal_on_a_run(fitted_run, short_drive_dir, tmp_path):
    """The same log with its accelerometer perturbed from sample K on: every adapted prediction and mass estimate
    of the windows before K - 50 (the run's accelerometer lag is a few samples) is unchanged."""
    from phvehicle.cli import main

    frame = pd.read_csv(short_drive_dir / "drive.csv")
    k = len(frame) // 2
    changed = frame.copy()
    changed.loc[changed.index[k:], "acc"] += np.random.default_rng(1).normal(0, 2.0, len(frame) - k)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    frame.to_csv(tmp_path / "a" / "drive.csv", index=False)
    changed.to_csv(tmp_path / "b" / "drive.csv", index=False)
    outs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.csv"
        assert main(["predict", str(fitted_run), str(tmp_path / name / "drive.csv"), "--out", str(out),
                     "--adapt-mass"]) == 0
        outs.append(pd.read_csv(out))
    a, b = outs
    past = a.time < (k - 50) * 0.05
    assert past.sum() > 1000
    np.testing.assert_array_equal(a.a_hat_adapted[past], b.a_hat_adapted[past])
    np.testing.assert_array_equal(a.mass_adapted_kg[past], b.mass_adapted_kg[past])
    assert not np.array_equal(a.mass_adapted_kg[~past], b.mass_adapted_kg[~past])


def test_evaluate_adapt_mass_reports_both_rmses_and_writes_the_figure(fitted_run, short_drive_dir, tmp_path, capsys):
    import json

    from phvehicle.cli import main

    fig = tmp_path / "mass.png"
    assert main(["evaluate", str(fitted_run), str(short_drive_dir / "drive.csv"), "--adapt-mass",
                 "--mass-figure", str(fig), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    a = info["mass_adaptation"]
    assert set(a["rmse_adapted"]) == {"proposed", "structured_fir"} and all(0 < x < 1 for x in a["rmse_adapted"].values())
    (trip, m), = a["final_mass_kg"].items()
    assert 0.4 * a["nominal_mass_kg"] < m < 2.5 * a["nominal_mass_kg"]
    assert 0 < a["free_run_adapted"]["vel_rmse_horizon_mps"] < 5 and a["free_run_adapted"]["picard_max_change_mps"] < 1e-4
    assert fig.stat().st_size > 1000
    assert main(["evaluate", str(fitted_run), str(short_drive_dir / "drive.csv"), "--mass-figure", str(fig)]) == 2
    assert "--mass-figure needs --adapt-mass" in capsys.readouterr().err
