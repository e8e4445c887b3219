"""The spec's "auto" keys follow the channels the data has; the run stores the resolved spec."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from phvehicle.cli import main
from phvehicle.datasets.io import load_drive, parse_column_map
from phvehicle.models.resolve import complete_drive, resolve_bound, resolve_spec
from phvehicle.models.spec import RESIDUAL_FEATURES, SpecError, check_drive, load_spec, spec_from_dict, spec_to_toml

NO_GEAR_BRAKE_ALT = "gear=none,brk=none,alt=none"


def test_auto_resolves_an_ev_log_without_gear_brake_or_altitude(short_drive_dir):
    drive = load_drive(short_drive_dir / "drive.csv", parse_column_map(NO_GEAR_BRAKE_ALT))
    r = resolve_spec(load_spec(), drive)
    s = r.spec
    assert s.resolved and s.drive.enabled and s.drive.gears == (1,)
    assert not s.brake.enabled and not s.grade.enabled and s.road.enabled
    assert s.residual.features == ("drive_history", "drive_increments", "velocity_history", "velocity")
    assert any("single-speed" in n for n in r.notes)
    assert any("no brake column" in w for w in r.warnings) and any("no altitude" in w for w in r.warnings)
    full = complete_drive(s, drive)
    assert full.has("gear") and np.all(full.column("gear") == 1.0) and not drive.has("gear")
    check_drive(s, full)  # nothing missing


def test_auto_with_every_column_is_the_papers_model(short_drive_dir):
    drive = load_drive(short_drive_dir / "drive.csv")
    s = resolve_spec(load_spec(), drive).spec
    assert s.drive.gears == tuple(int(g) for g in np.unique(drive.column("gear")) if g >= 1)
    assert s.brake.enabled and s.grade.enabled and s.grade.mode == "profile"
    assert s.residual.features == RESIDUAL_FEATURES


def test_explicit_keys_are_kept_and_checked(short_drive_dir):
    drive = load_drive(short_drive_dir / "drive.csv", parse_column_map("gear=none"))
    spec = spec_from_dict({"drive": {"gears": [1, 2]}, "brake": {"enabled": False}}, "two.toml")
    s = resolve_spec(spec, drive).spec
    assert s.drive.gears == (1, 2) and not s.brake.enabled
    with pytest.raises(SpecError, match=r"column 'gear' needed by the drive channel of two.toml .*gears = \[1\]"):
        check_drive(s, complete_drive(s, drive))
    single = resolve_spec(spec_from_dict({"drive": {"gears": [1]}}), drive).spec
    check_drive(single, complete_drive(single, drive))  # a single-speed spec needs no gear column


def test_resolved_spec_round_trips_through_toml(short_drive_dir, tmp_path):
    drive = load_drive(short_drive_dir / "drive.csv", parse_column_map("brk=none"))
    auto_b = spec_from_dict({"residual": {"bound_mps2": "auto"}}).with_mass(1440.0)
    assert "residual.bound_mps2" in auto_b.auto and "residual.bound_mps2" not in load_spec().auto
    s, note = resolve_bound(resolve_spec(auto_b, drive).spec, 0.2)
    assert s.resolved and abs(s.residual.bound_mps2 - 0.45 * 0.2 / 0.1087) < 1e-12 and "auto" in note
    assert resolve_bound(resolve_spec(auto_b, drive).spec, 0.05)[0].residual.bound_mps2 == 0.45
    path = tmp_path / "spec.toml"
    path.write_text(spec_to_toml(s, "resolved"), encoding="utf-8")
    back = load_spec(path)
    assert back.resolved and back.replace(source=s.source) == s
    assert load_spec().auto and not spec_from_dict({"drive": {"gears": "auto"}}).resolved
    with pytest.raises(SpecError, match=r'\[grade\] enabled must be bool or "auto", got 1'):
        spec_from_dict({"grade": {"enabled": 1}})


def test_fit_without_spec_on_a_log_without_gear_and_brake(short_drive_dir, tmp_path):
    """One command, no spec: the run stores the resolved spec; predict flags extrapolation."""
    csv = tmp_path / "ev.csv"
    frame = pd.read_csv(short_drive_dir / "drive.csv")
    frame.drop(columns=[c for c in frame.columns if c.lower() in ("gear", "brk")]).to_csv(csv, index=False)
    out = tmp_path / "run"
    assert main(["fit", str(csv), "--columns", "gear=none,brk=none", "--out", str(out), "--quiet", "--set", "blackbox=false",
                 "--set", "bootstrap=0"]) == 0
    m = json.loads((out / "metrics.json").read_text(encoding="utf-8"))
    assert list(m["parameters"]["drive_kernels"]) == ["1"] and m["parameters"]["brake_kernel"] is None
    assert any("single-speed" in n for n in m["notes"]) and any("no brake column" in w for w in m["warnings"])
    # one kernel and no neutral: a command offset moves A, so A and c0 are flagged wherever flags are read
    assert m["parameters"]["road_load_A_identified"] is False
    # (without a bootstrap, so the flags are the confound's alone)
    confound = "road load A not identified: " + m["parameters"]["road_load_A_confound"]["reason"]
    assert m["uncertainty"]["not_identified"] == {"road_load_A_N": confound, "c0": confound}
    assert m["warnings"].count(confound) == 1
    assert "(not identified: confounded with a command offset" in (out / "report.md").read_text(encoding="utf-8")
    spec = load_spec(out / "model" / "resolved.toml")
    assert spec.resolved and spec.drive.gears == (1,) and not spec.brake.enabled and spec.residual.bound_mps2 == 0.45
    x = m["extrapolation"]
    assert set(x["input_ranges"]) == {"vel", "trq", "grade"} and 0.0 <= x["share_outside"] <= 1.0
    v_lo, v_hi = x["input_ranges"]["vel"]
    pred = tmp_path / "pred.csv"
    fast = tmp_path / "fast.csv"
    frame = pd.read_csv(csv)
    frame["vel"] = frame["vel"] * 1.5  # faster than anything in training
    frame.to_csv(fast, index=False)
    assert main(["predict", str(out), str(fast), "--columns", "gear=none,brk=none", "--out", str(pred)]) == 0
    p = pd.read_csv(pred)
    assert set(p["flag_outside_training_range"].unique()) <= {0, 1}
    fast_rows = p["vel"] > v_hi
    assert fast_rows.any() and p.loc[fast_rows, "flag_outside_training_range"].eq(1).all()


def test_auto_bound_candidates_are_the_paper_bound_and_the_ratio_bound():
    from phvehicle.models.resolve import bound_candidates, bound_spec

    auto_b = spec_from_dict({"residual": {"bound_mps2": "auto"}})
    assert bound_candidates(load_spec(), 0.3) == (0.45,)  # an explicit bound is the only candidate
    assert bound_candidates(auto_b, 0.05) == (0.45,)  # the ratio bound is 0.45 itself
    assert bound_candidates(auto_b, 0.11) == (0.45,)  # within 10 % of it: no second selection
    lo, hi = bound_candidates(auto_b, 0.3)
    assert lo == 0.45 and abs(hi - 0.45 * 0.3 / 0.1087) < 1e-12
    chosen = bound_spec(auto_b, hi)
    assert chosen.residual.bound_mps2 == hi and "residual.bound_mps2" not in chosen.auto


def test_auto_bound_is_chosen_on_the_monitor_segment(short_drive_dir, tmp_path):
    """A speed-dependent force of 1.2 m/s^2 amplitude that no backbone channel can represent: with
    bound_mps2 = "auto" the epoch selection runs for both bounds, and the bound kept is the one with the lower
    monitor loss at its selected epoch (which one wins is the drive's outcome, not asserted)."""
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    frame = pd.read_csv(short_drive_dir / "drive.csv")
    frame["acc"] = frame["acc"] + 1.2 * np.sin(frame["vel"] / 2.0)
    csv = tmp_path / "drive.csv"
    frame.to_csv(csv, index=False)
    drive = load_drive(csv)
    spec = spec_from_dict({"residual": {"bound_mps2": "auto"}})
    cfg = TrainConfig(max_epochs=40, patience=40, bootstrap_replicates=0)
    res = pipeline.fit(drive, spec, cfg, blackbox=False, parallel=False)
    note = next(n for n in res.notes if "chosen on the monitor segment" in n)
    losses = [float(x.split(": ")[1].rstrip(")")) for x in note.split("epoch ")[1].split(", ")]
    bounds = [float(x.split("B = ")[1].split(":")[0]) for x in note.split("epoch ")[1].split(", ")]
    assert len(losses) == 2 and bounds[0] == 0.45 and bounds[1] > 0.9, note
    assert res.spec.residual.bound_mps2 == pytest.approx(bounds[int(np.argmin(losses))], abs=5e-4)
    assert res.spec.resolved and "residual.bound_mps2" not in res.spec.auto


def test_residual_bound_option_overrides_the_spec():
    spec = load_spec()
    assert "residual.bound_mps2" in spec.with_bound("auto").auto
    fixed = spec_from_dict({"residual": {"bound_mps2": "auto"}}).with_bound("0.8")
    assert fixed.residual.bound_mps2 == 0.8 and "residual.bound_mps2" not in fixed.auto
    for bad in ("-1", "inf", "big", "11"):
        with pytest.raises(SpecError, match="--residual-bound"):
            spec.with_bound(bad)


def test_residual_bound_option_refuses_bad_values_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["fit", "--set", "residual.bound_mps2=huge", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "[residual] bound_mps2" in err and "with --set" in err and len(err.splitlines()) == 1 and not out.exists()


def test_residual_lr_auto_is_chosen_on_the_monitor_segment(short_drive_dir):
    """`residual_lr = "auto"`: the epoch selection runs at the paper's 2e-4 and at Adam's 1e-3, and the rate with
    the lower monitor loss at its selected epoch is kept, in the config the final residual is trained with."""
    from phvehicle.training import pipeline
    from phvehicle.training.config import TrainConfig

    cfg = TrainConfig(max_epochs=40, patience=40, bootstrap_replicates=0, residual_lr="auto")
    res = pipeline.fit(load_drive(short_drive_dir / "drive.csv"), load_spec(), cfg, blackbox=False, parallel=False)
    rows = res.residual_choice
    assert [r["lr"] for r in rows] == [2e-4, 1e-3] and all(r["bound_mps2"] == 0.45 for r in rows)
    best = min(rows, key=lambda r: (r["monitor_loss"], r["lr"]))
    assert res.config.lr == best["lr"] and res.selected_epoch == best["selected_epoch"]
    assert rows[0]["monitor_loss"] != rows[1]["monitor_loss"]  # two real trainings, not one reused
    note = next(n for n in res.notes if n.startswith("residual learning rate"))
    assert f"lr = 0.0002: {rows[0]['monitor_loss']:.5f}" in note and f"lr = 0.001: {rows[1]['monitor_loss']:.5f}" in note
    paper = TrainConfig(max_epochs=40, patience=40, bootstrap_replicates=0)
    assert paper.lr_candidates() == (2e-4,) and pipeline.fit(
        load_drive(short_drive_dir / "drive.csv"), load_spec(), paper, blackbox=False, parallel=False).residual_choice is None


def test_residual_lr_values(tmp_path, capsys):
    from phvehicle.training.config import TrainConfig

    assert TrainConfig(residual_lr="auto").lr_candidates() == (2e-4, 1e-3)
    fixed = TrainConfig(residual_lr="5e-4")
    assert fixed.lr == 5e-4 and fixed.lr_candidates() == (5e-4,)
    for bad in ("fast", "0", "-1e-3", "nan", "2"):
        with pytest.raises(ValueError, match="residual_lr"):
            TrainConfig(residual_lr=bad)
    out = tmp_path / "run"
    assert main(["fit", "--set", "residual_lr=fast", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "residual_lr 'fast'" in err[0] and not out.exists()
