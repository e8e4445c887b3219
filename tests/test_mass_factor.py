"""The mass factor gamma_m of eq. (18) with rotating inertia: M_eff(G) = gamma_m(G) M (docs/equations.md).

Parity of every forward-pass implementation with a mass factor is in tests/test_parity.py; here: the spec and
option forms, recovery of the road load from data that obey M_eff(G) a = sum F, and one fit end to end.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from conftest import SCALES, random_params, random_series
from phvehicle.cli import main
from phvehicle.models.spec import SpecError, load_spec, mass_factors, spec_from_dict, spec_to_toml
from phvehicle.models.vehicle import build_vehicle


def test_mass_factor_forms_round_trip_and_refusals(tmp_path):
    assert load_spec().vehicle.mass_factor == (1.0,)
    one = spec_from_dict({"vehicle": {"mass_factor": 1.05}, "drive": {"gears": [1, 2]}})
    assert mass_factors(one) == (1.05, 1.05, 1.05)
    per_gear = spec_from_dict({"vehicle": {"mass_factor": [1.02, 1.3, 1.15, 1.08]}, "drive": {"gears": [1, 3]}})
    assert mass_factors(per_gear) == (1.02, 1.3, 1.08)  # neutral, gear 1, gear 3: indexed by gear number
    path = tmp_path / "spec.toml"
    path.write_text(spec_to_toml(per_gear), encoding="utf-8")
    assert load_spec(path).vehicle.mass_factor == (1.02, 1.3, 1.15, 1.08)
    assert per_gear.with_mass(1200.0).vehicle.mass_factor == per_gear.vehicle.mass_factor
    assert load_spec().with_mass_factor("1.01,1.2").vehicle.mass_factor == (1.01, 1.2)
    with pytest.raises(SpecError, match=r"\[vehicle\] mass_factor has 2 values \(gears 0 to 1\).*to gear 3"):
        spec_from_dict({"vehicle": {"mass_factor": [1.0, 1.1]}, "drive": {"gears": [1, 3]}})
    with pytest.raises(SpecError, match=r"\[vehicle\] mass_factor must be one or more numbers in \[1, 3\]"):
        spec_from_dict({"vehicle": {"mass_factor": 0.9}})
    for bad in ("0.5", "1.1,x", "inf", "4"):
        with pytest.raises(SpecError, match="--mass-factor"):
            load_spec().with_mass_factor(bad)


def test_a_per_gear_factor_on_a_log_without_gears_warns_and_uses_gear_1(short_drive_dir):
    from phvehicle.datasets.io import load_drive
    from phvehicle.models.resolve import resolve_spec

    drive = load_drive(short_drive_dir / "drive.csv", {"gear": "none"})
    res = resolve_spec(load_spec().with_mass_factor("1.02,1.3,1.1"), drive)
    assert res.spec.drive.gears == (1,) and mass_factors(res.spec) == (1.02, 1.3)
    assert any("no gear column: gear 1's gamma_m = 1.3 is used throughout" in w for w in res.warnings)
    assert not any("gamma_m" in w for w in resolve_spec(load_spec().with_mass_factor("1.04"), drive).warnings)


def _exact_drive(spec, n: int = 6000, seed: int = 2):
    """Series and a target that obey eq. (18) with `spec`'s mass factor exactly (random backbone values)."""
    vm = build_vehicle(spec, SCALES)
    values = random_params(vm, seed=seed)
    vm = build_vehicle(spec, SCALES, values)
    series = random_series(n, seed=seed)
    series["gear"] = np.rint(np.clip(series["gear"], 0, 3))
    from phvehicle.models.evaluate import graph_windows, run_graph

    ends = np.arange(max(vm.windows.values()) + 2, n)
    a = run_graph(vm, graph_windows(vm, series, ends), float64=True)["a_fir"]
    return series, ends, a, values


def test_stage1_recovers_road_load_from_data_with_rotating_inertia():
    """Data made by M_eff(G) a = sum F (gamma_m 1.03 in neutral to 1.30 in first gear): stage 1 with the same
    factors returns the true c0 and c2; with the paper's static mass it cannot, and c0 comes out low (the
    road-load deceleration of each gear is c0 / gamma_m(G))."""
    from phvehicle.training import stage1
    from phvehicle.training.regressors import backbone_regressors

    raw = {"drive": {"gears": [1, 2, 3]}, "residual": {"enabled": False}, "brake": {"motion_gate": False}}
    truth_spec = spec_from_dict({**raw, "vehicle": {"mass_factor": [1.03, 1.30, 1.12, 1.06]}})
    series, ends, target, values = _exact_drive(truth_spec)
    for spec, exact in ((truth_spec, True), (spec_from_dict(raw), False)):
        infos = build_vehicle(spec, SCALES).params
        res = stage1.solve_lsq_blocks(lambda e: backbone_regressors(spec, SCALES, series, e), ends, target,
                                      infos, 1e-12, series["gear"][ends], spec.drive.gears)
        got = res.values
        c0, c2 = float(np.ravel(got["c0"])[0]), float(np.ravel(got["c2"])[0])
        t0, t2 = float(np.ravel(values["c0"])[0]), float(np.ravel(values["c2"])[0])
        if exact:
            assert c0 == pytest.approx(t0, rel=1e-5) and c2 == pytest.approx(t2, rel=1e-5)
        else:
            assert c0 < 0.97 * t0


def test_fit_with_the_true_mass_factor_end_to_end(short_drive_dir, tmp_path):
    """`fit --set vehicle.mass_factor=...` with the simulated car's own M_eff(G) / M: the run stores the factors and reloads with
    them (evaluate, predict), the power identity of eq. (22) still closes with p_dot = gamma_m M a, and the
    predicted forces sum to gamma_m M a_hat."""
    truth = json.loads((short_drive_dir / "truth.json").read_text())
    m_eff = truth["effective_mass_per_gear"]
    gammas = [m_eff[str(g)] / truth["mass_kg"] for g in range(len(m_eff))]
    out = tmp_path / "run"
    arg = ",".join(f"{x:.6f}" for x in gammas)
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--set", f"vehicle.mass_factor={arg}", "--out", str(out), "--quiet",
                 "--set", "blackbox=false"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    spec = load_spec(out / "model" / "resolved.toml")
    assert spec.vehicle.mass_factor == tuple(round(x, 6) for x in gammas)
    assert any(n.startswith("mass factor gamma_m") and "(gear 1)" in n for n in m["notes"])
    d = m["diagnostics"]
    assert d["dissipativity_violations"] == 0 and d["power_identity_rms_error_W"] < 1e-6 * d["port_power_rms_W"]
    pred = tmp_path / "pred.csv"
    assert main(["predict", str(out), str(short_drive_dir / "drive.csv"), "--out", str(pred)]) == 0
    p = pd.read_csv(pred)
    total = p.F_drive_N - p.F_road_N - p.F_brake_N + p.F_grade_N + p.F_residual_N
    assert p.mass_factor.min() == pytest.approx(min(gammas), abs=1e-5) and p.mass_factor.max() > 1.1
    mass = json.loads((out / "model" / "state.json").read_text())["mass_kg"]
    np.testing.assert_allclose(total, p.mass_factor * mass * p.a_hat, rtol=1e-5, atol=0.05)  # 6 significant digits


def test_bad_mass_factor_exits_2_and_writes_nothing(short_drive_dir, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["fit", "--set", "vehicle.mass_factor=0.5", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "[vehicle] mass_factor" in err and len(err.splitlines()) == 1 and not out.exists()
    # two values, but the drive's gear column reaches gear 6: refused once the gears are known
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--set", "vehicle.mass_factor=1.02,1.2", "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "[vehicle] mass_factor has 2 values" in err and len(err.splitlines()) == 1 and not out.exists()
    fleet = tmp_path / "fleet"
    assert main(["fleet", str(short_drive_dir), "--set", "vehicle.mass_factor=x", "--out", str(fleet), "--quiet"]) == 2
    assert "[vehicle] mass_factor" in capsys.readouterr().err and not fleet.exists()


def test_trip_gain_and_payload_follow_the_mass_factor():
    """A trip 8 % heavier than the reference under eq. (18) with gamma_m = 1.25 in first and 1.05 in top gear:
    the per-trip gain divides the channels by each window's gamma_m as the balance does, so it comes out
    exactly, and the payload is gamma_m M (gamma_ref / gamma_k - 1) with the windows' mean gamma_m."""
    from phvehicle.fleet.payload import payloads, trip_gain

    rng = np.random.default_rng(3)
    n = 4000
    gamma = np.where(rng.random(n) < 0.3, 1.25, 1.05)
    s = np.cumsum(np.full(n, 1.0))
    drive, road, grade = rng.normal(0.5, 0.4, n), 0.02 + 0.1 * rng.random(n), rng.normal(0, 0.05, n)
    outputs = {"a_drive": drive, "a_road": road, "a_grade": grade, "a_brake": np.zeros(n), "a_res": np.zeros(n)}
    c0 = 0.02
    ends = np.arange(n)

    def target(ratio: float) -> np.ndarray:  # the trip's gain ratio on the force-over-mass channels
        return (ratio * (drive - (road - c0)) + grade - c0) / gamma

    ref = trip_gain(outputs, target(1.0), ends, s, c0, 200.0, 50, 7, 1.0 / gamma)
    heavy = trip_gain(outputs, target(1 / 1.08), ends, s, c0, 200.0, 50, 7, 1.0 / gamma)
    assert ref.gain == pytest.approx(1.0, abs=1e-9) and heavy.gain == pytest.approx(1 / 1.08, abs=1e-9)
    static = trip_gain(outputs, target(1.0), ends, s, c0, 200.0, 50, 7)  # the channels not divided: biased
    assert abs(static.gain - 1.0) > 0.03
    mean_gamma = float(np.mean(gamma))
    dm, label = payloads([ref, heavy], [True, False], 1500.0, [10.0, 10.0], mean_gamma)
    assert dm[1]["payload_kg"] == pytest.approx(0.08 * 1500.0 * mean_gamma, rel=1e-6) and "mass factor" in label
    assert payloads([ref, heavy], [True, False], 1500.0, [10.0, 10.0])[0][1]["payload_kg"] == pytest.approx(120.0, rel=1e-6)
