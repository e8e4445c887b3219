"""Stage-1 block bootstrap: the solver, determinism, the intervals, the flags and the run outputs (issue 13)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from phvehicle.datasets.embedded import default_drive
from phvehicle.datasets.schema import Drive
from phvehicle.models.spec import load_spec
from phvehicle.training import bootstrap as bs
from phvehicle.training import identifiability, modelbias, pipeline, stage1
from phvehicle.training.config import TrainConfig
from phvehicle.training.regressors import backbone_regressors
from phvehicle.training.uncertainty import interval, payload_samples, slope_replicates, stage1_uncertainty

URBAN_MPS = 50.0 / 3.6  # the urban speed limit: a drive that never leaves town


def city_only(drive: Drive, vmax: float) -> Drive:
    """The drive with every stretch faster than `vmax` cut out; each cut starts a new segment and the
    altitude is re-joined at the cut (the road on both sides is kept, no step is invented)."""
    f = drive.frame
    keep = f["vel"].to_numpy() <= vmax
    seg = np.concatenate([[0], np.cumsum(np.diff(np.flatnonzero(keep)) > 1)])
    g = f.loc[keep].copy()
    starts = np.flatnonzero(np.diff(seg)) + 1
    for col in ("alt", "true_alt"):
        if col in g:
            a = g[col].to_numpy().copy()
            for s0 in starts:
                a[s0:] -= a[s0] - a[s0 - 1]
            g[col] = a
    g["segment"] = seg
    g["time"] = np.arange(len(g)) * drive.dt
    return Drive(g.reset_index(drop=True), f"{drive.source} (v <= {vmax:.1f} m/s)", drive.format, drive.dt,
                 drive.absent, None, drive.truth)


def _stage1(drive: Drive, replicates: int = 200, seed: int = 7):
    """The final stage 1 of `phvehicle fit` (resolved spec, protocol windows) and its bootstrap."""
    cfg = TrainConfig()
    s = pipeline._setup(drive, load_spec(None), cfg)
    prep, ends = s.prep, s.ends.train
    infos = {n: i for n, i in s.template.params.items() if i.channel != "residual"}
    regf = lambda e: backbone_regressors(s.spec, prep.scales, s.series, e)  # noqa: E731
    res = stage1.solve_lsq_blocks(regf, ends, prep.acc_bar[ends], infos, cfg.lambda_fir)
    u = stage1_uncertainty(s.spec, prep, ends, infos, cfg.lambda_fir, res.values, regf, replicates=replicates, seed=seed)
    exc = identifiability.excitation(prep, ends, s.spec.drive.gears)
    return SimpleNamespace(spec=s.spec, prep=prep, ends=ends, infos=infos, regf=regf, res=res, u=u, exc=exc)


@pytest.fixture(scope="module")
def default_fit():
    return _stage1(default_drive())


def test_schur_nnls_solver_matches_bvls_with_active_bounds():
    rng = np.random.default_rng(3)
    p, n = 30, 400
    phi = rng.normal(size=(n, p))
    y = phi @ np.concatenate([rng.normal(size=20), -np.abs(rng.normal(size=10))]) + rng.normal(0, 0.1, n)
    lo, hi = np.full(p, -np.inf), np.full(p, np.inf)
    lo[20:] = 0.0  # the true values there are negative: most bounds end up active
    h, g = phi.T @ phi / n + 1e-4 * np.eye(p), phi.T @ y / n
    chol = np.linalg.cholesky(h)
    ref = lsq_linear(chol.T, np.linalg.solve(chol, g), bounds=(lo, hi), method="bvls", tol=1e-14).x
    got = bs.solve_normal(h, g, lo, hi)
    assert np.sum(got[20:] == 0.0) >= 3
    np.testing.assert_allclose(got, ref, atol=1e-9)


def test_every_cell_once_reproduces_stage1(default_fit):
    f = default_fit
    prep, ends, infos, regf, res = f.prep, f.ends, f.infos, f.regf, f.res
    cells = bs.make_cells(prep.s, [np.arange(prep.splits.train.size)[prep.splits.train]], ends, 1000.0)
    pieces = bs.cell_pieces(regf, ends, prep.acc_bar[ends], cells.of_end, cells.n, infos)
    theta = bs.full_theta(pieces, TrainConfig().lambda_fir)
    ref = np.concatenate([np.ravel(res.values[n]) for n in pieces.blocks])
    np.testing.assert_allclose(theta, ref, atol=1e-8)
    assert cells.cell_m == 200.0 and 170 <= cells.n <= 190  # 36 km in 200 m cells


def test_blocks_are_contiguous_and_deterministic(default_fit):
    prep, ends = default_fit.prep, default_fit.ends
    cells = bs.make_cells(prep.s, [np.flatnonzero(prep.splits.train)], ends, 1000.0)
    d1, d2 = bs.draw_blocks(cells, 50, 7), bs.draw_blocks(cells, 50, 7)
    np.testing.assert_array_equal(d1, d2)
    assert not np.array_equal(d1, bs.draw_blocks(cells, 50, 8))
    assert d1.shape == (50, cells.n)
    steps = np.diff(d1[:, : cells.per_block], axis=1) % cells.n  # inside a block: consecutive cells
    assert np.all(steps == 1)


def test_intervals_same_for_same_seed_and_cover_the_estimate(default_fit):
    f = default_fit
    u = f.u
    again = stage1_uncertainty(f.spec, f.prep, f.ends, f.infos, TrainConfig().lambda_fir, f.res.values, f.regf)
    for name, iv in u.intervals.items():
        assert again.intervals[name] == iv
        assert iv.lo <= iv.value <= iv.hi, name
        assert iv.se > 0, name
    a = u.intervals["road_load_A_N"]
    assert 0.5 * a.se * 2 * 1.96 < a.hi - a.lo < 2.0 * a.se * 2 * 1.96  # percentile width ~ 2 x 1.96 SE


def test_default_drive_flags_exactly_the_intervals_that_fail_the_rule(default_fit):
    """Re-derived from the intervals, not pinned to an outcome: a quantity is flagged exactly when its 95 %
    interval reaches its bound, excludes the fit itself, or is wider than WIDTH_FRACTION of it; each reason
    quotes that interval. (Whether the default drive's C is identified, and the truth's coverage, are model
    outcomes: benchmarks/pinned_outcomes.py and benchmarks/uncertainty_coverage.py.)"""
    u, exc = default_fit.u, default_fit.exc
    fl = identifiability.flags(u.intervals, exc)
    for name, iv in u.intervals.items():
        if name.startswith("b_star"):
            assert name not in fl
            continue
        fails = ((iv.bound is not None and iv.lo <= iv.bound + 1e-12 * max(1.0, abs(iv.value)))
                 or not iv.lo <= iv.value <= iv.hi or iv.hi - iv.lo > identifiability.WIDTH_FRACTION * abs(iv.value))
        assert (name in fl) == fails, (name, iv)
        if fails:
            assert f"{iv.lo:.4g} to {iv.hi:.4g}" in fl[name]


def test_city_only_drive_flags_c_with_its_reason():
    city = _stage1(city_only(default_drive(), URBAN_MPS))
    u, exc = city.u, city.exc
    fl = identifiability.flags(u.intervals, exc)
    assert "road_load_C_N_per_mps2" in fl
    assert "0% of its training distance above 20 m/s" in fl["road_load_C_N_per_mps2"]
    c = u.intervals["road_load_C_N_per_mps2"]
    assert c.hi - c.lo > identifiability.WIDTH_FRACTION * c.value
    assert exc["distance_share_above_20mps"] == 0.0 and exc["max_speed_mps"] <= URBAN_MPS


def test_interval_and_payload_helpers():
    rng = np.random.default_rng(0)
    x = rng.normal(10.0, 2.0, 20000)
    iv = interval(10.0, x, "kg")
    assert abs(iv.se - 2.0) < 0.05 and abs(iv.lo - (10 - 1.96 * 2)) < 0.1 and abs(iv.hi - (10 + 1.96 * 2)) < 0.1
    dm = payload_samples(np.array([1.0, 1500.0 / 1560.0]), 1500.0)
    np.testing.assert_allclose(dm, [0.0, 60.0])


def test_fit_run_reports_intervals_flags_and_figure(fitted_run):
    m = json.loads((fitted_run / "metrics.json").read_text(encoding="utf-8"))
    u = m["uncertainty"]
    assert u["method"]["replicates"] == 200 and u["method"]["block_m"] == 1000.0
    for key in ("road_load_A_N", "road_load_C_N_per_mps2", "c0", "c2", "brake_gain", "b_star", "drive_gain_g3"):
        iv = u["intervals"][key]
        assert iv["lo"] <= iv["hi"] and iv["se"] >= 0, key
        if not iv["lo"] <= iv["value"] <= iv["hi"]:  # a percentile interval need not hold the fit: then flagged
            assert key in u["not_identified"] or key == "b_star", key
    assert u["stage2_residual"].startswith("no interval")
    assert set(u["excitation"]) >= {"speed_distance_share", "command_per_gear", "braking_time_share"}
    assert abs(sum(u["excitation"]["speed_distance_share"]) - 1.0) < 1e-9
    for reason in u["not_identified"].values():
        assert reason in m["warnings"]
    report = (fitted_run / "report.md").read_text(encoding="utf-8")
    assert "## Uncertainty (95 % block-bootstrap intervals)" in report and "figures/road_load.png" in report
    assert (fitted_run / "figures" / "road_load.png").stat().st_size > 10000
    assert m["timings_s"]["bootstrap"] > 0


def test_robust_weights_are_carried_into_the_cell_sums(default_fit, monkeypatch):
    """Any weights the IRLS ends with: its last solve and the cell sums at those weights agree (two
    reweightings give weights below 1 on the 50-minute drive; converging changes nothing here)."""
    from phvehicle.training import robust

    monkeypatch.setattr(robust, "MAX_ITER", 2)
    prep, ends, infos, regf = default_fit.prep, default_fit.ends, default_fit.infos, default_fit.regf
    lam = TrainConfig().lambda_fir
    res = robust.solve_irls_blocks(regf, ends, prep.acc_bar[ends], infos, lam, "huber")
    assert np.any(res.weights < 1.0)
    cells = bs.make_cells(prep.s, [np.flatnonzero(prep.splits.train)], ends, 1000.0)
    pieces = bs.cell_pieces(regf, ends, prep.acc_bar[ends], cells.of_end, cells.n, infos, res.weights)
    ref = np.concatenate([np.ravel(res.values[n]) for n in pieces.blocks])
    np.testing.assert_allclose(bs.full_theta(pieces, lam), ref, atol=1e-8)


def test_road_load_figure_takes_a_fleet(tmp_path):
    from phvehicle.report.roadload_figure import RoadLoadPoint, write_road_load

    points = [RoadLoadPoint(f"car {i}", 120 + 10 * i, 110 + 10 * i, 130 + 10 * i, 0.40, 0.37, 0.43 + 0.1 * i,
                            flagged=i == 2) for i in range(3)]
    points.append(RoadLoadPoint("skewed", 150.0, 152.0, 170.0, 0.45, 0.46, 0.5))  # estimate outside its interval
    path = write_road_load(points, tmp_path / "fleet.png")
    assert path.stat().st_size > 10000
    with pytest.raises(ValueError):
        write_road_load([], tmp_path / "none.png")


def test_slope_replicates_give_a_calibrated_payload_interval():
    """A trip's gain with errors correlated over ~300 m of road: the block bootstrap's SE matches the
    spread of the estimate over independent trips (Monte Carlo), and Delta m = 0 is inside."""
    rng = np.random.default_rng(5)
    n, ds = 12000, 3.0  # 36 km of windows, 3 m apart
    s = np.arange(n) * ds
    ends = np.arange(n)
    est, ses = [], []
    for _ in range(40):
        x = rng.normal(size=n)
        e = np.convolve(rng.normal(size=n + 99), np.ones(100) / 10.0, "valid")  # correlated over 300 m
        y = 0.9 * x + e
        g, reps = slope_replicates(x, y, ends, s, replicates=200, seed=int(rng.integers(1 << 30)))
        est.append(g)
        ses.append(np.std(reps, ddof=1))
    ratio = np.mean(ses) / np.std(est, ddof=1)
    assert 0.7 < ratio < 1.4, ratio
    dm = interval(1500.0 * (0.9 / g - 1.0), payload_samples(reps / 0.9, 1500.0), "kg")
    assert dm.lo < 0.0 < dm.hi  # the trip carries no payload (gain = the reference's 0.9)


def _trip_problem(rng: np.random.Generator, n_trips: int, spread: float):
    """y = a_trip + 0.5 x + 0.1 noise over n_trips trips of 10 cells x 50 windows: the cell sums of the
    regression on [1, x] (bootstrap.Pieces) and the cells (one per block), with each trip's intercept."""
    cells_per, per_cell = 10, 50
    a = 1.0 + spread * rng.standard_normal(n_trips)
    n_cells = n_trips * cells_per
    gram, rhs = np.zeros((n_cells, 2, 2)), np.zeros((n_cells, 2))
    for c in range(n_cells):
        x = rng.standard_normal(per_cell)
        phi = np.column_stack([np.ones(per_cell), x])
        y = a[c // cells_per] + 0.5 * x + 0.1 * rng.standard_normal(per_cell)
        gram[c], rhs[c] = phi.T @ phi, phi.T @ y
    pieces = bs.Pieces(gram, rhs, np.zeros((n_cells, 2)), np.full(n_cells, float(per_cell)),
                       np.full(2, -np.inf), np.full(2, np.inf), {"c0": slice(0, 1), "x": slice(1, 2)})
    first = np.arange(n_cells) * per_cell
    trip = np.repeat(np.arange(n_trips), cells_per)
    cells = bs.Cells(first, first + per_cell, trip, np.repeat(np.arange(n_cells), per_cell), 200.0, 1)
    return pieces, cells, a


def test_resampling_whole_trips_sees_the_spread_between_them():
    """Trips whose intercepts differ (payload, wind): resampling whole trips gives the intercept the standard
    error of a mean over trips, sd(a) / sqrt(n), which the bootstrap within each trip misses by far."""
    pieces, cells, a = _trip_problem(np.random.default_rng(11), 30, 0.2)
    between = bs.weighted_thetas(pieces, bs.trip_multiplicities(cells.trip, 400, 7), 0.0)[:, 0]
    within = bs.replicate_thetas(pieces, bs.draw_blocks(cells, 400, 7), 0.0)[:, 0]
    expected = np.std(a, ddof=1) / np.sqrt(a.size)
    assert 0.75 < np.std(between, ddof=1) / expected < 1.3, (np.std(between, ddof=1), expected)
    assert np.std(within, ddof=1) < 0.1 * expected
    assert abs(bs.full_theta(pieces, 0.0)[0] - a.mean()) < 0.01


def test_trip_multiplicities_draw_whole_trips():
    """Every replicate holds n trips (with repeats), every cell of a trip as often as its trip, and cells of
    trip -1 (no training windows) never; the same seed gives the same draws."""
    trip = np.repeat(np.array([0, 1, -1, 2, 3]), [3, 2, 4, 1, 5])
    m = bs.trip_multiplicities(trip, 50, 3)
    assert m.shape == (50, trip.size)
    assert np.all(m[:, trip == -1] == 0)
    per_trip = np.stack([m[:, np.flatnonzero(trip == t)[0]] for t in range(4)], axis=1)
    assert np.all(per_trip.sum(axis=1) == 4)
    for t in range(4):
        assert np.all(m[:, trip == t] == per_trip[:, [t]])
    assert np.array_equal(m, bs.trip_multiplicities(trip, 50, 3))
    assert per_trip.std() > 0  # not every trip once


def _as_trips(drive: Drive, n: int) -> Drive:
    """The drive cut into n files of equal length, each its own segment and trip (per-trip b*)."""
    from dataclasses import replace

    from phvehicle.datasets.schema import Trip

    f = drive.frame.copy()
    bounds = np.linspace(0, len(f), n + 1).astype(int)
    f["segment"] = np.repeat(np.arange(n), np.diff(bounds))
    return replace(drive, frame=f, trips=[Trip(f"trip{i:02d}.csv", int(a), int(b))
                                          for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))])


@pytest.mark.parametrize("files", [8, 18])
def test_between_trip_intervals_need_ten_training_trips(files: int):
    """With 10 or more training trips stage 1 also gets intervals from resampling whole trips; on trips cut
    from one drive their standard errors are of the block bootstrap's order (0.5-3 times). Fewer: none, and why."""
    from phvehicle.report.uncertainty_md import between_trips_lines
    from phvehicle.training.uncertainty import MIN_TRIPS

    fit = _stage1(_as_trips(default_drive(), files), replicates=100)
    note = fit.u.method["between_trips"]
    if files == 8:  # 5 of them train (the paper's 36 of 55.7 km)
        assert fit.u.between_trips == {} and note.startswith("not computed:") and f"fewer than {MIN_TRIPS}" in note
        assert between_trips_lines({"method": fit.u.method}) == ["", f"Between trips: {note}."]
        return
    trained = int(note.split()[0])
    assert MIN_TRIPS <= trained < files
    for key in ("road_load_A_N", "road_load_C_N_per_mps2", "drive_gain_g3"):
        b, w = fit.u.intervals[key], fit.u.between_trips[key]
        assert w.value == b.value and w.lo <= w.value <= w.hi
        assert 0.5 < w.se / b.se < 3.0, (key, w.se, b.se)
    u = {"method": fit.u.method, "intervals": {k: iv.to_dict() for k, iv in fit.u.intervals.items()},
         "between_trips": {k: iv.to_dict() for k, iv in fit.u.between_trips.items()}}
    lines = between_trips_lines(u)
    assert f"{trained} training trips" in lines[1]
    assert any(line.startswith("| road load A = M c0 |") for line in lines)


def test_a_reason_shared_by_two_flags_is_listed_once():
    """A and c0 flagged by the command-offset confound carry one sentence: both rows say no, the list says it once."""
    from phvehicle.report.uncertainty_md import uncertainty_section

    iv = {"value": 150.0, "se": 5.0, "lo": 140.0, "hi": 160.0, "unit": "N"}
    why = "road load A not identified: one drive kernel and 0 moving windows in neutral"
    m = {"uncertainty": {"method": {"replicates": 200, "block_m": 1000.0, "cells": 20, "cell_m": 200.0, "seed": 7},
                         "intervals": {"road_load_A_N": iv, "c0": dict(iv, value=0.1, lo=0.09, hi=0.11, unit="m/s^2"),
                                       "road_load_C_N_per_mps2": dict(iv, value=0.4, lo=0.38, hi=0.42, unit="N/(m/s)^2")},
                         "not_identified": {"road_load_A_N": why, "c0": why}, "width_fraction": 0.5}}
    lines = uncertainty_section(m)
    rows = {line.split(" | ")[0]: line for line in lines if line.startswith("| ")}
    assert rows["| road load A = M c0"].endswith("| **no** |") and rows["| c0"].endswith("| **no** |")
    assert rows["| road load C = M c2 / v_scale^2"].endswith("| yes |")
    assert lines.count(f"- {why}") == 1


def test_speed_halves_widen_by_half_their_difference_and_flag_only_beyond_their_intervals(default_fit):
    """The model-bias component (training/modelbias.py): each half is stage 1 on its own windows, the interval
    with model bias is the whole fit's widened by delta = |slow - fast| / 2, and a flag appears exactly when the
    paired difference's interval excludes 0."""
    f = default_fit
    mb = modelbias.speed_halves(f.spec, f.prep, f.ends, f.infos, 3e-5, f.regf, None, f.u.intervals, 100, 1000.0, 7)
    v = f.prep.series()["vel"][f.ends]
    slow = bs.weighted_solution(f.regf, f.ends, f.prep.acc_bar[f.ends], f.infos, 3e-5, (v < mb["split_mps"]).astype(float))
    assert mb["subsets"]["slow"]["road_load_A_N"]["value"] == pytest.approx(f.spec.mass * slow["c0"][0], rel=1e-9)
    assert mb["split_mps"] == pytest.approx(float(np.median(v)))
    for key in modelbias.KEYS:
        a, b = mb["subsets"]["slow"][key]["value"], mb["subsets"]["fast"][key]["value"]
        delta, iv = abs(a - b) / 2, f.u.intervals[key]
        assert mb["bias"][key] == pytest.approx(delta)
        assert mb["with_bias"][key] == pytest.approx([max(iv.lo - delta, 0.0), iv.hi + delta])
        d = mb["difference"][key]
        assert d["value"] == pytest.approx(a - b)
        assert (key in mb["flags"]) == (not d["lo"] <= 0.0 <= d["hi"])
