"""The coast-down-equivalent road load (issue 28): open-driveline windows, the in-gear loss columns, and the
identifiability argument of docs/equations.md checked on noiseless data."""

from __future__ import annotations

import numpy as np

from phvehicle.models.channels import NONNEG, ParamInfo
from phvehicle.training import bootstrap as bs
from phvehicle.training import coastdown as cd
from phvehicle.training.regressors import Regression

V_SCALE = 30.0
GEARS = (1, 2, 3)
ROAD = {"c0": ParamInfo((1,), NONNEG, "road"), "c2": ParamInfo((1,), NONNEG, "road")}


def _series(n: int = 6000, open_share: float = 0.1, seed: int = 3) -> dict[str, np.ndarray]:
    """A speed sweep 3-35 m/s whose gear follows the speed; with `open_share`, neutral stretches of 50 samples."""
    rng = np.random.default_rng(seed)
    v = 3.0 + 32.0 * (0.5 - 0.5 * np.cos(np.linspace(0, 12 * np.pi, n))) + 0.3 * rng.standard_normal(n)
    gear = np.digitize(v, [12.0, 22.0]) + 1.0
    if open_share:
        for start in rng.choice(n - 60, int(open_share * n / 50), replace=False):
            gear[start:start + 50] = 0.0
    return {"vel": v, "gear": gear, "brk": np.zeros(n)}


def _road(series: dict[str, np.ndarray]):
    """Road-load regressors of eq. (30) as stage 1 builds them (entering with -)."""
    def build(ends: np.ndarray) -> Regression:
        v = series["vel"][ends] / V_SCALE
        return Regression(-np.column_stack([np.ones_like(v), v ** 2]), np.zeros(len(ends)),
                          {"c0": slice(0, 1), "c2": slice(1, 2)})
    return build


def _target(series, ends, c0=0.1, c2=0.35, p=0.04, d=(0.05, 0.02, 0.01)):
    """a = -(c0 + c2 v~^2) - 1[in gear] (p v_scale / max(v, V_MIN) + d_g): road load plus drive-side losses."""
    v, g = series["vel"][ends], np.rint(series["gear"][ends]).astype(int)
    loss = np.where(g > 0, p * V_SCALE / np.maximum(v, cd.V_MIN_MPS) + np.array((0.0, *d))[g], 0.0)
    return -(c0 + c2 * (v / V_SCALE) ** 2) - loss


def test_open_driveline_needs_the_whole_window_in_neutral_and_unbraked():
    gear = np.array([3, 0, 0, 0, 0, 0, 2, 0, 0, 0], dtype=float)
    brk = np.array([0, 0, 0, 0, 0, 0, 0, 0, 1, 0], dtype=float)
    ends = np.arange(2, 10)
    got = cd.open_driveline({"gear": gear, "brk": brk}, ends, 3)
    # windows [k-2, k]: neutral throughout at k = 3, 4, 5; k = 6-8 hold gear 2, k = 8, 9 the brake
    assert got.tolist() == [False, True, True, True, False, False, False, False]


def test_loss_columns_act_only_in_gear_and_floor_the_speed():
    s = {"vel": np.array([1.0, 6.0, 6.0, 30.0]), "gear": np.array([1.0, 0.0, 2.0, 3.0])}
    reg = cd.with_losses(_road(s), s, GEARS, V_SCALE)(np.arange(4))
    p = reg.phi[:, reg.blocks[cd.POWER]][:, 0]
    np.testing.assert_allclose(p, [-V_SCALE / cd.V_MIN_MPS, 0.0, -V_SCALE / 6.0, -1.0])
    for g in GEARS:
        np.testing.assert_array_equal(reg.phi[:, reg.blocks[cd.loss_name(g)]][:, 0], -(s["gear"] == g).astype(float))


def test_open_driveline_windows_identify_the_road_load_under_drive_side_losses():
    """Noiseless data: with open-driveline windows, c0, c2, P and every d_g come back exactly; the plain
    A + C v^2 fit absorbs the losses as a larger c0 and a smaller c2 (the sedan's bias, docs/simulator.md)."""
    s = _series()
    ends = np.arange(30, len(s["vel"]))
    y = _target(s, ends)
    infos = {**ROAD, **cd.loss_infos(GEARS)}
    got = bs.weighted_solution(cd.with_losses(_road(s), s, GEARS, V_SCALE), ends, y, infos, 1e-12, None)
    np.testing.assert_allclose([got["c0"][0], got["c2"][0], got[cd.POWER][0]], [0.1, 0.35, 0.04], rtol=1e-5)
    np.testing.assert_allclose([got[cd.loss_name(g)][0] for g in GEARS], [0.05, 0.02, 0.01], rtol=1e-4, atol=1e-7)
    plain = bs.weighted_solution(_road(s), ends, y, ROAD, 1e-12, None)
    assert plain["c0"][0] > 0.15 and plain["c2"][0] < 0.35


def test_without_open_driveline_windows_the_road_load_and_losses_trade_exactly():
    """All in gear: c0 + delta with every d_g - delta fits the same data exactly, so c0 is not identified."""
    s = _series(open_share=0.0)
    ends = np.arange(30, len(s["vel"]))
    y = _target(s, ends)
    reg = cd.with_losses(_road(s), s, GEARS, V_SCALE)(ends)
    theta = np.zeros(reg.phi.shape[1])
    for name, x in {"c0": 0.1, "c2": 0.35, cd.POWER: 0.04, "dl_g1": 0.05, "dl_g2": 0.02, "dl_g3": 0.01}.items():
        theta[reg.blocks[name]] = x
    shifted = theta.copy()
    shifted[reg.blocks["c0"]] += 0.01
    for g in GEARS:
        shifted[reg.blocks[cd.loss_name(g)]] -= 0.01
    np.testing.assert_allclose(reg.phi @ theta, y, atol=1e-12)
    np.testing.assert_allclose(reg.phi @ shifted, y, atol=1e-12)
    assert not cd.open_driveline(s, ends, 25).any()


def test_effective_road_load_is_flagged_exactly_when_no_coast_down_one_is_identified():
    off = {"computed": False, "reason": "[road] drive_losses = false"}
    no_gear = {"computed": False, "reason": "no gear column"}
    few = {"computed": True, "flags": {"coastdown_road_load_A_N": "coast-down A not identified: 0 open-driveline windows"}}
    wide = {"computed": True, "flags": {"coastdown_road_load_C_N_per_mps2": "coast-down C not identified: its interval is wide"}}
    assert cd.effective_flags(off) == {} and cd.effective_flags(wide) == {}
    for case, why in ((no_gear, "no gear column"), (few, "0 open-driveline windows")):
        flags = cd.effective_flags(case)
        assert set(flags) == set(cd.ROAD_KEYS) and all(f.endswith(why) for f in flags.values())
