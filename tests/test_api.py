"""The Python API (phvehicle.api.VehicleModel): scikit-learn conventions, one code path with the CLI,
presets, the resolved spec, and the docs/api.md example run as written."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from conftest import REPO
from phvehicle import NotFittedError, SpecError, VehicleModel, load_drive
from phvehicle.cli import main

SHORT = {"epochs": 8, "bootstrap": 20}  # a short stage 2, the bootstrap kept (its intervals are compared too)


def _comparable(metrics: dict) -> dict:
    out = dict(metrics)
    out.pop("timings_s")
    return out


@pytest.fixture(scope="module")
def cli_run(short_drive_dir, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("api") / "cli"
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--out", str(out), "--quiet",
                 *[a for k, v in SHORT.items() for a in ("--set", f"{k}={v}")]]) == 0
    return out


@pytest.fixture(scope="module")
def api_model(short_drive_dir) -> VehicleModel:
    return VehicleModel(settings=SHORT).fit(load_drive(short_drive_dir / "drive.csv"))


def test_fit_through_the_api_and_the_cli_gives_identical_metrics(cli_run, api_model):
    cli_metrics = json.loads((cli_run / "metrics.json").read_text())
    assert _comparable(cli_metrics) == _comparable(api_model.metrics_)
    assert (cli_run / "model" / "state.json").read_bytes() == (api_model.run_.paths.state).read_bytes()


def test_resolved_spec_refits_the_run_bit_for_bit(cli_run, short_drive_dir, tmp_path):
    """`fit --model run/model/resolved.toml` with no other option: the same parameters, epochs and RMSE."""
    resolved = cli_run / "model" / "resolved.toml"
    import tomllib

    raw = tomllib.loads(resolved.read_text())
    assert raw.pop("protocol")["epochs"] == 8
    assert not [f"{t}.{k}" for t, table in raw.items() for k, v in table.items() if v == "auto"]
    again = tmp_path / "again"
    assert main(["fit", str(short_drive_dir / "drive.csv"), "--model", str(resolved), "--out", str(again),
                 "--quiet"]) == 0
    sa, sb = (json.loads((r / "model" / "state.json").read_text()) for r in (cli_run, again))
    assert sb["data"].pop("model_spec") == str(resolved) and sa["data"].pop("model_spec") != str(resolved)
    assert sa == sb  # every parameter to the last bit
    a, b = (json.loads((r / "metrics.json").read_text()) for r in (cli_run, again))
    for key in ("rmse_val", "rmse_train", "selected_epoch", "parameters", "diagnostics", "uncertainty", "free_run"):
        assert a[key] == b[key], key
    assert (again / "training_history.csv").read_bytes() == (cli_run / "training_history.csv").read_bytes()


def test_estimator_conventions(api_model):
    params = api_model.get_params()
    assert params == {"mass_kg": None, "preset": "best", "model": None, "seed": None, "settings": SHORT,
                      "verbose": False}
    clone = VehicleModel(**params)
    assert clone.get_params() == params and not hasattr(clone, "metrics_")
    assert clone.set_params(seed=3) is clone and clone.seed == 3
    with pytest.raises(ValueError, match="invalid parameter 'lr'"):
        clone.set_params(lr=1e-3)
    with pytest.raises(NotFittedError, match="not fitted"):
        clone.predict(pd.DataFrame())
    assert repr(VehicleModel(mass_kg=780, preset="paper")) == "VehicleModel(mass_kg=780, preset='paper')"
    assert all(name.endswith("_") for name in vars(api_model) if not name.startswith("_")
               and name not in params)


def test_predict_forces_simulate_and_reload(api_model, short_drive_dir, tmp_path):
    drive = load_drive(short_drive_dir / "drive.csv")
    a_hat = api_model.predict(drive)
    table = api_model.forces(drive)
    n_h = api_model.spec_.n_h
    assert a_hat.shape == (drive.n,) and np.isnan(a_hat[: n_h - 1]).all()
    np.testing.assert_array_equal(a_hat[~np.isnan(a_hat)], table["a_hat"].to_numpy())
    # eq. (15)/(18): the channel forces, each with its sign in the balance, sum to M a_hat
    from phvehicle.models.registry import kinds

    total = sum(k.sign * table[f"F_{k.name}_N"] for k in kinds() if f"F_{k.name}_N" in table)
    np.testing.assert_allclose(total, api_model.spec_.mass * table["a_hat"], atol=1e-3, rtol=1e-6)
    v = api_model.simulate(drive, v0=10.0)
    first = int(np.flatnonzero(~np.isnan(v))[0])
    assert v[first] == 10.0 and np.nanmin(v) >= 0.0
    run = api_model.save(tmp_path / "run")
    with pytest.raises(ValueError, match="already exists"):
        api_model.save(run)
    loaded = VehicleModel.load(run)
    np.testing.assert_array_equal(loaded.predict(drive), a_hat)
    assert loaded.parameters_ == api_model.parameters_ and loaded.result_ is None
    paths = loaded.export(tmp_path / "exp", format="torch")
    assert [p.name for p in paths][1:] == ["blackbox.py"] and all(p.is_file() for p in paths)  # the black box beside it
    with pytest.raises(ValueError, match="inside the run folder"):
        loaded.export(run / "x", format="json")


def test_presets_and_settings_resolve_as_documented():
    paper = VehicleModel(preset="paper").resolve()
    assert (paper.protocol.stage1, paper.protocol.residual_lr, paper.protocol.epochs) == ("lsq", "paper", 180)
    assert paper.spec.residual.bound_mps2 == 0.45 and not paper.spec.drive.regen and not paper.spec.inertia.enabled
    cfg = paper.config
    assert (cfg.lr, cfg.max_epochs, cfg.patience, cfg.batch, cfg.lambda_fir, cfg.lambda_delta) == \
        (2e-4, 180, 80, 4096, 3e-5, 5e-3)  # section 4 and eq. (41)
    mine = VehicleModel(preset="paper", seed=5, settings={"epochs": 40, "residual.bound_mps2": "auto"}).resolve()
    assert mine.protocol.seed == 5 and mine.protocol.epochs == 40 and "residual.bound_mps2" in mine.spec.auto
    assert mine.protocol.stage1 == "lsq"  # the rest of the preset stays
    with pytest.raises(SpecError, match="unknown protocol key 'stage2'"):
        VehicleModel(settings={"stage2": "x"}).resolve()
    with pytest.raises(SpecError, match="preset 'fast'"):
        VehicleModel(preset="fast").resolve()


@pytest.mark.parametrize("flag, replacement", [("--stage1", "--set stage1=VALUE"), ("--no-blackbox", "--set blackbox=false"),
                                               ("--residual-bound", "--set residual.bound_mps2=VALUE")])
def test_folded_options_say_what_replaced_them(flag, replacement, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["fit", flag, "x", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{flag} is now {replacement}" in err and not out.exists()


def test_fit_has_at_most_ten_options():
    from phvehicle.arguments import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices["fit"]
    options = [a for a in sub._actions if a.option_strings and a.dest != "help"]
    assert len(options) <= 10, [a.option_strings for a in options]


def _blocks(lang: str) -> list[str]:
    text = (REPO / "docs" / "api.md").read_text()
    return re.findall(rf"^```{lang}\n(.*?)^```", text, re.M | re.S)


def test_docs_api_example_runs_as_written(tmp_path, monkeypatch, capsys):
    """docs/api.md's bash block through the CLI, then its python block, in a scratch folder."""
    import shlex

    monkeypatch.chdir(tmp_path)
    (bash,) = _blocks("bash")
    argv = shlex.split(bash.strip())
    assert argv[0] == "phvehicle" and main(argv[1:]) == 0
    (python,) = _blocks("python")
    exec(compile(python, "docs/api.md", "exec"), {"__name__": "docs_api"})
    assert (tmp_path / "demo_run" / "metrics.json").is_file()
    assert any(p.suffix == ".py" for p in (tmp_path / "demo_export").iterdir())


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch):
    """README.md's 'Use the model in Python': its bash line through the CLI, then its python block."""
    import shlex

    monkeypatch.chdir(tmp_path)
    section = (REPO / "README.md").read_text().split("## Use the model in Python", 1)[1].split("\n## ", 1)[0]
    (bash,) = re.findall(r"^```bash\n(.*?)^```", section, re.M | re.S)
    (python,) = re.findall(r"^```python\n(.*?)^```", section, re.M | re.S)
    argv = shlex.split(bash.strip())
    assert argv[0] == "phvehicle" and main(argv[1:]) == 0
    exec(compile(python, "README.md", "exec"), {"__name__": "readme"})
    assert (tmp_path / "demo_run" / "metrics.json").is_file() and any((tmp_path / "demo_export").iterdir())
