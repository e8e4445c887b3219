"""Robust stage 1 (IRLS over the bounded ridge LSQ), the epoch-0 candidate and the extrapolation guard."""

from __future__ import annotations

import numpy as np

from conftest import SCALES, random_params, random_series
from phvehicle.models.evaluate import graph_windows, run_graph
from phvehicle.models.spec import spec_from_dict
from phvehicle.models.vehicle import build_vehicle
from phvehicle.training import robust, stage1
from phvehicle.training.nnfit import History
from phvehicle.training.regressors import Regression, backbone_regressors
from phvehicle.training.stage2 import ResidualSet, backbone_loss, select_epoch


def _braking_unlogged(seed: int = 3, n: int = 6000, share: float = 0.12):
    """A known backbone; on `share` of the windows a deceleration no channel explains (an unlogged
    friction brake), in bursts of 40 windows, plus Gaussian noise."""
    spec = spec_from_dict({"residual": {"enabled": False}, "drive": {"gears": [1, 2, 3, 4, 5, 6]}})
    vm = build_vehicle(spec, SCALES)
    truth = random_params(vm, seed)
    truth["c0"] = np.array([0.15])
    vm = build_vehicle(spec, SCALES, truth)
    series = random_series(n, seed)
    ends = np.arange(30, n)
    a = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_fir"]
    rng = np.random.default_rng(seed)
    hit = np.zeros(ends.size, dtype=bool)
    for start in rng.choice(ends.size - 40, size=int(share * ends.size / 40), replace=False):
        hit[start:start + 40] = True
    target = a + rng.normal(0, 0.05, a.size) - 1.5 * hit
    return spec, vm, vm.parameter_values(), series, ends, target, hit


def test_tukey_irls_removes_the_bias_of_unexplained_braking():
    spec, vm, truth, series, ends, target, hit = _braking_unlogged()
    infos = vm.params
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    plain = stage1.solve_lsq_blocks(regs, ends, target, infos, 3e-5)
    tukey = robust.solve_irls_blocks(regs, ends, target, infos, 3e-5, "tukey", block=1000, margin=10)
    huber = robust.solve_irls_blocks(regs, ends, target, infos, 3e-5, "huber")
    c0 = truth["c0"][0]
    err = {k: abs(r.values["c0"][0] - c0) for k, r in (("lsq", plain), ("huber", huber), ("tukey", tukey))}
    assert err["lsq"] > 0.1  # the unexplained decelerations went into the road load
    assert err["tukey"] < 0.01 and err["huber"] < err["lsq"] / 5, err
    w = tukey.weights
    assert w.shape == ends.shape and tukey.robust["rejected"] >= 0.9 * hit.sum()
    assert np.mean(w[~hit] > 0.5) > 0.9  # the explained windows keep their weight (but the 0.5 s event margins)
    assert tukey.robust["downweighted"] == int(np.sum(w < 0.5)) and tukey.robust["mean_residual_downweighted_mps2"] < -0.9
    assert all(tukey.values[k].min() >= 0 for k in ("c0", "c2", "wb"))


def test_irls_without_outliers_equals_plain_lsq_closely():
    spec, vm, truth, series, ends, target, hit = _braking_unlogged(share=0.0)
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    plain = stage1.solve_lsq_blocks(regs, ends, target, vm.params, 3e-5)
    tukey = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey")
    assert abs(tukey.values["c0"][0] - plain.values["c0"][0]) < 0.01
    assert tukey.robust["rejected"] < 0.002 * ends.size  # Gaussian noise beyond 4.685 sigma only


def test_epoch_zero_is_a_candidate():
    h = History(monitor={"fit": [0.9, 0.7, 0.8]})
    assert select_epoch(h) == 2 and select_epoch(h, epoch0=0.75) == 2 and select_epoch(h, epoch0=0.6) == 0
    data = ResidualSet(np.zeros((4, 1)), np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 1.0, 1.0, 1.0]))
    assert abs(backbone_loss(data, 0.5) - (0 + 0 + 4 + 16) / 4) < 1e-6


def test_event_margin_widens_runs_only_and_never_across_gaps():
    ends = np.concatenate([np.arange(0, 40), np.arange(100, 140)])  # a gap between 39 and 100
    flagged = np.zeros(ends.size, dtype=bool)
    flagged[10:16] = True  # an event of 6 windows
    flagged[30] = True  # an isolated noise tail
    flagged[36:40] = True  # an event at the end of the first run
    m = robust.event_mask(ends, flagged, margin=3, min_run=4)
    assert m[7:19].all() and not m[6] and not m[19]
    assert m[30] and not m[29] and not m[31]
    assert m[33:40].all() and not m[40]  # ends 100.. are not neighbours of 39


def test_many_downweighted_windows_are_explained_by_their_sign():
    from types import SimpleNamespace

    from phvehicle.training.checks import robust_warnings

    def s1(down, mean):
        return SimpleNamespace(robust={"windows": 1000, "downweighted": down, "mean_residual_downweighted_mps2": mean})

    assert robust_warnings(s1(100, -0.5)) == [] and robust_warnings(None) == []
    up = robust_warnings(s1(330, 0.28))[0]
    assert "33%" in up and "above the model" in up and "+0.280" in up
    assert "below the model" in robust_warnings(s1(400, -0.3))[0]


def test_normal_equations_path_equals_the_qr_irls():
    """The fast iterations (row-grouped Phi^T W Phi, Cholesky + BVLS) reach the QR reference's weights
    and parameters (same stop rule) on a problem with 12 % one-sided outliers, to 1e-10 (measured: 7e-16,
    since the reported solve is the QR one at the final weights; the weights agree to 5e-14)."""
    spec, vm, truth, series, ends, target, hit = _braking_unlogged()
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    fast = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10)
    ref = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10, gram=False)
    assert fast.robust["iterations_per_stage"] == ref.robust["iterations_per_stage"]
    np.testing.assert_array_equal(fast.weights == 0, ref.weights == 0)
    np.testing.assert_allclose(fast.weights, ref.weights, atol=1e-10)
    for name in ref.values:
        np.testing.assert_allclose(fast.values[name], ref.values[name], atol=1e-10, err_msg=name)
    assert abs(fast.cond - ref.cond) < 1e-9 * ref.cond


def test_row_groups_give_the_dense_weighted_gram():
    spec, vm, truth, series, ends, target, hit = _braking_unlogged(n=3000)
    reg = backbone_regressors(spec, SCALES, series, ends)
    w = np.random.default_rng(1).random(ends.size)
    g = np.zeros((reg.phi.shape[1],) * 2)
    groups = robust._row_groups(reg)
    assert len(groups) > 1 and sum(len(rows) for rows, _, _ in groups) == ends.size
    for rows, cols, sub in groups:
        g[np.ix_(cols, cols)] += (sub.T * w[rows]) @ sub
    dense = (reg.phi.T * w) @ reg.phi
    np.testing.assert_allclose(g, dense, rtol=0, atol=1e-12 * np.abs(dense).max())


def test_ill_conditioned_normal_equations_fall_back_to_qr():
    """Without the ridge, cond(Phi^T W Phi) is cond(Phi)^2: beyond GRAM_MAX_COND the normal equations
    are refused (and the IRLS takes the QR path)."""
    spec, vm, truth, series, ends, target, hit = _braking_unlogged(n=3000)
    reg = backbone_regressors(spec, SCALES, series, ends)
    x = reg.phi.copy()
    x[:, 1] = x[:, 0] + 1e-6 * x[:, 1]  # two taps almost collinear
    bounds = stage1._bounds(Regression(x, reg.fixed, reg.blocks), vm.params)
    g, b = x.T @ x / ends.size, x.T @ target / ends.size
    assert robust._gram_solve(g, b, bounds, 0.0) is None
    assert robust._gram_solve(g, b, bounds, 3e-5) is not None
    collinear = lambda e: Regression(x[e - 30], reg.fixed[e - 30], reg.blocks)  # noqa: E731
    fast = robust.solve_irls_blocks(collinear, ends, target, vm.params, 1e-12, "huber", block=1000)
    ref = robust.solve_irls_blocks(collinear, ends, target, vm.params, 1e-12, "huber", block=1000, gram=False)
    # every iteration took the QR path: the weights differ by the rounding of the residuals only (1e-10)
    np.testing.assert_allclose(fast.weights, ref.weights, rtol=0, atol=1e-8)


def test_regressors_rebuilt_above_the_cache_size_give_the_same_fit(monkeypatch):
    spec, vm, truth, series, ends, target, hit = _braking_unlogged(n=3000)
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    kept = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10)
    monkeypatch.setattr(robust, "CACHE_BYTES", 0)
    rebuilt = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10)
    np.testing.assert_array_equal(kept.weights, rebuilt.weights)
    for name in kept.values:
        np.testing.assert_array_equal(kept.values[name], rebuilt.values[name])


def test_irls_stops_early_on_a_well_posed_problem():
    """MASS::rlm's rule ends both weight functions long before MAX_ITER when the outliers are clear."""
    spec, vm, truth, series, ends, target, hit = _braking_unlogged()
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    res = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10)
    per = res.robust["iterations_per_stage"]
    assert res.robust["converged"] and set(per) == {"huber", "tukey"}, res.robust
    assert max(per.values()) < robust.MAX_ITER and res.robust["last_residual_change"] <= robust.ACC, per
    # a tighter tolerance runs twice as long and moves c0 (truth 0.15 m/s^2) by ~5e-6 m/s^2
    tight = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10, acc=1e-8)
    assert tight.robust["iterations"] > res.robust["iterations"]
    assert abs(tight.values["c0"][0] - res.values["c0"][0]) < 2e-5


def test_upper_scale_ignores_negative_contamination():
    rng = np.random.default_rng(5)
    r = rng.normal(0.0, 0.1, 20000)
    assert abs(robust.robust_scale(r, "upper") / 0.1 - 1) < 0.03 and abs(robust.robust_scale(r) / 0.1 - 1) < 0.03
    r[:5000] -= rng.uniform(0.0, 1.0, 5000)  # a quarter of the samples decelerated by an unlogged brake
    assert abs(robust.robust_scale(r, "upper") / 0.1 - 1) < 0.15
    assert robust.robust_scale(r) > 1.4 * 0.1


def test_upper_scale_without_a_brake_channel_keeps_the_noise_scale_and_the_road_load():
    """No brake channel and service braking no channel explains (plateaus of 0.2-1 m/s^2 for 3-8 s with
    0.5 s ramps, on a quarter of the windows): the upper scale stays at the noise's 0.05 m/s^2 while the
    MAD grows with the contamination, and c0 is recovered."""
    spec = spec_from_dict({"residual": {"enabled": False}, "brake": {"enabled": False},
                           "drive": {"gears": [1, 2, 3, 4, 5, 6]}})
    truth = random_params(build_vehicle(spec, SCALES), 3)
    truth["c0"] = np.array([0.15])
    vm = build_vehicle(spec, SCALES, truth)
    series, ends = random_series(6000, 3), np.arange(30, 6000)
    rng = np.random.default_rng(3)
    target = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_fir"] + rng.normal(0, 0.05, ends.size)
    brake, k = np.zeros(ends.size), 0
    while k < ends.size - 200:
        k += int(rng.integers(100, 400))
        n, depth = int(rng.integers(60, 160)), rng.uniform(0.2, 1.0)
        ramp = np.minimum(1.0, np.minimum(np.arange(n) + 1, n - np.arange(n)) / 10)
        brake[k:k + n] = -depth * ramp[:max(0, min(n, ends.size - k))]
        k += n
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    plain = stage1.solve_lsq_blocks(regs, ends, target + brake, vm.params, 3e-5)
    fits = {s: robust.solve_irls_blocks(regs, ends, target + brake, vm.params, 3e-5, "tukey", block=2000,
                                        margin=10, scale=s) for s in robust.SCALES}
    c0 = vm.parameter_values()["c0"][0]
    assert plain.values["c0"][0] - c0 > 0.05  # least squares books the braking as road load
    assert abs(fits["upper"].robust["scale_mps2"] / 0.05 - 1) < 0.1 < fits["mad"].robust["scale_mps2"] / 0.05 - 1
    assert abs(fits["upper"].values["c0"][0] - c0) < 0.01 and fits["upper"].robust["scale_estimator"] == "upper"


def test_released_command_mask_removes_shallow_unlogged_braking():
    """Shallow unlogged braking (0.15 m/s^2, 3 sigma: inside the bisquare's 4.685 sigma) with the accelerator
    released biases the Tukey road load; leaving out the windows at the command's floor removes the bias."""
    from phvehicle.training.unlogged import released_mask

    spec = spec_from_dict({"residual": {"enabled": False}, "drive": {"gears": [1, 2, 3, 4, 5, 6]}})
    vm = build_vehicle(spec, SCALES)
    truth = random_params(vm, 5)
    truth["c0"] = np.array([0.15])
    vm = build_vehicle(spec, SCALES, truth)
    n, seed = 6000, 5
    series = random_series(n, seed)
    ends = np.arange(30, n)
    rng = np.random.default_rng(seed)
    hit = np.zeros(ends.size, dtype=bool)
    for start in rng.choice(ends.size - 40, size=int(0.2 * ends.size / 40), replace=False):
        hit[start:start + 40] = True
    series["trq"][ends[hit]] = -150.0  # the accelerator released: the command at its floor
    a = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_fir"]
    target = a + rng.normal(0, 0.05, a.size) - 0.15 * hit
    regs = lambda e: backbone_regressors(spec, SCALES, series, e)  # noqa: E731
    prior, info = released_mask(series["trq"][ends])
    assert info["applied"] and info["floor"] == -150.0 and prior[hit].max() == 0.0
    assert 0 < np.sum(prior[~hit] == 0) < 0.02 * ends.size  # windows under drive near the floor: about 1 %
    plain = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10,
                                     scale="upper")
    masked = robust.solve_irls_blocks(regs, ends, target, vm.params, 3e-5, "tukey", block=1000, margin=10,
                                      scale="upper", prior=prior)
    c0 = truth["c0"][0]
    assert abs(plain.values["c0"][0] - c0) > 0.01  # shallow braking leaks into the road load
    assert abs(masked.values["c0"][0] - c0) < 0.005, masked.values["c0"]
    rob = masked.robust
    assert rob["left_out"] == int(np.sum(prior == 0)) and masked.left_out.sum() == rob["left_out"]
    assert np.all(masked.weights[prior == 0] == 0.0)
    assert rob["downweighted"] == int(np.sum((masked.weights < 0.5) & (prior > 0)))


def test_released_mask_is_refused_when_the_command_rests_at_its_floor():
    from phvehicle.training.unlogged import MIN_KEPT_SHARE, released_mask

    command = np.concatenate([np.zeros(800), np.linspace(1, 100, 200)])  # 80 % at 0 %, 1 % more within the band
    prior, info = released_mask(command)
    assert prior is None and not info["applied"] and "81%" in info["reason"] and 0.19 < MIN_KEPT_SHARE
    prior, info = released_mask(np.linspace(0, 100, 1001))
    assert info["applied"] and info["threshold"] == 1.0 + 0.05 * 98.0 and int(np.sum(prior == 0)) == 60


def test_robust_warnings_name_the_mask_and_count_only_the_solved_windows():
    from types import SimpleNamespace

    from phvehicle.training.checks import robust_warnings

    rob = {"windows": 1000, "left_out": 400, "downweighted": 100, "mean_residual_downweighted_mps2": -0.4,
           "released_mask": {"applied": True, "masked": 400, "windows": 1000, "threshold": -11.75}}
    lines = robust_warnings(SimpleNamespace(robust=rob))
    assert len(lines) == 1 and "left out 400 of 1000 training windows" in lines[0] and "<= -11.75" in lines[0]
    rob["downweighted"] = 150  # 25 % of the 600 solved windows
    assert "downweighted 25% of the training windows (150 of 600" in robust_warnings(SimpleNamespace(robust=rob))[1]
    from phvehicle.training.unlogged import NO_EVIDENCE

    rob.update(left_out=0, downweighted=10, released_mask={"applied": False, "candidate": True, "reason": NO_EVIDENCE})
    assert robust_warnings(SimpleNamespace(robust=rob)) == [f"no brake channel: the released-command mask is not "
                                                            f"applied: {NO_EVIDENCE}"]
    rob["released_mask"] = {"applied": False, "reason": "the brake channel carries the braking"}
    assert robust_warnings(SimpleNamespace(robust=rob)) == []


def test_fit_without_brake_channel_leaves_out_the_released_windows(tmp_path):
    """`phvehicle fit --columns brk=none` on a drive with braking: metrics.json carries the mask and its
    evidence, per file, and the run warns; the other stage-1 counts cover the remaining windows."""
    import json

    import pytest

    from clitools import CONTRACT, MINUTES, SEED
    from phvehicle.cli import main
    from phvehicle.datasets.simulator import simulate
    from phvehicle.training.config import TrainConfig

    sim = simulate(SEED, MINUTES)
    sim.frame[CONTRACT].to_csv(tmp_path / "drive.csv", index=False)
    out = tmp_path / "run"
    assert main(["fit", str(tmp_path / "drive.csv"), "--columns", "brk=none", "--out", str(out), "--quiet",
                 "--set", "blackbox=false", "--set", "bootstrap=0"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    rob = m["stage1"]["robust"]
    mask = rob["released_mask"]
    assert mask["applied"] and mask["band"] == 0.05 and rob["left_out"] == mask["masked"]
    trq = sim.frame["trq"].to_numpy()
    assert np.percentile(trq, 0.5) <= mask["floor"] < 0 and mask["threshold"] < 0.5 * np.percentile(trq, 99)
    assert 0 < rob["left_out"] <= int(np.sum(trq <= mask["threshold"]))  # training windows are a subset of the rows
    per_file = rob["downweighted_per_segment"]
    assert sum(p["left_out"] for p in per_file.values()) == rob["left_out"]
    assert sum(p["downweighted"] for p in per_file.values()) == rob["downweighted"]
    assert any(w.startswith("no brake channel: stage 1 left out") for w in m["warnings"])
    ev = mask["evidence"]  # the unmasked fit found braking at the floor: most rejected decelerations are there
    assert ev["braking"] and ev["rate_ratio"] > ev["excess"] and ev["p_value"] < 1e-3
    assert ev["floor_windows"] == mask["masked"] and ev["floor_windows"] + ev["drive_windows"] == rob["windows"]
    with pytest.raises(ValueError, match="brake_mask 'always'"):
        TrainConfig(brake_mask="always")


def test_braking_evidence_separates_braking_from_coasting_at_the_floor():
    """Rejected decelerations at the floor: as frequent as under drive (noise) is coasting; 5 times as frequent
    is braking. The decision needs the excess to be significant, so a handful of windows decides nothing."""
    from phvehicle.training.unlogged import braking_evidence

    rng = np.random.default_rng(0)
    n = 20000
    floor = rng.random(n) < 0.25
    residuals = rng.normal(0, 1, n)
    weights = np.where(np.abs(residuals) > 2.53, 0.2, 1.0)  # Tukey's w < 0.5 beyond 0.541 c sigma
    coasting = braking_evidence(weights, residuals, floor)
    assert not coasting["braking"] and 0.7 < coasting["rate_ratio"] < 1.4
    braking = weights.copy()
    braking[floor & (rng.random(n) < 0.025)] = 0.0  # 2.5 % of the floor windows: an unlogged brake
    residuals_b = np.where(braking == 0.0, -np.abs(residuals) - 3.0, residuals)
    found = braking_evidence(braking, residuals_b, floor)
    assert found["braking"] and found["rate_ratio"] > 4 and found["p_value"] < 1e-6
    few = np.zeros(n, dtype=bool)
    few[:20] = True
    assert not braking_evidence(braking, residuals_b, few)["braking"]  # 20 windows: no evidence either way


def test_the_regressor_cache_is_an_eighth_of_the_machine_memory():
    """Above CACHE_BYTES every IRLS iteration rebuilds the regressors (on a 974 km folder, 767,557 windows of
    102 parameters: 454 s of stage 1 at the former fixed 256 MiB, 48 s cached); the cache is sized from the
    machine, 256 MiB-4 GiB."""
    from pathlib import Path

    import pytest

    meminfo = Path("/proc/meminfo")
    if not meminfo.is_file():
        pytest.skip("no /proc/meminfo to check the machine's memory against")
    total = int(next(line.split()[1] for line in meminfo.read_text().splitlines() if line.startswith("MemTotal:"))) * 1024
    expected = min(robust.CACHE_MAX_BYTES, max(robust.CACHE_MIN_BYTES, total // 8))
    assert abs(robust.CACHE_BYTES - expected) <= 0.01 * expected  # sysconf counts pages, MemTotal kernel-reserved memory
